"""The deductive engine: facts, safety axioms, five-level arbitration in Clingo.

    from nsjax.reasoning import decide
    d = decide({"ego": {"speed": 6.9, "command": "straight"}, "objects": [...]})
    d.action, d.speed, d.tier, d.trace

Parts: `scene` (the JSON contract), `facts` (encoder), `axioms/*.lp` (static
base), `validate` (rule validation), `engine` (Clingo arbitration),
`extractors` (rule extractors by name), `api` (decide, Reasoner),
`precompute` (decisions for a sample store, written to the decisions store
`nsjax.data.decisions`), `score` (agreement with the driver).
"""

from nsjax.reasoning.api import Decision, Reasoner, decide
from nsjax.reasoning.scene import SceneError, load_scene, scene_from_sample, validate_scene

__all__ = ["Decision", "Reasoner", "SceneError", "decide", "load_scene", "scene_from_sample", "validate_scene"]

"""What a closed-loop run found, apart from writing it: `SimReport`, built by `sim_report` from the rollouts.

The report is plain data: a test builds one from hand-made scores, and the
command line (`nsjax.cli.sim`) turns it into metrics.json with `to_json`
and writes it once, through `nsjax.io`.
"""

from __future__ import annotations

import dataclasses

from nsjax.sim import metrics
from nsjax.sim.loop import Rollout
from nsjax.sim.world import LoggedScene

CENTRE_LINES = "centre lines buffered by 2 m"


@dataclasses.dataclass(frozen=True)
class SimReport:
    """One closed-loop run: its settings, the scores (`nsjax.sim.metrics.aggregate`) and its speed.

    Attributes:
      policy: the policy's name (`nsjax.sim.policies.POLICIES`).
      store: the sample store simulated, as given.
      reactive: whether vehicles braked for the ego (`nsjax.sim.reactive`).
      drivable_area: how the drivable area was built (`drivable_area_note`).
      perception: what the policy saw of the agents (`nsjax.sim.perception.SimPerception.describe`), None: the
        true agents.
      scores: `nsjax.sim.metrics.aggregate` of the per-scene scores (`scene_entry`): the means, the collision
        counts and `per_scene`.
      wall_seconds: s the simulation itself took (not loading, scoring or writing).
    """

    policy: str
    store: str
    reactive: bool
    drivable_area: str
    perception: dict | None
    scores: dict
    wall_seconds: float

    @property
    def simulated_scene_seconds(self) -> float:
        """s simulated, summed over scenes."""
        return sum(e["simulated_seconds"] for e in self.scores["per_scene"])

    @property
    def realtime_factor(self) -> float | None:
        """Simulated scene-seconds per wall second (None when no wall time passed)."""
        return round(self.simulated_scene_seconds / self.wall_seconds, 2) if self.wall_seconds > 0 else None

    def to_json(self) -> dict:
        """metrics.json: the settings, the scores, then the speed (the keys in the order readers have seen)."""
        return {"policy": self.policy, "store": self.store, "reactive": self.reactive,
                "drivable_area": self.drivable_area, "perception": self.perception, **self.scores,
                "speed": {"wall_seconds": round(self.wall_seconds, 3), "simulated_scene_seconds": self.simulated_scene_seconds,
                          "simulated_seconds_per_wall_second": self.realtime_factor}}  # fmt: skip


def drivable_area_note(outlined: int, scenes: int, *, polygons_given: bool) -> str:
    """How the drivable area was built: lane polygons on `outlined` of `scenes` scenes where they were given."""
    if not polygons_given:
        return CENTRE_LINES
    return f"lane polygons + {CENTRE_LINES} on {outlined} of {scenes} scenes, {CENTRE_LINES} on the others"


def scene_entry(scene: LoggedScene, rollout: Rollout) -> dict:
    """One scene's scores (`nsjax.sim.metrics.score_scene`), its drivable area and its decisions (None when the
    policy never decided)."""
    entry = metrics.score_scene(scene, rollout)
    entry["drivable_area"] = "lane polygons + centre lines" if scene.lane_polygons else "centre lines"
    entry["decisions"] = rollout.decisions if any(d is not None for d in rollout.decisions) else None
    return entry


def sim_report(scenes: list[LoggedScene], rollouts: list[Rollout], *, policy: str, store: str, reactive: bool,
               polygons_given: bool, perception: dict | None, wall_seconds: float) -> SimReport:  # fmt: skip
    """The report of a run that simulated `rollouts` of `scenes`; `polygons_given`: lane polygons were offered
    (`--lane-polygons`), whether or not they outlined every scene."""
    outlined = sum(s.lane_polygons > 0 for s in scenes)
    return SimReport(
        policy=policy, store=store, reactive=bool(reactive),
        drivable_area=drivable_area_note(outlined, len(scenes), polygons_given=polygons_given),
        perception=perception, scores=metrics.aggregate([scene_entry(s, r) for s, r in zip(scenes, rollouts)]),
        wall_seconds=wall_seconds,
    )  # fmt: skip

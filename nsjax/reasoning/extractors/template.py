"""The `template` extractor: deterministic, offline, the default.

It writes 3-6 scene-adaptive rules: which rules appear depends on what the
facts contain (vulnerable road users, a slower lead vehicle with a free lane
beside it, stopped traffic ahead, a turn command with traffic on that side,
cones or barriers beside the path), and their thresholds are instantiated
from the frame (the ego's stopping distance and speed, snapped up to a few
levels so that similar situations give equal rule texts and the engine
reuses their grounding).
The rules go through the same validation as an LLM's.
"""

from __future__ import annotations

import time

from nsjax.reasoning.extractors.base import Extraction

TEMPLATE_VERSION = "template-v3"  # part of the cache key: bump when the rules change


def _bucket(x: float, levels: tuple[int, ...]) -> int:
    """The smallest level >= x (the largest if none): few distinct thresholds, so rules repeat across
    frames and the engine grounds each once (every distinct rule costs every later solve a little)."""
    for level in levels:
        if x <= level:
            return level
    return levels[-1]


NEAR_LEVELS = (15, 30, 45)  # m
SLOWER_LEVELS = (4, 8, 12)  # m/s
STOPPED_LEVELS = (20, 40, 60)  # m


def _parse_objects(facts_text: str):
    """(slot, category, distance, speed, rel_pos, attribute) of each object/8 fact line."""
    out = []
    for line in facts_text.splitlines():
        if line.startswith("object("):
            a = line[7:-2].split(",")
            out.append((int(a[0]), a[1], int(a[2]), int(a[3]), a[5], a[6]))
    return out


def _scalar(facts_text: str, name: str):
    key = name + "("
    for line in facts_text.splitlines():
        if line.startswith(key):
            v = line[len(key):-2]
            return int(v) if v.lstrip("-").isdigit() else v
    return None


def template_rules(scene: dict, facts_text: str) -> list[str]:
    """The rule texts for one frame (pure function of the scene and its facts).

    Each rule keeps its ground size small (one object literal, at most one
    integer compared, thresholds from a few levels): every distinct rule
    stays in the engine's pool and costs every later solve a little.
    """
    objs = _parse_objects(facts_text)
    flags = set(facts_text.splitlines())
    ego_v = float(scene["ego"]["speed"])
    stop = _scalar(facts_text, "stop_distance") or 0
    lead = _scalar(facts_text, "lead")
    command = scene["ego"]["command"]
    near = _bucket(stop + 5, NEAR_LEVELS)
    rules = []
    for cat in ("pedestrian", "cyclist"):
        if any(o[1] == cat and o[5] == "moving" and o[2] < near for o in objs):
            rules.append(f"suggestion(keep_lane, slow, safety) :- object(I, {cat}, D, _, _, _, moving, _), D < {near}.")
    lead_obj = next((o for o in objs if o[0] == lead), None)
    if lead_obj is not None:
        if lead_obj[3] + 2 < ego_v and lead_obj[5] == "moving":
            slower = _bucket(ego_v - 2, SLOWER_LEVELS)  # m/s: the lead is ~2+ m/s slower than the ego
            for side in ("left", "right"):
                if f"{side}_lane_free." in flags:
                    rules.append(f"suggestion(change_lane_{side}, normal, efficiency) :- lead(I), "
                                 f"object(I, vehicle, _, V, _, _, moving, _), V < {slower}, {side}_lane_free.")
                    break
        if lead_obj[5] == "stopped":
            rules.append("suggestion(keep_lane, slow, efficiency) :- lead(I), object(I, vehicle, _, _, _, _, stopped, _).")
        rules.append("suggestion(keep_lane, slow, safety) :- lead(I), headway(H), H < 20.")
    if command in ("left", "right"):
        sector = f"front_{command}"
        for cat in ("vehicle", "cyclist", "pedestrian"):
            if any(o[1] == cat and o[4] == sector and o[5] == "moving" and o[2] < 20 for o in objs):
                rules.append(f"suggestion(turn_{command}, creep, safety) :- command({command}), "
                             f"object(I, {cat}, D, _, _, {sector}, moving, _), D < 20.")
    for cat in ("barrier", "traffic_cone"):
        for side in ("front_left", "front_right"):
            if any(o[1] == cat and o[4] == side and o[2] < 10 for o in objs):
                rules.append(f"suggestion(keep_lane, slow, comfort) :- object(I, {cat}, D, _, _, {side}, _, _), D < 10.")
    generic = [
        "suggestion(keep_lane, normal, efficiency) :- command(straight), not lead(_), not entering_path(_).",
        "suggestion(keep_lane, creep, safety) :- in_path(I), within_stop(I).",
        "suggestion(keep_lane, current, comfort) :- current_speed(normal), not in_path(_).",
    ]
    for g in generic:
        if len(rules) >= 3:
            break
        rules.append(g)
    return rules[:6]


class TemplateExtractor:
    """Deterministic rules from the facts (see the module docstring)."""

    name = "template"
    model = TEMPLATE_VERSION
    prompt_hash = TEMPLATE_VERSION

    def __init__(self, config=None):
        self.config = config

    @classmethod
    def from_config(cls, config) -> "TemplateExtractor":
        return cls(config)

    def extract(self, scene: dict, facts: str) -> Extraction:
        t0 = time.perf_counter()
        rules = template_rules(scene, facts)
        return Extraction(rules=rules, source="template", elapsed_ms=(time.perf_counter() - t0) * 1e3,
                          meta={"model": TEMPLATE_VERSION})

"""The `template` extractor: deterministic, offline, the default.

It writes 3-6 scene-adaptive rules: which rules appear depends on what the
facts contain (vulnerable road users entering the path corridor, a slower
lead vehicle with a free lane beside it, stopped traffic ahead, a closing
lead, a turn command with traffic entering the turn's corridor), every rule
is conditioned on the corridor and keeps the command's route action in its
head, and the few thresholds are instantiated from the frame (the ego's
speed, snapped up to a few levels so that similar situations give equal rule
texts and the engine reuses their grounding).
The rules go through the same validation as an LLM's.
"""

from __future__ import annotations

import time

from nsjax.reasoning.extractors.base import Extraction

TEMPLATE_VERSION = "template-v5"  # part of the cache key: bump when the rules change


def _bucket(x: float, levels: tuple[int, ...]) -> int:
    """The smallest level >= x (the largest if none): few distinct thresholds, so rules repeat across
    frames and the engine grounds each once (every distinct rule costs every later solve a little)."""
    for level in levels:
        if x <= level:
            return level
    return levels[-1]


SLOWER_LEVELS = (4, 8, 12)  # m/s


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
            v = line[len(key) : -2]
            return int(v) if v.lstrip("-").isdigit() else v
    return None


ROUTE_ACTION = {"left": "turn_left", "right": "turn_right", "straight": "keep_lane"}


def template_rules(scene: dict, facts_text: str) -> list[str]:
    """The rule texts for one frame (pure function of the scene and its facts).

    Every rule looks at the path corridor (`in_path`, `entering_path`, the
    lead, which is in the path, or their absence), and every slow-down keeps
    the route action of the command (`turn_left` under `command(left)`), so
    that no rule contradicts the axioms' composition of speed and route.
    Each rule keeps its ground size small (one object literal, no distance
    compared where the corridor test already bounds it, thresholds from a few
    levels): every distinct rule stays in the engine's pool and costs every
    later solve a little.
    """
    objs = _parse_objects(facts_text)
    flags = set(facts_text.splitlines())
    ego_v = float(scene["ego"]["speed"])
    lead = _scalar(facts_text, "lead")
    command = scene["ego"]["command"]
    route = ROUTE_ACTION[command]
    if command == "straight":  # a lane that turns is driven as the turn (axioms: lane_turn)
        route = next((f"turn_{side}" for side in ("left", "right") if f"path_bends({side})." in facts_text), route)
    when = f"command({command}), "
    entering = {int(line[len("entering_path(") : -2]) for line in flags if line.startswith("entering_path(")}
    rules = []
    for cat in ("pedestrian", "cyclist"):
        # a moving VRU crossing into the corridor ahead (entering: it is there while the ego arrives, within
        # the ego's stopping distance or 3 s of driving): slow down, on the route
        if any(o[1] == cat and o[5] == "moving" and o[0] in entering for o in objs):
            rules.append(
                f"suggestion({route}, slow, safety) :- {when}entering_path(I), object(I, {cat}, _, _, _, _, moving, _)."
            )
    lead_obj = next((o for o in objs if o[0] == lead), None)
    if lead_obj is not None:
        # a lead moving at under half the ego's speed is worth passing when a lane beside is free
        if lead_obj[3] + 2 < ego_v and 2 * lead_obj[3] < ego_v and lead_obj[5] == "moving" and command == "straight":
            slower = _bucket(ego_v - 2, SLOWER_LEVELS)  # m/s: the lead is ~2+ m/s slower than the ego
            for side in ("left", "right"):
                if f"{side}_lane_free." in flags:
                    rules.append(
                        f"suggestion(change_lane_{side}, normal, efficiency) :- lead(I), "
                        f"object(I, vehicle, _, V, _, _, moving, _), V < {slower}, {side}_lane_free."
                    )
                    break
        if lead_obj[5] == "stopped" and lead_obj[1] == "vehicle" and lead_obj[2] < 40:
            # a queue ahead beyond the stopping distance: approach it at `slow` (the axioms take over nearer)
            rules.append(
                f"suggestion({route}, slow, efficiency) :- {when}lead(I), "
                "object(I, vehicle, _, _, _, _, stopped, _), not current_speed(zero)."
            )
        if "headway(" in facts_text:  # stated only while the ego closes in on its lead
            rules.append(f"suggestion({route}, slow, safety) :- {when}lead(I), headway(H), H < 20.")
    if command in ("left", "right"):
        for cat in ("vehicle", "cyclist", "pedestrian"):
            if any(o[1] == cat and o[5] == "moving" and o[2] < 20 and o[0] in entering for o in objs):
                rules.append(
                    f"suggestion(turn_{command}, creep, safety) :- command({command}), "
                    f"entering_path(I), object(I, {cat}, _, _, _, _, moving, _)."
                )
    generic = [
        "suggestion(keep_lane, normal, efficiency) :- command(straight), not lead(_), not entering_path(_), "
        "not current_speed(zero).",
        f"suggestion({route}, creep, safety) :- {when}in_path(I), within_stop(I).",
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
    def from_config(cls, config) -> TemplateExtractor:
        return cls(config)

    def extract(self, scene: dict, facts: str) -> Extraction:
        t0 = time.perf_counter()
        rules = template_rules(scene, facts)
        return Extraction(
            rules=rules,
            source="template",
            elapsed_ms=(time.perf_counter() - t0) * 1e3,
            meta={"model": TEMPLATE_VERSION},
        )

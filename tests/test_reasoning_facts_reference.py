"""The facts encoder's object facts against a straightforward reference: one object at a time, in plain Python.

The encoder vectorises what ranks the objects and tests the kept ones in
plain Python (numpy's cost is per call, not per object); the reference
below follows the definitions of nsjax/reasoning/facts.py's docstring
object by object. It shares only the centre-line projection
(`to_path_frame`, tested in test_reasoning_corridor.py), called on the same
batches of points as the encoder: beyond a bend's outer vertex the two
segments meeting there are equally near, and the rounding of the batch's
matrix product picks one. Random
scenes with map paths, command arcs and the straight corridor, some on a
0.5 m grid (ties and exact boundaries).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from nsjax import vocab
from nsjax.reasoning import config as rconfig
from nsjax.reasoning import facts as F
from nsjax.reasoning.scene import validate_scene

CFG = rconfig.get_section()
SLOT_PREDICATES = (
    "object",
    "in_path",
    "entering_path",
    "within_stop",
    "occluding",
    "passable",
    "evadable",
    "lead",
    "lead_pulling_away",
    "headway",
    "side_clear",
)


def _path_points(prepared, xy: list) -> list:
    """(s, d, theta) of each point (x, y) of `xy` in one batch (the ego frame for the straight corridor)."""
    if prepared is None or not xy:
        return [(x, y, 0.0) for x, y in xy]
    return list(zip(*(a.tolist() for a in F.to_path_frame(prepared, np.array(xy)))))


def _reference_object(o: dict, path_point: tuple, v: float, c) -> dict:
    """Every quantity of one object (dict of the scene, (s, d, theta) of its centre) by the docstring's
    definitions; `entering` before the curved corridor's check (`_crossing_hits`)."""
    front, hw_ego = c.ego_center_x + 0.5 * c.ego_length, 0.5 * c.ego_width
    rear, hw = front - c.ego_length, hw_ego + c.path_margin
    s, d, theta = path_point
    vx = o["vx"] * math.cos(theta) + o["vy"] * math.sin(theta)
    vy = -o["vx"] * math.sin(theta) + o["vy"] * math.cos(theta)
    yaw = o["yaw"] - theta
    ex = 0.5 * (abs(math.cos(yaw)) * o["length"] + abs(math.sin(yaw)) * o["width"])
    ey = 0.5 * (abs(math.sin(yaw)) * o["length"] + abs(math.cos(yaw)) * o["width"])
    x0, x1, y0, y1 = s - ex, s + ex, d - ey, d + ey
    gap_x, gap_y = max(x0 - front, rear - x1, 0.0), max(y0 - hw_ego, -hw_ego - y1, 0.0)
    left, right = y0 > hw, y1 < -hw
    in_path = not left and not right and x1 > rear and x0 < front + c.path_length
    # crossing ahead (across more than twice as fast as along) and out of the corridor by
    # crossing_clear_margin s before the ego's front gets there at the ego's speed: not in its path
    if in_path and abs(vy) >= c.moving_speed and abs(vy) > 2.0 * abs(vx) and x0 > front:
        t_out = (hw - y0) / vy if vy > 0 else (y1 + hw) / -vy
        in_path = t_out + c.crossing_clear_margin > gap_x / max(v, 0.1)
    closing = v - vx
    ttc = gap_x / closing if closing > c.closing_min and x1 > front else math.inf
    d_stop = v * c.reaction_time + v * v / (2.0 * c.comfort_decel)
    entering, t_enter, t_exit = False, math.inf, math.inf
    speed_y = -vy if left else vy
    if (left and vy < -0.1) or (right and vy > 0.1):
        t_enter = ((y0 - hw) if left else (-hw - y1)) / speed_y
        t_exit = ((y1 + hw) if left else (hw - y0)) / speed_y
        # the ego meets it at its own speed plus the object's towards it (oncoming: w > 0)
        w = max(-vx, 0.0)
        approach = max(v + w, 0.1)
        t_arrive, t_pass = gap_x / approach, (gap_x + (x1 - x0) + c.ego_length) / approach
        entering = (
            x1 > front
            and t_enter <= c.entering_horizon
            and gap_x <= max(d_stop, v * c.entering_horizon) + w * c.entering_horizon
            and t_exit >= t_arrive
            and t_enter <= t_pass
        )
        if entering:
            ttc = max(t_enter, min(ttc, gap_x / max(v, 0.1)))
    if not in_path and not entering:
        ttc = math.inf
    v_along = max(vx, 0.0)
    d_rel = max(v - v_along, 0.0) * c.reaction_time + max(v * v - v_along * v_along, 0.0) / (2.0 * c.comfort_decel)
    speed = float(np.hypot(vx, vy))
    moving = float(np.hypot(o["vx"], o["vy"])) >= c.moving_speed
    attr = "static" if o["category"] in F.STATIC_CATEGORIES else "moving" if speed >= c.moving_speed else "stopped"
    lat = "left" if left else "right" if right else ""
    lon = "front" if x0 > front else "rear" if x1 < rear else ""
    # beside the ego and across the corridor is an overlap: front
    pos = "_".join(p for p in (lon, lat) if p) if (lon, lat) != ("", "") else "front"
    yaw_wrapped = math.atan2(math.sin(o["yaw"]), math.cos(o["yaw"]))
    heading = math.degrees(math.atan2(o["vy"], o["vx"]) if moving else yaw_wrapped)
    heading = round(heading / F.HEADING_STEP) * F.HEADING_STEP
    band = x1 > rear and x0 < front + c.side_clear_length and not in_path
    return dict(
        o=o,
        dist=float(np.hypot(gap_x, gap_y)),
        gap_x=gap_x,
        in_path=in_path,
        entering=entering,
        ttc=ttc,
        t_enter=t_enter,
        t_exit=t_exit,
        d_rel=d_rel,
        speed=speed,
        pos=pos,
        attr=attr,
        heading=heading + 360 if heading <= -180 else heading,
        closing=closing,
        passable_left=in_path and y1 + hw <= c.nudge_max,
        passable_right=in_path and hw - y0 <= c.nudge_max,
        # evadable: judged once `entering` is final (the crossing check below may set it)
        shift_left=y1 + hw,
        shift_right=hw - y0,
        near_edge=max(y0 - hw, -y1 - hw),
        still=speed < c.moving_speed,
        front_ahead=x1 > front,
        d_stop=d_stop,
        occupies_left=band and y1 > hw and y0 < hw + c.nudge_max + 0.5,
        occupies_right=band and -y0 > hw and -y1 < hw + c.nudge_max + 0.5,
    )


def _crossing_hits(refs: list, prepared, hw: float) -> list:
    """Of the entering objects, whether their footprint, moved on straight in the ego frame, overlaps the
    curved corridor laterally at the start, middle or end of the first 2 s of the predicted crossing."""
    times = [[r["t_enter"] + min(r["t_exit"] - r["t_enter"], 2.0) * f for f in F.ENTER_CHECK.tolist()] for r in refs]
    points = _path_points(
        prepared,
        [(r["o"]["x"] + r["o"]["vx"] * t, r["o"]["y"] + r["o"]["vy"] * t) for r, ts in zip(refs, times) for t in ts],
    )
    out = []
    for k, r in enumerate(refs):
        o, hits = r["o"], []
        for _, d, theta in points[k * len(F.ENTER_CHECK) : (k + 1) * len(F.ENTER_CHECK)]:
            rel = o["yaw"] - theta
            hits.append(abs(d) - 0.5 * (abs(math.sin(rel)) * o["length"] + abs(math.cos(rel)) * o["width"]) < hw)
        out.append(any(hits))
    return out


def _clip(x: float, hi: int) -> int:
    return int(min(max(math.floor(x + 1e-6), 0), hi))


def reference_slot_facts(scene: dict, c=CFG) -> list:
    """The object facts (SLOT_PREDICATES) of a validated scene, object by object."""
    _, _, prepared = F.corridor_line(scene, c)
    v = max(scene["ego"]["speed"], 0.0)
    front = c.ego_center_x + 0.5 * c.ego_length
    near = [
        o
        for o in scene["objects"]
        if front - c.ego_length - c.range_rear < o["x"] < front + c.range_front and abs(o["y"]) <= c.range_lateral
    ]
    centres = _path_points(prepared, [(o["x"], o["y"]) for o in near])
    refs = [_reference_object(o, p, v, c) for o, p in zip(near, centres)]
    crossing = [r for r in refs if r["entering"]]
    if prepared is not None and crossing:
        for r, hit in zip(crossing, _crossing_hits(crossing, prepared, 0.5 * c.ego_width + c.path_margin)):
            r["entering"] = hit
            r["ttc"] = r["ttc"] if hit else math.inf
    for r in refs:
        r["within_stop"] = (
            (r["in_path"] or r["entering"])
            and (r["closing"] > c.closing_min or r["entering"])
            and r["gap_x"] <= r["d_rel"] + c.stop_margin
        )
        # a stopped vehicle beside the corridor, its near edge within occlusion_gap of it, its front end ahead
        # within the (absolute) stopping distance plus stop_margin
        r["occluding"] = (
            r["o"]["category"] == "vehicle"
            and r["still"]
            and not r["in_path"]
            and not r["entering"]
            and r["near_edge"] <= c.occlusion_gap
            and r["front_ahead"]
            and r["gap_x"] <= r["d_stop"] + c.stop_margin
        )
    # in path first, then entering, then nearest; a stable sort keeps the scene order among ties
    kept = sorted(refs, key=lambda r: (not r["in_path"], not r["entering"], r["dist"]))[: c.max_objects]
    lines, lead = [], None
    for slot, r in enumerate(kept, start=1):
        ttc = r["ttc"] * 10.0
        ttc = _clip(ttc, F.MAX_TTC) if ttc < F.MAX_TTC + 1 else "none"
        lines.append(
            f"object({slot},{r['o']['category']},{_clip(r['dist'], F.MAX_DISTANCE)},"
            f"{_clip(round(r['speed']), F.MAX_SPEED)},{r['heading']},{r['pos']},{r['attr']},{ttc})."
        )
        lines += [
            f"{name}({slot})."
            for key, name in (
                ("in_path", "in_path"),
                ("entering", "entering_path"),
                ("within_stop", "within_stop"),
                ("occluding", "occluding"),
            )
            if r[key]
        ]
        lines += [f"passable({slot},{side})." for side in F.SIDES if r[f"passable_{side}"]]
        lines += [
            f"evadable({slot},{side})."
            for side in F.SIDES
            if (r["in_path"] or r["entering"]) and r[f"shift_{side}"] <= CFG.evade_max
        ]
        if (
            r["in_path"]
            and r["o"]["category"] in ("vehicle", "cyclist")
            and r["pos"] == "front"
            and (lead is None or r["gap_x"] < lead[1]["gap_x"])
        ):
            lead = (slot, r)
    if lead is not None:
        slot, r = lead
        lines.append(f"lead({slot}).")
        if -r["closing"] > c.closing_min and r["attr"] == "moving":
            lines.append("lead_pulling_away.")
        if v >= c.moving_speed and r["closing"] > c.closing_min and r["gap_x"] / v * 10.0 < F.MAX_HEADWAY + 1:
            lines.append(f"headway({_clip(r['gap_x'] / v * 10.0, F.MAX_HEADWAY)}).")
    lines += [f"side_clear({side})." for side in F.SIDES if not any(r[f"occupies_{side}"] for r in refs)]
    return lines


def random_scene(rng, with_path: bool) -> dict:
    grid = rng.random() < 0.2  # on a 0.5 m grid: ties in distance and objects exactly on the corridor's edges

    def num(x: float) -> float:
        return round(x * 2.0) / 2.0 if grid else x

    objs = [
        {
            "id": f"o{i}",
            "category": str(rng.choice(vocab.CATEGORIES)),
            "x": num(rng.uniform(-25, 75)),
            "y": num(rng.uniform(-15, 15)),
            "vx": num(rng.normal(0, 4)),
            "vy": num(rng.normal(0, 1.5)),
            "length": num(rng.uniform(0.5, 5)),
            "width": num(rng.uniform(0.5, 2.5)),
            "yaw": num(rng.uniform(-3.2, 3.2)),
        }
        for i in range(int(rng.integers(0, 50)))
    ]
    for o in objs:  # a quarter stand still, half of them at the corridor's edges (parked cars: `occluding`)
        if rng.random() < 0.25:
            o["vx"] = o["vy"] = 0.0
            if rng.random() < 0.5:
                o["y"] = num(float(rng.choice([-1.0, 1.0]) * rng.uniform(1.2, 3.5)))
                o["category"] = "vehicle"
    out = {"ego": {"speed": num(rng.uniform(0, 16)), "command": str(rng.choice(vocab.COMMANDS))}, "objects": objs}
    if with_path:  # a lane centre line of slowly changing curvature, 2 m apart
        heading, pts = 0.0, [[0.0, 0.0]]
        curvature = float(rng.normal(0, 0.05))
        for _ in range(int(rng.integers(2, 35))):
            heading += 2.0 * curvature
            pts.append([pts[-1][0] + 2.0 * math.cos(heading), pts[-1][1] + 2.0 * math.sin(heading)])
        out["path"] = {"points": pts, "source": "map"}
    return validate_scene(out)


@pytest.mark.parametrize("with_path", [False, True])
def test_object_facts_match_the_object_by_object_reference(with_path):
    rng = np.random.default_rng(11 + with_path)
    entering = occluding = 0
    for _ in range(300):
        scene = random_scene(rng, with_path)
        facts = [line for line in F.encode(scene, CFG).text if line.split("(")[0].rstrip(".") in SLOT_PREDICATES]
        assert facts == reference_slot_facts(scene), scene
        entering += any(line.startswith("entering_path") for line in facts)
        occluding += any(line.startswith("occluding") for line in facts)
    assert entering > 30  # the entering tests (and on curves their straight-motion check) were exercised
    assert occluding >= 10, occluding  # and the encoder said no where the reference does, in every scene

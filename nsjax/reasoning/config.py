"""Default configuration of the reasoning engine (config key `reasoning`).

Every threshold is a physical quantity with its unit and the reasoning that
sets it. The encoder turns the scene into integer facts with these; the
axioms (`axioms/*.lp`) receive the integer thresholds as `#const`s. Values
are read when a Reasoner / Engine is built (and cached per config object on
the per-frame path): set them before building one.
"""

from __future__ import annotations

import ml_collections

from nsjax.config import ConfigError
from nsjax.reasoning.llm_config import get_llm_section


def get_section() -> ml_collections.ConfigDict:
    c = ml_collections.ConfigDict()

    # --- ego geometry (nuScenes Renault Zoe, as in the collision metric) ---
    c.ego_length = 4.084  # m
    c.ego_width = 1.85  # m
    c.ego_center_x = 0.5  # m: the ego box centre lies 0.5 m ahead of the frame origin (as in the collision metric)

    # --- which objects can matter ---
    c.max_objects = 8  # slots in the facts; the most relevant objects are kept (in path first, then nearest)
    c.range_front = 60.0  # m ahead: 60 m is > the stopping distance from 17 m/s (~61 km/h) with 1 s reaction
    c.range_rear = 10.0  # m behind: only close followers can matter for lane changes
    c.range_lateral = 12.0  # m either side: about three lanes
    c.path_margin = 0.3  # m added to the ego half width: the swept corridor keeps a 30 cm buffer
    c.path_length = 60.0  # m: in-path tests look this far along the corridor (the path the ego drives for its command)
    # Without a map the corridor is a bicycle-model arc for the command: the radius the ego can drive at its
    # speed with a comfortable lateral acceleration (v^2 / R), never tighter than a tight urban corner.
    c.turn_lateral_accel = 3.0  # m/s^2: comfortable lateral acceleration in a turn (about 0.3 g)
    c.turn_min_radius = 7.0  # m: a tight urban corner (about the ego's minimum turning radius plus margin)

    # A lane that itself turns (the map path under a `straight` command) is driven as a turn: its heading
    # `bend_horizon` s of driving ahead differs from the ego's by at least `bend_heading` (a turn, not the drift of
    # a gently curving lane), once the ego drives at least a curvature window (6 m) in that time.
    c.bend_heading = 15.0  # deg
    c.bend_horizon = 3.0  # s: the decision's horizon (the planner's 3 s future)

    # --- motion classes ---
    c.moving_speed = 0.5  # m/s: slower than walking pace is "stopped" (annotation velocity noise ~0.2 m/s)

    # --- time-to-collision and headway ---
    c.ttc_emergency = 1.5  # s: below 1 s reaction + ~0.5 s to build full braking nothing but braking avoids contact
    c.ttc_safety = 3.0  # s: the usual forward-collision-warning threshold; slow down before it becomes an emergency
    c.headway_min = 1.5  # s: time gap to the lead vehicle; under 1.5 s (urban "2-second rule" relaxed) keep back
    c.entering_horizon = 3.0  # s: a crossing object counts as entering the path if it gets there within this
    # An object crossing the corridor ahead whose far edge leaves it this long before the ego gets there is not
    # in its path: crossing traffic that is gone by then needs no braking (0.5 s: a car length at urban speed).
    c.crossing_clear_margin = 0.5  # s
    # Closing speed: below this the ego is not gaining on an object (annotation velocity noise ~0.2 m/s):
    # no TTC, no headway concern, no stopping-distance concern for a lead at the ego's speed or pulling away.
    c.closing_min = 0.5  # m/s
    c.min_gap = 2.0  # m: standstill gap to anything in the path; closer than this the ego must hold still
    c.queue_gap = 5.0  # m: behind a stopped vehicle closer than this, stop (queueing distance)
    # A standing ego stays standing while a non-moving vehicle (a queue) or a pedestrian / cyclist is in its
    # path this close: ~2 car lengths plus the queueing gap, where moving off would only close up.
    c.hold_distance = 12.0  # m

    # --- stopping distance d = v * reaction + v^2 / (2 * decel) + margin ---
    c.reaction_time = 1.0  # s: human-like perception-to-brake delay used for planning margins
    c.comfort_decel = 3.0  # m/s^2: firm but comfortable braking (emergency braking is ~7-8 m/s^2)
    c.stop_margin = 3.0  # m: extra distance kept on top of the stopping distance

    # --- the ego's own trend: its acceleration measured from its timed past poses (scene `ego.acceleration`) ---
    # A driver who is speeding up from low speed keeps doing so, one braking into a stop stands soon after, one
    # braking firmly slows down (chosen on the nuScenes ego-train trajectories, one value per quantity).
    c.trend_accel = 0.7  # m/s^2: above this the ego is speeding up (past the ~0.3 m/s^2 noise of 2 Hz pose differences)
    c.trend_brake = 1.5  # m/s^2: braking harder than this is firm (half the comfortable deceleration)
    c.trend_stop_time = 2.5  # s: at its measured deceleration the ego stands within this: it is stopping

    # --- vulnerable road users and static obstacles ---
    c.vru_stop_distance = 8.0  # m: a pedestrian/cyclist in the path closer than this: stop, do not creep
    c.vru_near_distance = 10.0  # m: any VRU this close ahead or beside caps the speed at `slow`
    # A vehicle standing this close beside the corridor (its near edge within a 3.5 m lane: 1.75 - 1.225 m)
    # hides the kerb behind it from the ego: within the stopping distance it caps the speed at `slow`
    c.occlusion_gap = 0.5  # m
    c.static_detect_distance = 15.0  # m: react to static obstacles in the path from this far (or the stopping distance)
    c.nudge_max = 1.0  # m: the largest lateral shift a nudge makes inside the lane
    c.evade_max = 1.75  # m: the largest shift evading an oncoming vehicle makes: half a 3.5 m lane, to the lane's edge
    c.side_clear_length = 20.0  # m: a nudge side is clear if no object is in that side band over this length ahead
    c.free_path_distance = 30.0  # m: no in-path object this close -> cruise at `normal`

    # --- speed classes: nominal speeds (m/s) for caps and for naming the ego's current speed ---
    # zero 0, creep walking pace, slow residential 15 km/h, normal urban 30 km/h, fast arterial 50 km/h.
    c.speed_creep = 1.5  # m/s
    c.speed_slow = 4.0  # m/s
    c.speed_normal = 8.3  # m/s (30 km/h)
    c.speed_fast = 13.9  # m/s (50 km/h)

    # --- rule extraction and validation ---
    c.extractor = "template"  # registry name: template | openai | llamacpp
    c.fallback_extractor = "template"  # used, and recorded, when the configured extractor fails
    c.llm_every = 1  # frames: dual-rate mode, rules refreshed every K frames of a scene (Clingo every frame)
    c.max_rules = 8  # rules per frame; more are rejected with a reason
    c.max_rule_chars = 400  # characters per rule
    c.max_body_literals = 8  # literals in a rule body
    c.max_object_literals = 2  # `object/8` literals in one body (joins over more explode grounding)
    c.max_ground_estimate = 20000  # ground instances a rule may produce (estimated); more is rejected
    # Bounds on the work one frame's rule text can cause (docs/guarantees.md): a text (or rules file) over
    # this many characters is refused whole (100 k is ~250 rules at the 400-character cap, 30x max_rules);
    # past max_statements statements the rest are reported as one rejection, unread (8x max_rules).
    c.max_rule_text_chars = 100_000
    c.max_statements = 64

    # --- engine ---
    # Each distinct rule is grounded once into the engine's pool and switched per frame; the arbitration is
    # regrounded (a small copy) when the pool grows. Solving slows with everything ever grounded (released
    # copies included), so the Control is rebuilt (~10 ms CPU) past these sizes; that also bounds memory.
    c.rebuild_rules = 64  # distinct rules in the pool; past it, rebuild with the current frame's rules only
    c.rebuild_parts = 8  # arbitration copies; past it, rebuild with the whole pool under one copy

    # --- LLM extractors: the `llm` sub-section (owned by nsjax.reasoning.llm_config) ---
    c.llm = get_llm_section()
    return c


# Keys that must be >= 1 (counts and caps) and > 0 (physical quantities that divide or scale).
_POSITIVE_INTS = (
    "max_objects",
    "llm_every",
    "max_rules",
    "max_rule_chars",
    "max_body_literals",
    "max_object_literals",
    "max_ground_estimate",
    "max_rule_text_chars",
    "max_statements",
    "rebuild_rules",
    "rebuild_parts",
)
_POSITIVE_FLOATS = (
    "ego_length",
    "ego_width",
    "range_front",
    "path_length",
    "comfort_decel",
    "speed_creep",
    "speed_slow",
    "speed_normal",
    "speed_fast",
    "entering_horizon",
    "crossing_clear_margin",
    "occlusion_gap",
    "trend_accel",
    "trend_brake",
    "trend_stop_time",
)


def check_section(c: ml_collections.ConfigDict, *, prefix: str = "reasoning.") -> ml_collections.ConfigDict:
    """Raises ConfigError naming the first key whose value cannot work; returns `c` (run before any data work)."""
    for key in _POSITIVE_INTS:
        v = c.get(key)
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise ConfigError(f"{prefix}{key}={v!r}: must be an integer >= 1")
    for key in _POSITIVE_FLOATS:
        v = c.get(key)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not v > 0:
            raise ConfigError(f"{prefix}{key}={v!r}: must be a number > 0")
    return c

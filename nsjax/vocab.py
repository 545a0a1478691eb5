"""The shared vocabulary of nsjax: every integer code used anywhere comes from here.

The order of each tuple *is* the integer code (index), in the Python API, the
array stores, the ASP programs' string constants and the neural embeddings.
"""

from __future__ import annotations

ACTIONS: tuple[str, ...] = (
    "keep_lane",
    "change_lane_left",
    "change_lane_right",
    "turn_left",
    "turn_right",
    "nudge_left",
    "nudge_right",
    "yield",
    "emergency_stop",
)
SPEEDS: tuple[str, ...] = ("current", "zero", "creep", "slow", "normal", "fast")
COMMANDS: tuple[str, ...] = ("left", "right", "straight")
# Highest priority first: a lower code always wins arbitration.
RULE_TYPES: tuple[str, ...] = ("emergency", "safety", "legal", "efficiency", "comfort")
# Agent categories seen by the planner and the reasoning engine.
CATEGORIES: tuple[str, ...] = ("vehicle", "pedestrian", "cyclist", "barrier", "traffic_cone", "other")
# Map polyline kinds.
MAP_KINDS: tuple[str, ...] = ("lane_centerline", "lane_divider", "road_boundary", "crossing")

NUM_ACTIONS = len(ACTIONS)
NUM_SPEEDS = len(SPEEDS)
NUM_COMMANDS = len(COMMANDS)
NUM_RULE_TYPES = len(RULE_TYPES)
NUM_CATEGORIES = len(CATEGORIES)
NUM_MAP_KINDS = len(MAP_KINDS)

# The time grid: nuScenes keyframes are 0.5 s apart (2 Hz), the step of every history and future in a Sample.
# Declared once here; the config's data.dt defaults to it and model.dt / metrics.planning.dt reference data.dt.
KEYFRAME_DT = 0.5  # s

# nuScenes command rule: final GT lateral offset >= 2 m left / right, else straight.
COMMAND_LATERAL_THRESHOLD = 2.0  # m
# The rule reads the GT at most this many keyframes ahead (3 s), however long the plan: a 6 s plan's frame gets
# the command of its 3 s one, so the horizon changes the target, not the inputs (nor the decisions made on them).
COMMAND_STEPS = 6

_TABLES = {
    "action": ACTIONS,
    "speed": SPEEDS,
    "command": COMMANDS,
    "rule_type": RULE_TYPES,
    "category": CATEGORIES,
    "map_kind": MAP_KINDS,
}


def code(kind: str, name: str) -> int:
    """Integer code of `name` in vocabulary `kind`; ValueError names both when unknown."""
    try:
        table = _TABLES[kind]
    except KeyError:
        raise ValueError(f"unknown vocabulary {kind!r}; known: {sorted(_TABLES)}") from None
    try:
        return table.index(name)
    except ValueError:
        raise ValueError(f"unknown {kind} {name!r}; expected one of {list(table)}") from None


def name(kind: str, code_: int) -> str:
    """Name for integer `code_` in vocabulary `kind`."""
    try:
        table = _TABLES[kind]
    except KeyError:
        raise ValueError(f"unknown vocabulary {kind!r}; known: {sorted(_TABLES)}") from None
    if not 0 <= int(code_) < len(table):
        raise ValueError(f"{kind} code {code_} out of range [0, {len(table)})")
    return table[int(code_)]


def command_from_lateral_offset(final_y):
    """nuScenes command from the final GT lateral offset y (m, +left); works on arrays."""
    import numpy as np

    y = np.asarray(final_y)
    return np.where(
        y >= COMMAND_LATERAL_THRESHOLD,
        COMMANDS.index("left"),
        np.where(y <= -COMMAND_LATERAL_THRESHOLD, COMMANDS.index("right"), COMMANDS.index("straight")),
    ).astype(np.int32)

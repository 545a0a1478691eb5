"""Defaults of the metrics (config key `metrics`).

`evaluate_planning(..., **config.metrics.planning)` and
`kinematic_feasibility(traj, dt, **config.metrics.feasibility)` take the
sections as keyword arguments, unchanged. The protocol and TPC mode are not
settings: `nsjax eval` reports every protocol ("stp3" with TPC "momad" and
"scene", and "uniad") side by side, and every agent class counts (the
future GT boxes carry none).
"""

from __future__ import annotations

import ml_collections

from nsjax.metrics import feasibility, geometry, planning


def get_section() -> ml_collections.ConfigDict:
    c = ml_collections.ConfigDict()
    p = ml_collections.ConfigDict()
    p.dt = planning.DT  # s per planning step
    p.avg_seconds = tuple(planning.AVG_SECONDS)  # s, horizons averaged into *_avg
    p.ego_length = geometry.EGO_LENGTH  # m
    p.ego_width = geometry.EGO_WIDTH  # m
    p.ego_forward_offset = geometry.EGO_FORWARD_OFFSET  # m, box centre ahead of the plan point
    p.stationary_distance = geometry.STATIONARY_DISTANCE  # m, first-to-last below this: heading straight ahead
    c.planning = p
    f = ml_collections.ConfigDict()
    f.max_acceleration = feasibility.MAX_ACCELERATION  # m/s^2
    f.max_curvature = feasibility.MAX_CURVATURE  # 1/m
    f.max_yaw_rate = feasibility.MAX_YAW_RATE  # rad/s
    f.max_jerk = feasibility.MAX_JERK  # m/s^3
    f.min_speed = feasibility.MIN_SPEED  # m/s, slower steps carry no heading
    c.feasibility = f
    return c

"""nuScenes open-loop planning metrics and kinematic feasibility (pure numpy / JAX).

Public API:
  evaluate_planning(pred, gt, gt_valid, agent_boxes, agent_valid, scene_index,
                    *, protocol="stp3", tpc_mode="momad", ego_pose=None, dt=0.5, ...) -> dict
  kinematic_feasibility(traj, dt, *, valid=None, max_acceleration=..., ...) -> dict
  feasibility_violations / kinematic_quantities: the jit-able array versions.
  trajectory_headings, ego_boxes, boxes_intersect, trajectory_collisions:
    the jit-able box geometry the collision metric uses.
  get_section(): the `metrics` config section.
"""

from nsjax.metrics.config import get_section
from nsjax.metrics.feasibility import feasibility_violations, kinematic_feasibility, kinematic_quantities
from nsjax.metrics.geometry import (
    EGO_FORWARD_OFFSET,
    EGO_LENGTH,
    EGO_WIDTH,
    STATIONARY_DISTANCE,
    boxes_intersect,
    ego_boxes,
    trajectory_collisions,
    trajectory_headings,
)
from nsjax.metrics.planning import PROTOCOLS, TPC_MODES, MetricsInputError, evaluate_planning

__all__ = [
    "EGO_FORWARD_OFFSET",
    "EGO_LENGTH",
    "EGO_WIDTH",
    "PROTOCOLS",
    "STATIONARY_DISTANCE",
    "TPC_MODES",
    "MetricsInputError",
    "boxes_intersect",
    "ego_boxes",
    "evaluate_planning",
    "feasibility_violations",
    "get_section",
    "kinematic_feasibility",
    "kinematic_quantities",
    "trajectory_collisions",
    "trajectory_headings",
]

"""Default configuration of the data part (`config.data`)."""

from __future__ import annotations

import ml_collections

from nsjax import vocab


def get_section() -> ml_collections.ConfigDict:
    """Sample shapes, ranges and source locations; every length in metres, time in seconds."""
    c = ml_collections.ConfigDict()
    # Sample shapes.
    c.num_future = 6  # T future keyframes at dt (6 -> 3 s; 12 for the 6 s setting)
    c.num_history = 4  # H past keyframes (2 s at 2 Hz)
    c.dt = vocab.KEYFRAME_DT  # s between keyframes; the one owner of dt (model.dt and metrics.planning.dt reference it)
    c.max_agents = 64  # A nearest agents at the current keyframe
    c.max_gt_boxes = 128  # G GT boxes kept per future keyframe (nearest to the GT ego pose then)
    c.max_polylines = 96  # P map polylines
    c.points_per_polyline = 20  # V vertices per polyline
    # Ranges.
    c.agent_range = 60.0  # m, agents farther than this from the ego are dropped
    c.gt_box_range = 60.0  # m, future GT boxes farther than this from the GT ego pose are dropped
    c.map_range = 40.0  # m, half-size of the square map crop around the ego
    c.map_chunk_length = 20.0  # m, long map lines are cut into pieces at most this long
    c.min_lidar_points = 1  # boxes (agents and future GT) need at least this many lidar points
    # Sources.
    c.dataroot = ""  # nuScenes root (tables under dataroot/version)
    c.version = "v1.0-mini"  # v1.0-mini | v1.0-trainval | v1.0-test
    c.split = "all"  # nuScenes official split name (train, val, mini_train, mini_val, ...) or all
    c.use_map = True  # read NuScenesMap when dataroot/maps/expansion exists
    c.use_can_bus = True  # read ego status from dataroot/can_bus when present
    c.scenes_per_shard = 8  # conversion unit: one ArrayRecord file per this many scenes
    # Synthetic default data (the project's embedded default).
    c.synthetic_scenes = 24  # scenes written by the one-call synthetic -> store helper
    c.synthetic_seconds = 20.0  # s per synthetic scene
    c.synthetic_seed = 0
    return c

"""Scene builders shared by the reasoning tests (ego frame, default reasoning config)."""

from __future__ import annotations

EGO_FRONT = 0.5 + 4.084 / 2  # m: ego_center_x + ego_length / 2 (default config)


def obj(category, gap, y=0.0, *, vx=0.0, vy=0.0, length=None, width=None, yaw=0.0, id=None):
    """An object whose rear edge lies `gap` m ahead of the ego's front bumper (yaw 0)."""
    from nsjax.reasoning.scene import DEFAULT_SIZE

    L, W = DEFAULT_SIZE[category]
    L = length if length is not None else L
    W = width if width is not None else W
    o = {
        "category": category,
        "x": EGO_FRONT + gap + L / 2,
        "y": y,
        "vx": vx,
        "vy": vy,
        "length": L,
        "width": W,
        "yaw": yaw,
    }
    if id is not None:
        o["id"] = id
    return o


def scene(speed, objects=(), command="straight", **map_fields):
    return {"ego": {"speed": speed, "command": command}, "objects": list(objects), "map": dict(map_fields)}

"""Pytree datatypes for what flows between the parts of nsjax.

Conventions (docs/design.md): the current ego frame of each sample, x forward,
y left, yaw counter-clockwise from +x; metres, seconds, radians. Every type
is a struct-of-arrays `flax.struct.dataclass` with a boolean `valid` mask
instead of NaN sentinels or ragged lists; any leading batch dims `...` are
allowed. Time lies on the axis just before the feature axis, always.
Integer codes are those of `nsjax.vocab`.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np
from flax import struct


def _shape(x) -> tuple[int, ...]:
    return tuple(np.shape(x))


def _expect(cond: bool, type_name: str, message: str) -> None:
    if not cond:
        raise ValueError(f"{type_name}: {message}")


@struct.dataclass
class EgoState:
    """Ego kinematic state at the current keyframe.

    Attributes:
      speed: (...) m/s, longitudinal speed.
      acceleration: (...) m/s^2, longitudinal acceleration.
      yaw_rate: (...) rad/s.
      valid: (...) bool; False when the source has no ego status (e.g. no
        CAN bus), in which case the other fields are zero.
    """

    speed: jnp.ndarray
    acceleration: jnp.ndarray
    yaw_rate: jnp.ndarray
    valid: jnp.ndarray

    def validate(self) -> None:
        s = _shape(self.valid)
        for f in ("speed", "acceleration", "yaw_rate"):
            _expect(_shape(getattr(self, f)) == s, "EgoState", f"{f} shape {_shape(getattr(self, f))} != valid {s}")

    def kbm_state(self) -> jnp.ndarray:
        """(..., 4) KBM state (x, y, v, yaw) at the ego-frame origin."""
        zero = jnp.zeros_like(jnp.asarray(self.speed, jnp.float32))
        return jnp.stack([zero, zero, jnp.asarray(self.speed, jnp.float32), zero], axis=-1)


@struct.dataclass
class Trajectory:
    """Poses over time.

    Attributes:
      xy: (..., T, 2) m.
      yaw: (..., T) rad.
      valid: (..., T) bool.
      time: (..., T) s, each pose's timestamp relative to the current
        keyframe (negative in the past), from the source's real timestamps;
        0 where invalid. Keyframe gaps are not exactly dt (nuScenes:
        0.40-0.65 s), and speeds from poses need the real gap.
    """

    xy: jnp.ndarray
    yaw: jnp.ndarray
    valid: jnp.ndarray
    time: jnp.ndarray

    @property
    def num_steps(self) -> int:
        return _shape(self.valid)[-1]

    def validate(self) -> None:
        v = _shape(self.valid)
        _expect(_shape(self.xy) == v + (2,), "Trajectory", f"xy shape {_shape(self.xy)} != valid {v} + (2,)")
        _expect(_shape(self.yaw) == v, "Trajectory", f"yaw shape {_shape(self.yaw)} != valid {v}")
        _expect(_shape(self.time) == v, "Trajectory", f"time shape {_shape(self.time)} != valid {v}")


@struct.dataclass
class Controls:
    """Bicycle-model controls, held constant over each step of dt.

    Attributes:
      acceleration: (..., T) m/s^2.
      steering: (..., T) rad, front-wheel steering angle (+ turns left).
    """

    acceleration: jnp.ndarray
    steering: jnp.ndarray

    def as_array(self) -> jnp.ndarray:
        """(..., T, 2) in the `nsjax.kbm` layout (a, delta)."""
        return jnp.stack([self.acceleration, self.steering], axis=-1)

    @classmethod
    def from_array(cls, controls) -> Controls:
        return cls(acceleration=controls[..., 0], steering=controls[..., 1])


@struct.dataclass
class Boxes:
    """Oriented bird's-eye-view boxes.

    Attributes:
      center: (..., 2) m.
      size: (..., 2) m, (length along heading, width).
      yaw: (...) rad.
      valid: (...) bool.
    """

    center: jnp.ndarray
    size: jnp.ndarray
    yaw: jnp.ndarray
    valid: jnp.ndarray

    def as_array(self) -> jnp.ndarray:
        """(..., 5) = (x, y, length, width, yaw), the layout `nsjax.metrics` takes."""
        return jnp.concatenate([self.center, self.size, self.yaw[..., None]], axis=-1)

    @classmethod
    def from_array(cls, boxes, valid) -> Boxes:
        return cls(center=boxes[..., 0:2], size=boxes[..., 2:4], yaw=boxes[..., 4], valid=valid)

    def validate(self) -> None:
        v = _shape(self.valid)
        _expect(_shape(self.center) == v + (2,), "Boxes", f"center shape {_shape(self.center)} != valid {v} + (2,)")
        _expect(_shape(self.size) == v + (2,), "Boxes", f"size shape {_shape(self.size)} != valid {v} + (2,)")
        _expect(_shape(self.yaw) == v, "Boxes", f"yaw shape {_shape(self.yaw)} != valid {v}")


@struct.dataclass
class Agents:
    """Perceived agents around the ego at the current keyframe.

    Attributes:
      boxes: Boxes with leading (..., A).
      velocity: (..., A, 2) m/s in the ego frame.
      category: (..., A) int32 code of `vocab.CATEGORIES`.
      valid: (..., A) bool (same as boxes.valid).
    """

    boxes: Boxes
    velocity: jnp.ndarray
    category: jnp.ndarray
    valid: jnp.ndarray

    def validate(self) -> None:
        self.boxes.validate()
        v = _shape(self.valid)
        _expect(_shape(self.boxes.valid) == v, "Agents", f"boxes.valid {_shape(self.boxes.valid)} != valid {v}")
        _expect(_shape(self.velocity) == v + (2,), "Agents", f"velocity shape {_shape(self.velocity)} != {v} + (2,)")
        _expect(_shape(self.category) == v, "Agents", f"category shape {_shape(self.category)} != valid {v}")


@struct.dataclass
class Polylines:
    """Map polylines, resampled to a fixed number of vertices.

    Attributes:
      points: (..., P, V, 2) m.
      kind: (..., P) int32 code of `vocab.MAP_KINDS`.
      valid: (..., P, V) bool per vertex; a polyline is present where any
        vertex is valid.
    """

    points: jnp.ndarray
    kind: jnp.ndarray
    valid: jnp.ndarray

    def validate(self) -> None:
        v = _shape(self.valid)
        _expect(_shape(self.points) == v + (2,), "Polylines", f"points shape {_shape(self.points)} != valid {v} + (2,)")
        _expect(_shape(self.kind) == v[:-1], "Polylines", f"kind shape {_shape(self.kind)} != {v[:-1]}")


@struct.dataclass
class Decision:
    """One arbitrated decision per frame (codes of `nsjax.vocab`).

    Attributes:
      action: (...) int32, `vocab.ACTIONS`.
      speed: (...) int32, `vocab.SPEEDS`.
      tier: (...) int32, `vocab.RULE_TYPES` of the winning suggestion.
      valid: (...) bool; False where no decision is available.
    """

    action: jnp.ndarray
    speed: jnp.ndarray
    tier: jnp.ndarray
    valid: jnp.ndarray


@struct.dataclass
class Sample:
    """One planning sample (a keyframe), everything in its current ego frame.

    String identifiers (sample / scene tokens) live beside the arrays in the
    store; in a batch a sample is addressed by `index` into the store.
    Dtypes, units, padding and how each source fills every field:
    nsjax/data/README.md.

    Attributes:
      index: (...) int32, position in the store.
      scene_index: (...) int32, scene ordinal; samples are time-ordered in it.
      frame_index: (...) int32, keyframe index within the scene.
      timestamp: (...) float64 s.
      ego_pose: (..., 3) global (x, y, yaw) of the ego, for TPC "scene" mode.
      ego_history: Trajectory (..., H, ...) past poses, oldest first, the last
        at -dt (2 s of history: H = 4 at 2 Hz).
      ego_state: EgoState (...).
      future: Trajectory (..., T, ...) GT poses at (k+1)*dt.
      command: (...) int32, `vocab.COMMANDS`.
      agents: Agents (..., A) nearest agents at the current keyframe.
      future_boxes: Boxes (..., T, G) every GT box at each future keyframe.
      map: Polylines (..., P, V).
    """

    index: jnp.ndarray
    scene_index: jnp.ndarray
    frame_index: jnp.ndarray
    timestamp: jnp.ndarray
    ego_pose: jnp.ndarray
    ego_history: Trajectory
    ego_state: EgoState
    future: Trajectory
    command: jnp.ndarray
    agents: Agents
    future_boxes: Boxes
    map: Polylines

    def validate(self) -> None:
        self.ego_history.validate()
        self.ego_state.validate()
        self.future.validate()
        self.agents.validate()
        self.future_boxes.validate()
        self.map.validate()
        batch = _shape(self.command)
        _expect(
            _shape(self.future.valid)[:-1] == batch,
            "Sample",
            f"future batch dims {_shape(self.future.valid)[:-1]} != {batch}",
        )
        _expect(
            _shape(self.ego_pose) == batch + (3,), "Sample", f"ego_pose shape {_shape(self.ego_pose)} != {batch} + (3,)"
        )


@struct.dataclass
class Plan:
    """The planner's output (`nsjax.model.Planner`).

    Mode m belongs to command m // K (K = M / 3 modes per command, commands
    in `vocab.COMMANDS` order), the layout of the k-means anchors.

    Attributes:
      modes: (..., M, T, 2) m, every mode's trajectory, baseline + residual.
      mode_logits: (..., M) unnormalised mode scores.
      controls: Controls (..., M, T), bounded KBM controls (zeros without the KBM).
      baseline: (..., M, T, 2) m, KBM rollout of the controls (without the
        KBM: the directly regressed trajectory).
      residual: (..., M, T, 2) m, lambda * tanh(r) added to the baseline
        (zeros without the KBM).
      chosen: (..., T, 2) m, the selected trajectory: the highest-scoring
        mode among the sample's command's modes.
      chosen_mode: (...) int32 index into M.
      action_logits: (..., NUM_ACTIONS) auxiliary action classification,
        predicted from the scene before the decision is added.
      initial_speed: (...) m/s, v0' = v0 + b_v the KBM started from.
      velocity_bias: (...) m/s, b_v from the decision (0 without ASP or
        where the decision is invalid).
    """

    modes: jnp.ndarray
    mode_logits: jnp.ndarray
    controls: Controls
    baseline: jnp.ndarray
    residual: jnp.ndarray
    chosen: jnp.ndarray
    chosen_mode: jnp.ndarray
    action_logits: jnp.ndarray
    initial_speed: jnp.ndarray
    velocity_bias: jnp.ndarray

    @property
    def num_modes(self) -> int:
        return _shape(self.mode_logits)[-1]

    def validate(self) -> None:
        m = _shape(self.mode_logits)
        batch, t = m[:-1], _shape(self.chosen)[-2]
        for f in ("modes", "baseline", "residual"):
            _expect(
                _shape(getattr(self, f)) == m + (t, 2),
                "Plan",
                f"{f} shape {_shape(getattr(self, f))} != {m} + ({t}, 2)",
            )
        _expect(
            _shape(self.controls.acceleration) == m + (t,),
            "Plan",
            f"controls shape {_shape(self.controls.acceleration)} != {m} + ({t},)",
        )
        _expect(
            _shape(self.chosen) == batch + (t, 2), "Plan", f"chosen shape {_shape(self.chosen)} != {batch} + ({t}, 2)"
        )
        for f in ("chosen_mode", "initial_speed", "velocity_bias"):
            _expect(_shape(getattr(self, f)) == batch, "Plan", f"{f} shape {_shape(getattr(self, f))} != {batch}")


@dataclasses.dataclass(frozen=True)
class RowCapacity:
    """Static sizes of a batch whose valid tokens the encoder packs into rows (`nsjax.model._rows`).

    Hashable: a static field of the train batch, so part of the train step's cache key.

    Attributes:
      groups: G, contiguous groups of B / G samples the batch is cut into (one per data shard).
      tokens: C_t, scene tokens (ego + agents + polylines) kept per group; at least each group's valid count.
      polylines: C_p, map polylines encoded per group; at least each group's valid count.
    """

    groups: int
    tokens: int
    polylines: int

    def __post_init__(self):
        for name in ("groups", "tokens", "polylines"):
            if not isinstance(getattr(self, name), int) or getattr(self, name) < (1 if name == "groups" else 0):
                raise ValueError(
                    f"RowCapacity.{name}={getattr(self, name)!r} must be an int >= {1 if name == 'groups' else 0}"
                )

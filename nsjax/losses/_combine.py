"""Named loss terms on (Plan, Sample, Decision) and the weighted combinator."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import NamedTuple

import jax
import jax.numpy as jnp
import ml_collections

from nsjax import types
from nsjax.losses import _terms


class UnknownLossTermError(ValueError):
    """The config names a loss term that is not registered."""


class LossTerm(NamedTuple):
    """fn(plan, sample, decision, config) -> (values, mask); needs_decision: reads the Decision."""

    fn: Callable
    needs_decision: bool = False


TERMS: dict[str, LossTerm] = {}


def register(name: str, term: LossTerm) -> None:
    """Adds a named term; a duplicate name raises."""
    if name in TERMS:
        raise ValueError(f"loss term {name!r} is already registered")
    TERMS[name] = term


def _trajectory(plan: types.Plan, sample: types.Sample, decision, config):
    # No past pose (a scene's first keyframe): no input tells the modes apart.
    no_past = ~sample.ego_history.valid[..., -1] if config.get("no_history_all_modes", False) else None
    return _terms.trajectory_regression(
        plan.modes,
        sample.future.xy,
        sample.future.valid,
        sample.command,
        norm=config.trajectory_norm,
        all_modes=no_past,
    )


def _mode_cls(plan: types.Plan, sample: types.Sample, decision, config):
    return _terms.focal_mode_classification(
        plan.mode_logits, plan.modes, sample.future.xy, sample.future.valid, sample.command, gamma=config.focal_gamma
    )


def _residual(plan: types.Plan, sample, decision, config):
    return _terms.anisotropic_residual(
        plan.residual,
        longitudinal_weight=config.residual_longitudinal_weight,
        lateral_weight=config.residual_lateral_weight,
    )


def _smoothness(plan: types.Plan, sample, decision, config):
    return _terms.control_smoothness(
        plan.controls.as_array(),
        acceleration_weight=config.smoothness_acceleration_weight,
        steering_weight=config.smoothness_steering_weight,
    )


def _action_cls(plan: types.Plan, sample, decision: types.Decision, config):
    return _terms.action_classification(plan.action_logits, decision.action, decision.valid)


register("trajectory", LossTerm(_trajectory))
register("mode_cls", LossTerm(_mode_cls))
register("residual", LossTerm(_residual))
register("smoothness", LossTerm(_smoothness))
register("action_cls", LossTerm(_action_cls, needs_decision=True))


def check_weights(weights: Mapping[str, float]) -> dict[str, float]:
    """{name: weight} as floats; unknown names or negative weights raise."""
    unknown = sorted(set(weights) - set(TERMS))
    if unknown:
        raise UnknownLossTermError(f"unknown loss term(s) {unknown} in loss.weights; known: {sorted(TERMS)}")
    out = {}
    for name, w in weights.items():
        w = float(w)
        if not w >= 0.0:
            raise ValueError(f"loss.weights.{name}={w}: weights must be >= 0")
        out[name] = w
    return out


def combine(config: ml_collections.ConfigDict) -> Callable:
    """The combinator: config.weights {name: weight} -> fn(plan, sample, decision) -> (total, per-term means).

    Terms of weight 0 are skipped. The dict holds each active term's
    unweighted masked mean under its name and the weighted sum as "total".
    """
    weights = {n: w for n, w in check_weights(dict(config.weights)).items() if w > 0.0}

    def loss_fn(plan: types.Plan, sample: types.Sample, decision: types.Decision | None):
        with jax.named_scope("total_loss"):
            metrics = {}
            total = jnp.zeros((), jnp.float32)
            for name, w in weights.items():
                term = TERMS[name]
                if term.needs_decision and decision is None:
                    raise ValueError(f"loss term {name!r} needs a Decision; pass one or set loss.weights.{name}=0")
                values, mask = term.fn(plan, sample, decision, config)
                metrics[name] = _terms.masked_mean(values, mask)
                total = total + w * metrics[name]
            metrics["total"] = total
            return total, metrics

    return loss_fn


def total_loss(
    plan: types.Plan, sample: types.Sample, decision: types.Decision | None, config: ml_collections.ConfigDict
):
    """Weighted sum of the configured terms -> (scalar, {name: unweighted mean, "total": scalar})."""
    return combine(config)(plan, sample, decision)

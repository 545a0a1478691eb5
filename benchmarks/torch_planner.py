"""A PyTorch port of nsjax's planner and losses, the baseline of the train-step benchmark.

The same computation as `nsjax.model.Planner` + `nsjax.losses.total_loss`
(VectorEncoder -> decision embedder -> control/residual/score heads -> RK2
bicycle model -> the five loss terms), written the way a PyTorch user would:
`nn.Module`s, `nn.MultiheadAttention`, a Python loop over the horizon for the
bicycle model. `load_nnx_params` copies a Flax planner's parameters in, so
the benchmark can assert the same parameter count and the same loss value
on the same batch before it times anything.

Inputs are a flat dict of tensors (`batch_tensors` builds it from an nsjax
`Batch`), leading batch dim B everywhere. The parts of the step run under
`record_function` scopes (`scope`, on while `PROFILE_SCOPES` is set) named as the model's JAX named scopes (`PARTS`), so
`torch.profiler` attributes their time (benchmarks/bench_profile.py).
"""

from __future__ import annotations

import contextlib

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from nsjax import vocab

_NEG = -1e9  # masked max-pool fill, as in nsjax.model._encoder
_LN_EPS = 1e-6  # flax LayerNorm's epsilon (torch's default is 1e-5)
# The record_function scopes of one forward pass and loss, in order (the JAX model's named scopes).
PARTS = ("ego_encoder", "agent_encoder", "polyline_encoder", "scene_attention", "decoder_attention", "heads",
         "bicycle_model", "losses")  # fmt: skip
PROFILE_SCOPES = (
    False  # True: `scope` opens record_function scopes (off for timing: no profiler hooks, no graph breaks)
)


def scope(name: str):
    """A `record_function(name)` scope while PROFILE_SCOPES is set, else a no-op context."""
    return torch.autograd.profiler.record_function(name) if PROFILE_SCOPES else contextlib.nullcontext()


def batch_tensors(batch) -> dict[str, torch.Tensor]:
    """nsjax `Batch` (numpy leaves) -> the dict of tensors the torch planner reads."""
    s, d = batch.sample, batch.decision
    t = lambda x, dtype=None: torch.as_tensor(np.array(x), dtype=dtype)  # noqa: E731
    return {
        "hist_xy": t(s.ego_history.xy, torch.float32), "hist_yaw": t(s.ego_history.yaw, torch.float32),
        "hist_valid": t(s.ego_history.valid, torch.bool), "hist_time": t(s.ego_history.time, torch.float32),
        "agent_center": t(s.agents.boxes.center, torch.float32), "agent_size": t(s.agents.boxes.size, torch.float32),
        "agent_yaw": t(s.agents.boxes.yaw, torch.float32), "agent_velocity": t(s.agents.velocity, torch.float32),
        "agent_category": t(s.agents.category, torch.long), "agent_valid": t(s.agents.valid, torch.bool),
        "map_points": t(s.map.points, torch.float32), "map_valid": t(s.map.valid, torch.bool),
        "map_kind": t(s.map.kind, torch.long), "command": t(s.command, torch.long),
        "future_xy": t(s.future.xy, torch.float32), "future_valid": t(s.future.valid, torch.bool),
        "action": t(d.action, torch.long), "speed": t(d.speed, torch.long), "decision_valid": t(d.valid, torch.bool),
    }  # fmt: skip


class MLP(nn.Module):
    def __init__(self, features):
        super().__init__()
        self.layers = nn.ModuleList(nn.Linear(i, o) for i, o in zip(features[:-1], features[1:]))

    def forward(self, x):
        for i, layer in enumerate(self.layers):
            x = layer(x)
            if i < len(self.layers) - 1:
                x = F.relu(x)
        return x


class FeedForward(nn.Module):
    def __init__(self, d, hidden, dropout):
        super().__init__()
        self.norm = nn.LayerNorm(d, eps=_LN_EPS)
        self.up, self.down = nn.Linear(d, hidden), nn.Linear(hidden, d)
        self.drop = nn.Dropout(dropout)

    def forward(self, x):
        return x + self.drop(self.down(F.gelu(self.up(self.norm(x)), approximate="tanh")))


class Attention(nn.Module):
    """Pre-norm residual attention; key_valid (B, K) bool."""

    def __init__(self, d, heads, dropout, cross):
        super().__init__()
        self.norm_q = nn.LayerNorm(d, eps=_LN_EPS)
        self.norm_kv = nn.LayerNorm(d, eps=_LN_EPS) if cross else None
        self.attn = nn.MultiheadAttention(d, heads, dropout=dropout, batch_first=True)

    def forward(self, q, kv, key_valid):
        qn = self.norm_q(q)
        kvn = qn if self.norm_kv is None else self.norm_kv(kv)
        out, _ = self.attn(qn, kvn, kvn, key_padding_mask=~key_valid, need_weights=False)
        return q + out


class Block(nn.Module):
    def __init__(self, d, heads, hidden, dropout, cross):
        super().__init__()
        self.self_attn = Attention(d, heads, dropout, cross=False)
        self.cross_attn = Attention(d, heads, dropout, cross=True) if cross else None
        self.ffn = FeedForward(d, hidden, dropout)

    def forward(self, x, x_valid, memory=None, memory_valid=None):
        x = self.self_attn(x, None, x_valid)
        if self.cross_attn is not None:
            x = self.cross_attn(x, memory, memory_valid)
        return self.ffn(x)


def kbm_rollout(v0, controls, *, dt, wheelbase, substeps):
    """RK2 bicycle model from (0, 0, v0, 0): v0 (B, M), controls (B, M, T, 2) -> positions (B, M, T, 2)."""
    x = torch.zeros_like(v0)
    y, yaw, v = torch.zeros_like(v0), torch.zeros_like(v0), v0
    h = dt / substeps
    out = []
    for k in range(controls.shape[-2]):  # the PyTorch way: a Python loop over time
        a, delta = controls[..., k, 0], controls[..., k, 1]
        for _ in range(substeps):
            vm = v + 0.5 * h * a
            yaw_m = yaw + 0.5 * h * v * torch.tan(delta) / wheelbase
            x = x + h * vm * torch.cos(yaw_m)
            y = y + h * vm * torch.sin(yaw_m)
            yaw = yaw + h * vm * torch.tan(delta) / wheelbase
            v = v + h * a
        out.append(torch.stack([x, y], dim=-1))
    return torch.stack(out, dim=-2)


class TorchPlanner(nn.Module):
    """`nsjax.model.Planner` (VectorEncoder, use_kbm=True, use_asp=True, fusion "add") in PyTorch."""

    def __init__(self, config, anchors):
        super().__init__()
        c = config
        if not (
            c.use_kbm
            and c.use_asp
            and c.decision_fusion == "add"
            and not c.use_ego_status
            and c.use_history_kinematics
            and c.ctra_prior
        ):
            raise ValueError(
                "the torch port covers the default planner: use_kbm, use_asp, decision_fusion='add', no ego status, "
                "history kinematics and the CTRA prior on"
            )
        d, hidden = c.d_model, c.mlp_ratio * c.d_model
        anchors = torch.as_tensor(np.array(anchors), dtype=torch.float32)
        self.num_modes, self.horizon = anchors.shape[0], anchors.shape[1]
        self.k = self.num_modes // vocab.NUM_COMMANDS
        self.ps, self.ss, self.vs = float(c.position_scale), float(c.size_scale), float(c.velocity_scale)
        self.dt, self.wheelbase, self.substeps = float(c.dt), float(c.wheelbase), int(c.kbm_substeps)
        self.limits = (float(c.a_max), float(c.delta_max))
        self.residual_scale, self.max_bias = float(c.residual_scale), float(c.max_velocity_bias)
        self.acs, self.ts, self.prior_accel = (
            float(c.acceleration_scale),
            float(c.history_steps * c.dt),
            float(c.prior_acceleration_scale),
        )
        targets = [0.0 if s == "current" else float(c.speed_targets[s]) for s in vocab.SPEEDS]
        self.register_buffer("speed_targets", torch.tensor(targets))
        self.register_buffer("anchors", anchors)
        agent_in = 8 + vocab.NUM_CATEGORIES
        self.ego_mlp = MLP([9 * c.history_steps + 4, d, d])
        self.agent_mlp = MLP([agent_in, d, d])
        self.vertex_mlp = MLP([5, d // 2, d // 2])
        self.map_kind = nn.Embedding(vocab.NUM_MAP_KINDS, d // 2)
        self.map_out = nn.Linear(d // 2, d)
        self.token_type = nn.Embedding(3, d)
        self.scene_blocks = nn.ModuleList(
            Block(d, c.num_heads, hidden, c.dropout, False) for _ in range(c.scene_layers)
        )
        self.anchor_mlp = MLP([self.horizon * 2, d, d])
        self.mode_embed = nn.Parameter(0.02 * torch.randn(self.num_modes, d))
        self.decoder_blocks = nn.ModuleList(
            Block(d, c.num_heads, hidden, c.dropout, True) for _ in range(c.decoder_layers)
        )
        self.out_norm = nn.LayerNorm(d, eps=_LN_EPS)
        self.action_head = MLP([d, d, vocab.NUM_ACTIONS])
        self.unknown_speed = MLP([d + vocab.NUM_COMMANDS, d, 1])  # scene summary + one-hot command
        self.dec_action = nn.Embedding(vocab.NUM_ACTIONS, d)
        self.dec_speed = nn.Embedding(vocab.NUM_SPEEDS, d)
        self.dec_mlp = MLP([d, d, d])
        self.dec_gate = MLP([2 * d + 1, d, 1])
        self.controls = MLP([d, d, self.horizon * 2])
        self.residual = MLP([d, d, self.horizon * 2])
        self.score = MLP([d, d, 1])

    def kinematics(self, b):
        """(speed, acceleration, yaw rate, known) from the timed history, as `nsjax.model.history_kinematics`."""
        x, t, v = b["hist_xy"][..., 0], b["hist_time"], b["hist_valid"]
        ok1, ok2 = v[..., -1], v[..., -1] & v[..., -2]
        x1, x2 = x[..., -1], x[..., -2]
        h1 = torch.where(ok1, (-t[..., -1]).clamp(min=1e-3), 1.0)
        h2 = torch.where(ok2, torch.maximum(-t[..., -2], h1 + 1e-3), h1 + 1.0)
        det = h1 * h2 * (h2 - h1)
        speed = torch.where(ok2, (h1**2 * x2 - h2**2 * x1) / det, torch.where(ok1, -x1 / h1, 0.0))
        accel = torch.where(ok2, 2.0 * (h1 * x2 - h2 * x1) / det, 0.0)
        yaw_rate = torch.where(ok1, -b["hist_yaw"][..., -1] / h1, 0.0)
        return speed, accel, yaw_rate, ok1

    def encode(self, b):
        with scope("ego_encoder"):
            ego = self.ego_token(b)
        with scope("agent_encoder"):
            agent = torch.cat([b["agent_center"] / self.ps, b["agent_size"] / self.ss, torch.cos(b["agent_yaw"])[..., None],
                               torch.sin(b["agent_yaw"])[..., None], b["agent_velocity"] / self.vs,
                               F.one_hot(b["agent_category"], vocab.NUM_CATEGORIES).float()], -1)  # fmt: skip
            agents = self.agent_mlp(torch.where(b["agent_valid"][..., None], agent, 0.0))
        with scope("polyline_encoder"):
            pts, mv = b["map_points"], b["map_valid"]
            step = torch.cat([pts[..., 1:, :] - pts[..., :-1, :], torch.zeros_like(pts[..., :1, :])], -2)
            step_valid = torch.cat([mv[..., 1:] & mv[..., :-1], torch.zeros_like(mv[..., :1])], -1)
            vf = torch.cat(
                [pts / self.ps, torch.where(step_valid[..., None], step / self.ss, 0.0), mv[..., None].float()], -1
            )
            vert = self.vertex_mlp(torch.where(mv[..., None], vf, 0.0))
            poly_valid = mv.any(-1)
            pooled = torch.where(mv[..., None], vert, _NEG).amax(-2)
            pooled = torch.where(poly_valid[..., None], pooled, 0.0)
            polys = self.map_out(F.relu(pooled + self.map_kind(b["map_kind"].clamp(0, vocab.NUM_MAP_KINDS - 1))))
        with scope("scene_attention"):
            tt = self.token_type.weight
            tokens = torch.cat([(ego + tt[0])[:, None], agents + tt[1], polys + tt[2]], 1)
            valid = torch.cat([torch.ones_like(poly_valid[:, :1]), b["agent_valid"], poly_valid], 1)
            for block in self.scene_blocks:
                tokens = block(tokens, valid)
        with scope("decoder_attention"):
            q = self.mode_embed + self.anchor_mlp((self.anchors / self.ps).flatten(1))
            q = q[None] + ego[:, None]
            q_valid = torch.ones(q.shape[:2], dtype=torch.bool, device=q.device)
            for block in self.decoder_blocks:
                q = block(q, q_valid, tokens, valid)
            return self.out_norm(q)

    def ego_token(self, b):
        hv = b["hist_valid"][..., None]
        xy, t = b["hist_xy"], b["hist_time"]
        nxt_xy = torch.cat([xy[:, 1:], torch.zeros_like(xy[:, :1])], 1)
        nxt_t = torch.cat([t[:, 1:], torch.zeros_like(t[:, :1])], 1)
        gap = torch.where(hv[..., 0], (nxt_t - t).clamp(min=1e-3), 1.0)
        vel = torch.where(hv, (nxt_xy - xy) / gap[..., None], 0.0) / self.vs
        steps = torch.where(hv, torch.cat([vel, (t / self.ts)[..., None], hv.float()], -1), 0.0)
        per_step = torch.cat([xy / self.ps, torch.cos(b["hist_yaw"])[..., None],
                              torch.sin(b["hist_yaw"])[..., None], hv.float(), steps], -1)  # fmt: skip
        speed, accel, yaw_rate, known = self.kinematics(b)
        kin = torch.stack([speed / self.vs, accel / self.acs, yaw_rate, known.float()], -1)
        return self.ego_mlp(
            torch.cat([torch.where(hv, per_step, 0.0).flatten(1), torch.where(known[:, None], kin, 0.0)], -1)
        )

    def ctra_controls(self, v0, accel, yaw_rate):
        k = torch.arange(self.horizon, dtype=v0.dtype, device=v0.device)
        v_start = (v0[:, None] + accel[:, None] * k * self.dt).clamp(min=0.0)
        a_k = torch.maximum(accel[:, None].expand_as(v_start), -v_start / self.dt).clamp(
            -self.limits[0], self.limits[0]
        )
        v_mid = v_start + 0.5 * a_k * self.dt
        moving = v_mid > 0.1
        delta = torch.where(
            moving, torch.atan(yaw_rate[:, None] * self.wheelbase / torch.where(moving, v_mid, 1.0)), 0.0
        )
        return torch.stack([a_k, delta.clamp(-self.limits[1], self.limits[1])], -1)

    def forward(self, b):
        """-> dict(modes, mode_logits, controls, residual, action_logits), shapes as in `nsjax.types.Plan`."""
        q = self.encode(b)
        with scope("heads"):
            scene = q.mean(1)
            speed, accel, yaw_rate, known = self.kinematics(b)
            cmd = F.one_hot(b["command"].clamp(0, vocab.NUM_COMMANDS - 1), vocab.NUM_COMMANDS).to(scene.dtype)
            v0 = torch.where(known, speed, F.softplus(self.unknown_speed(torch.cat([scene, cmd], -1))[:, 0]))
            action_logits = self.action_head(scene)
            dv = b["decision_valid"]
            d = self.dec_mlp(self.dec_action(b["action"].clamp(0, vocab.NUM_ACTIONS - 1))
                             + self.dec_speed(b["speed"].clamp(0, vocab.NUM_SPEEDS - 1)))  # fmt: skip
            d = torch.where(dv[:, None], d, 0.0)
            speed = b["speed"].clamp(0, len(vocab.SPEEDS) - 1)
            pull = (self.speed_targets[speed] - v0).clamp(-self.max_bias, self.max_bias)
            gate = torch.sigmoid(self.dec_gate(torch.cat([d, scene, (v0 / self.vs)[:, None]], -1))[:, 0])
            b_v = torch.where(dv & (speed != vocab.code("speed", "current")), gate * pull, 0.0)
            q = q + d[:, None]
            shape = q.shape[:-1] + (self.horizon, 2)
            limits = torch.tensor(self.limits, dtype=q.dtype, device=q.device)
            prior = self.ctra_controls(
                v0 + b_v, torch.where(known, self.prior_accel * accel, 0.0), torch.where(known, yaw_rate, 0.0)
            )
            eps = 1e-6
            prior_raw = torch.atanh((prior / limits).clamp(-1.0 + eps, 1.0 - eps))
            controls_raw = self.controls(q).reshape(shape) + prior_raw[:, None]
            residual_raw = self.residual(q).reshape(shape)
            mode_logits = self.score(q)[..., 0]
        with scope("bicycle_model"):
            controls = limits * torch.tanh(controls_raw)
            v = (v0 + b_v)[:, None].expand(shape[:2])
            baseline = kbm_rollout(v, controls, dt=self.dt, wheelbase=self.wheelbase, substeps=self.substeps)
            residual = self.residual_scale * torch.tanh(residual_raw)
            modes = baseline + residual
        return {"modes": modes, "mode_logits": mode_logits, "controls": controls, "residual": residual,
                "action_logits": action_logits}  # fmt: skip


def _own(x, command, k):
    idx = command[:, None] * k + torch.arange(k, device=x.device)  # (B, K)
    return x[torch.arange(x.shape[0], device=x.device)[:, None], idx]


def _masked_mean(values, mask):
    return torch.where(mask, values, 0.0).sum() / mask.float().sum().clamp(min=1.0)


def total_loss(plan, b, config, k):
    """`nsjax.losses.total_loss` in torch for the default terms -> (total, {name: mean})."""
    with scope("losses"):
        return _total_loss(plan, b, config, k)


def _total_loss(plan, b, config, k):
    c = config
    target, valid, command = b["future_xy"], b["future_valid"], b["command"].clamp(0, vocab.NUM_COMMANDS - 1)
    own = _own(plan["modes"], command, k)  # (B, K, T, 2)
    err = torch.sqrt(((own - target[:, None]) ** 2).sum(-1) + 1e-12)
    w = valid[:, None].float()
    winner = ((err * w).sum(-1) / w.sum(-1).clamp(min=1.0)).argmin(-1)
    rows = torch.arange(own.shape[0], device=own.device)
    diff = own[rows, winner] - target
    if c.trajectory_norm == "l1":
        traj = diff.abs().sum(-1)
    else:
        traj = torch.sqrt((diff**2).sum(-1) + 1e-12)
    logp = F.log_softmax(_own(plan["mode_logits"], command, k), -1)
    logp_t = logp[rows, winner]
    r, ctl = plan["residual"], plan["controls"]
    dctl = ctl[..., 1:, :] - ctl[..., :-1, :]
    ce = -F.log_softmax(plan["action_logits"], -1)[rows, b["action"].clamp(0, vocab.NUM_ACTIONS - 1)]
    terms = {
        "trajectory": _masked_mean(traj, valid),
        "mode_cls": _masked_mean(-((1.0 - logp_t.exp()) ** c.focal_gamma) * logp_t, valid.any(-1)),
        "residual": (
            c.residual_longitudinal_weight * r[..., 0].abs() + c.residual_lateral_weight * r[..., 1].abs()
        ).mean(),
        "smoothness": (
            c.smoothness_acceleration_weight * dctl[..., 0] ** 2 + c.smoothness_steering_weight * dctl[..., 1] ** 2
        ).mean(),  # fmt: skip
        "action_cls": _masked_mean(ce, b["decision_valid"]),
    }
    weights = {n: float(wt) for n, wt in dict(c.weights).items() if float(wt) > 0}
    unknown = set(weights) - set(terms)
    if unknown:
        raise ValueError(f"the torch port has no loss term(s) {sorted(unknown)}")
    total = sum(wt * terms[n] for n, wt in weights.items())
    return total, terms


def num_params(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


# --- copying a Flax planner's parameters in --------------------------------------------------------


def _linear(dst: nn.Linear, src: dict) -> None:
    dst.weight.copy_(torch.as_tensor(np.array(src["kernel"])).T)
    dst.bias.copy_(torch.as_tensor(np.array(src["bias"])))


def _mlp(dst: MLP, src: dict) -> None:
    for i, layer in enumerate(dst.layers):
        _linear(layer, src["layers"][i])


def _norm(dst: nn.LayerNorm, src: dict) -> None:
    dst.weight.copy_(torch.as_tensor(np.array(src["scale"])))
    dst.bias.copy_(torch.as_tensor(np.array(src["bias"])))


def _attention(dst: Attention, src: dict) -> None:
    _norm(dst.norm_q, src["norm_q"])
    if dst.norm_kv is not None:
        _norm(dst.norm_kv, src["norm_kv"])
    a = src["attn"]
    d = dst.attn.embed_dim
    w = [np.asarray(a[n]["kernel"]).reshape(d, d).T for n in ("query", "key", "value")]
    dst.attn.in_proj_weight.copy_(torch.as_tensor(np.concatenate(w, 0)))
    dst.attn.in_proj_bias.copy_(
        torch.as_tensor(np.concatenate([np.asarray(a[n]["bias"]).reshape(d) for n in ("query", "key", "value")]))
    )
    dst.attn.out_proj.weight.copy_(torch.as_tensor(np.array(a["out"]["kernel"]).reshape(d, d).T))
    dst.attn.out_proj.bias.copy_(torch.as_tensor(np.array(a["out"]["bias"])))


def _block(dst: Block, src: dict) -> None:
    _attention(dst.self_attn, src["self_attn"])
    if dst.cross_attn is not None:
        _attention(dst.cross_attn, src["cross_attn"])
    _norm(dst.ffn.norm, src["ffn"]["norm"])
    _linear(dst.ffn.up, src["ffn"]["up"])
    _linear(dst.ffn.down, src["ffn"]["down"])


@torch.no_grad()
def load_nnx_params(model: TorchPlanner, params: dict) -> None:
    """Copies `nnx.split(planner, nnx.Param, ...)[1].to_pure_dict()` into `model`."""
    e = params["encoder"]
    for name in ("ego_mlp", "agent_mlp", "vertex_mlp", "anchor_mlp"):
        _mlp(getattr(model, name), e[name])
    model.map_kind.weight.copy_(torch.as_tensor(np.array(e["map_kind"]["table"])))
    model.token_type.weight.copy_(torch.as_tensor(np.array(e["token_type"]["table"])))
    _linear(model.map_out, e["map_out"])
    model.mode_embed.copy_(torch.as_tensor(np.array(e["mode_embed"])))
    for i, blk in enumerate(model.scene_blocks):
        _block(blk, e["scene_blocks"][i])
    for i, blk in enumerate(model.decoder_blocks):
        _block(blk, e["decoder_blocks"][i])
    _norm(model.out_norm, e["out_norm"])
    _mlp(model.action_head, params["action_head"])
    _mlp(model.unknown_speed, params["unknown_speed"])
    de = params["decision_embedder"]
    model.dec_action.weight.copy_(torch.as_tensor(np.array(de["action"]["table"])))
    model.dec_speed.weight.copy_(torch.as_tensor(np.array(de["speed"]["table"])))
    _mlp(model.dec_mlp, de["mlp"])
    _mlp(model.dec_gate, de["gate"])
    h = params["heads"]
    for name in ("controls", "residual", "score"):
        _mlp(getattr(model, name), h[name])

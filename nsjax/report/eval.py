"""The page of one open-loop evaluation (`nsjax eval`): WORKDIR/eval/index.html beside its metrics.json.

The numbers of metrics.json say how good the planner is on average; the
page adds where it is bad: the metric table (L2 / collision / TPC at 1-3 s, 1-6 s for a 6 s plan),
the per-step curves behind it, the frames with the largest L2 and every
frame whose plan collides, each as a bird's-eye thumbnail linking to the
frame's whole `nsjax explain` chain (PNG + JSON in explain/), and the rule
report (which axiom fired, won, was overridden). Everything it links is
written under the same folder.
"""

from __future__ import annotations

import pathlib
import re
import zipfile

import numpy as np
from matplotlib.figure import Figure

from nsjax import viz, vocab
from nsjax.data import perception as perception_lib
from nsjax.data import store as store_lib
from nsjax.data.decisions import read_traces
from nsjax.evaluate import explain
from nsjax.evaluate.run import horizons as plan_horizons
from nsjax.evaluate.scoring import load_decisions
from nsjax.reasoning import Reasoner
from nsjax.report import html as H
from nsjax.workdir import checkpoint

PAGE = "index.html"
HORIZONS = ("1s", "2s", "3s", "avg")
ROWS = (
    ("L2 (m)", "l2", 3),
    ("Col. (%)", "col", 2),
    ("TPC (m)", "tpc", 3),
    ("TPC-sc (m)", "tpc_scene", 3),
    ("L2 uniad (m)", "uniad_l2", 3),
    ("Col. uniad (%)", "uniad_col", 2),
)
REQUIRED_ROWS = ("l2", "col", "tpc")  # the paper's Table 1; the others are shown where present
PER_STEP = ("time_s", "l2", "col", "tpc")
PREDICTIONS = ("token", "scene_token", "l2", "collided", "action", "speed", "tier", "decision_found")
WORST = 6  # frames with the largest mean L2 on the page


def check_metrics(metrics: dict, where: str) -> None:
    """ReportInputError naming `where` and the field when metrics.json lacks what the page shows."""
    for key in REQUIRED_ROWS:
        for h in HORIZONS:
            H.require(metrics, f"{key}_{h}", where)
    per_step = H.require(metrics, "per_step", where)
    for key in PER_STEP:
        H.require(per_step, key, f"{where}: per_step")
    H.require(metrics, "provenance", where)


def load_predictions(path: pathlib.Path) -> dict:
    """The arrays of predictions.npz the page needs; ReportInputError naming the file and the missing array."""
    try:
        with np.load(path, allow_pickle=False) as z:
            missing = [k for k in PREDICTIONS if k not in z.files]
            if missing:
                raise H.ReportInputError(
                    f"{path}: array {missing[0]!r} missing (written by an older nsjax eval? run nsjax eval again)"
                )
            return {k: z[k] for k in PREDICTIONS}
    except FileNotFoundError:
        raise H.ReportInputError(f"{path}: file missing") from None
    except (OSError, ValueError, zipfile.BadZipFile) as e:
        raise H.ReportInputError(f"{path}: unreadable ({e})") from None


def frame_l2(l2: np.ndarray) -> np.ndarray:
    """(N,) mean L2 of each frame over its valid future steps; NaN where none is valid."""
    valid = np.isfinite(l2)
    total = np.where(valid, l2, 0.0).sum(axis=1)
    count = valid.sum(axis=1)
    return np.where(count > 0, total / np.maximum(count, 1), np.nan)


def select_frames(l2: np.ndarray, collided: np.ndarray, *, worst: int = WORST) -> list[tuple[int, list[str]]]:
    """(index, why it is shown) of the `worst` frames by mean L2 (largest first), then of every other frame
    whose plan collides (store order): the frames a reader should look at."""
    mean = frame_l2(l2)
    ranked = [int(i) for i in np.argsort(-np.nan_to_num(mean, nan=-np.inf), kind="stable") if np.isfinite(mean[i])]
    hit = np.asarray(collided).any(axis=1)
    out: dict[int, list[str]] = {}
    for rank, i in enumerate(ranked[:worst]):
        out[i] = [f"L2 rank {rank + 1}"]
    for i in np.flatnonzero(hit):
        out.setdefault(int(i), []).append("collision")
    return list(out.items())


def safe_stem(token: str) -> str:
    """A file name part made of `token` (the explanation's own rule: `nsjax.evaluate.explain.write_explanation`)."""
    return re.sub(r"[^A-Za-z0-9._-]", "_", str(token))


def decision_name(pred: dict, i: int) -> str:
    """The decision frame `i` was conditioned on, in words."""
    if not bool(pred["decision_found"][i]):
        return "none found"
    return (
        f"{vocab.ACTIONS[int(pred['action'][i])]}/{vocab.SPEEDS[int(pred['speed'][i])]} "
        f"[{vocab.RULE_TYPES[int(pred['tier'][i])]}]"
    )


def metric_table(metrics: dict) -> str:
    """The paper's Table 1 layout, plus the scene-reset TPC and the uniad protocol where present."""
    columns = [f"{h}s" for h in plan_horizons(metrics)] + ["avg"]
    rows = []
    for label, key, digits in ROWS:
        if key not in REQUIRED_ROWS and f"{key}_avg" not in metrics:
            continue
        rows.append([H.text(label), *(H.number(metrics.get(f"{key}_{h}"), digits) for h in columns)])
    return H.table(["", *(f"{h} s" for h in plan_horizons(metrics)), "Avg."], rows, table_id="metrics", sortable=False)


def settings(metrics: dict, where: str) -> str:
    """Where the numbers come from: checkpoint, split, store, decisions, model switches, throughput."""
    p = metrics["provenance"]
    model = p.get("model") or {}
    t = metrics.get("throughput") or {}
    items = [
        ("checkpoint step", p.get("checkpoint_step")),
        ("workdir", p.get("workdir")),
        ("split", p.get("split")),
        ("store", p.get("store")),
        ("decisions", p.get("decisions")),
        ("model", ", ".join(f"{k}={v}" for k, v in model.items()) or "n/a"),
        ("frames", t.get("frames")),
        ("planner frames/s", t.get("planner_frames_per_s")),
        ("metrics", where),
    ]
    return H.definitions(items)


def frames_table(pred: dict, chosen: list[tuple[int, list[str]]], links: dict[int, dict]) -> str:
    """One row per shown frame: thumbnail, token, scene, L2, collision steps, decision, why shown, explanation."""
    mean = frame_l2(pred["l2"])
    dt = vocab.KEYFRAME_DT  # s per future step
    rows = []
    for i, why in chosen:
        token = str(pred["token"][i])
        hit = np.flatnonzero(pred["collided"][i])
        when = ", ".join(f"{(k + 1) * dt:.1f} s" for k in hit) if len(hit) else "-"
        files = links.get(i, {})
        thumb = (
            H.link(files["png"], H.image(files["thumb"], f"bird's-eye view of {token}", width=150, css="thumb"))
            if "thumb" in files
            else "-"
        )
        chain = (H.link(files["png"], "figure") + " / " + H.link(files["json"], "JSON")) if "png" in files else "-"
        rows.append(
            [
                H.Cell(thumb, i),
                H.text(token),
                H.text(pred["scene_token"][i]),
                H.number(float(mean[i])),
                H.number(float(pred["l2"][i, -1]) if np.isfinite(pred["l2"][i, -1]) else None),
                H.text(when, sort=float(len(hit)), css="fail" if len(hit) else None),
                H.text(decision_name(pred, i)),
                H.text(", ".join(why)),
                H.Cell(chain),
            ]
        )
    headers = [
        "view",
        "token",
        "scene",
        "mean L2 (m)",
        f"L2 at {pred['l2'].shape[1] * dt:g} s (m)",
        "collides at",
        "decision",
        "shown for",
        "nsjax explain",
    ]
    return H.table(headers, rows, table_id="frames", caption="frames to look at (click a header to sort)")


def rule_report(report: dict | None, where: str) -> str:
    """Per axiom: fired / suggested / won / overridden, sortable; the extracted rules and winning tiers."""
    if report is None:
        return '<p class="note">No rule report: the decisions have no traces.jsonl.</p>'
    frames = H.require(report, "frames", where)
    axioms = H.require(report, "axioms", where)
    cols = ("fired", "suggested", "won", "overridden")
    rows = [
        [H.text(name), *(H.number(H.require(c, k, f"{where}: axioms.{name}"), 0) for k in cols)]
        for name, c in sorted(axioms.items())
    ]
    out = [f'<p class="note">over {H.esc(frames)} frames</p>', H.table(["axiom", *cols], rows, table_id="axioms")]
    extracted = report.get("extracted_rules") or {}
    if extracted:
        keys = sorted({k for c in extracted.values() for k in c})
        out.append(
            H.table(
                ["extracted rules", *keys],
                [[H.text(n), *(H.number(c.get(k), 0) for k in keys)] for n, c in sorted(extracted.items())],
                table_id="extracted",
            )
        )
    tiers = report.get("winner_tiers") or {}
    if tiers:
        out.append(
            H.table(
                ["winning tier", "frames"], [[H.text(t), H.number(n, 0)] for t, n in tiers.items()], table_id="tiers"
            )
        )
    return "\n".join(out)


def eval_page(
    metrics: dict,
    pred: dict,
    chosen: list[tuple[int, list[str]]],
    links: dict[int, dict],
    *,
    per_step_png: str,
    where: str,
) -> str:
    """The whole page; `links`: {frame index: {"thumb", "png", "json"} paths relative to the page}."""
    check_metrics(metrics, where)
    p = metrics["provenance"]
    n_hit = int(np.asarray(pred["collided"]).any(axis=1).sum())
    body = [
        f"<h2>Settings</h2>\n{settings(metrics, where)}",
        f"<h2>Metrics (stp3 protocol)</h2>\n{metric_table(metrics)}",
        f"<h2>Per step</h2>\n{H.image(per_step_png, 'per-step L2, collision rate and TPC')}",
        f'<h2>Frames</h2>\n<p class="note">the {min(WORST, len(pred["token"]))} frames with the largest mean L2 '
        f"and all {n_hit} frames whose plan collides (of {len(pred['token'])}); a thumbnail opens the frame's "
        "whole explanation chain</p>\n" + frames_table(pred, chosen, links),
        f"<h2>Rule report</h2>\n{rule_report(metrics.get('rule_report'), where + ': rule_report')}",
    ]
    return H.page(f"nsjax eval: checkpoint {p.get('checkpoint_step')} on {p.get('split')}", "\n".join(body))


def per_step_figure(metrics: dict) -> Figure:
    """L2, collision rate and TPC against the future step's time, as the metric table aggregates them."""
    s = metrics["per_step"]
    fig = Figure(figsize=(10.5, 2.8), dpi=90)
    axes = fig.subplots(1, 3)
    t = np.asarray(s["time_s"], float)
    for ax, (key, label) in zip(axes, (("l2", "L2 (m)"), ("col", "collision (%)"), ("tpc", "TPC (m)"))):
        y = np.asarray([np.nan if v is None else v for v in s[key]], float)
        ax.plot(t[: len(y)], y, "o-", ms=3, label="stp3")
        if key == "tpc" and "tpc_scene" in s:
            y2 = np.asarray([np.nan if v is None else v for v in s["tpc_scene"]], float)
            ax.plot(t[: len(y2)], y2, "s--", ms=3, label="scene reset")
            ax.legend(fontsize=7)
        ax.set_xlabel("future time (s)")
        ax.set_title(label, fontsize=9)
        ax.grid(alpha=0.3)
    fig.tight_layout()
    return fig


def thumbnail(sample, plan, token: str) -> Figure:
    """A small bird's-eye view of one frame (map, agents, GT future, the chosen plan)."""
    fig = Figure(figsize=(2.6, 2.6), dpi=80)
    ax = fig.add_subplot(1, 1, 1)
    viz.plot_bev(ax, sample, plan, show_modes=False, show_velocities=False, legend=False)
    ax.set_title(str(token)[:16], fontsize=7)
    ax.tick_params(labelsize=5)
    ax.set_xlabel("")
    ax.set_ylabel("")
    fig.subplots_adjust(left=0.1, right=0.98, bottom=0.08, top=0.9)
    return fig


def explain_frames(config, workdir, store, decisions_dir, indices: list[int], out_dir: pathlib.Path) -> dict[int, dict]:
    """Writes explain/explain_TOKEN.{png,json} (the `nsjax explain` chain) and thumbs/TOKEN.png of each frame;
    {index: paths relative to `out_dir`}. The decision is the precomputed one the evaluation conditioned on."""
    if not indices:
        return {}
    planner, step = checkpoint.load_planner(config, workdir)
    traces = read_traces(decisions_dir) or {}
    tokens = [str(store.tokens[i]) for i in indices]
    decisions = load_decisions(tokens, decisions_dir, allow_missing=True)
    reasoner = None

    def decide(scene):
        nonlocal reasoner  # built once, and only where a trace lacks its facts
        reasoner = reasoner or Reasoner(config.reasoning, config.inputs.extractor)
        return reasoner.decide(scene)

    links = {}
    for j, (i, token) in enumerate(zip(indices, tokens)):
        frame = store.sample(int(i))
        trace = explain.trace_with_facts(traces.get(token), frame, decide)
        one = explain.decision_at(decisions, j)
        ex, plan = explain.explain_frame(
            planner,
            frame,
            trace,
            token=token,
            decision=one,
            extras={
                "checkpoint_step": step,
                "store_index": int(i),
                "config": {"use_kbm": bool(config.model.use_kbm), "use_asp": bool(config.model.use_asp)},
            },
        )
        stem = "explain_" + safe_stem(token)
        explain.write_explanation(ex, frame, plan, out_dir / "explain", stem=stem, config=config.get("viz"), quiet=True)
        viz.save_figure(thumbnail(frame, plan, token), out_dir / "thumbs" / f"{safe_stem(token)}.png", quiet=True)
        links[i] = {
            "png": f"explain/{stem}.png",
            "json": f"explain/{stem}.json",
            "thumb": f"thumbs/{safe_stem(token)}.png",
        }
    return links


def write_eval_report(
    config, out_dir, metrics: dict, *, workdir, perception=None, score_threshold: float = 0.0, worst: int = WORST
) -> pathlib.Path:
    """Writes OUT/index.html with its plots, thumbnails and explanations for the evaluation whose metrics are
    `metrics` (its store and decisions named in their provenance, its predictions in OUT/predictions.npz);
    `perception`/`score_threshold`: the detector results it planned from, if any. Returns the page's path."""
    out_dir = pathlib.Path(out_dir)
    where = str(out_dir / "metrics.json")
    check_metrics(metrics, where)
    prov = metrics["provenance"]
    store_dir = H.require(prov, "store", f"{where}: provenance")
    decisions_dir = H.require(prov, "decisions", f"{where}: provenance")
    pred = load_predictions(out_dir / "predictions.npz")
    store = perception_lib.perceived(store_lib.open_store(store_dir), perception, score_threshold)
    if len(store) != len(pred["token"]) or any(str(a) != str(b) for a, b in zip(store.tokens, pred["token"])):
        raise H.ReportInputError(f"{out_dir / 'predictions.npz'}: its tokens are not those of the store {store_dir}")
    chosen = select_frames(pred["l2"], pred["collided"], worst=worst)
    links = explain_frames(config, workdir, store, decisions_dir, [i for i, _ in chosen], out_dir)
    viz.save_figure(per_step_figure(metrics), out_dir / "plots" / "per_step.png", quiet=True)
    page = eval_page(metrics, pred, chosen, links, per_step_png="plots/per_step.png", where=where)
    return H.write_page(out_dir / PAGE, page)

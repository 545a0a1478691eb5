"""The page of one closed-loop run (`nsjax sim`): OUT/index.html beside OUT/metrics.json.

What a reader needs before opening metrics.json: the run's settings; its
mean sub-scores beside those of the other policies simulated into the same
parent folder (runs/sim/log-replay beside runs/sim/planner), so a number has
its reference; a per-scene table, sortable, with the sub-score that cost the
scene its score highlighted; and per scene its animation (OUT/gifs/ when
`--gif` made them, else a still), the decision of every replanning step as
a timeline coloured by tier, and the first at-fault contact and the first
exit from the drivable area marked in time on it.
"""

from __future__ import annotations

import pathlib
import re

from nsjax.report import html as H
from nsjax.sim import animate, metrics as sim_metrics
from nsjax.sim.dynamics import SIM_DT, SUBSTEPS

PAGE = "index.html"
REPLAN_S = SIM_DT * SUBSTEPS  # s between replanning steps: one timeline cell each
SUBSCORES = tuple(k for k in sim_metrics.KEYS if k != "score")  # NC, DAC, EP, TTC, C
SHORT = {
    "score": "score",
    "no_at_fault_collision": "NC",
    "drivable_area_compliance": "DAC",
    "ego_progress": "EP",
    "time_to_collision": "TTC",
    "comfort": "C",
}
# Weights of the PDM score's weighted mean: the sub-score losing most of them is the one to look at first.
WEIGHTS = {"time_to_collision": 5.0, "ego_progress": 5.0, "comfort": 2.0}
RUN_FIELDS = ("policy", "store", "reactive", "scenes", "per_scene", "score", *SUBSCORES)
SCENE_FIELDS = ("scene_token", "score", *SUBSCORES, "simulated_seconds", "first_at_fault_collision_s")
TIER_COLOURS = {
    "emergency": "#d62728",
    "safety": "#ff7f0e",
    "legal": "#9467bd",
    "efficiency": "#2ca02c",
    "comfort": "#1f77b4",
    "default": "#7f7f7f",
}
EVENTS = {
    "first_at_fault_collision_s": "first at-fault contact",
    "first_drivable_area_exit_s": "first drivable-area exit",
}
LABEL = re.compile(
    r"^(?P<action>[^/\s]+)/(?P<speed>\S+) \((?P<tier>[^:)]+)(?:: (?P<source>[^)]*))?\)"
    r"(?: \[(?P<plan>[^\]]+)\])?$"
)


def check_run(report: dict, where: str) -> None:
    """ReportInputError naming `where` and the field when the run's metrics lack what the page shows."""
    for key in RUN_FIELDS:
        H.require(report, key, where)
    if not isinstance(report["per_scene"], list):
        raise H.ReportInputError(f"{where}: field 'per_scene' is not a list")
    for i, entry in enumerate(report["per_scene"]):
        for key in SCENE_FIELDS:
            H.require(entry, key, f"{where}: per_scene[{i}]")


def check_reference(report: dict, where: str) -> None:
    """A reference run needs only its policy and mean sub-scores."""
    for key in ("policy", "scenes", "score", *SUBSCORES):
        H.require(report, key, where)


def reference_runs(out_dir) -> list[tuple[str, dict]]:
    """(folder name, metrics) of every other `nsjax sim` run beside `out_dir` (its parent's sub-folders with a
    metrics.json naming a policy), sorted by name; a malformed one is an error naming it, not a silent gap."""
    out_dir = pathlib.Path(out_dir).resolve()
    found = []
    for sibling in sorted(p for p in out_dir.parent.iterdir() if p.is_dir() and p != out_dir):
        path = sibling / "metrics.json"
        if not path.is_file():
            continue
        report = H.read_json(path)
        if not isinstance(report, dict) or "per_scene" not in report:
            continue  # some other tool's metrics.json (an eval folder), not a closed-loop run
        check_reference(report, str(path))
        found.append((sibling.name, report))
    return found


def failing_subscore(entry: dict) -> str | None:
    """The sub-score that cost the scene most: a multiplier (NC, DAC) below 1 first, else the weighted term
    losing the most weight; None when the score is perfect."""
    for key in ("no_at_fault_collision", "drivable_area_compliance"):
        if entry[key] is not None and entry[key] < 1.0:
            return key
    losses = {k: w * (1.0 - entry[k]) for k, w in WEIGHTS.items() if entry[k] is not None}
    worst = max(losses, key=losses.get, default=None)
    return worst if worst is not None and losses[worst] > 1e-9 else None


def parse_decision(label: str | None) -> dict:
    """The parts of a planner step's label "action/speed (tier: winning source) [plan source]"; a label of
    another shape (an older run's) keeps its text as the action."""
    if label is None:
        return {"action": None, "speed": None, "tier": None, "source": None, "plan": None}
    m = LABEL.match(str(label))
    if m is None:
        return {"action": str(label), "speed": None, "tier": None, "source": None, "plan": None}
    return m.groupdict()


def event_steps(entry: dict, steps: int) -> dict[int, list[str]]:
    """{replanning step: [event names]} of the scene's first at-fault contact and drivable-area exit."""
    out: dict[int, list[str]] = {}
    for key, name in EVENTS.items():
        t = entry.get(key)
        if t is not None and steps > 0:
            k = min(int(t // REPLAN_S), steps - 1)
            out.setdefault(k, []).append(f"{name} at {t:.1f} s")
    return out


def timeline(entry: dict) -> str:
    """The decision of every replanning step as a row of cells coloured by tier, each with its label as a
    tooltip; a cell in which an event happens is outlined in red and the events are listed under it."""
    decisions = entry.get("decisions")
    events = [f"{name} at {entry[key]:.1f} s" for key, name in EVENTS.items() if entry.get(key) is not None]
    said = "; ".join(events) if events else "no at-fault contact, never off the drivable area"
    if not decisions:
        return f'<p class="note">The policy decides nothing per step (no timeline). Events: {H.esc(said)}.</p>'
    marks = event_steps(entry, len(decisions))
    cells = []
    for k, label in enumerate(decisions):
        d = parse_decision(label)
        colour = TIER_COLOURS.get(d["tier"] or "", "#bbbbbb")
        tip = f"t = {k * REPLAN_S:.1f} s: {label}" + ("".join(f"; {e}" for e in marks.get(k, ())))
        css = "step event" if k in marks else "step"
        cells.append(f'<span class="{css}" style="background:{colour}" title="{H.esc(tip)}"></span>')
    used = sorted({parse_decision(x)["tier"] for x in decisions if x} - {None})
    legend = "".join(
        f'<span style="background:{TIER_COLOURS.get(t, "#bbbbbb")};color:#fff">{H.esc(t)}</span>' for t in used
    )
    wins: dict[str, int] = {}
    for x in decisions:
        d = parse_decision(x)
        key = f"{d['action']}/{d['speed']} ({d['tier']}: {d['source']})" if d["tier"] else str(d["action"])
        wins[key] = wins.get(key, 0) + 1
    rows = [[H.text(k), H.number(n, 0)] for k, n in sorted(wins.items(), key=lambda kv: -kv[1])]
    return (
        f'<div class="legend">tier: {legend} <span class="note">one cell per {REPLAN_S:g} s step; hover for '
        f"the decision; red outline: {H.esc(said)}</span></div>\n"
        f'<div class="timeline">{"".join(cells)}</div>\n'
        f'<div class="note">0 s &rarr; {len(decisions) * REPLAN_S:.1f} s</div>\n'
        + H.table(
            ["decision (tier: winning rule)", "steps"],
            rows,
            table_id=H.anchor(entry["scene_token"]) + "-dec",
            sortable=False,
        )
    )


def settings(report: dict, where: str) -> str:
    """The run's settings as a definition list."""
    speed = report.get("speed") or {}
    items = [
        ("policy", report["policy"]),
        ("store", report["store"]),
        ("scenes", report["scenes"]),
        ("agents", "reactive (IDM braking)" if report["reactive"] else "replayed from the log"),
        ("drivable area", report.get("drivable_area", "n/a")),
        ("perception", report.get("perception") or "ground truth"),
        ("metrics", f"{where}"),
    ]
    if speed:
        items.append(
            (
                "speed",
                f"{speed.get('simulated_scene_seconds')} scene-seconds in {speed.get('wall_seconds')} s "
                f"wall ({speed.get('simulated_seconds_per_wall_second')} x real time)",
            )
        )
    return H.definitions(items)


def aggregate_table(report: dict, references: list[tuple[str, dict]]) -> str:
    """This run's mean sub-scores (bold) beside each reference run's."""
    keys = ("score", *SUBSCORES)
    rows = [
        [H.text(f"{report['policy']} (this run)"), H.number(report["scenes"], 0), *(H.number(report[k]) for k in keys)]
    ]
    for name, ref in references:
        rows.append(
            [H.text(f"{ref['policy']} ({name}/)"), H.number(ref["scenes"], 0), *(H.number(ref[k]) for k in keys)]
        )
    out = H.table(["policy", "scenes", *(SHORT[k] for k in keys)], rows, table_id="aggregate")
    if not references:
        out += (
            '<p class="note">No other policy was simulated into the same parent folder; '
            "run e.g. <code>make sim POLICY=log-replay</code> to see its scores here.</p>"
        )
    return out.replace("<tr><td", '<tr class="this"><td', 1)  # the first body row: this run, in bold


def scene_table(per_scene: list[dict]) -> str:
    """One row per scene, sortable; the failing sub-score's cell highlighted (class "fail")."""
    rows = []
    for entry in per_scene:
        bad = failing_subscore(entry)
        token = entry["scene_token"]
        cells = [H.Cell(H.link("#" + H.anchor(token), H.esc(token)), token), H.number(entry["score"])]
        for k in SUBSCORES:
            cells.append(
                H.number(
                    entry[k],
                    css="fail" if k == bad else None,
                    title=f"{SHORT[k]} cost this scene most" if k == bad else None,
                )
            )
        for key in EVENTS:
            t = entry.get(key)
            cells.append(H.text("-" if t is None else f"{t:.1f} s", sort=-1.0 if t is None else t))
        cells.append(H.text(SHORT[bad] if bad else "-"))
        rows.append(cells)
    headers = [
        "scene",
        "score",
        *(SHORT[k] for k in SUBSCORES),
        "first at-fault contact",
        "first drivable-area exit",
        "costs most",
    ]
    return H.table(headers, rows, table_id="scenes", caption="per scene (click a header to sort)")


def scene_section(entry: dict, media: str | None) -> str:
    """One scene: its animation or still, its sub-scores in words and its decision timeline."""
    token = entry["scene_token"]
    picture = H.image(media, f"scene {token}", css="anim") if media else '<p class="note">no image</p>'
    facts = [
        ("score", entry["score"]),
        *((SHORT[k], entry[k]) for k in SUBSCORES),
        ("simulated", f"{entry['simulated_seconds']:.1f} s"),
        ("drivable area", entry.get("drivable_area", "n/a")),
    ]
    return (
        f'<section id="{H.anchor(token)}"><h3>{H.esc(token)}</h3>\n<div class="scene">{picture}'
        f"<div>{H.definitions(facts)}</div></div>\n{timeline(entry)}</section>"
    )


def sim_page(report: dict, *, references: list[tuple[str, dict]], media: dict[str, str], where: str) -> str:
    """The whole page. `media`: {scene token: the GIF or PNG's path relative to the page}; `where`: the
    metrics file's name, for errors and the settings."""
    check_run(report, where)
    body = [
        f"<h2>Settings</h2>\n{settings(report, where)}",
        f"<h2>Mean sub-scores</h2>\n{aggregate_table(report, references)}",
        '<p class="note">score = NC * DAC * (5 TTC + 5 EP + 2 C) / 12 (docs/closed_loop.md)</p>',
        f"<h2>Scenes</h2>\n{scene_table(report['per_scene'])}",
    ]
    body += [scene_section(e, media.get(e["scene_token"])) for e in report["per_scene"]]
    return H.page(f"nsjax sim: {report['policy']} on {report['scenes']} scenes", "\n".join(body))


def scene_media(
    out_dir: pathlib.Path, per_scene: list[dict], scenes=None, rollouts=None, *, gifs: bool = True
) -> dict[str, str]:
    """{token: relative path} of each scene's picture: gifs/TOKEN.gif where `--gif` wrote it (with `gifs`; a
    run without --gif passes False, so an earlier run's GIF is not shown as this one's), else a still
    stills/TOKEN.png drawn now from the rollout (marked at the scene's first event) when the rollouts are given,
    else the still the run drew."""
    by_token = {s.scene_token: (s, r) for s, r in zip(scenes or (), rollouts or ())}
    out = {}
    for entry in per_scene:
        token = entry["scene_token"]
        safe = re.sub(r"[^A-Za-z0-9._-]", "_", token)
        gif = pathlib.Path("gifs") / f"{token}.gif"
        if gifs and (out_dir / gif).is_file():
            out[token] = gif.as_posix()
            continue
        png = pathlib.Path("stills") / f"{safe}.png"
        if token in by_token:
            times = [entry.get(k) for k in EVENTS if entry.get(k) is not None]
            animate.save_png(*by_token[token], out_dir / png, mark_s=min(times) if times else None)
        if (out_dir / png).is_file():  # drawn now, or (a page rebuilt from metrics.json alone) by the run itself
            out[token] = png.as_posix()
    return out


def write_sim_report(out_dir, report: dict, *, scenes=None, rollouts=None, gifs: bool = True) -> pathlib.Path:
    """Writes OUT/index.html (and the stills it needs) for the run whose metrics are `report`; returns its path.
    `gifs`: show OUT/gifs/TOKEN.gif where present (`scene_media`)."""
    out_dir = pathlib.Path(out_dir)
    where = str(out_dir / "metrics.json")
    check_run(report, where)
    media = scene_media(out_dir, report["per_scene"], scenes, rollouts, gifs=gifs)
    references = reference_runs(out_dir)
    return H.write_page(out_dir / PAGE, sim_page(report, references=references, media=media, where=where))

"""Everything a person looks at after a run, rebuilt from the run log alone (``sotif replay``).

From the runs of an MCAP log (:func:`sotif.runtime.log.load_runs`): the Fig. 9 plots of every run
in it, the SOTIF entropy of the scenario's key actors over time (Fig. 5), the risk and
supervisor-state timeline, the annotated video and a strip of annotated frames, the per-planner
summary (the scenario's own, :meth:`~sotif.scenario.base.Scenario.summarise`), and one
self-contained ``report.html`` holding all of it (written by :mod:`sotif.outputs.document`).
Figures are plain matplotlib ``Figure`` objects, not pyplot: saving one as PNG renders it with Agg,
so importing or using this module never switches the user's backend.
"""

from __future__ import annotations

import io
import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from matplotlib.figure import Figure

from sotif.outputs import document as doc, jsonable, prepare_out_dir
from sotif.perception.render import VideoWriter
from sotif.quantify.scores import DEFAULT_SCORE
from sotif.runtime.verdict import run_outcome, verdict
from sotif.runtime.video import annotated_frames
from sotif.runtime.warning import warning_accuracy
from sotif.scenario.base import ReportTable, Scenario
from sotif.scenario.plots import plot_fig9
from sotif.scenario.record import RunRecord, to_json
from sotif.scenario.registry import build_scenario
from sotif.scenario.summary import posture_of, track_on

STATE_COLOURS = {"nominal": "#2ca02c", "degraded": "#ff7f0e", "minimal_risk": "#d62728",
                 "minimal_risk_condition": "#7f0000"}
STAGES = ("render", "perception", "tracking", "planning", "plant")
STRIP_FRAMES = 6   # annotated frames shown in the report per run


def scenario_of(run: RunRecord) -> Scenario | None:
    """The scenario a run ran in the synthetic world of (None for recorded frames)."""
    if run.info.scenario is None:
        return None
    return build_scenario(run.info.scenario, run.info.params or {}, source=f"run {run.name} info")


def run_summary(run: RunRecord) -> dict:
    scenario = scenario_of(run)
    has_truth = any(s.truth is not None for s in run.steps)
    if scenario is not None and has_truth:
        summary: dict[str, Any] = {**run_outcome(run, scenario), **scenario.summarise(run)}
    else:
        summary = {"steps": len(run), "fallback_steps": run.fallback_steps}
    events = [e for s in run.steps for e in s.events]
    summary["transitions"] = [to_json(e) for e in events if e.kind == "transition"]
    summary["fault_events"] = sum(e.kind == "fault" for e in events)
    summary["final_state"] = run.steps[-1].state.state if run.steps and run.steps[-1].state else None
    stages = {}
    for stage in STAGES:
        values = [s.timings.stages_ms[stage] for s in run.steps if s.timings and stage in s.timings.stages_ms]
        if values:
            stages[stage] = round(float(np.median(values)), 3)
    summary["stage_ms_median"] = stages
    accuracy = warning_accuracy(run)
    if accuracy is not None:
        summary["warning_accuracy"] = accuracy
    summary["verdict"] = verdict(summary)
    return summary


# ----------------------------------------------------------------------------------- figures
def _png(fig: Figure) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    return buf.getvalue()


def _whose(scenario: Scenario) -> str:
    keys = [a for a in scenario.actors(0.0) if a.key]
    return f"The {keys[0].name}'s" if len(keys) == 1 and keys[0].name else "The key objects'"


def tracked_score(runs: Mapping[str, RunRecord]) -> tuple[str, str]:
    """(What the tracks filtered, its symbol): the paper's SOTIF entropy E* unless the run selected
    another risk score, which its tracks name."""
    score = next((tr.score for run in runs.values() for s in run.steps if s.tracks for tr in s.tracks.tracks),
                 DEFAULT_SCORE)
    return ("SOTIF entropy", "E*") if score == DEFAULT_SCORE else (f"{score} risk score", score)


def entropy_figure(runs: Mapping[str, RunRecord], scenario: Scenario, thresholds: Sequence[float]) -> bytes:
    """Fig. 5: the key actors' E* (or the selected risk score) over time, raw and filtered, with the
    first one's posture script shaded."""
    what, symbol = tracked_score(runs)
    fig = Figure(figsize=(9, 3.6), constrained_layout=True)
    ax = fig.subplots()
    first = next(iter(runs.values()))
    keys = [a for a in scenario.actors(0.0) if a.key]
    if keys:
        postures = [posture_of(step, keys[0].ident) for step in first.steps]
        times = first.t
        start = 0
        for k in range(1, len(postures) + 1):
            if k == len(postures) or postures[k] != postures[start]:
                if postures[start] is not None:
                    ax.axvspan(times[start], times[min(k, len(times) - 1)], alpha=0.08 + 0.08 * (start % 2),
                               color="gray")
                    ax.text(times[start], 0.02, postures[start], transform=ax.get_xaxis_transform(), fontsize=8)
                start = k
    t = np.zeros(0)
    for name, run in runs.items():
        t = run.t
        for actor in keys:
            tracks = [track_on(step, actor.ident) for step in run.steps]
            filtered = np.array([np.nan if tr is None else tr.entropy for tr in tracks])
            raw = np.array([np.nan if tr is None else tr.raw_entropy for tr in tracks])
            who = name if len(keys) == 1 else f"{name}, {actor.name or actor.cls}"
            line, = ax.plot(t, filtered, lw=2, label=f"{who}: filtered {symbol}")
            ax.plot(t, raw, lw=0.8, alpha=0.6, color=line.get_color(), label=f"{who}: per-frame {symbol}")
    for th, label in zip(thresholds, ("θ_lm", "θ_mh")):
        ax.axhline(th, color="k", ls="--", lw=0.8)
        ax.text(t[-1] if len(t) else 0, th, f" {label}", va="bottom", fontsize=8)
    ax.set(xlabel="t (s)", ylabel=what if symbol in what else f"{what} {symbol}",
           title=f"{_whose(scenario)} {what} (cf. Fig. 5)")
    ax.legend(fontsize=7, loc="upper left")
    ax.grid(alpha=0.3)
    return _png(fig)


def risk_figure(runs: Mapping[str, RunRecord]) -> bytes:
    fig = Figure(figsize=(9, 2.4 * len(runs)), constrained_layout=True)
    axes = fig.subplots(len(runs), 1, squeeze=False)
    for ax, (name, run) in zip(axes[:, 0], runs.items()):
        t = run.t
        for key, style in (("overall", dict(color="k", lw=2)), ("inherent", dict(color="tab:purple")),
                           ("external", dict(color="tab:orange"))):
            ax.plot(t, [getattr(s.risk, key) if s.risk else np.nan for s in run.steps], label=key, **style)
        for k, s in enumerate(run.steps):
            if k + 1 < len(t) and s.state is not None:
                ax.axvspan(t[k], t[k + 1], color=STATE_COLOURS.get(s.state.state, "gray"), alpha=0.15, lw=0)
        ax.set(ylim=(0, 1.05), ylabel="risk", title=f"{name}: risk and supervisor state "
                                                      "(green nominal, orange degraded, red minimal risk)")
        ax.legend(fontsize=7, loc="upper left")
    axes[-1, 0].set_xlabel("t (s)")
    return _png(fig)


def frame_strip(tiles: Sequence[np.ndarray]) -> np.ndarray | None:
    """The tiles three to a row, each halved (the video keeps the full size)."""
    if not tiles:
        return None
    h, w = tiles[0].shape[0] // 2, tiles[0].shape[1] // 2
    cols = 3
    rows = -(-len(tiles) // cols)
    canvas = np.zeros((rows * h, cols * w, 3), np.uint8)
    for i, tile in enumerate(tiles):
        r, c = divmod(i, cols)
        canvas[r * h:(r + 1) * h, c * w:(c + 1) * w] = cv2.resize(tile, (w, h))
    return canvas


# ------------------------------------------------------------------------------------ report
def _table(rows: Sequence[Sequence[Any]], header: Sequence[str]) -> doc.Table:
    return doc.Table(header, [[doc.format_value(v) for v in row] for row in rows])


WARNING_KEYS = ("accuracy", "frames", "true_positive", "false_positive", "false_negative", "true_negative")
SUMMARY_KEYS = ("max_lateral_offset_m", "min_distance_m", "min_lateral_clearance_m", "evasion_onset_s", "collision",
                "solve_ms_median", "solve_ms_p99", "fallback_steps", "fault_events", "final_state")


def write_outputs(runs: Mapping[str, RunRecord], out: Path, *, title: str, cases: Mapping[str, dict] | None = None,
                  case_figures: Mapping[str, Path] | None = None, video: bool = True) -> dict:
    """Plots, annotated video(s), summary.json and report.html under ``out``; returns the summary."""
    out = prepare_out_dir(out)
    runs = {name: run for name, run in runs.items() if len(run)}
    summary: dict[str, Any] = {"runs": {name: run_summary(run) for name, run in runs.items()}}
    if cases:
        summary["cases"] = cases
    first = next(iter(runs.values()))
    thresholds = first.info.thresholds or (1.2, 1.6)
    figures: list[tuple[str, bytes]] = []
    tables: list[ReportTable] = []
    with_scenario = {n: r for n, r in runs.items()
                     if scenario_of(r) is not None and any(s.truth is not None for s in r.steps)}
    if with_scenario:
        scenario = scenario_of(next(iter(with_scenario.values())))
        fig9 = plot_fig9(with_scenario, scenario, out / "fig9_closed_loop.png",
                         f"{title}: closed loop with the ensemble in the loop", scenario.markers())
        figures.append(("Fig. 9 (closed loop): trajectory, speed, force, steering", fig9.read_bytes()))
        entropy_png = entropy_figure(with_scenario, scenario, thresholds)
        (out / "entropy.png").write_bytes(entropy_png)
        figures.append((f"{_whose(scenario)} {tracked_score(with_scenario)[0]} over time (cf. Fig. 5)", entropy_png))
        tables = scenario.report_tables({n: summary["runs"][n] for n in with_scenario})
    risk_png = risk_figure(runs)
    (out / "risk.png").write_bytes(risk_png)
    figures.append(("Risk and supervisor state", risk_png))
    strips = []
    for i, (name, run) in enumerate(runs.items()):
        scenario = scenario_of(run)
        with_image = sum(s.image is not None for s in run.steps)
        picks = set(np.linspace(0, max(with_image - 1, 0), STRIP_FRAMES).round().astype(int).tolist())
        writer = VideoWriter(out / ("annotated.mp4" if i == 0 else f"annotated-{name}.mp4"),
                             fps=1.0 / max(run.info.dt, 1e-3)) if video else None
        tiles = []
        # Streamed: a run's frames at video size are never all in memory at once.
        for k, (_, picture) in enumerate(annotated_frames(run, None if scenario is None else scenario.road)):
            if writer is not None:
                writer.write(picture)
            if k in picks:
                tiles.append(picture)
        if writer is not None:
            writer.close()
        strip = frame_strip(tiles)
        if strip is not None:
            ok, png = cv2.imencode(".png", strip)
            strips.append((f"{name}: annotated frames", png.tobytes()))
    (out / "summary.json").write_text(json.dumps(summary, indent=2, default=jsonable) + "\n")
    (out / "report.html").write_text(_html(title, summary, figures, strips, runs, case_figures or {}, tables),
                                     encoding="utf-8")
    return summary


def _html(title: str, summary: dict, figures, strips, runs: Mapping[str, RunRecord], case_figures,
          tables: Sequence[ReportTable] = ()) -> str:
    run_rows = [[name] + [s.get(k) for k in SUMMARY_KEYS] for name, s in summary["runs"].items()]
    blocks = [doc.Heading(title, 1), doc.Heading("Verdicts"),
              *(doc.Paragraph(f"{name}: {s['verdict']}") for name, s in summary["runs"].items()),
              doc.Heading("Summary"), _table(run_rows, ["run"] + list(SUMMARY_KEYS))]
    warnings = [[name] + [s["warning_accuracy"][k] for k in WARNING_KEYS] + [", ".join(s["warning_accuracy"]
                                                                                    ["confused_postures"]) or "none"]
                for name, s in summary["runs"].items() if "warning_accuracy" in s]
    if warnings:
        blocks += [doc.Heading("Warning accuracy (cf. Fig. 5): should the key actor be warned, was its track"),
                   _table(warnings, ["run", *WARNING_KEYS, "confused postures"])]
    for table in tables:
        blocks += [doc.Heading(table.caption), _table(table.rows, table.header)]
    for caption, png in figures:
        blocks += [doc.Heading(caption), doc.Figure(png, caption)]
    for caption, png in strips:
        blocks += [doc.Heading(caption), doc.Figure(png, caption)]
    if summary.get("cases"):
        rows = []
        for case, s in summary["cases"].items():
            for planner in ("baseline", "puadm"):
                if planner in s:
                    rows.append([case, planner] + [s[planner].get(k) for k in SUMMARY_KEYS[:7]])
        blocks += [doc.Heading("The scenario's scripted cases (cf. Fig. 9)"),
                   _table(rows, ["case", "planner"] + list(SUMMARY_KEYS[:7]))]
        for case, path in case_figures.items():
            blocks.append(doc.Figure(Path(path).read_bytes(), f"case {case}"))
    events = [(name, s.t, e) for name, run in runs.items() for s in run.steps for e in s.transitions]
    faults = {name: sum(len(s.faults) for s in run.steps) for name, run in runs.items()}
    blocks += [doc.Heading("State transitions"),
               _table([[n, round(t, 3), e.source, e.target, e.reason] for n, t, e in events],
                      ["run", "t (s)", "from", "to", "reason"]),
               doc.Paragraph(f"Fault events logged: {json.dumps(faults)}")]
    return doc.html(blocks, title)

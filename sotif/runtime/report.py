"""Everything a person looks at after a run, rebuilt from the run log alone (``sotif replay``).

From an MCAP log: the Fig. 9 plots of every run in it, the worker's entropy over time (Fig. 5),
the risk and supervisor-state timeline, the annotated video and a strip of annotated frames, the
per-planner summary, and one self-contained ``report.html`` holding all of it (written by
:mod:`sotif.outputs.document`). Figures are plain matplotlib ``Figure`` objects, not pyplot: saving
one as PNG renders it with Agg, so importing or using this module never switches the user's backend.
"""

from __future__ import annotations

import base64
import io
import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from matplotlib.figure import Figure

from sotif.errors import InputError
from sotif.outputs import document as doc, jsonable, prepare_out_dir
from sotif.perception.render import VideoWriter, draw_objects
from sotif.quantify.nms import box_iou
from sotif.quantify.types import EnsembleObjects
from sotif.runtime.log import TOPIC_ROOTS, read_log
from sotif.scenario.closed_loop import Trace
from sotif.scenario.plots import plot_fig9
from sotif.scenario.sanitation import SanitationScenario, summarize

STATE_COLOURS = {"nominal": "#2ca02c", "degraded": "#ff7f0e", "minimal_risk": "#d62728"}
_VEHICLE_KEYS = ("u", "v", "r", "phi", "X", "Y")


@dataclass
class RunData:
    """One run's messages, by topic, in step order."""

    name: str
    info: dict[str, Any] = field(default_factory=dict)
    t: list[float] = field(default_factory=list)
    vehicle: list[dict] = field(default_factory=list)
    plan: list[dict] = field(default_factory=list)
    state: list[dict] = field(default_factory=list)
    risk: list[dict] = field(default_factory=list)
    objects: list[dict] = field(default_factory=list)
    tracks: list[dict] = field(default_factory=list)
    truth: list[dict] = field(default_factory=list)
    images: dict[float, bytes] = field(default_factory=dict)
    events: list[tuple[float, dict]] = field(default_factory=list)
    timings: list[dict] = field(default_factory=list)

    @property
    def steps(self) -> int:
        return len(self.plan)

    def trace(self) -> Trace:
        n = self.steps
        states = np.array([[v[k] for k in _VEHICLE_KEYS] for v in self.vehicle[:n]])
        commands = np.array([[p["force"], p["steer"]] for p in self.plan[:n]])
        return Trace(t=np.array(self.t[:n]), states=states, commands=commands, final_state=states[-1],
                     solve_ms=np.array([p["solve_ms"] for p in self.plan]),
                     solve_cpu_ms=np.array([p.get("solve_cpu_ms", np.nan) for p in self.plan]),
                     step_ms=np.array([p["step_ms"] for p in self.plan]), status=[p["status"] for p in self.plan],
                     fallback_reasons=[p.get("fallback_reason") for p in self.plan], objects=[[] for _ in range(n)],
                     planner=self.name, solver=self.info.get("solver", ""))

    def scenario(self) -> SanitationScenario:
        return SanitationScenario.from_mapping(self.info.get("scenario", {}), source=f"run {self.name} info")


def load_runs(path: str | Path) -> dict[str, RunData]:
    """Group a log's messages by run (the topic prefix, e.g. ``/puadm/...``); only complete steps."""
    runs: dict[str, RunData] = {}
    for topic, t, msg in read_log(path):
        parts = topic.strip("/").split("/")
        name, rest = ("run", parts) if parts[0] in TOPIC_ROOTS else (parts[0], parts[1:])
        run = runs.setdefault(name, RunData(name))
        key = "/".join(rest)
        if key == "run":
            run.info = msg
        elif key == "camera/image":
            run.images[round(t, 6)] = base64.b64decode(msg["data"])
        elif key == "perception/objects":
            run.objects.append(msg)
        elif key == "tracks":
            run.tracks.append(msg)
        elif key == "vehicle":
            run.t.append(t)
            run.vehicle.append(msg)
        elif key == "events":
            run.events.append((t, msg))
        elif key in ("plan", "state", "risk", "truth", "timings"):
            getattr(run, key).append(msg)
    # A killed run can end mid-step: keep the steps whose plan (logged after the plant step) exists.
    for run in runs.values():
        n = min(len(run.plan), len(run.vehicle))
        for key in ("t", "vehicle", "plan", "state", "risk", "objects", "tracks"):
            setattr(run, key, getattr(run, key)[:n])
    if not runs or not any(r.steps for r in runs.values()):
        raise InputError("the log holds no complete loop step", source=str(path))
    return runs


def worker_track(run: RunData) -> list[dict | None]:
    """Per step, the track on the worker (best IoU with the rendered worker box), if any."""
    out: list[dict | None] = []
    for k in range(run.steps):
        truth = run.truth[k] if k < len(run.truth) else None
        tracks = run.tracks[k]["tracks"] if k < len(run.tracks) else []
        if not truth or truth.get("worker_box") is None or not tracks:
            out.append(None)
            continue
        iou = box_iou(np.array([truth["worker_box"]]), np.array([tr["box"] for tr in tracks]))[0]
        best = int(np.argmax(iou))
        out.append(tracks[best] if iou[best] >= 0.2 else None)
    return out


def entropy_by_posture(run: RunData) -> dict[str, dict]:
    """Mean filtered entropy and traffic-cone share of the worker's track per posture."""
    rows: dict[str, list[dict]] = {}
    for k, tr in enumerate(worker_track(run)):
        if tr is None or k >= len(run.truth) or not run.truth[k]:
            continue
        rows.setdefault(run.truth[k]["posture"], []).append(tr)
    return {p: {"frames": len(v), "mean_filtered_entropy": round(float(np.mean([x["entropy"] for x in v])), 4),
                "mean_raw_entropy": round(float(np.mean([x["raw_entropy"] for x in v])), 4),
                "traffic_cone_share": round(float(np.mean([x["class"] == "traffic_cone" for x in v])), 4)}
            for p, v in rows.items()}


def run_summary(run: RunData) -> dict:
    trace = run.trace()
    summary: dict[str, Any] = {}
    if run.info.get("scenario") is not None and run.truth:
        summary.update(summarize(trace, run.scenario()))
    else:
        summary.update({"steps": run.steps, "fallback_steps": trace.fallback_steps})
    faults = [e for _, e in run.events if e.get("kind") == "fault"]
    summary["transitions"] = [e for _, e in run.events if e.get("kind") == "transition"]
    summary["fault_events"] = len(faults)
    summary["final_state"] = run.state[-1]["state"] if run.state else None
    summary["worker_entropy_by_posture"] = entropy_by_posture(run)
    stages = {}
    for stage in ("render", "perception", "tracking", "planning", "plant"):
        values = [t["stages_ms"][stage] for t in run.timings if stage in t.get("stages_ms", {})]
        if values:
            stages[stage] = round(float(np.median(values)), 3)
    summary["stage_ms_median"] = stages
    return summary


# ----------------------------------------------------------------------------------- figures
def _png(fig: Figure) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    return buf.getvalue()


def entropy_figure(runs: Mapping[str, RunData], thresholds: Sequence[float]) -> bytes:
    """Fig. 5: the worker's E* over time, raw and filtered, with the posture script shaded."""
    fig = Figure(figsize=(9, 3.6), constrained_layout=True)
    ax = fig.subplots()
    first = next(iter(runs.values()))
    if first.truth:
        postures = [tr["posture"] for tr in first.truth]
        start = 0
        for k in range(1, len(postures) + 1):
            if k == len(postures) or postures[k] != postures[start]:
                ax.axvspan(first.t[start], first.t[min(k, len(first.t) - 1)], alpha=0.08 + 0.08 * (start % 2),
                           color="gray")
                ax.text(first.t[start], 0.02, postures[start], transform=ax.get_xaxis_transform(), fontsize=8)
                start = k
    for name, run in runs.items():
        wt = worker_track(run)
        t = np.array(run.t)
        filtered = np.array([np.nan if w is None else w["entropy"] for w in wt])
        raw = np.array([np.nan if w is None else w["raw_entropy"] for w in wt])
        line, = ax.plot(t, filtered, lw=2, label=f"{name}: filtered E*")
        ax.plot(t, raw, lw=0.8, alpha=0.6, color=line.get_color(), label=f"{name}: per-frame E*")
    for th, label in zip(thresholds, ("θ_lm", "θ_mh")):
        ax.axhline(th, color="k", ls="--", lw=0.8)
        ax.text(t[-1] if len(t) else 0, th, f" {label}", va="bottom", fontsize=8)
    ax.set(xlabel="t (s)", ylabel="SOTIF entropy E*", title="The worker's SOTIF entropy (cf. Fig. 5)")
    ax.legend(fontsize=7, loc="upper left")
    ax.grid(alpha=0.3)
    return _png(fig)


def risk_figure(runs: Mapping[str, RunData]) -> bytes:
    fig = Figure(figsize=(9, 2.4 * len(runs)), constrained_layout=True)
    axes = fig.subplots(len(runs), 1, squeeze=False)
    for ax, (name, run) in zip(axes[:, 0], runs.items()):
        t = np.array(run.t)
        for key, style in (("overall", dict(color="k", lw=2)), ("inherent", dict(color="tab:purple")),
                           ("external", dict(color="tab:orange"))):
            ax.plot(t, [r[key] for r in run.risk], label=key, **style)
        for k, s in enumerate(run.state):
            if k + 1 < len(t):
                ax.axvspan(t[k], t[k + 1], color=STATE_COLOURS.get(s["state"], "gray"), alpha=0.15, lw=0)
        ax.set(ylim=(0, 1.05), ylabel="risk", title=f"{name}: risk and supervisor state "
                                                      "(green nominal, orange degraded, red minimal risk)")
        ax.legend(fontsize=7, loc="upper left")
    axes[-1, 0].set_xlabel("t (s)")
    return _png(fig)


def annotated_frames(run: RunData) -> list[tuple[float, np.ndarray]]:
    """Every logged camera frame drawn Fig-10 style, with the loop's state in the corner."""
    out = []
    for k in range(run.steps):
        t = run.t[k]
        jpeg = run.images.get(round(t, 6))
        if jpeg is None:
            continue
        image = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
        msg = run.objects[k]
        objects = EnsembleObjects.from_records(msg["objects"], msg["members"], msg["class_names"],
                                               num_classes=len(msg["class_names"]))
        picture = draw_objects(image, objects, scale=0.32)
        state, risk = run.state[k], run.risk[k]
        text = f"{run.name} t={t:.2f}s {state['state']} R={risk['overall']:.2f} v={run.vehicle[k]['u']:.1f}"
        cv2.rectangle(picture, (0, 0), (picture.shape[1], 14), (0, 0, 0), -1)
        cv2.putText(picture, text, (3, 10), cv2.FONT_HERSHEY_SIMPLEX, 0.33,
                    (255, 255, 255), 1, cv2.LINE_AA)
        out.append((t, picture))
    return out


def frame_strip(frames: Sequence[tuple[float, np.ndarray]], count: int = 6) -> np.ndarray | None:
    if not frames:
        return None
    picks = np.linspace(0, len(frames) - 1, min(count, len(frames))).round().astype(int)
    tiles = [frames[i][1] for i in picks]
    h, w = tiles[0].shape[:2]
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


SUMMARY_KEYS = ("max_lateral_offset_m", "min_distance_m", "min_lateral_clearance_m", "evasion_onset_s", "collision",
                "solve_ms_median", "solve_ms_p99", "fallback_steps", "fault_events", "final_state")


def write_outputs(runs: Mapping[str, RunData], out: Path, *, title: str, cases: Mapping[str, dict] | None = None,
                  case_figures: Mapping[str, Path] | None = None, video: bool = True) -> dict:
    """Plots, annotated video(s), summary.json and report.html under ``out``; returns the summary."""
    out = prepare_out_dir(out)
    summary: dict[str, Any] = {"runs": {name: run_summary(run) for name, run in runs.items()}}
    if cases:
        summary["cases"] = cases
    first = next(iter(runs.values()))
    thresholds = first.info.get("thresholds", (1.2, 1.6))
    figures: list[tuple[str, bytes]] = []
    with_scenario = {n: r for n, r in runs.items() if r.info.get("scenario") is not None and r.truth}
    if with_scenario:
        fig9 = plot_fig9({n: r.trace() for n, r in with_scenario.items()}, first.scenario(),
                         out / "fig9_closed_loop.png", f"{title}: closed loop with the ensemble in the loop",
                         [(t, p) for t, p in first.info.get("postures", []) if t > 0])
        figures.append(("Fig. 9 (closed loop): trajectory, speed, force, steering", fig9.read_bytes()))
        entropy_png = entropy_figure(with_scenario, thresholds)
        (out / "entropy.png").write_bytes(entropy_png)
        figures.append(("The worker's SOTIF entropy over time (cf. Fig. 5)", entropy_png))
    risk_png = risk_figure(runs)
    (out / "risk.png").write_bytes(risk_png)
    figures.append(("Risk and supervisor state", risk_png))
    strips = []
    for i, (name, run) in enumerate(runs.items()):
        frames = annotated_frames(run)
        if video and frames:
            writer = VideoWriter(out / ("annotated.mp4" if i == 0 else f"annotated-{name}.mp4"),
                                 fps=1.0 / max(run.info.get("dt", 0.033), 1e-3))
            for _, picture in frames:
                writer.write(picture)
            writer.close()
        strip = frame_strip(frames)
        if strip is not None:
            ok, png = cv2.imencode(".png", strip)
            strips.append((f"{name}: annotated frames", png.tobytes()))
    (out / "summary.json").write_text(json.dumps(summary, indent=2, default=jsonable) + "\n")
    (out / "report.html").write_text(_html(title, summary, figures, strips, runs, case_figures or {}), encoding="utf-8")
    return summary


def _html(title: str, summary: dict, figures, strips, runs: Mapping[str, RunData], case_figures) -> str:
    run_rows = [[name] + [s.get(k) for k in SUMMARY_KEYS] for name, s in summary["runs"].items()]
    blocks = [doc.Heading(title, 1), doc.Heading("Summary"), _table(run_rows, ["run"] + list(SUMMARY_KEYS))]
    posture_rows = [[name, p, v["frames"], v["mean_filtered_entropy"], v["mean_raw_entropy"], v["traffic_cone_share"]]
                    for name, s in summary["runs"].items() for p, v in s["worker_entropy_by_posture"].items()]
    if posture_rows:
        blocks += [doc.Heading("The worker by posture"),
                   _table(posture_rows, ["run", "posture", "frames", "mean filtered E*", "mean per-frame E*",
                                         "share labelled traffic_cone"])]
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
        blocks += [doc.Heading("The paper's four scripted cases (Fig. 9)"),
                   _table(rows, ["case", "planner"] + list(SUMMARY_KEYS[:7]))]
        for case, path in case_figures.items():
            blocks.append(doc.Figure(Path(path).read_bytes(), f"case {case}"))
    events = [(name, t, e) for name, run in runs.items() for t, e in run.events if e.get("kind") == "transition"]
    faults = {name: sum(1 for _, e in run.events if e.get("kind") == "fault") for name, run in runs.items()}
    blocks += [doc.Heading("State transitions"),
               _table([[n, round(t, 3), e.get("from"), e.get("to"), e.get("reason")] for n, t, e in events],
                      ["run", "t (s)", "from", "to", "reason"]),
               doc.Paragraph(f"Fault events logged: {json.dumps(faults)}")]
    return doc.html(blocks, title)

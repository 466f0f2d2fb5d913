"""The evaluation report: ``metrics.json``, ``report.md`` / ``report.html`` and their figures.

Both documents are rendered from one list of blocks, so the Markdown and the HTML always say the
same thing. Figures: the ACR–FAR curve over the warning threshold, the E* histogram of accurate
vs inaccurate results, and the worst frames drawn Fig-10 style (box in the level's colour —
white low, yellow medium, red high —, the 3σ boxes dashed, class/confidence/E* above it) with the
ground truth and each result's outcome overlaid.
"""

from __future__ import annotations

import html
import json
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from sotif.evaluation.pesotif import Evaluation
from sotif.evaluation.protocol import CELLS, GHOST, INDICATORS, MISS, OUTCOME_NAMES
from sotif.perception.types import three_sigma_boxes

LEVEL_COLOURS = ("white", "yellow", "red")
WORST_FRAMES = 12
_MAX_SIDE = 640  # px: worst-frame thumbnails are drawn at most this wide


def write_report(ev: Evaluation, out: str | Path, *, title: str = "PeSOTIF evaluation",
                 worst: int = WORST_FRAMES, inputs: dict[str, Any] | None = None) -> dict[str, Path]:
    """Write metrics.json, report.md, report.html and the figures under ``out``; returns their paths."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    metrics = {**ev.metrics, "inputs": inputs or {}}
    paths = {"metrics": out / "metrics.json"}
    paths["metrics"].write_text(json.dumps(metrics, indent=2, ensure_ascii=False) + "\n", encoding="utf-8")
    import matplotlib
    matplotlib.use("Agg")
    paths["acr_far"] = _plot_curve(ev, out / "acr_far_curve.png")
    paths["entropy"] = _plot_entropy(ev, out / "entropy_histogram.png")
    paths["worst"] = _plot_worst(ev, out / "worst_frames.png", worst)
    blocks = _blocks(metrics, title, paths)
    paths["markdown"] = out / "report.md"
    paths["markdown"].write_text(_markdown(blocks), encoding="utf-8")
    paths["html"] = out / "report.html"
    paths["html"].write_text(_html(blocks, title), encoding="utf-8")
    return paths


# --------------------------------------------------------------------------------- documents
def _fmt(value: Any) -> str:
    if value is None:
        return "null"
    if isinstance(value, float):
        return f"{value:.4f}"
    return str(value)


def _blocks(m: dict[str, Any], title: str, paths: dict[str, Path]) -> list[tuple]:
    c, th, rule = m["counts"], m["thresholds"], m["rule"]
    blocks: list[tuple] = [("h1", title)]
    blocks.append(("p", f"Dataset `{m['dataset']}`: {c['frames_scored']} of {c['frames']} frames scored, "
                        f"{c['ground_truth_objects']} ground-truth objects ({c['key_objects']} key), "
                        f"{c['objects_scored']} of {c['objects']} ensemble objects in the dataset's classes."))
    for name, value in (m.get("inputs") or {}).items():
        blocks.append(("p", f"{name}: `{value}`"))
    blocks.append(("p", f"Warned: E* ≥ {th['warn_threshold']:g} (levels {', '.join(rule['warned_levels'])}; "
                        f"θ_lm = {th['theta_lm']:g}, θ_mh = {th['theta_mh']:g}, {th['source']}). "
                        f"Matching: IoU ≥ {rule['iou_threshold']:g}, {rule['matching']}. "
                        f"Misses: {rule['misses']}. Ghosts: {rule['ghosts']}."))
    blocks.append(("h2", "Indicators"))
    keys = [*INDICATORS, "mAP50", "mAP50_95", "AUROC"]
    blocks.append(("table", ["indicator", "value", "why null"],
                   [[k, _fmt(m[k]), m["null_reasons"].get(k, "")] for k in keys]))
    other = m["other_warned_level"]
    blocks.append(("p", "With warned = " + ", ".join(other["warned_levels"]) + ": "
                   + "; ".join(f"{k} {_fmt(other[k])}" for k in INDICATORS) + "."))
    blocks.append(("h2", "Counts"))
    blocks.append(("p", "Each result is one cell of accurate/inaccurate × uncertain/certain × easy/hard; "
                        "every set and indicator above is a sum of these cells."))
    blocks.append(("table", ["cell", "count"], [[k.replace("_", " ∩ "), str(c[k])] for k in CELLS]))
    blocks.append(("table", ["outcome", "count"], [[k, str(c[k])] for k in OUTCOME_NAMES]))
    blocks.append(("h2", "Per scenario category"))
    blocks.append(("table", ["group", "category", "frames", *INDICATORS, "|I|", "|A|", "|U|"],
                   [[r["group"], r["category"], str(r["frames"]), *(_fmt(r[k]) for k in INDICATORS),
                     str(r["sets"]["I"]), str(r["sets"]["A"]), str(r["sets"]["U"])] for r in m["per_category"]]))
    blocks.append(("h2", "Figures"))
    blocks.append(("img", paths["acr_far"].name, "ACR–FAR curve over the warning threshold"))
    blocks.append(("img", paths["entropy"].name, "E* of accurate vs inaccurate results"))
    blocks.append(("img", paths["worst"].name, "Worst frames (most unwarned inaccurate results and false alerts)"))
    if m["problems"]:
        blocks.append(("h2", f"Problems ({len(m['problems'])})"))
        blocks.append(("table", ["file", "line", "problem"],
                       [[p["source"], "" if p["line"] is None else str(p["line"]), p["message"]]
                        for p in m["problems"]]))
    return blocks


def _markdown(blocks: Sequence[tuple]) -> str:
    lines: list[str] = []
    for kind, *rest in blocks:
        if kind == "h1":
            lines += [f"# {rest[0]}", ""]
        elif kind == "h2":
            lines += [f"## {rest[0]}", ""]
        elif kind == "p":
            lines += [rest[0], ""]
        elif kind == "table":
            header, rows = rest
            cell = lambda s: str(s).replace("|", "\\|")  # noqa: E731 - table cells only
            lines += ["| " + " | ".join(cell(h) for h in header) + " |", "|" + "---|" * len(header)]
            lines += ["| " + " | ".join(cell(v) for v in row) + " |" for row in rows]
            lines.append("")
        elif kind == "img":
            lines += [f"![{rest[1]}]({rest[0]})", ""]
    return "\n".join(lines)


def _html(blocks: Sequence[tuple], title: str) -> str:
    body: list[str] = []
    for kind, *rest in blocks:
        if kind in ("h1", "h2"):
            body.append(f"<{kind}>{html.escape(rest[0])}</{kind}>")
        elif kind == "p":
            body.append(f"<p>{html.escape(rest[0])}</p>")
        elif kind == "table":
            header, rows = rest
            head = "".join(f"<th>{html.escape(h)}</th>" for h in header)
            trs = "".join("<tr>" + "".join(f"<td>{html.escape(str(v))}</td>" for v in row) + "</tr>" for row in rows)
            body.append(f"<table><tr>{head}</tr>{trs}</table>")
        elif kind == "img":
            body.append(f'<figure><img src="{html.escape(rest[0])}" alt="{html.escape(rest[1])}">'
                        f"<figcaption>{html.escape(rest[1])}</figcaption></figure>")
    style = ("body{font-family:sans-serif;max-width:1100px;margin:2em auto}table{border-collapse:collapse;"
             "margin:1em 0}td,th{border:1px solid #aaa;padding:2px 8px}img{max-width:100%}")
    return (f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title>"
            f"<style>{style}</style></head><body>{''.join(body)}</body></html>\n")


# ----------------------------------------------------------------------------------- figures
def _plot_curve(ev: Evaluation, path: Path) -> Path:
    import matplotlib.pyplot as plt
    curve = ev.metrics["acr_far_curve"]
    far = np.array([np.nan if p["FAR"] is None else p["FAR"] for p in curve])
    acr = np.array([np.nan if p["ACR"] is None else p["ACR"] for p in curve])
    t = np.array([p["threshold"] for p in curve])
    fig, ax = plt.subplots(figsize=(5, 4), dpi=100)
    ax.plot(far, acr, "-", color="0.3", lw=1.2, label="warn iff E* ≥ θ")
    for theta, name, colour in ((ev.thresholds[0], "θ_lm", "goldenrod"), (ev.thresholds[1], "θ_mh", "red")):
        k = int(np.searchsorted(t, theta, side="left")) if t.size else 0
        k = min(k, t.size - 1)
        if t.size and np.isfinite(far[k]) and np.isfinite(acr[k]):
            ax.plot(far[k], acr[k], "o", color=colour, label=f"{name} = {theta:g}")
    ax.set_xlabel("FAR  |A∩U∩E| / |U|")
    ax.set_ylabel("ACR  |I∩U| / |I|")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1.02)
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right", fontsize=8)
    ax.set_title("ACR–FAR over the warning threshold", fontsize=10)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def _plot_entropy(ev: Evaluation, path: Path) -> Path:
    import matplotlib.pyplot as plt
    r = ev.results
    scored = r.scored
    fig, ax = plt.subplots(figsize=(5, 3.5), dpi=100)
    values = r.score[scored]
    bins = np.linspace(0.0, max(float(values.max()) if values.size else 1.0, ev.thresholds[1] * 1.2), 31)
    ax.hist([values[r.accurate[scored]], values[~r.accurate[scored]]], bins=bins,
            label=["accurate", "inaccurate"], color=["tab:green", "tab:red"], alpha=0.75)
    for theta, name in zip(ev.thresholds, ("θ_lm", "θ_mh")):
        ax.axvline(theta, color="0.2", ls="--", lw=1)
        ax.text(theta, ax.get_ylim()[1] * 0.95, f" {name}", fontsize=8, va="top")
    ax.set_xlabel("penalized SOTIF entropy E*")
    ax.set_ylabel("results")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def worst_frames(ev: Evaluation, count: int) -> list[int]:
    """Frames with the most unwarned inaccurate results plus false alerts (ties: more inaccurate)."""
    r = ev.results
    warned = r.score >= ev.rule.warn_threshold(ev.thresholds)
    n = len(ev.frames)
    unwarned_wrong = np.bincount(r.frame[~r.accurate & ~warned], minlength=n)
    false_alert = np.bincount(r.frame[r.accurate & warned & ~r.hard], minlength=n)
    wrong = np.bincount(r.frame[~r.accurate], minlength=n)
    badness = unwarned_wrong + false_alert
    order = np.lexsort((np.arange(n), -wrong, -badness))
    return [int(k) for k in order if badness[k] > 0 and ev.predictions[k] is not None][:count]


def _plot_worst(ev: Evaluation, path: Path, count: int) -> Path:
    import matplotlib.pyplot as plt
    frames = worst_frames(ev, count)
    cols = min(3, max(1, len(frames)))
    rows = max(1, -(-len(frames) // cols))
    fig, axes = plt.subplots(rows, cols, figsize=(5.2 * cols, 3.4 * rows), dpi=100, squeeze=False)
    for ax in axes.flat:
        ax.axis("off")
    if not frames:
        axes[0, 0].text(0.5, 0.5, "no frame has an unwarned inaccurate result or a false alert",
                        ha="center", va="center", fontsize=9)
    for ax, k in zip(axes.flat, frames):
        _draw_frame(ax, ev, k)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def _draw_frame(ax, ev: Evaluation, k: int) -> None:
    import cv2
    from matplotlib.patches import Rectangle
    frame, objects = ev.frames[k], ev.predictions[k]
    scale = min(1.0, _MAX_SIDE / max(frame.width, frame.height))
    image = cv2.imread(frame.source, cv2.IMREAD_COLOR)
    if image is None:
        image = np.full((frame.height, frame.width, 3), 40, dtype=np.uint8)
    image = cv2.resize(image, (max(1, round(frame.width * scale)), max(1, round(frame.height * scale))),
                       interpolation=cv2.INTER_AREA)
    ax.imshow(image[:, :, ::-1])
    ax.set_title(frame.name, fontsize=8)

    def rect(box, colour, ls="-", lw=1.2):
        x0, y0, x1, y1 = np.asarray(box) * scale
        ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, fill=False, ec=colour, ls=ls, lw=lw))

    r = ev.results.select(ev.results.frame == k)
    for gt_row, outcome in zip(r.gt, r.outcome):
        if gt_row >= 0:
            rect(frame.boxes[gt_row], "magenta" if frame.key[gt_row] else "lime", ":" if outcome == MISS else "-", 0.8)
    levels = r.levels(ev.thresholds)
    rows = ev.keep[k]
    inner, outer = three_sigma_boxes(objects.boxes[rows], objects.box_std[rows])
    for obj, outcome, level, score in zip(r.obj, r.outcome, levels, r.score):
        if obj < 0:
            continue
        colour = LEVEL_COLOURS[level]
        row = rows[obj]
        rect(objects.boxes[row], colour)
        rect(outer[obj], colour, "--", 0.7)
        rect(inner[obj], colour, "--", 0.7)
        x0, y0 = objects.boxes[row][:2] * scale
        tag = "" if outcome == 0 else f" [{OUTCOME_NAMES[outcome]}]"
        ax.text(x0, y0 - 2, f"{ev.ground_truth.class_names[ev.labels[k][obj]]} {objects.confidence[row]:.2f}{tag}\n"
                f"E*={score:.2f}", color=colour, fontsize=5.5, va="bottom",
                bbox={"facecolor": "black", "alpha": 0.55, "pad": 0.6, "lw": 0})
    missed = int((r.outcome == MISS).sum())
    ghosts = int((r.outcome == GHOST).sum())
    ax.text(2, image.shape[0] - 2, f"misses {missed} · ghosts {ghosts} · gt: green easy, magenta key, "
            "dotted missed", color="white", fontsize=5.5, va="bottom",
            bbox={"facecolor": "black", "alpha": 0.55, "pad": 0.6, "lw": 0})

"""The evaluation report: ``metrics.json``, ``report.md`` / ``report.html`` and their figures.

Both documents are rendered from one list of blocks (:mod:`sotif.outputs.document`), so the
Markdown and the HTML always say the same thing; the HTML embeds the figures. Figures: the ACR–FAR
curve over the warning threshold, the E* histogram of accurate vs inaccurate results, and the
worst frames drawn Fig-10 style (box in the level's colour — white low, yellow medium, red high —,
the 3σ boxes dashed, class/confidence/E* above it) with the ground truth and each result's outcome
overlaid. They are drawn on plain matplotlib ``Figure`` objects, not pyplot, so making them never
switches the user's matplotlib backend.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import replace
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

from sotif.data.sources import read_image
from sotif.errors import InputError
from sotif.evaluation.pesotif import HEADLINE, Evaluation
from sotif.evaluation.protocol import CELLS, CORRECT, GHOST, INDICATORS, MISS, OUTCOME_NAMES
from sotif.evaluation.risk import score_table
from sotif.outputs import document as doc, prepare_out_dir, write_text_atomic
from sotif.perception.render import dashed_rectangle, draw_objects
from sotif.quantify.scores import DEFAULT_SCORE

WORST_FRAMES = 12
_MAX_SIDE = 640  # px: worst-frame thumbnails are drawn at most this wide


def write_report(ev: Evaluation, out: str | Path, *, title: str = "PeSOTIF evaluation",
                 worst: int = WORST_FRAMES, inputs: dict[str, Any] | None = None) -> dict[str, Path]:
    """Write metrics.json, report.md, report.html and the figures under ``out``; returns their paths."""
    out = prepare_out_dir(out)
    metrics = {**ev.metrics, "inputs": inputs or {}}
    paths = {"metrics": out / "metrics.json"}
    write_text_atomic(paths["metrics"], json.dumps(metrics, indent=2, ensure_ascii=False) + "\n")
    paths["acr_far"] = plot_acr_far(metrics["acr_far_curve"], operating_points(metrics), out / "acr_far_curve.png",
                                    score=_symbol(metrics))
    paths["entropy"] = _plot_entropy(ev, out / "entropy_histogram.png")
    paths["worst"] = _plot_worst(ev, out / "worst_frames.png", worst)
    blocks = _blocks(metrics, title, paths)
    paths["markdown"] = out / "report.md"
    paths["markdown"].write_text(doc.markdown(blocks), encoding="utf-8")
    paths["html"] = out / "report.html"
    paths["html"].write_text(doc.html(blocks, title), encoding="utf-8")
    return paths


def operating_points(metrics: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """The evaluation's two operating points (warned = medium+high at θ_lm, high only at θ_mh)."""
    th = metrics["thresholds"]
    blocks = [metrics, metrics["other_warned_level"]]
    if metrics["rule"]["warned_levels"] == ["high"]:
        blocks.reverse()
    return {f"θ_lm = {th['theta_lm']:g} (medium+high)": blocks[0], f"θ_mh = {th['theta_mh']:g} (high)": blocks[1]}


def _symbol(metrics: dict[str, Any]) -> str:
    """How the documents name the selected score: E* for the paper's, else its registry name."""
    name = metrics.get("score_name", DEFAULT_SCORE)
    return "E*" if name == DEFAULT_SCORE else name


# --------------------------------------------------------------------------------- documents
# As metrics.json says them: a missing value is null.
_fmt = partial(doc.format_value, digits=4, missing="null")


def _blocks(m: dict[str, Any], title: str, paths: dict[str, Path]) -> list[doc.Block]:
    c, th, rule = m["counts"], m["thresholds"], m["rule"]
    blocks: list[doc.Block] = [doc.Heading(title, 1)]
    blocks.append(doc.Paragraph(
        f"Dataset `{m['dataset']}`: {c['frames_scored']} of {c['frames']} frames scored, "
        f"{c['ground_truth_objects']} ground-truth objects ({c['key_objects']} key), "
        f"{c['objects_scored']} of {c['objects']} ensemble objects in the dataset's classes."))
    for name, value in (m.get("inputs") or {}).items():
        blocks.append(doc.Paragraph(
            f"{name}: " + ", ".join(f"`{v}`" for v in (value if isinstance(value, list) else [value]))))
    blocks.append(doc.Paragraph(
        f"Warned: {_symbol(m)} ≥ {th['warn_threshold']:g} (levels {', '.join(rule['warned_levels'])}; "
        f"θ_lm = {th['theta_lm']:g}, θ_mh = {th['theta_mh']:g}, {th['source']}). "
        f"Matching: IoU ≥ {rule['iou_threshold']:g}, {rule['matching']}. "
        f"Misses: {rule['misses']}. Ghosts: {rule['ghosts']}."))
    blocks.append(doc.Heading("Indicators"))
    blocks.append(doc.Table(["indicator", "value", "why null"],
                            [[k, _fmt(m[k]), m["null_reasons"].get(k, "")] for k in HEADLINE]))
    other = m["other_warned_level"]
    blocks.append(doc.Paragraph("With warned = " + ", ".join(other["warned_levels"]) + ": "
                                + "; ".join(f"{k} {_fmt(other[k])}" for k in INDICATORS) + "."))
    risk = m["risk_scores"]
    blocks.append(doc.Heading("Risk scores"))
    blocks.append(doc.Paragraph(
        f"Every score against the warn-all policy, so that warning everything cannot pass for a signal "
        f"(selected: `{risk['selected']}`). AUROC: {risk['AUROC']}. Operating point: {risk['operating_point']}. "
        f"Warn rate: {risk['warn_rate']}. A score whose operating point is warn-all's (warn rate 1) "
        f"separates nothing at that FAR; its AUROC says whether it ranks the results at all."))
    blocks.append(score_table(risk))
    blocks.append(doc.Bullets([f"`{name}`: {text}" + ("" if risk["values_from"][name] == "the detections"
                                                       else f" (values {risk['values_from'][name]})")
                               for name, text in risk["definitions"].items()]))
    blocks.append(doc.Heading("Counts"))
    blocks.append(doc.Paragraph("Each result is one cell of accurate/inaccurate × uncertain/certain × easy/hard; "
                                "every set and indicator above is a sum of these cells."))
    blocks.append(doc.Table(["cell", "count"], [[k.replace("_", " ∩ "), str(c[k])] for k in CELLS]))
    blocks.append(doc.Table(["outcome", "count"], [[k, str(c[k])] for k in OUTCOME_NAMES]))
    blocks.append(doc.Heading("Per scenario category"))
    blocks.append(doc.Table(["group", "category", "frames", *INDICATORS, "|I|", "|A|", "|U|"],
                            [[r["group"], r["category"], str(r["frames"]), *(_fmt(r[k]) for k in INDICATORS),
                              str(r["sets"]["I"]), str(r["sets"]["A"]), str(r["sets"]["U"])]
                             for r in m["per_category"]]))
    blocks.append(doc.Heading("Figures"))
    for key, caption in (("acr_far", "ACR–FAR curve over the warning threshold"),
                         ("entropy", f"{_symbol(m)} of accurate vs inaccurate results"),
                         ("worst", "Worst frames (most unwarned inaccurate results and false alerts)")):
        blocks.append(doc.Figure(paths[key].read_bytes(), caption, caption, paths[key].name))
    if m["problems"]:
        blocks.append(doc.Heading(f"Problems ({len(m['problems'])})"))
        blocks.append(doc.Table(["file", "line", "problem"],
                                [[p["source"], "" if p["line"] is None else str(p["line"]), p["message"]]
                                 for p in m["problems"]]))
    return blocks


# ----------------------------------------------------------------------------------- figures
def plot_acr_far(curve: Sequence[dict[str, Any]], marks: dict[str, dict[str, Any]], path: Path,
                 score: str = "E*") -> Path:
    """ACR against FAR over the warning threshold on ``score`` (points ``{"threshold", "ACR", "FAR"}``),
    with ``marks`` (label -> a point with ``ACR`` and ``FAR``) drawn as operating points."""
    from matplotlib.figure import Figure

    far = np.array([np.nan if p["FAR"] is None else p["FAR"] for p in curve])
    acr = np.array([np.nan if p["ACR"] is None else p["ACR"] for p in curve])
    fig = Figure(figsize=(5, 4), dpi=100)
    ax = fig.subplots()
    ax.plot(far, acr, ".-", color="0.3", lw=1.2, ms=3, label=f"warn iff {score} ≥ θ")
    for (label, point), colour in zip(marks.items(), ("goldenrod", "red", "tab:blue")):
        if point.get("FAR") is not None and point.get("ACR") is not None:
            ax.plot(point["FAR"], point["ACR"], "o", color=colour, label=label)
    ax.set_xlabel("FAR  |A∩U∩E| / |U|")
    ax.set_ylabel("ACR  |I∩U| / |I|")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1.02)
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right", fontsize=8)
    ax.set_title("ACR–FAR over the warning threshold", fontsize=10)
    fig.tight_layout()
    fig.savefig(path)
    return path


def _plot_entropy(ev: Evaluation, path: Path) -> Path:
    from matplotlib.figure import Figure

    r = ev.results
    scored = r.scored
    fig = Figure(figsize=(5, 3.5), dpi=100)
    ax = fig.subplots()
    values = r.score[scored]
    bins = np.linspace(0.0, max(float(values.max()) if values.size else 1.0, ev.thresholds[1] * 1.2), 31)
    ax.hist([values[r.accurate[scored]], values[~r.accurate[scored]]], bins=bins,
            label=["accurate", "inaccurate"], color=["tab:green", "tab:red"], alpha=0.75)
    for theta, name in zip(ev.thresholds, ("θ_lm", "θ_mh")):
        ax.axvline(theta, color="0.2", ls="--", lw=1)
        ax.text(theta, ax.get_ylim()[1] * 0.95, f" {name}", fontsize=8, va="top")
    ax.set_xlabel("penalized SOTIF entropy E*" if ev.score == DEFAULT_SCORE else f"{ev.score} risk score")
    ax.set_ylabel("results")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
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
    from matplotlib.figure import Figure

    frames = worst_frames(ev, count)
    cols = min(3, max(1, len(frames)))
    rows = max(1, -(-len(frames) // cols))
    fig = Figure(figsize=(5.2 * cols, 3.2 * rows), dpi=120)
    axes = fig.subplots(rows, cols, squeeze=False)
    for ax in axes.flat:
        ax.axis("off")
    if not frames:
        axes[0, 0].text(0.5, 0.5, "no frame has an unwarned inaccurate result or a false alert",
                        ha="center", va="center", fontsize=9)
    for ax, k in zip(axes.flat, frames):
        ax.imshow(render_result_frame(ev, k)[:, :, ::-1])
        ax.set_title(ev.frames[k].name, fontsize=8)
    fig.suptitle("Worst frames. Ground truth: green easy, magenta key, dashed = missed; "
                 "objects Fig-10 style (white low, yellow medium, red high)", fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    return path


def render_result_frame(ev: Evaluation, k: int, max_side: int = _MAX_SIDE) -> np.ndarray:
    """Frame ``k`` drawn Fig-10 style (levels under the evaluation's thresholds) with its ground
    truth and each inaccurate object's outcome; BGR, at most ``max_side`` px wide or high."""
    import cv2

    frame, objects = ev.frames[k], ev.predictions[k]
    scale = min(1.0, max_side / max(frame.width, frame.height))
    size = (max(1, round(frame.width * scale)), max(1, round(frame.height * scale)))
    try:
        image = cv2.resize(read_image(frame.source), size, interpolation=cv2.INTER_AREA)
    except InputError:
        image = np.full((size[1], size[0], 3), 60, dtype=np.uint8)
    r = ev.results.select(ev.results.frame == k)
    is_object = r.obj >= 0
    shown = objects.select(ev.keep[k])
    shown = replace(shown, boxes=shown.boxes * scale, box_std=shown.box_std * scale,
                    level=r.levels(ev.thresholds)[is_object])
    for gt_row, outcome in zip(r.gt, r.outcome):
        if gt_row < 0:
            continue
        colour = (255, 0, 255) if frame.key[gt_row] else (0, 200, 0)
        box = frame.boxes[gt_row] * scale
        if outcome == MISS:
            dashed_rectangle(image, box, colour, 2, dash=4)
        else:
            x1, y1, x2, y2 = (int(round(v)) for v in box)
            cv2.rectangle(image, (x1, y1), (x2, y2), colour, 1, cv2.LINE_AA)
    image = draw_objects(image, shown, scale=0.33)
    for obj, outcome, gt_label in zip(r.obj[is_object], r.outcome[is_object], r.gt_label[is_object]):
        if outcome == CORRECT:
            continue
        tag = "ghost" if outcome == GHOST else f"gt: {ev.ground_truth.class_names[gt_label]}"
        x1, _, _, y2 = (int(round(v)) for v in shown.boxes[obj])
        cv2.putText(image, tag, (x1, min(y2 + 11, image.shape[0] - 2)), cv2.FONT_HERSHEY_SIMPLEX, 0.33,
                    (0, 0, 255), 1, cv2.LINE_AA)
    return image

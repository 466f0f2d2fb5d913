"""The disagreement report on hand-built members, and the ensemble benchmark's fused graph."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from yolo_builders import requires_ultralytics

from sotif.data.datasets import GroundTruth, GroundTruthFrame
from sotif.evaluation.members import disagreement, member_maps
from sotif.evaluation.pesotif import evaluate
from sotif.quantify.entropy import penalized_entropy, sotif_entropy
from sotif.quantify.merge import merge_members
from sotif.quantify.types import MemberDetections

NAMES = ("car", "person")


def _frame():
    # Two labelled objects: a car at (10, 10, 50, 40) and a person at (100, 20, 120, 70).
    return GroundTruthFrame("f.jpg", 200, 100, np.array([[10, 10, 50, 40], [100, 20, 120, 70]], float),
                            np.array([0, 1]), np.zeros(2, bool), "f.jpg")


def test_disagreement_counts_partial_detections_and_splits_entropy_by_match():
    car = [0.9, 0.05]
    both = [MemberDetections(np.array([[10, 10, 50, 40], [150, 60, 190, 95]], float), np.array([car, [0.5, 0.4]]), 0),
            MemberDetections(np.array([[10, 10, 50, 40]], float), np.array([[0.8, 0.1]]), 1)]
    objects = merge_members(both, class_names=NAMES)
    gt = GroundTruth([_frame()], NAMES, Path("."))
    report = disagreement(evaluate(gt, [objects], thresholds=(1.2, 1.6)))

    assert report["members"] == 2 and report["objects"] == 2
    assert report["objects_d_below_T"] == 1 and report["d_histogram"] == {"1": 1, "2": 1}
    matched_e = float(sotif_entropy(np.array([0.85, 0.075])))  # mean class vector of the two car boxes
    ghost_e = float(sotif_entropy(np.array([0.5, 0.4])))
    assert report["by_match"]["matched"]["objects"] == 1 and report["by_match"]["ghost"]["objects"] == 1
    assert report["by_match"]["matched"]["mean_entropy"] == pytest.approx(matched_e, abs=1e-4)
    assert report["by_match"]["ghost"]["mean_entropy"] == pytest.approx(ghost_e, abs=1e-4)
    assert report["by_match"]["ghost"]["mean_penalized_entropy"] == pytest.approx(
        float(penalized_entropy(ghost_e, 1, 2)), abs=1e-4)
    assert report["by_match"]["ghost"]["mean_confidence"] == pytest.approx(0.5)
    assert report["entropy"]["max"] == pytest.approx(ghost_e, abs=1e-4)


def test_member_maps_score_each_member_alone():
    perfect = MemberDetections(np.array([[10, 10, 50, 40], [100, 20, 120, 70]], float),
                               np.array([[0.9, 0.0], [0.0, 0.9]]), 0)
    blind = MemberDetections(np.array([[150, 60, 190, 95]], float), np.array([[0.9, 0.0]]), 1)
    gt = GroundTruth([_frame()], NAMES, Path("."))
    maps = member_maps(gt, [[perfect, blind]], NAMES)
    assert maps[0]["mAP50"] == pytest.approx(1.0) and maps[1]["mAP50"] == pytest.approx(0.0)


@requires_ultralytics
def test_fused_graph_equals_the_separate_members(tiny_ensemble):
    import onnxruntime as ort

    from sotif.benchmarks.ensemble import fused_model

    onnx = tiny_ensemble / "member0.onnx"
    fused = ort.InferenceSession(fused_model([onnx] * 3).SerializeToString(), providers=["CPUExecutionProvider"])
    single = ort.InferenceSession(str(onnx), providers=["CPUExecutionProvider"])
    x = np.random.default_rng(1).random((1, 3, 64, 64), dtype=np.float32)
    outputs = fused.run(None, {fused.get_inputs()[0].name: x})
    assert len(fused.get_inputs()) == 1 and len(outputs) == 3
    for out in outputs:
        np.testing.assert_array_equal(out, single.run(None, {"images": x})[0])


@requires_ultralytics
def test_bench_ensemble_prints_the_comparison(tiny_ensemble, capsys):
    from sotif.cli import main

    assert main(["bench", "ensemble", "--onnx", str(tiny_ensemble / "member0.onnx"), "--members", "3",
                 "--imgsz", "64", "--repeats", "2"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["members"] == 3 and report["member_median_ms"] > 0
    assert report["budget_ms"] == pytest.approx(3 * report["member_median_ms"] + 2.0, abs=2e-3)
    assert isinstance(report["within_budget"], bool) and report["inference_only"]["fused_graph_median_ms"] > 0

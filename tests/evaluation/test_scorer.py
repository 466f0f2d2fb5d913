"""The PeSOTIF scorer merges: a dataset scored in three shards (in separate processes) and merged in
any order gives exactly the single-process metrics.json, every key of it."""

from __future__ import annotations

import copy
import itertools
import json
import multiprocessing
import pickle
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
import pytest
from eval_builders import ensemble_objects, score_shard, write_image, write_simulated_detections, write_yolo_frame

from sotif.benchmarks.evaluate import write_synthetic_set
from sotif.data.datasets import GroundTruthFrame, read_dataset
from sotif.data.records import JsonlWriter
from sotif.errors import InputError
from sotif.evaluation.pesotif import (
    Evaluation,
    PesotifScorer,
    ScoringSetup,
    score_dataset,
    score_detected,
)
from sotif.evaluation.protocol import MatchRule
from sotif.evaluation.report import write_report
from sotif.perception.detect import DatasetFrames, detect_frames
from sotif.quantify.entropy import DEFAULT_THRESHOLDS
from sotif.quantify.merge import merge_members
from sotif.quantify.types import PESOTIF_CLASSES, MemberDetections

THRESHOLDS = tuple(DEFAULT_THRESHOLDS)


def _shards(frames: int, count: int = 3, seed: int = 0) -> list[list[int]]:
    """``count`` interleaved shards of the frame indices, so that no shard is a contiguous run."""
    order = np.random.default_rng(seed).permutation(frames)
    return [sorted(int(k) for k in part) for part in np.array_split(order, count)]


def _synthetic_set(root: Path) -> tuple[Path, Path]:
    """write_synthetic_set, roughened so every part of metrics.json has something to merge: a
    label file lenient reading skips, a frame without detections, a detections line naming no
    image, and a frame whose detector calls cones "dog" (objects outside the dataset's classes)."""
    dataset = root / "synthetic"
    detections = write_synthetic_set(dataset, 30, seed=5)
    write_yolo_frame(dataset, "Environment/Rain/Natural/bad", ["0 0.5 0.5 0.1"])
    lines = [json.loads(line) for line in detections.read_text().splitlines()]
    del lines[4]
    lines[7]["class_names"] = [("dog" if c == "traffic_cone" else c) for c in lines[7]["class_names"]]
    for obj in lines[7]["objects"]:
        obj["class"] = "dog" if obj["class"] == "traffic_cone" else obj["class"]
    lines.append({**lines[0], "source": "/elsewhere/not/in/the/dataset.png"})
    with JsonlWriter(detections) as writer:
        for line in lines:
            writer.write(line)
    return dataset, detections


def _metrics_json(ev: Evaluation, out: Path) -> str:
    return (write_report(ev, out, worst=2)["metrics"]).read_text(encoding="utf-8")


def _assert_every_key_identical(merged: dict, single: dict) -> None:
    assert list(merged) == list(single)
    for key in single:
        assert merged[key] == single[key], key


def _assert_same_scoring(merged: Evaluation, single: Evaluation) -> None:
    """Every key of the metrics identical (as JSON has them), and the same frames and results behind them."""
    _assert_every_key_identical(json.loads(json.dumps(merged.metrics)), json.loads(json.dumps(single.metrics)))
    assert [f.source for f in merged.frames] == [f.source for f in single.frames]
    for name in single.results.__dataclass_fields__:
        np.testing.assert_array_equal(getattr(merged.results, name), getattr(single.results, name), err_msg=name)


def _assert_same_evaluation(merged: Evaluation, single: Evaluation, out: Path) -> None:
    """:func:`_assert_same_scoring`, and the metrics.json the report writes identical key by key and byte for byte."""
    _assert_same_scoring(merged, single)
    expected, got = _metrics_json(single, out / "single"), _metrics_json(merged, out / "merged")
    _assert_every_key_identical(json.loads(got), json.loads(expected))
    assert got == expected


def _merge(scorers: list[PesotifScorer]) -> PesotifScorer:
    merged = scorers[0]
    for other in scorers[1:]:
        merged = merged.merge(other)
    return merged


@pytest.fixture(scope="module")
def spawn_pool():
    """Three fresh interpreters (spawned, not forked: nothing is inherited but what is pickled)."""
    with ProcessPoolExecutor(3, mp_context=multiprocessing.get_context("spawn")) as pool:
        yield pool


def _spawned_shards(pool, dataset: Path, detections: Path, shards: list[list[int]]) -> list[PesotifScorer]:
    """One scorer per shard, each scored in its own worker process and pickled back."""
    futures = [pool.submit(score_shard, str(dataset), str(detections), shard, THRESHOLDS) for shard in shards]
    return [future.result() for future in futures]


def test_synthetic_set_exercises_every_part_of_the_metrics(tmp_path):
    dataset, detections = _synthetic_set(tmp_path)
    m = score_dataset(dataset, detections=detections, thresholds=THRESHOLDS, lenient=True).metrics
    c = m["counts"]
    assert c["frames"] == 31 and c["frames_scored"] == 29 and c["frames_skipped"] == 2
    assert c["objects_outside_dataset_classes"]["dog"] > 0
    assert len(m["problems"]) == 3 and m["null_reasons"] == {}
    assert all(m[k] is not None for k in ("ACR", "FAR", "CQS", "UQS", "mAP50", "mAP50_95", "AUROC"))
    assert len(m["per_category"]) == 4 + 2 + 8 and len(m["acr_far_curve"]) > 10


def test_three_shards_in_separate_processes_merge_into_the_single_process_metrics_json(spawn_pool, tmp_path):
    dataset, detections = _synthetic_set(tmp_path)
    single = score_dataset(dataset, detections=detections, thresholds=THRESHOLDS, lenient=True)
    scorers = _spawned_shards(spawn_pool, dataset, detections, _shards(len(single.frames)))
    assert sorted(len(s) for s in scorers) == [10, 10, 10]
    _assert_same_evaluation(_merge([scorers[2], scorers[0], scorers[1]]).evaluation(), single, tmp_path)


def test_every_merge_order_of_pickled_shards_gives_the_same_metrics(tmp_path):
    dataset, detections = _synthetic_set(tmp_path)
    single = score_dataset(dataset, detections=detections, thresholds=THRESHOLDS, lenient=True)
    shards = [pickle.dumps(score_shard(str(dataset), str(detections), shard, THRESHOLDS))
              for shard in _shards(30, seed=1)]
    for order in itertools.permutations(range(3)):
        _assert_same_scoring(_merge([pickle.loads(shards[k]) for k in order]).evaluation(), single)


class _GreyLevelEnsemble:
    """Three members whose detections are drawn from the image's grey level (so each frame has its
    own), failing on grey levels 70 and 110 as a broken member would."""

    def member_detections(self, image):
        grey = int(image[0, 0, 0])
        if grey in (70, 110):
            raise InputError(f"member 1 returned NaN probabilities on grey {grey}")
        rng = np.random.default_rng(grey)
        corner = rng.uniform(0, 30, (4, 2))
        boxes = np.concatenate([corner, corner + rng.uniform(5, 20, (4, 2))], axis=1)
        return [MemberDetections(boxes + rng.normal(0, 1, (4, 4)), rng.dirichlet(np.ones(3), 4) * 0.99, t)
                for t in range(3)]

    def merge(self, members):
        return merge_members(members, class_names=("a", "b", "c"))


def test_shards_of_an_ensemble_run_merge_into_the_single_run(tmp_path):
    root = tmp_path / "grey"
    (root / "classes.txt").parent.mkdir(parents=True)
    (root / "classes.txt").write_text("a\nb\nc\n")
    for k in range(9):
        name = f"Env/{('Rain', 'Snow')[k % 2]}/Natural/{k}"
        write_yolo_frame(root, name, [f"{k % 3} 0.3 0.4 0.3 0.5 {k % 2}", "1 0.7 0.5 0.2 0.3 0"], 50, 50)
        write_image(root / "images" / f"{name}.png", 50, 50, grey=40 + 10 * k)
    ensemble = _GreyLevelEnsemble()
    single = score_dataset(root, ensemble=lambda gt: ensemble, thresholds=THRESHOLDS)
    assert [p["message"] for p in single.metrics["problems"]] == [
        f"detection failed (member 1 returned NaN probabilities on grey {grey}); frame skipped" for grey in (70, 110)]
    risk = single.metrics["risk_scores"]  # every score is compared, and merges like every other key
    for policy in ("misses_counted", "misses_ignored"):
        assert all(risk[policy][name][key] is not None for name in ("sotif", "epistemic", "confidence", "warn_all")
                   for key in ("threshold", "ACR", "CQS", "warn_rate"))
        assert "needs a fitted model" in risk[policy]["learned"]["null_reasons"]["score"]
    ground_truth = read_dataset(root)
    setup = ScoringSetup.for_dataset(ground_truth, thresholds=THRESHOLDS)
    scorers = [pickle.loads(pickle.dumps(score_detected(PesotifScorer(setup), ground_truth,
                                                        detect_frames(ensemble, DatasetFrames(ground_truth, shard)))))
               for shard in _shards(9, seed=2)]  # [2, 6, 7], [3, 5, 8], [0, 1, 4]: frame 7 merged before 3
    _assert_same_evaluation(_merge([scorers[0], scorers[2], scorers[1]]).evaluation(), single, tmp_path)


def test_pesotif_samples_in_three_processes_merge_into_the_single_process_metrics_json(shared_dir, spawn_pool,
                                                                                       tmp_path):
    dataset = shared_dir / "data" / "pesotif-samples"
    detections = write_simulated_detections(read_dataset(dataset), tmp_path / "detections.jsonl", seed=3)
    single = score_dataset(dataset, detections=detections, thresholds=THRESHOLDS, lenient=True)
    assert single.metrics["counts"]["frames_scored"] == 73 and single.metrics["AUROC"] is not None
    scorers = _spawned_shards(spawn_pool, dataset, detections, _shards(73, seed=4))
    _assert_same_evaluation(_merge([scorers[1], scorers[2], scorers[0]]).evaluation(), single, tmp_path)


def _frame(name: str) -> GroundTruthFrame:
    return GroundTruthFrame(name, 100, 50, [[0, 0, 10, 10]], [0], [False], name)


def test_a_scorer_refuses_what_would_not_be_one_evaluation():
    setup = ScoringSetup("ds", PESOTIF_CLASSES, THRESHOLDS)
    objects = ensemble_objects([([0, 0, 10, 10], 0, 0.9, 0.5)])
    first, second = PesotifScorer(setup), PesotifScorer(setup)
    first.update(0, _frame("a"), objects)
    with pytest.raises(ValueError, match="frame 0 was scored twice"):
        first.update(0, _frame("a"), objects)
    second.update(0, _frame("a"), objects)
    with pytest.raises(ValueError, match="frame 0 was scored by both"):
        copy.deepcopy(first).merge(second)
    other_rule = PesotifScorer(ScoringSetup("ds", PESOTIF_CLASSES, THRESHOLDS, MatchRule(iou_threshold=0.7)))
    with pytest.raises(ValueError, match="same evaluation"):
        first.merge(other_rule)


def test_frames_take_their_position_in_the_merged_result():
    # Shards of frames 3 and 7 of some dataset: the result knows them as frames 0 and 1.
    setup = ScoringSetup("ds", PESOTIF_CLASSES, THRESHOLDS)
    late, early = PesotifScorer(setup), PesotifScorer(setup)
    late.update(7, _frame("b"), ensemble_objects([([50, 0, 60, 10], 0, 0.9, 0.5)]))
    early.update(3, _frame("a"), None)
    ev = late.merge(early).evaluation()
    assert [f.name for f in ev.frames] == ["a", "b"] and ev.predictions[0] is None
    assert ev.results.frame.tolist() == [1, 1]  # the ghost and the miss of frame "b"
    assert ev.metrics["counts"]["frames_scored"] == 1 and ev.metrics["counts"]["frames_skipped"] == 1

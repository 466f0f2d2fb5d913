"""`sotif bench ensemble` with a configured ensemble: per-member and per-frame latency, pinned."""

import json
import os

import numpy as np
import pytest
from onnx_models import constant_head_model, ultralytics_head

from sotif.cli import main

NAMES = "{0: 'person', 1: 'car'}"


@pytest.fixture(scope="module")
def two_members(tmp_path_factory):
    folder = tmp_path_factory.mktemp("bench")
    # The same box of the frame for both input sizes (a plain resize scales it with the input).
    return [str(constant_head_model(folder / f"m{size}.onnx",
                                    ultralytics_head(np.array([[16.0, 16.0, 5.0, 10.0]]) * size / 32,
                                                     np.array([[0.9, 0.05]])),
                                    imgsz=size, metadata={"names": NAMES, "preprocess": "resize"}))
            for size in (64, 96)]


def test_each_member_and_the_whole_frame_are_timed_on_the_pinned_cores(two_members, capsys):
    before = os.sched_getaffinity(0)
    assert main(["bench", "ensemble", "--models", *two_members, "--repeats", "3", "--cores", "1",
                 "--score", "confidence"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert os.sched_getaffinity(0) == before                       # the pin ends with the benchmark
    assert report["members"] == 2 and report["cores"] == [min(before)] and report["score"] == "confidence"
    assert report["frame_size"] == [1280, 720] and report["objects"] == 1
    assert [(m["member"], m["layout"], m["input"]) for m in report["per_member"]] == [
        (0, "ultralytics", [64, 64]), (1, "ultralytics", [96, 96])]
    for timed in [*report["per_member"], report["ensemble_frame"]]:
        assert 0 < timed["min_ms"] <= timed["median_ms"] <= timed["max_ms"]
    assert report["members_sum_median_ms"] == pytest.approx(sum(m["median_ms"] for m in report["per_member"]),
                                                            abs=2e-3)
    assert set(report["stages_median_ms"]) == {"preprocess", "members", "nms", "merge_and_scores"}


def test_members_of_one_input_size_are_also_timed_fused_and_the_providers_recorded(tmp_path, capsys):
    paths = [str(constant_head_model(tmp_path / f"m{t}.onnx",
                                     ultralytics_head(np.array([[16.0, 16.0, 5.0, 10.0]]), np.array([[0.9, 0.05]])),
                                     imgsz=32, metadata={"names": NAMES, "preprocess": "resize"}))
             for t in range(2)]
    assert main(["bench", "ensemble", "--models", *paths, "--repeats", "2", "--cores", "1"]) == 0
    report = json.loads(capsys.readouterr().out)
    execution = report["execution"]
    assert report["device"] == "cpu" and report["providers"] == ["CPUExecutionProvider"] * 2
    assert {m["provider"] for m in report["per_member"]} == {"CPUExecutionProvider"}
    ways = ("sessions_concurrent", "sessions_cores_at_once", "sessions_sequential", "fused")
    for way in ways:
        assert 0 < execution[way]["min_ms"] <= execution[way]["median_ms"] <= execution[way]["max_ms"]
    assert "distinct weights" in execution["batched"]["unavailable"]
    assert execution["fastest"] in ways
    assert execution["fused_over_sessions_concurrent"] == pytest.approx(
        execution["fused"]["median_ms"] / execution["sessions_concurrent"]["median_ms"], abs=2e-3)
    assert report["frame_over_floor"] == pytest.approx(
        report["ensemble_frame"]["median_ms"] / report["members_sum_median_ms"], abs=2e-3)   # one core
    # On one core, one member per core is one member: the cores' speedup is one, up to timing.
    contention = execution["contention"]
    assert contention["parallel_speedup"] == pytest.approx(
        contention["one_member"]["median_ms"] / contention["one_member_per_core"]["median_ms"], abs=2e-3)
    assert report["frame_over_parallel_floor"] == pytest.approx(
        report["ensemble_frame"]["median_ms"] * contention["parallel_speedup"] / report["members_sum_median_ms"],
        abs=2e-3)


def test_members_of_different_input_sizes_cannot_be_fused(two_members, capsys):
    assert main(["bench", "ensemble", "--models", *two_members, "--repeats", "1", "--cores", "1"]) == 0
    assert "different inputs" in json.loads(capsys.readouterr().out)["execution"]["unavailable"]


def test_a_shipped_ensemble_by_name(capsys):
    assert main(["bench", "ensemble", "--ensemble", "builtin", "--repeats", "1"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["ensemble"] == "builtin" and len(report["per_member"]) == report["members"] == 5


@pytest.mark.parametrize("args,message", [
    (["--onnx", "m.onnx", "--ensemble", "builtin"], "cannot be combined with --models/--ensemble"),
    (["--ensemble", "builtin", "--members", "3"], "--members and --imgsz go with --onnx"),
    (["--ensemble", "builtin", "--cores", "0"], "--cores must lie in [1, "),
])
def test_bad_combinations_are_refused(args, message, capsys):
    assert main(["bench", "ensemble", *args]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0]


def test_the_floor_shares_the_members_among_no_more_cores_than_there_are_members():
    from sotif.benchmarks.ensemble import over_floor

    assert over_floor(6.0, 10.0, cores=2, members=5) == 1.2
    assert over_floor(6.0, 10.0, cores=16, members=2) == 1.2   # two members keep two cores busy, not 16

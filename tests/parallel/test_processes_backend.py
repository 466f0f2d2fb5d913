"""Frames in shards over a process pool: the ensemble reaches each worker as model bytes, and
what the command writes is the in-process run's."""

import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

from sotif import parallel
from sotif.cli import main
from sotif.data.datasets import read_dataset
from sotif.parallel import INLINE_RESULT_BYTES, Throughput, make_executor
from sotif.perception.detect import SHARD_FRAMES, detect_dataset_frames
from sotif.perception.ensemble import Ensemble

REPO = Path(__file__).resolve().parents[2]


def test_ensemble_evaluate_over_processes_is_the_in_process_report_and_counts_every_frame_once(shared_dir, capsys):
    dataset = str(shared_dir / "data" / "pesotif-samples")
    reports = []
    for backend in (("--backend", "local"), ("--backend", "processes", "--workers", "2")):
        assert main(["ensemble", "evaluate", "--dataset", dataset, "--ensemble", "builtin", "--quiet", *backend]) == 0
        out, err = capsys.readouterr()
        reports.append(json.loads(out))
        assert "frames/s overall" in err
    assert reports[0] == reports[1]


def test_shards_come_back_in_frame_order_with_each_workers_frames_counted(shared_dir):
    ground_truth = read_dataset(shared_dir / "data" / "pesotif-samples")
    lines: list[dict] = []
    throughput = Throughput()
    with Ensemble.builtin() as ensemble:
        done = list(detect_dataset_frames(ensemble, ground_truth, executor=make_executor("processes", 2),
                                          writer=type("Lines", (), {"write": staticmethod(lines.append)})(),
                                          throughput=throughput))
    assert [d.index for d in done] == [line["frame"] for line in lines] == list(range(len(ground_truth.frames)))
    assert len(ground_truth.frames) > 2 * SHARD_FRAMES and throughput.items == len(ground_truth.frames)
    assert all(d.frame.image is None for d in done)   # pixels stay on the worker


def test_detect_of_a_folder_over_processes_writes_the_in_process_lines_in_frame_order(shared_dir, tmp_path, capsys):
    images = shared_dir / "data" / "pesotif-samples" / "images"
    lines = []
    for name, backend in (("local", ()), ("pool", ("--backend", "processes", "--workers", "2"))):
        out = tmp_path / name
        assert main(["detect", "--source", str(images), "--ensemble", "builtin", "--out", str(out), "--quiet",
                     "--no-render", *backend]) == 0
        records = [json.loads(line) for line in (out / "detections.jsonl").read_text().splitlines()]
        lines.append([{k: v for k, v in r.items() if k != "ensemble_ms"} for r in records])   # a wall time
    assert lines[0] == lines[1] and [r["frame"] for r in lines[1]] == list(range(len(lines[1])))
    assert "frames/s overall on 2 worker(s)" in capsys.readouterr().err


def test_big_results_come_back_through_files_that_the_map_removes(tmp_path, monkeypatch):
    """A result bigger than INLINE_RESULT_BYTES is written to a file in the map's own folder: sent
    through the pool's pipe, a worker stopped mid-send (Ctrl-C, SIGTERM) left a partial message
    there, which the pool's manager thread waited on for ever, and the driver with it. Small
    results still come through the pipe."""
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))

    def folders():   # multiprocessing keeps its own (pymp-*) there too
        return sorted(tmp_path.glob("sotif-results-*"))

    sizes = [10, 3 * INLINE_RESULT_BYTES, 200_000, 0]
    seen = []
    results = {}
    for index, outcome in make_executor("processes", 2).map(bytes, sizes):
        results[index] = outcome
        seen.append(folders())
    assert results == {i: bytes(n) for i, n in enumerate(sizes)}
    assert all(len(found) == 1 for found in seen) and len(set(map(tuple, seen))) == 1, seen
    assert not folders()                                             # the folder goes with the map
    # Interrupted: the results no one took go too.
    spilled = make_executor("processes", 2).map(bytes, [200_000] * 6)
    next(spilled)
    spilled.close()
    assert not folders()


def test_a_spilled_result_is_read_once_and_its_file_removed(tmp_path, monkeypatch):
    monkeypatch.setattr(parallel, "_worker_spill", str(tmp_path))
    assert parallel._SpilledResult.of((1, "small")) == (1, "small")
    spilled = parallel._SpilledResult.of((2, b"x" * (INLINE_RESULT_BYTES + 1)))
    assert isinstance(spilled, parallel._SpilledResult) and [p.suffix for p in tmp_path.iterdir()] == [".pickle"]
    assert spilled.load() == (2, b"x" * (INLINE_RESULT_BYTES + 1))
    assert not any(tmp_path.iterdir())


def test_a_map_stopped_while_its_workers_send_big_results_ends():
    """Stopping a map (as Ctrl-C and SIGTERM do) stops its workers wherever they are. When one was
    sending a 20 MB result through the pool's pipe, the pool's manager thread waited for the rest
    of the message for ever, and the driver in the pool's shutdown with it (every time, before big
    results went through files). Run in its own interpreter, so that a hang fails the test."""
    code = ("from sotif.parallel import make_executor\n"
            "for _ in range(3):\n"
            "    results = make_executor('processes', 2).map(bytes, [20_000_000] * 8)\n"
            "    next(results)\n"
            "    results.close()\n"
            "print('stopped')\n")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}
    done = subprocess.run([sys.executable, "-c", code], cwd=REPO, env=env, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0 and done.stdout == "stopped\n", done.stderr

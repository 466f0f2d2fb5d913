"""A driver stopped by a signal: no pool worker outlives it, and a rerun of an interrupted detect or
evaluate resumes from the shards it left, giving the outputs of a run that was never stopped."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from sotif.cli import main
from sotif.perception.detect import SHARD_FRAMES, SHARD_SUFFIX
from sotif.synth.dataset import generate_dataset

REPO = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads process trees from /proc")


def children(pid: int) -> set[int]:
    """Every live descendant of ``pid`` (zombies left out: they are dead, waiting to be reaped)."""
    parents = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
            except (OSError, IndexError):
                continue
            if fields[0] != "Z":
                parents[int(entry.name)] = int(fields[1])
    found, frontier = set(), {pid}
    while frontier:
        frontier = {child for child, parent in parents.items() if parent in frontier} - found
        found |= frontier
    return found


def alive(pids: set[int]) -> set[int]:
    out = set()
    for pid in pids:
        try:
            state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
        except (OSError, IndexError):
            continue
        if state != "Z":
            out.add(pid)
    return out


def start(args: list[str]) -> subprocess.Popen:
    # faulthandler: a driver that does not end is made to print every thread's stack (stopped).
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]),
           "PYTHONFAULTHANDLER": "1"}
    return subprocess.Popen([sys.executable, "-m", "sotif", *args], cwd=REPO, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def ended(driver: subprocess.Popen, timeout_s: float = 30.0) -> None:
    """Until ``driver`` ends; one still running after ``timeout_s`` fails with its threads' stacks."""
    try:
        driver.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        driver.send_signal(signal.SIGABRT)   # faulthandler prints the stacks, then the process dies
        try:
            _, err = driver.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            driver.kill()
            _, err = driver.communicate()
        raise AssertionError(f"the driver still ran {timeout_s:.0f} s after the signal:\n{err[-20000:]}") from None


def wait_for(condition, driver: subprocess.Popen, what: str, timeout_s: float = 120.0, poll_s: float = 0.1) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if driver.poll() is not None:
            raise AssertionError(f"the driver ended (rc {driver.returncode}) before {what}: {driver.stderr.read()}")
        if time.monotonic() > deadline:
            driver.kill()
            raise AssertionError(f"no {what} within {timeout_s:.0f} s")
        time.sleep(poll_s)


def pool_args(kind: str, shared_dir: Path, out: Path) -> list[str]:
    samples = shared_dir / "data" / "pesotif-samples"
    pool = ["--backend", "processes", "--workers", "2"]
    if kind == "sweep":
        return ["sweep", "sanitation-worker", "--grid", "y0=0.3:1.5:0.1", "case=4", "--out", str(out), "--quiet", *pool]
    if kind == "evaluate":
        return ["evaluate", "pesotif", "--dataset", str(samples), "--ensemble", "builtin", "--out", str(out),
                "--quiet", *pool]
    return ["detect", "--source", str(samples / "images"), "--ensemble", "builtin", "--out", str(out), "--quiet",
            "--no-render", *pool]


def first_item_done(kind: str, out: Path) -> bool:
    if kind == "sweep":
        runs = out / "runs.jsonl"
        return runs.exists() and runs.read_text().count("\n") >= 1
    return bool(shard_files(out / "detections.jsonl.shards"))


@pytest.mark.parametrize("kind, signum", [("sweep", signal.SIGTERM), ("evaluate", signal.SIGTERM),
                                          ("detect", signal.SIGTERM), ("sweep", signal.SIGKILL)])
def test_a_signalled_driver_leaves_no_pool_worker_running(kind, signum, shared_dir, tmp_path):
    out = tmp_path / "out"
    driver = start(pool_args(kind, shared_dir, out))
    # The fork server and its two workers, the workers busy with the items after their first: a
    # fixed wait let a quiet machine finish the whole job before the signal.
    wait_for(lambda: len(children(driver.pid)) >= 3 and first_item_done(kind, out), driver,
             "pool of two workers with one item done", poll_s=0.02)
    pool = children(driver.pid)
    driver.send_signal(signum)
    ended(driver)
    err = driver.stderr.read()
    assert driver.returncode == (128 + signal.SIGTERM if signum == signal.SIGTERM else -signal.SIGKILL), err
    if signum == signal.SIGTERM:
        assert err.strip().splitlines()[-1] == "sotif: terminated", err
    deadline = time.monotonic() + 5.0
    while alive(pool) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not alive(pool), f"pool processes still running 5 s after the driver ended: {sorted(alive(pool))}"


def shard_files(journal: Path) -> list[Path]:
    return sorted(journal.glob("shard-" + "[0-9]" * 6 + SHARD_SUFFIX))


@pytest.fixture(scope="module")
def synthetic_set(tmp_path_factory) -> Path:
    """Eight shards of small frames (the built-in members' size): quick to run, long enough to stop."""
    root = tmp_path_factory.mktemp("synthetic") / "set"
    generate_dataset(root, 8 * SHARD_FRAMES, 0, size=(320, 192))
    return root


def evaluate_args(dataset: Path, out: Path, *extra: str) -> list[str]:
    return ["evaluate", "pesotif", "--dataset", str(dataset), "--ensemble", "builtin", "--out", str(out), "--quiet",
            *extra]


@pytest.mark.slow   # three evaluations with their reports, one in a fresh interpreter
def test_an_interrupted_evaluation_resumes_from_its_shards_to_the_uninterrupted_outputs(synthetic_set, tmp_path,
                                                                                      capsys):
    reference = tmp_path / "reference"
    assert main(evaluate_args(synthetic_set, reference)) == 0
    frames = len((reference / "detections.jsonl").read_text().splitlines())
    assert frames > 4 * SHARD_FRAMES

    out = tmp_path / "out"
    journal = out / "detections.jsonl.shards"
    driver = start(evaluate_args(synthetic_set, out))
    wait_for(lambda: len(shard_files(journal)) >= 2, driver, "two finished shards", poll_s=0.02)
    driver.send_signal(signal.SIGINT)
    ended(driver)
    assert driver.returncode == 130, driver.stderr.read()
    kept = shard_files(journal)
    assert 2 <= len(kept) < -(-frames // SHARD_FRAMES)
    assert not (out / "metrics.json").exists() and not (out / "detections.jsonl").exists()

    # Other settings would mix two runs' shards: refused in one line, the journal left as it was.
    capsys.readouterr()
    assert main(evaluate_args(synthetic_set, out, "--conf", "0.4")) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "finished shard(s) of an interrupted run with other ensemble" in err, err
    assert shard_files(journal) == kept

    assert main(evaluate_args(synthetic_set, out)) == 0
    err = capsys.readouterr().err
    ran_now = int(err.split("detection (local): ")[1].split()[0])
    assert ran_now == frames - len(kept) * SHARD_FRAMES   # the journal's shards were not run again
    assert (out / "detections.jsonl").read_bytes() == (reference / "detections.jsonl").read_bytes()
    metrics, expected = (json.loads((d / "metrics.json").read_text()) for d in (out, reference))
    assert metrics.keys() == expected.keys()
    for key in expected:
        assert metrics[key] == expected[key], key
    assert not journal.exists()   # the outputs are in place: nothing left to resume


@pytest.mark.slow   # three detections, two pools started
def test_an_interrupted_detect_over_a_pool_resumes_to_the_uninterrupted_lines(synthetic_set, tmp_path):
    images = synthetic_set / "images"

    def lines(out: Path) -> list[dict]:
        records = [json.loads(line) for line in (out / "detections.jsonl").read_text().splitlines()]
        return [{k: v for k, v in r.items() if k != "ensemble_ms"} for r in records]   # a wall time

    args = ["detect", "--source", str(images), "--ensemble", "builtin", "--quiet", "--no-render"]
    assert main([*args, "--out", str(tmp_path / "reference")]) == 0
    out = tmp_path / "out"
    driver = start([*args, "--out", str(out), "--backend", "processes", "--workers", "2"])
    wait_for(lambda: len(shard_files(out / "detections.jsonl.shards")) >= 2, driver, "two finished shards",
             poll_s=0.02)
    driver.send_signal(signal.SIGTERM)
    ended(driver)
    assert driver.returncode == 128 + signal.SIGTERM, driver.stderr.read()
    assert shard_files(out / "detections.jsonl.shards")
    assert main([*args, "--out", str(out), "--backend", "processes", "--workers", "2"]) == 0
    assert lines(out) == lines(tmp_path / "reference")
    assert not (out / "detections.jsonl.shards").exists()

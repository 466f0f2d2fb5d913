"""The ray backend on a real local Ray cluster (127.0.0.1, 2 CPUs, no dashboard): what a command
writes is the local backend's, byte for byte, even when a worker process is killed mid-shard."""

import json
import math
import os
import signal
import threading
import time

import pytest

from sotif.cli import main
from sotif.parallel import TaskError, make_executor
from sotif.scenario.registry import build_scenario
from sotif.scenario.sweep import RUNS_FILE, SWEEP_FILE, run_sweep

ray = pytest.importorskip("ray", reason="the ray backend needs Ray: pip install 'sotif[ray]'")
psutil = pytest.importorskip("psutil", reason="killing a Ray worker by its PID needs psutil (Ray depends on it)")

SCENARIO = "sanitation-worker"
GRID = ["y0=0.6,1.0", "ego_speed=12,15", "case=3,4"]


@pytest.fixture(scope="module")
def cluster():
    """One cluster for the module: the executors join it (and leave it running) instead of each
    starting their own."""
    if os.environ.get("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER") != "0":
        pytest.skip("set RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0 before Ray is imported (tests/conftest.py does): "
                    "the test cluster must listen on 127.0.0.1 only")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, logging_level="ERROR")
    assert [node["NodeManagerAddress"] for node in ray.nodes()] == ["127.0.0.1"]
    yield
    ray.shutdown()


def evaluate(shared_dir, out, *backend):
    assert main(["evaluate", "pesotif", "--dataset", str(shared_dir / "data" / "pesotif-samples"),
                 "--ensemble", "builtin", "--out", str(out), "--quiet", *backend]) == 0
    return json.loads((out / "metrics.json").read_text()), (out / "detections.jsonl").read_bytes()


@pytest.fixture(scope="module")
def local_evaluation(shared_dir, tmp_path_factory):
    return evaluate(shared_dir, tmp_path_factory.mktemp("local"))


def busy_workers() -> list:
    """This test's Ray worker processes running a task (Ray titles them after the task's function)."""
    return [p for p in psutil.Process().children(recursive=True)
            if p.is_running() and p.cmdline()[:1] == ["ray::_ray_call"]]


def kill_one_busy_worker(killed: list, stop: threading.Event) -> None:
    while not stop.is_set() and not killed:
        for worker in busy_workers():
            time.sleep(0.2)   # well into its shard
            try:
                worker.send_signal(signal.SIGKILL)
            except psutil.NoSuchProcess:
                continue
            killed.append(worker.pid)
            return
        time.sleep(0.05)


def test_evaluate_pesotif_on_ray_writes_the_local_metrics_and_detections(cluster, shared_dir, tmp_path,
                                                                         local_evaluation):
    metrics, detections = evaluate(shared_dir, tmp_path, "--backend", "ray", "--workers", "2")
    assert metrics == local_evaluation[0]
    assert detections == local_evaluation[1]


def test_a_worker_killed_mid_shard_is_retried_and_nothing_is_lost_or_counted_twice(cluster, shared_dir, tmp_path,
                                                                                    local_evaluation):
    killed: list[int] = []
    stop = threading.Event()
    killer = threading.Thread(target=kill_one_busy_worker, args=(killed, stop), daemon=True)
    killer.start()
    try:
        metrics, detections = evaluate(shared_dir, tmp_path, "--backend", "ray", "--workers", "2")
    finally:
        stop.set()
        killer.join()
    assert killed, "no Ray worker was seen running a shard"
    assert not psutil.pid_exists(killed[0]) or psutil.Process(killed[0]).status() == psutil.STATUS_ZOMBIE
    frames = [json.loads(line)["frame"] for line in detections.splitlines()]
    assert frames == sorted(set(frames))
    assert metrics == local_evaluation[0] and detections == local_evaluation[1]


def test_a_sweep_on_ray_writes_the_local_sweep(cluster, tmp_path):
    base = build_scenario(SCENARIO, {"duration": 3.0}).params()

    def sweep(name, **backend):
        result = run_sweep(SCENARIO, base, GRID, tmp_path / name, planners=("puadm", "baseline"), **backend)
        return result, json.loads((result.out / SWEEP_FILE).read_text())

    here, local = sweep("local", workers=1)
    there, on_ray = sweep("ray", backend="ray", workers=2)
    assert here.ran == there.ran == 8
    assert on_ray == local
    lines = (there.out / RUNS_FILE).read_text().splitlines()
    assert len(lines) == 8


def test_a_shared_object_reaches_every_task_and_an_error_is_its_items_result(cluster):
    outcomes = dict(make_executor("ray", 2).map(divmod, [7, 0, 9], shared=3))
    assert outcomes[0] == (0, 3) and outcomes[2] == (0, 3)
    outcomes = dict(make_executor("ray", 2).map(math.sqrt, [4.0, -1.0]))
    assert outcomes[0] == 2.0
    assert isinstance(outcomes[1], TaskError) and str(outcomes[1]) == "ValueError: math domain error"


def test_a_cluster_at_ray_address_is_joined_as_at_ray_address_the_option(cluster, monkeypatch):
    """RAY_ADDRESS is honoured as Ray honours it (a job's driver gets it from `ray job submit` or
    KubeRay); --ray-address wins over it. The head's port passes the reachability check (TCP, then
    gRPC) of a real cluster."""
    gcs = ray.get_runtime_context().gcs_address
    monkeypatch.setenv("RAY_ADDRESS", gcs)
    from_env = make_executor("ray", 2)
    assert (from_env.address, from_env.source) == (gcs, "RAY_ADDRESS")
    assert dict(from_env.map(divmod, [7, 9], shared=5)) == {0: (0, 5), 1: (0, 5)}
    given = make_executor("ray", 2, "auto")
    assert (given.address, given.source) == ("auto", "--ray-address")

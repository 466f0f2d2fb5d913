"""The one executor seam: independent work items run in-process, over a pool of processes or on a
Ray cluster, and come back as each finishes, tagged with their index so the caller can put them
back in order.

    executor = make_executor("processes", workers=4)
    for index, outcome in executor.map(run_one, items):
        ...   # outcome is run_one(items[index]), or a TaskError if it raised
    for index, outcome in executor.map(detect_shard, shards, shared=ensemble):
        ...   # detect_shard(ensemble, shards[index]); the ensemble reaches each worker once

``backend="local"`` runs every item in this process (no pickling, the debugger works);
``"processes"`` a pool of worker processes on this machine; ``"ray"`` tasks on a Ray cluster (a
private one of ``workers`` CPUs on 127.0.0.1, or the one at ``ray_address``). Whatever the backend,
``fn``, ``shared`` and the items must be picklable (a module-level function and plain data; an
ensemble pickles with its model bytes), and a caller that needs results independent of the
backend and the worker count orders them by index before it combines them: items finish in any
order. On Ray a task whose worker process dies is run again (:data:`RAY_TASK_RETRIES` times), so
an item's result arrives exactly once or, when every try died, as a :class:`TaskError`.
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import multiprocessing
import os
import select
import shutil
import signal
import socket
import tempfile
import threading
import traceback
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from multiprocessing.connection import Connection
from multiprocessing.reduction import ForkingPickler
from typing import Any, Literal, Protocol

from sotif.errors import InputError
from sotif.interrupts import raise_if_interrupted

Backend = Literal["local", "processes", "ray"]
BACKENDS = ("local", "processes", "ray")
RAY_INSTALL_HINT = "pip install 'sotif[ray]'"
# How long an unreachable cluster address may take to fail, twice: the head's port must accept a
# TCP connection within this, then speak gRPC (a Ray head's GCS does) within this again. Ray's own
# join retries for minutes where something else answers at the address.
RAY_CONNECT_TIMEOUT_S = 5.0
RAY_TASK_RETRIES = 3
# Items queued per worker beyond the one it runs: enough that no worker waits for the driver, few
# enough that an interrupted run has little queued work to throw away.
QUEUED_PER_WORKER = 2
# A pool worker's result at most this big (pickled) goes through the pool's result pipe; a bigger
# one through a file (:class:`_SpilledResult`). The pipe's message is then one write of under
# PIPE_BUF (4096) bytes, which the kernel makes atomic, so a worker stopped mid-send never leaves
# a partial message that the pool's manager thread would wait on for ever.
INLINE_RESULT_BYTES = 2048


@dataclass(frozen=True)
class TaskError:
    """What an item that raised comes back as: the exception's type and message, and its traceback."""

    type: str
    message: str
    traceback: str = ""

    def __str__(self) -> str:
        return f"{self.type}: {self.message}" if self.message else self.type


class Executor(Protocol):
    backend: str
    workers: int
    # The cores one item may keep busy without the workers oversubscribing the machine: a worker
    # that runs several threads per item (an ensemble's members) runs at most this many at once.
    cores_per_worker: int

    def map(self, fn: Callable[..., Any], items: Iterable[Any], shared: Any = None) -> Iterator[tuple[int, Any]]:
        """``(index, fn(item) or TaskError)`` for every item, in the order they finish; with
        ``shared``, ``fn(shared, item)``, ``shared`` sent to each worker once, not with every item."""


@dataclass(frozen=True)
class ParallelConfig:
    """Where a frame command (detect, evaluate pesotif/calibrate, ensemble evaluate) runs its frames: ``backend``
    local (this process, the default), processes or ray; ``workers`` as :func:`make_executor`
    takes it; ``ray_address`` an existing Ray cluster (``auto`` or ``HOST:PORT``)."""

    backend: Backend = "local"
    workers: int | None = None
    ray_address: str | None = None

    def __post_init__(self) -> None:
        check_settings(self.backend, self.workers, self.ray_address)

    def executor(self) -> Executor:
        """The backend's executor; the local one runs the shards in this process, one after
        another, as the others do on their workers (and resumes an interrupted run the same way)."""
        return make_executor(self.backend, self.workers, self.ray_address)


def check_settings(backend: str, workers: int | None, ray_address: str | None) -> None:
    """Bad input where ``backend``, ``workers`` and ``ray_address`` do not go together."""
    if backend not in BACKENDS:
        raise InputError(f"unknown backend {backend!r} (expected one of {', '.join(BACKENDS)})")
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int) or workers < 1):
        raise InputError(f"workers must be a whole number >= 1, got {workers!r}")
    if backend == "local" and workers not in (None, 1):
        raise InputError(f"the local backend runs in this process: workers must be 1, got {workers}")
    if ray_address is not None and backend != "ray":
        raise InputError(f"a Ray address is for the ray backend, not {backend!r}")


def worker_name() -> str:
    """This process as a throughput report names a worker: host and process id."""
    return f"{socket.gethostname()}:{os.getpid()}"


@dataclass
class Throughput:
    """Items done and seconds busy per worker, and the driver's wall time: the rates a command's
    summary prints (what ran where is no part of any result file)."""

    wall_s: float = 0.0
    by_worker: dict[str, list[float]] = field(default_factory=dict)   # worker -> [items, busy seconds]

    def record(self, worker: str, items: int, seconds: float) -> None:
        done = self.by_worker.setdefault(worker, [0, 0.0])
        done[0] += items
        done[1] += seconds

    @property
    def items(self) -> int:
        return int(sum(items for items, _ in self.by_worker.values()))

    def summary(self, unit: str) -> str:
        """``I unit run now in S s: R unit/s overall on W worker(s); unit/s per worker while busy:
        WORKER RATE, ...`` (what a resumed run took from its journal is not counted)."""
        overall = self.items / self.wall_s if self.wall_s > 0 else float("nan")
        each = ", ".join(f"{worker} {items / busy:.2f}" if busy > 0 else f"{worker} -"
                         for worker, (items, busy) in sorted(self.by_worker.items()))
        return (f"{self.items} {unit} run now in {self.wall_s:.1f} s: {overall:.2f} {unit}/s overall on "
                f"{len(self.by_worker)} worker(s); {unit}/s per worker while busy: {each}")


def available_cores() -> int:
    """The CPUs this process may run on (its affinity, not the machine's count)."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def make_executor(backend: str = "local", workers: int | None = None, ray_address: str | None = None) -> Executor:
    """An executor of ``backend``; ``workers`` is the pool size of ``processes`` (default: every
    available core) and must be 1 or left out for ``local``. On ``ray`` it is the CPUs of the private
    cluster started on this machine, or, with ``ray_address`` (``auto`` or ``HOST:PORT``), how many
    tasks run at once on that cluster (default: its CPUs)."""
    check_settings(backend, workers, ray_address)
    if backend == "local":
        return LocalExecutor()
    if backend == "processes":
        return ProcessExecutor(workers or available_cores())
    return RayExecutor(workers, ray_address)


def _call(fn: Callable[..., Any], index: int, item: Any, shared: Any = None) -> tuple[int, Any]:
    try:
        return index, (fn(item) if shared is None else fn(shared, item))
    except Exception as exc:  # noqa: BLE001 - an item's failure is its result; the other items go on
        return index, TaskError(type(exc).__name__, str(exc), traceback.format_exc())


class LocalExecutor:
    backend = "local"
    workers = 1

    @property
    def cores_per_worker(self) -> int:
        return available_cores()

    def map(self, fn, items, shared=None):
        for index, item in enumerate(items):
            raise_if_interrupted()
            yield _call(fn, index, item, shared)


# What the driver shares with every item of one map, in a worker process (set once per worker),
# and the folder the worker's big results go through.
_worker_shared: Any = None
_worker_spill: str | None = None


@dataclass(frozen=True)
class _SpilledResult:
    """A pool worker's result too big for the result pipe, pickled into ``path`` in the map's own
    folder (made by the driver, private to its user: the same trust as the pipe). A worker stopped
    mid-write leaves only a temporary file, which the map's folder takes with it."""

    path: str

    @classmethod
    def of(cls, result: Any) -> Any:
        """``result`` as it goes back to the driver: itself when small, else written to a file."""
        data = ForkingPickler.dumps(result)
        if len(data) <= INLINE_RESULT_BYTES:
            return result
        handle, partial = tempfile.mkstemp(dir=_worker_spill, suffix=".partial")
        with os.fdopen(handle, "wb") as out:
            out.write(data)
        path = partial[:-len(".partial")] + ".pickle"
        os.replace(partial, path)
        return cls(path)

    def load(self) -> Any:
        with open(self.path, "rb") as f:
            data = f.read()
        os.unlink(self.path)
        return ForkingPickler.loads(data)


def _start_worker(shared: Any, stop: Connection, spill: str) -> None:
    """A pool worker's start: it watches ``stop`` (:func:`_exit_on_stop`) before it takes the
    map's shared object from the queue ``shared`` (None: none); big results go through ``spill``."""
    global _worker_shared, _worker_spill
    _worker_spill = spill
    # Ctrl-C reaches the whole process group; the driver alone handles it (it stops the pool), so
    # the workers do not each print a traceback.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    # tqdm's default lock is a multiprocessing one, a named semaphore the resource tracker must see
    # released: a worker stopped mid-item never releases it, and the tracker warns of a leak at
    # exit. A worker draws no bar, so a thread lock does.
    from tqdm import tqdm

    tqdm.set_lock(threading.RLock())
    _exit_on_stop(stop)
    _worker_shared = None if shared is None else ForkingPickler.loads(shared.get())


def _exit_on_stop(stop: Connection) -> None:
    """End this worker at once when the driver closes its end of ``stop``: to stop the pool (Ctrl-C,
    SIGTERM, an error), or because the driver ended, however it ended (SIGKILL included: the kernel
    closes its end), so that no worker outlives the command computing for nobody. A pool worker
    is the fork server's child, not the driver's, and the fork server stays while any worker
    does, so neither a parent-death signal nor the pool's own shutdown (which waits for the items
    running) would reach it in time."""
    def watch() -> None:
        select.select([stop], [], [])   # readable at end of file: the driver's end closed
        os._exit(1)

    threading.Thread(target=watch, name="sotif-driver-watch", daemon=True).start()


def _call_in_worker(fn: Callable[..., Any], index: int, item: Any) -> Any:
    return _SpilledResult.of(_call(fn, index, item, _worker_shared))


class ProcessExecutor:
    """A pool of ``workers`` processes forked from a fork server that has imported ``fn``'s module:
    a worker starts without re-importing the stack (seconds on a busy machine) and without the
    driver's threads (a progress bar's monitor, BLAS pools), which a plain fork would copy in
    whatever state they were."""

    backend = "processes"

    def __init__(self, workers: int):
        self.workers = workers

    @property
    def cores_per_worker(self) -> int:
        return max(1, available_cores() // self.workers)

    def map(self, fn, items, shared=None):
        context = multiprocessing.get_context("forkserver")
        context.set_forkserver_preload([fn.__module__])   # takes effect when the server starts
        # The workers' stop line (_exit_on_stop): only this process holds its sending end.
        watched, stop = context.Pipe(duplex=False)
        # The shared object (an ensemble: megabytes of model bytes) goes to each worker through a
        # queue its start reads, not in the data a worker is spawned with: the driver would block
        # writing that into each new worker while the worker builds the models from it (the next
        # worker spawned only then), and a signal mid-write would leave it a truncated pickle.
        # Pickled here, once: an object that does not pickle fails in the driver, not in a worker.
        queue = None if shared is None else context.Queue()
        blob = None if shared is None else bytes(ForkingPickler.dumps(shared))
        for _ in range(self.workers if queue is not None else 0):
            queue.put(blob)
        spill = tempfile.mkdtemp(prefix="sotif-results-")
        pool = cf.ProcessPoolExecutor(self.workers, mp_context=context, initializer=_start_worker,
                                      initargs=(queue, watched, spill))
        completed = False
        try:
            for future, _ in as_finished(items, self.workers * (1 + QUEUED_PER_WORKER),
                                         lambda index, item: pool.submit(_call_in_worker, fn, index, item),
                                         lambda futures: cf.wait(futures, return_when=cf.FIRST_COMPLETED)[0]):
                result = future.result()
                yield result.load() if isinstance(result, _SpilledResult) else result
            completed = True
        finally:
            if not completed:
                # Interrupted (Ctrl-C, SIGTERM) or stopped by an error: the items running are
                # thrown away, not waited for (a sweep point runs for seconds).
                stop.close()
            pool.shutdown(wait=True, cancel_futures=True)
            stop.close()
            watched.close()
            if queue is not None:   # copies no worker took (fewer items than workers) are dropped
                queue.cancel_join_thread()
                queue.close()
            shutil.rmtree(spill, ignore_errors=True)   # the results an interrupted map did not take


def as_finished(items: Iterable, capacity: int, submit: Callable[[int, Any], Any],
                wait: Callable[[list], Iterable], cancel: Callable[[list], None] = lambda handles: None,
                ) -> Iterator[tuple[Any, int]]:
    """Submit ``items`` (``submit(index, item)`` → a handle) keeping at most ``capacity`` pending, and
    yield ``(handle, index)`` as they finish (``wait`` returns the finished among the pending),
    lowest index first among those finished together; ``cancel`` gets the handles still pending
    when the consumer stops early (an error, Ctrl-C)."""
    pending: dict[Any, int] = {}
    todo = iter(enumerate(items))
    try:
        while True:
            while len(pending) < capacity and (nxt := next(todo, None)) is not None:
                pending[submit(*nxt)] = nxt[0]
            if not pending:
                return
            for handle in sorted(wait(list(pending)), key=pending.__getitem__):
                raise_if_interrupted()
                yield handle, pending.pop(handle)
    finally:
        cancel(list(pending))


def import_ray():
    """The ``ray`` module, its usage statistics off; bad input naming the extra where it is missing."""
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    try:
        import ray
    except ImportError:
        raise InputError(f"the ray backend needs Ray: {RAY_INSTALL_HINT}") from None
    return ray


def ray_address(given: str | None) -> tuple[str | None, str]:
    """The cluster to join and where that came from: ``given`` (``--ray-address``), else the
    environment's ``RAY_ADDRESS``, as Ray itself reads it (``ray job submit`` and KubeRay set it
    for a job's driver), else None: a private cluster."""
    if given is not None:
        return given, "--ray-address"
    return os.environ.get("RAY_ADDRESS") or None, "RAY_ADDRESS"


def _check_reachable(address: str, source: str) -> None:
    host, sep, port = address.rpartition(":")
    if not sep or not port.isdigit():
        raise InputError(f"{source}: expected auto or HOST:PORT, got {address!r}")
    try:
        socket.create_connection((host, int(port)), timeout=RAY_CONNECT_TIMEOUT_S).close()
    except OSError as exc:
        raise InputError(f"no Ray cluster answers at {address} ({source}) within {RAY_CONNECT_TIMEOUT_S:.0f} s "
                         f"({exc.strerror or type(exc).__name__}); start one with `ray start --head`") from None
    import grpc  # a dependency of Ray's

    channel = grpc.insecure_channel(f"{host}:{port}")
    try:
        grpc.channel_ready_future(channel).result(timeout=RAY_CONNECT_TIMEOUT_S)
    except grpc.FutureTimeoutError:
        raise InputError(f"{address} ({source}) accepts connections but does not speak gRPC within "
                         f"{RAY_CONNECT_TIMEOUT_S:.0f} s: not a Ray head (`ray start --head` prints its address)"
                         ) from None
    finally:
        channel.close()


# The shared object of the latest map a Ray worker process took part in, by its object's id: a
# worker process runs many items of one map and must deserialise the ensemble once, not per item.
_ray_shared: dict[str, Any] = {}


def _ray_call(fn: Callable[..., Any], index: int, item: Any, shared_ref: list | None) -> tuple[int, Any]:
    if shared_ref is None:
        return _call(fn, index, item)
    key = shared_ref[0].hex()
    if key not in _ray_shared:
        import ray

        _ray_shared.clear()
        _ray_shared[key] = ray.get(shared_ref[0])
    return _call(fn, index, item, _ray_shared[key])


class RayExecutor:
    """Each item a Ray task of one CPU. Without an address (``address``, else ``RAY_ADDRESS``:
    :func:`ray_address`) it starts (and at the end stops) a private cluster of ``workers`` CPUs on
    127.0.0.1, without the dashboard; with one it joins that cluster as a driver. ``shared`` goes
    into the object store once (a worker on any node gets the model bytes from there, not from the
    driver's disk). A task whose worker process died is rerun by Ray; the item's result is
    whatever the last try returned."""

    backend = "ray"
    cores_per_worker = 1   # each task reserves one CPU of its node (num_cpus=1)

    def __init__(self, workers: int | None, address: str | None):
        address, self.source = ray_address(address)
        if address is None:
            # Ray's switch for a one-machine cluster (named for Windows and macOS, read on import): the
            # node's address is the loopback one and every server binds to it, so the private cluster
            # is not reachable from the network. A driver that joins a cluster keeps its real address.
            os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
        self.ray = import_ray()
        if address is not None and address != "auto":
            _check_reachable(address, self.source)
        self.address = address
        self.workers = workers or (available_cores() if address is None else 0)

    def _connect(self) -> bool:
        """Join or start the cluster; True when this executor started the connection (and ends it)."""
        ray = self.ray
        if ray.is_initialized():
            return False
        quiet = dict(include_dashboard=False, log_to_driver=False, configure_logging=True, logging_level="ERROR")
        try:
            if self.address is None:
                ray.init(num_cpus=self.workers, **quiet)
            else:
                ray.init(address=self.address, **quiet)
        except (OSError, RuntimeError, ValueError) as exc:   # ConnectionError, TimeoutError, a bad address
            ray.shutdown()   # whatever the failed start or join left half made
            where = "" if self.address is None else f" at {self.address} ({self.source})"
            raise InputError(f"cannot start or join the Ray cluster{where}: {str(exc).splitlines()[0]}") from None
        return True

    @contextlib.contextmanager
    def connected(self) -> Iterator[RayExecutor]:
        """The cluster joined (the private one started) once for several maps, left (stopped) at
        the end; a map inside keeps the connection instead of making its own."""
        started = self._connect()
        try:
            yield self
        finally:
            if started:
                self.ray.shutdown()

    def map(self, fn, items, shared=None):
        ray = self.ray
        started = self._connect()
        try:
            if not self.workers:
                self.workers = max(1, int(ray.cluster_resources().get("CPU", 1)))
            task = ray.remote(num_cpus=1, max_retries=RAY_TASK_RETRIES)(_ray_call)
            shared_ref = None if shared is None else [ray.put(shared)]
            yield from self._run(task, fn, items, shared_ref)
        finally:
            if started:
                ray.shutdown()

    def _run(self, task, fn, items, shared_ref):
        ray = self.ray

        def cancel(refs):
            for ref in refs:
                ray.cancel(ref, force=True)

        for ref, index in as_finished(items, self.workers * (1 + QUEUED_PER_WORKER),
                                      lambda index, item: task.remote(fn, index, item, shared_ref),
                                      lambda refs: ray.wait(refs, num_returns=1)[0], cancel):
            try:
                yield ray.get(ref)
            except ray.exceptions.RayError as exc:   # every try's worker died
                yield index, TaskError(type(exc).__name__, str(exc).splitlines()[0] if str(exc) else "")

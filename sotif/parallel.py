"""The one executor seam: independent work items run in-process or over a pool of processes, and
come back as each finishes, tagged with their index so the caller can put them back in order.

    executor = make_executor("processes", workers=4)
    for index, outcome in executor.map(run_one, items):
        ...   # outcome is run_one(items[index]), or a TaskError if it raised

``backend="local"`` runs every item in this process (no pickling, the debugger works);
``"processes"`` a pool of worker processes on this machine. A backend that spreads the items over
a cluster plugs in as one more :class:`Executor`. Whatever the backend, ``fn`` and the items must be
picklable (a module-level function and plain data), and a caller that needs results independent of
the backend and the worker count orders them by index before it combines them: items finish in any
order.
"""

from __future__ import annotations

import concurrent.futures as cf
import multiprocessing
import os
import signal
import traceback
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from typing import Any, Protocol

from sotif.errors import InputError

BACKENDS = ("local", "processes")
# Items queued per worker beyond the one it runs: enough that no worker waits for the driver, few
# enough that an interrupted run has little queued work to throw away.
QUEUED_PER_WORKER = 2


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

    def map(self, fn: Callable[[Any], Any], items: Iterable[Any]) -> Iterator[tuple[int, Any]]:
        """``(index, fn(item) or TaskError)`` for every item, in the order they finish."""


def available_cores() -> int:
    """The CPUs this process may run on (its affinity, not the machine's count)."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def make_executor(backend: str = "local", workers: int | None = None) -> Executor:
    """An executor of ``backend``; ``workers`` is the pool size of ``processes`` (default: every
    available core) and must be 1 or left out for ``local``."""
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int) or workers < 1):
        raise InputError(f"workers must be a whole number >= 1, got {workers!r}")
    if backend == "local":
        if workers not in (None, 1):
            raise InputError(f"the local backend runs in this process: workers must be 1, got {workers}")
        return LocalExecutor()
    if backend == "processes":
        return ProcessExecutor(workers or available_cores())
    raise InputError(f"unknown backend {backend!r} (expected one of {', '.join(BACKENDS)})")


def _call(fn: Callable[[Any], Any], index: int, item: Any) -> tuple[int, Any]:
    try:
        return index, fn(item)
    except Exception as exc:  # noqa: BLE001 - an item's failure is its result; the other items go on
        return index, TaskError(type(exc).__name__, str(exc), traceback.format_exc())


class LocalExecutor:
    backend = "local"
    workers = 1

    def map(self, fn, items):
        for index, item in enumerate(items):
            yield _call(fn, index, item)


def _ignore_interrupt() -> None:
    # Ctrl-C reaches the whole process group; the driver alone handles it (it stops the pool), so
    # the workers do not each print a traceback.
    signal.signal(signal.SIGINT, signal.SIG_IGN)


class ProcessExecutor:
    """A pool of ``workers`` processes forked from a fork server that has imported ``fn``'s module:
    a worker starts without re-importing the stack (seconds on a busy machine) and without the
    driver's threads (a progress bar's monitor, BLAS pools), which a plain fork would copy in
    whatever state they were."""

    backend = "processes"

    def __init__(self, workers: int):
        self.workers = workers

    def map(self, fn, items):
        context = multiprocessing.get_context("forkserver")
        context.set_forkserver_preload([fn.__module__])   # takes effect when the server starts
        pending: dict[cf.Future, int] = {}
        todo = iter(enumerate(items))
        pool = cf.ProcessPoolExecutor(self.workers, mp_context=context, initializer=_ignore_interrupt)
        try:
            while True:
                while len(pending) < self.workers * (1 + QUEUED_PER_WORKER):
                    nxt = next(todo, None)
                    if nxt is None:
                        break
                    pending[pool.submit(_call, fn, *nxt)] = nxt[0]
                if not pending:
                    break
                done, _ = cf.wait(pending, return_when=cf.FIRST_COMPLETED)
                for future in sorted(done, key=pending.__getitem__):
                    del pending[future]
                    yield future.result()
        finally:
            pool.shutdown(wait=True, cancel_futures=True)

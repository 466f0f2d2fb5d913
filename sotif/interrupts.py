"""Ctrl-C and SIGTERM as exceptions where a command is, and never lost.

Python raises a signal handler's exception wherever the main thread happens to be. When that is a
``__del__`` method or a weakref callback (a zip file or a progress bar being collected), Python
prints "Exception ignored in ..." and goes on: the interrupt is gone and the run finishes as if
nobody had asked it to stop. So the handlers also remember the signal, and the loops over units of
work (frames, shards, sweep runs) call :func:`raise_if_interrupted` between units, which raises it
again. A command therefore always ends at the first unit boundary after the signal, with the
finished units kept (shards and runs on disk) and its exit status saying it was stopped.
"""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Iterator

_received: list[int] = []


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised where the command is, as Ctrl-C is: ``finally`` blocks run, so a pool's
    workers are stopped, partial outputs removed and the finished shards or runs stay on disk."""


def _interrupt_for(signum: int) -> KeyboardInterrupt:
    return Terminated() if signum == signal.SIGTERM else KeyboardInterrupt()


def _handler(signum: int, frame) -> None:
    _received.append(signum)
    raise _interrupt_for(signum)


def raise_if_interrupted() -> None:
    """Raise the interrupt of a signal received since :func:`signals_as_interrupts` began, if any:
    a no-op unless the exception its handler raised was swallowed where it arrived."""
    if _received:
        raise _interrupt_for(_received[-1])


@contextlib.contextmanager
def signals_as_interrupts() -> Iterator[None]:
    """SIGINT raises :class:`KeyboardInterrupt` and SIGTERM :class:`Terminated`, both remembered
    for :func:`raise_if_interrupted`, until the block ends. Signals reach the main thread only: a
    command run from another thread keeps its caller's handling."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    _received.clear()
    previous = {s: signal.signal(s, _handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
        _received.clear()

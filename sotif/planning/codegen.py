"""CasADi functions compiled to machine code: C generated from the SX graph, built by the system C
compiler into a shared library cached on disk, loaded with ``casadi.external``.

CasADi's SX virtual machine interprets the MPC's residual Jacobian (~100k instructions) in about
0.19 ms; the same instructions compiled run in about 0.05 ms. The generated C performs the same
IEEE double operations, in the same order and through the same libm, as the virtual machine, so
with floating-point contraction off (``-ffp-contract=off``, no ``-ffast-math``) the two agree
bitwise. :meth:`Compiled.poll` checks that on a probe before a library is used, so a plan never
depends on whether, or from which step on, compiled code served it.

Compiling is slow (10-40 s per object count at -O1, which runs as fast as -O2 here and compiles in
two thirds of its time), and even generating the C costs more than building the functions, so a
planning step never waits for either. A missing library is built by a detached child process, at
most one at a time on the machine (a lock file in the cache): it rebuilds the functions from a
recipe, generates their C and compiles it, while the interpreted functions serve; the planner polls
for the library between steps, and the next run on the machine finds it built. Only
:meth:`Compiled.poll` with ``wait`` (the benchmark, the tests) blocks until it is built. The child
writes to a temporary file and renames it, so no process ever loads a half-written library; a
library that does not load, or does not reproduce the interpreted functions, is removed and built
again; a failed build is recorded next to it (``KEY.failed``) and not retried: delete the cache
folder to retry. A build keeps the :data:`KEEP` newest libraries.

No compiler (``$CC``, else ``cc``, not found) or ``SOTIF_MPC_COMPILE=off``: the interpreted
functions serve throughout.
"""

from __future__ import annotations

import hashlib
import importlib
import logging
import os
import pickle
import shlex
import shutil
import subprocess
import sys
import time
import traceback
from collections.abc import Sequence
from pathlib import Path

import casadi as ca
import numpy as np

try:
    import fcntl  # the build lock: POSIX; elsewhere the functions stay interpreted
except ImportError:
    fcntl = None

from sotif.cache import cache_dir
from sotif.errors import InputError

log = logging.getLogger(__name__)

MODE_ENV = "SOTIF_MPC_COMPILE"
MODES = ("auto", "off")
FLAGS = ("-O1", "-fPIC", "-shared", "-ffp-contract=off")
LIBS = ("-lm",)
POLL_S = 0.5          # between looks at the cache while a library is being built
KEEP = 64             # libraries kept in the cache (~1 MB each); a build removes the oldest beyond
_LOCK = "compile.lock"
_PACKAGE_ROOT = str(Path(__file__).resolve().parents[2])

# (module, function, arguments): the function returns the CasADi functions of a library.
Recipe = tuple[str, str, tuple]


def mode() -> str:
    value = os.environ.get(MODE_ENV, "auto").strip().lower() or "auto"
    if value not in MODES:
        raise InputError(f"{MODE_ENV} must be one of {', '.join(MODES)}, got {value!r}")
    return value


def compiler() -> tuple[str, ...] | None:
    """The C compiler command (``$CC``, else ``cc``), or None where it is not found (or there is no
    ``fcntl`` for the build lock: not POSIX)."""
    command = shlex.split(os.environ.get("CC", "cc"))
    if not command or fcntl is None:
        return None
    found = shutil.which(command[0])
    return None if found is None else (found, *command[1:])


def folder() -> Path:
    return cache_dir("mpc")


def setting() -> tuple:
    """What decides whether and where functions are compiled (part of a process-wide memo's key)."""
    return mode(), compiler(), str(folder())


class Library:
    """One shared library in the cache, holding the functions ``names``. Its file name is a digest
    of ``fingerprint`` (the caller's: everything the functions' C depends on), CasADi's version and
    the compiler command, so that finding it needs no code generation."""

    def __init__(self, names: Sequence[str], fingerprint: str, command: Sequence[str]):
        self.names = tuple(names)
        self.command = (*command, *FLAGS)
        digest = hashlib.sha256("\0".join([fingerprint, ca.__version__, *self.command, *LIBS]).encode())
        self.key = digest.hexdigest()[:32]
        self.path = folder() / f"{self.key}.so"
        self.failed = self.path.with_suffix(".failed")
        self._child: subprocess.Popen | None = None

    def load(self) -> dict[str, ca.Function] | None:
        """The compiled functions, None if the library is not built; one that does not load (a
        corrupt file) is removed, to be built again."""
        if not self.path.is_file():
            return None
        try:
            return {name: ca.external(name, str(self.path)) for name in self.names}
        except RuntimeError as exc:
            log.debug("removing %s, which does not load: %s", self.path, str(exc).splitlines()[0])
            self.path.unlink(missing_ok=True)
            return None

    def build(self, recipe: Recipe, wait: bool) -> bool:
        """Start the child that compiles the library from ``recipe`` (``wait``: and wait for it).

        Returns False, without waiting, where another build holds the machine's lock.
        """
        root = self.path.parent
        root.mkdir(parents=True, exist_ok=True)
        lock = os.open(root / _LOCK, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            try:
                fcntl.flock(lock, fcntl.LOCK_EX | (0 if wait else fcntl.LOCK_NB))
            except BlockingIOError:
                return False
            if self.path.is_file() or self.failed.is_file():
                return True   # built (or failed) by another process while this one looked
            env = dict(os.environ, PYTHONPATH=os.pathsep.join(
                filter(None, [_PACKAGE_ROOT, os.environ.get("PYTHONPATH")])))
            # The child inherits the lock (the same open file), which holds until it exits. The
            # recipe goes through its stdin, never through a file another process could replace.
            child = subprocess.Popen(
                [sys.executable, "-c", "import sys; from sotif.planning.codegen import main; main(sys.argv[1:])",
                 str(self.path), *self.command],
                pass_fds=(lock,), start_new_session=True, env=env,
                stdin=subprocess.PIPE, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            with child.stdin:
                child.stdin.write(pickle.dumps(recipe))
            log.debug("building %s (%s) in process %d", self.path, " ".join(self.names), child.pid)
            self._child = child   # kept, so that it is reaped rather than dropped while it runs
            if wait:
                child.wait()
            return True
        finally:
            os.close(lock)


def main(argv: Sequence[str]) -> None:
    """The build child: rebuild the functions from the recipe its parent pickled into its stdin,
    generate their C, compile it into a temporary file, and rename that to ``LIBRARY``. Any error
    but a signal is recorded in ``KEY.failed`` (so that no process starts the same failing build
    again)."""
    library, *command = argv
    target = Path(library)
    partial = target.with_name(f".{target.stem}.{os.getpid()}.so")
    source = partial.with_suffix(".c")
    try:
        os.nice(10)   # a cache build: the planners' own work comes first
        module, name, args = pickle.loads(sys.stdin.buffer.read())
        generator = ca.CodeGenerator(f"sotif_{target.stem}.c", {"with_header": False})
        for fn in getattr(importlib.import_module(module), name)(*args):
            generator.add(fn)
        source.write_text(generator.dump())
        done = subprocess.run([*command, "-o", str(partial), str(source), *LIBS], capture_output=True, text=True)
        if done.returncode == 0:
            os.replace(partial, target)
            prune(target.parent)
        elif done.returncode > 0:   # a compiler error; a signal (OOM killer, shutdown) is retried
            target.with_suffix(".failed").write_text(f"{shlex.join(done.args)}\n{done.stderr[-4000:]}")
    except Exception:  # noqa: BLE001 - whatever stops the build is recorded where the planner looks
        target.with_suffix(".failed").write_text(traceback.format_exc())
    finally:
        for path in (partial, source):
            path.unlink(missing_ok=True)


def prune(root: Path, keep: int = KEEP) -> None:
    """Remove all but the ``keep`` newest libraries in ``root``: every edit of the modules the
    functions are built from gives new names, and the old ones are never found again. (A process
    that has one loaded keeps it: the file goes, its mapping stays.)"""
    libraries = sorted(root.glob("*.so"), key=lambda p: p.stat().st_mtime_ns, reverse=True)
    for old in libraries[keep:]:
        old.unlink(missing_ok=True)


class Compiled:
    """The compiled twins of ``functions`` (interpreted CasADi functions), once they are built and
    reproduce ``functions`` bitwise at ``probe`` (one argument list for every function). ``recipe``
    rebuilds ``functions`` in the build child, so that generating their C (which costs more than
    building them) never holds up the process that plans."""

    def __init__(self, functions: Sequence[ca.Function], fingerprint: str, probe: Sequence[np.ndarray],
                 recipe: Recipe):
        self.interpreted = tuple(functions)
        self.fingerprint, self.recipe = fingerprint, recipe
        self.probe = [np.asarray(a, float) for a in probe]
        command = compiler() if mode() == "auto" else None
        self.library = None if command is None else Library([f.name() for f in functions], fingerprint, command)
        self.why = (f"{MODE_ENV}=off" if mode() == "off" else "no C compiler") if command is None else "not built yet"
        self.functions: dict[str, ca.Function] | None = None
        self._next_poll = 0.0
        self._rebuilt = False
        if self.library is None:
            log.debug("MPC functions %s interpreted: %s", ", ".join(f.name() for f in functions), self.why)

    @property
    def code(self) -> str:
        return "compiled" if self.functions is not None else "interpreted"

    def poll(self, wait: bool = False) -> dict[str, ca.Function] | None:
        """The compiled functions if they are ready; otherwise starts (``wait``: and finishes)
        building them. Without ``wait`` it looks at the cache at most every :data:`POLL_S`."""
        if self.functions is not None or self.library is None:
            return self.functions
        now = time.monotonic()
        if not wait and now < self._next_poll:
            return None
        self._next_poll = now + POLL_S
        try:
            return self._look(wait)
        except OSError as exc:   # a cache folder that cannot be written (read-only home, disk full)
            return self._give_up(f"the cache: {exc}")

    def _look(self, wait: bool) -> dict[str, ca.Function] | None:
        library = self.library
        # At most: load a damaged or stale file, build, load, rebuild, load.
        for _ in range(3):
            if library.failed.is_file():
                return self._give_up(f"the build failed ({library.failed})")
            loaded = library.load()
            if loaded is not None:
                if self._reproduces(loaded):
                    self.functions = loaded
                    log.debug("MPC functions %s compiled (%s)", ", ".join(loaded), library.path)
                    return loaded
                if self._rebuilt:
                    return self._give_up(f"{library.path} differs from the interpreted functions")
                # Stale (built from other code under the same fingerprint) or damaged: once more,
                # after closing it (the loader would hand back an open library of that path).
                loaded = None
                log.debug("rebuilding %s: it differs from the interpreted functions", library.path)
                library.path.unlink(missing_ok=True)
                self._rebuilt = True
            if not library.build(self.recipe, wait) or not wait:
                return None
        return self._give_up(f"{library.path} was not built")

    def _reproduces(self, compiled: dict[str, ca.Function]) -> bool:
        probe = [ca.DM(a) for a in self.probe]
        for fn in self.interpreted:
            try:
                got = compiled[fn.name()].call(probe)
            except RuntimeError:   # other argument sizes: built for another problem
                return False
            want = fn.call(probe)
            if not all(np.array_equal(np.asarray(a), np.asarray(b), equal_nan=True) for a, b in zip(want, got)):
                return False
        return True

    def _give_up(self, why: str) -> None:
        log.debug("MPC functions interpreted: %s", why)
        self.why, self.library = why, None
        return None

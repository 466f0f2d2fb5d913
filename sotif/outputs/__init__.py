"""What every command writes with: its output folder, JSON of numpy values, and documents
(:mod:`sotif.outputs.document`: the reports and the model card)."""

from __future__ import annotations

import contextlib
import fcntl
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from sotif.errors import InputError

LOCK_FILE = ".sotif.lock"
PARTIAL_SUFFIX = ".partial"

# Inside a command (command_scope): the output folders this process holds the lock of (resolved
# path -> open lock file), so a second command writing into one of them refuses instead of
# interleaving. None outside a command: a library caller manages its own folders.
_held: dict[Path, Any] | None = None


def prepare_out_dir(out: str | Path, *, what: str = "output", require_empty: bool = False) -> Path:
    """Create the folder ``out`` (and its parents) for a command's results and take its lock; a
    path that cannot be one — a file, an unwritable place, a non-empty folder where
    ``require_empty``, a folder another command is writing into — is the user's input at fault.
    ``what`` names the folder in the message (``output``, ``work``)."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise InputError(f"{what} path exists and is not a folder", source=str(out))
    if require_empty and out.is_dir() and any(p.name != LOCK_FILE for p in out.iterdir()):
        raise InputError(f"{what} folder is not empty; choose a new one", source=str(out))
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"cannot create {what} folder ({exc.strerror})", source=str(out)) from None
    lock_out_dir(out, what)
    return out


@contextlib.contextmanager
def command_scope() -> Iterator[None]:
    """One command: every folder :func:`prepare_out_dir` hands out is locked until the block ends."""
    global _held
    _held = {}
    try:
        yield
    finally:
        held, _held = _held, None
        for handle in held.values():
            handle.close()


def lock_out_dir(out: Path, what: str = "output") -> None:
    """Within a command, hold ``out``'s lock file until it ends (the kernel drops it if the process dies)."""
    key = out.resolve()
    if _held is None or key in _held:
        return
    try:
        handle = open(out / LOCK_FILE, "a+")
    except OSError as exc:
        raise InputError(f"cannot write into the {what} folder ({exc.strerror})", source=str(out)) from None
    try:
        fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        handle.seek(0)
        holder = handle.read().strip() or "?"
        handle.close()
        raise InputError(f"another sotif command (pid {holder}) is writing into this {what} folder; wait for it "
                         "or choose another", source=str(out)) from None
    try:
        handle.seek(0)
        handle.truncate()
        handle.write(f"{os.getpid()}\n")
        handle.flush()
    except OSError as exc:
        handle.close()
        raise InputError(f"cannot write into the {what} folder ({exc.strerror})", source=str(out)) from None
    _held[key] = handle


def partial_path(path: str | Path) -> Path:
    """Where ``path`` is written until it is complete (a killed run leaves its partial file here):
    ``detections.jsonl`` → ``detections.partial.jsonl``, the suffix kept for the tools that read it."""
    path = Path(path)
    return path.with_name(path.stem + PARTIAL_SUFFIX + path.suffix)


@contextlib.contextmanager
def atomic_output(path: str | Path) -> Iterator[Path]:
    """Write ``path`` as the file this yields, a temporary sibling; renamed into place when the block
    ends without an exception, removed when it raises. ``path`` itself is never seen half-written,
    and a command that fails leaves the previous one's ``path`` as it was. Interrupted (Ctrl-C, or
    killed) the partial file stays, for a reader that takes what was complete."""
    path = Path(path)
    partial = partial_path(path)
    try:
        yield partial
        if not partial.exists():
            return   # the block wrote nothing (e.g. a video of no frame): the previous file stays
        with open(partial, "rb+") as written:
            os.fsync(written.fileno())
        os.replace(partial, path)
    except OSError as exc:   # a full disk, a folder turned read-only: the place the user chose
        partial.unlink(missing_ok=True)
        raise InputError(f"cannot write the file ({exc.strerror or exc})",
                         source=str(exc.filename or path)) from None
    except Exception:
        partial.unlink(missing_ok=True)
        raise


def write_text_atomic(path: str | Path, text: str) -> Path:
    """``path.write_text(text)``, all or nothing (:func:`atomic_output`)."""
    with atomic_output(path) as partial:
        partial.write_text(text, encoding="utf-8")
    return Path(path)


def jsonable(value: Any) -> Any:
    """``json.dumps(..., default=jsonable)``: numpy arrays and scalars as the Python values they hold."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")

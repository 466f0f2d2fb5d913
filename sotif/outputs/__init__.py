"""What every command writes with: its output folder, JSON of numpy values, and documents
(:mod:`sotif.outputs.document`: the reports and the model card)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from sotif.errors import InputError


def prepare_out_dir(out: str | Path, *, what: str = "output", require_empty: bool = False) -> Path:
    """Create the folder ``out`` (and its parents) for a command's results; a path that cannot be
    one — a file, an unwritable place, or a non-empty folder where ``require_empty`` — is the user's
    input at fault. ``what`` names the folder in the message (``output``, ``work``)."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise InputError(f"{what} path exists and is not a folder", source=str(out))
    if require_empty and out.is_dir() and any(out.iterdir()):
        raise InputError(f"{what} folder is not empty; choose a new one", source=str(out))
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"cannot create {what} folder ({exc.strerror})", source=str(out)) from None
    return out


def jsonable(value: Any) -> Any:
    """``json.dumps(..., default=jsonable)``: numpy arrays and scalars as the Python values they hold."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")

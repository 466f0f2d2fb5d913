"""Reading the text and JSON files a user hands sotif: one reader, so that every way a file can be bad
(missing, unreadable, not UTF-8, not JSON, nested deeper than the parser's stack) is an
:class:`InputError` naming the file (and line), never a traceback."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from sotif.errors import InputError


def read_text(path: str | Path, what: str = "file") -> str:
    """The UTF-8 text in ``path``; ``what`` names the file's role in messages (``dataset yaml``)."""
    path = Path(path)
    try:
        return path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InputError(f"{what} not found", source=str(path)) from None
    except IsADirectoryError:
        raise InputError(f"{what} is a folder, not a file", source=str(path)) from None
    except UnicodeDecodeError as exc:
        raise InputError(f"{what} is not UTF-8 text (byte {exc.start})", source=str(path)) from None
    except OSError as exc:
        raise InputError(f"cannot read the {what} ({exc.strerror})", source=str(path)) from None


def read_json(path: str | Path, what: str = "JSON file") -> Any:
    """The JSON value in ``path``; ``what`` names the file's role in messages (``class map``)."""
    return parse_json(read_text(path, what), str(path), what)


def parse_json(text: str, source: str, what: str = "JSON", line: int | None = None) -> Any:
    """``json.loads(text)``; an error names ``source`` (and ``line`` of it, for JSONL)."""
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise InputError(f"{what} is not valid JSON ({exc.msg})", source=source,
                         line=exc.lineno if line is None else line) from None
    except RecursionError:
        raise InputError(f"{what} is nested too deeply to read", source=source, line=line) from None

"""The hardening battery's builders of crafted inputs and its one check (:func:`refuses`).

Every case runs one subcommand on bad input and holds it to the rule of README "Exit status":
the documented code, exactly one line on stderr that names the input at fault, no traceback,
and every file of the previous good output in ``--out`` byte for byte as it was. A module of its
own (not conftest) so that test files import it by a name no other test folder uses.
"""

from __future__ import annotations

import hashlib
import sys
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))   # tests/onnx_models.py
from onnx_models import constant_head_model, ultralytics_head

from sotif.cli import main

CLASSES = ("car", "person", "traffic_cone")
NAMES = "{0: 'car', 1: 'person', 2: 'traffic_cone'}"
HEAD = ultralytics_head(np.array([[32.0, 32.0, 20.0, 10.0], [10, 10, 8, 8]]),
                        np.array([[0.1, 0.9, 0.3], [0.6, 0.1, 0.55]]))


def model(path: Path, *, metadata: dict | None = None, head: np.ndarray = HEAD, imgsz=64, **kwargs) -> Path:
    return constant_head_model(path, head, imgsz=imgsz, metadata={"names": NAMES} if metadata is None else metadata,
                               **kwargs)


def image(path: Path, width: int = 96, height: int = 64, seed: int = 0) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    pixels = np.random.default_rng(seed).integers(0, 255, (height, width, 3), dtype=np.uint8)
    ok, encoded = cv2.imencode(path.suffix, pixels)   # not cv2.imwrite: a name that is not UTF-8 crashes it
    assert ok
    path.write_bytes(encoded.tobytes())
    return path


def dataset(root: Path) -> Path:
    """A PeSOTIF-style folder: images/ + labels/ (class cx cy w h key), classes.txt."""
    for k in range(2):
        image(root / "images" / "Env" / "Rain" / "Natural" / f"{k}.png", 96, 64, seed=k)
        label = root / "labels" / "Env" / "Rain" / "Natural" / f"{k}.txt"
        label.parent.mkdir(parents=True, exist_ok=True)
        label.write_text("1 0.333 0.5 0.2 0.16 1\n0 0.1 0.15 0.08 0.12 0\n")
    (root / "classes.txt").write_text("\n".join(CLASSES) + "\n")
    return root


def snapshot(folder: Path | None) -> dict[str, str]:
    """Digest of every file under ``folder`` but the lock file (held, not output)."""
    if folder is None or not folder.is_dir():
        return {}
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file() and p.name != ".sotif.lock"}


def refuses(capsys, argv: Sequence[str], naming: str, *, out: Path | None = None, code: int = 2) -> str:
    """Run ``sotif argv``: it must exit ``code`` with one stderr line naming ``naming``, leaving
    every file already in ``out`` as it was. Returns that line."""
    before = snapshot(out)
    capsys.readouterr()
    try:
        rc = main([str(a) for a in argv])
    except SystemExit as exc:   # argparse's usage errors: what the process would exit with
        rc = exc.code
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.strip()]
    assert "Traceback" not in err
    assert rc == code, f"exit {rc}, stderr: {err}"
    assert len(lines) == 1, f"expected one stderr line, got: {err}"
    assert naming in lines[0], f"{naming!r} not named in {lines[0]!r}"
    assert snapshot(out) == before, "a failing command changed the previous good output"
    return lines[0]



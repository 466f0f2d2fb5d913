"""Crafted inputs of the hardening battery, built by the tests themselves (no file is shipped):
the good inputs each bad case starts from (see hardening_helpers for the builders)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from hardening_helpers import CLASSES, dataset, image, model

from sotif.cli import main


@pytest.fixture(scope="session")
def corpus(tmp_path_factory) -> dict[str, Path]:
    """The good inputs each bad case starts from, and the output of a good run of each command."""
    root = tmp_path_factory.mktemp("corpus")
    files = {"model": model(root / "m.onnx"), "images": root / "imgs", "dataset": dataset(root / "ds")}
    image(files["images"] / "a.png")
    image(files["images"] / "b.jpg", seed=1)
    files["detect_out"] = root / "detect_out"
    assert main(["detect", "--models", str(files["model"]), "--source", str(files["images"]),
                 "--out", str(files["detect_out"]), "--quiet"]) == 0
    files["eval_out"] = root / "eval_out"
    assert main(["evaluate", "pesotif", "--models", str(files["model"]), "--dataset", str(files["dataset"]),
                 "--out", str(files["eval_out"]), "--quiet"]) == 0
    files["detections"] = files["eval_out"] / "detections.jsonl"
    manifest = {"format": "sotif-ensemble/1", "classes": list(CLASSES), "members": [{"onnx": "m.onnx"}]}
    files["manifest"] = root / "ensemble.json"
    files["manifest"].write_text(json.dumps(manifest))
    return files


@pytest.fixture
def previous(corpus, tmp_path):
    """A copy of a good run's output folder, to run a failing command into."""
    def copy(name: str) -> Path:
        return Path(shutil.copytree(corpus[name], tmp_path / name))
    return copy

"""Fixtures of the YOLO tests: one tiny ultralytics ensemble trained once per session."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from yolo_builders import requires_ultralytics, write_dataset, write_model


@pytest.fixture(scope="session", autouse=True)
def _sotif_cache(tmp_path_factory):
    """ultralytics' settings and font go to a throwaway folder, never the user's home."""
    os.environ.setdefault("SOTIF_CACHE_DIR", str(tmp_path_factory.mktemp("sotif-cache")))


@pytest.fixture(scope="session")
def tiny_data(tmp_path_factory) -> Path:
    return write_dataset(tmp_path_factory.mktemp("tiny-data"))


@pytest.fixture(scope="session")
def tiny_model(tmp_path_factory) -> Path:
    return write_model(tmp_path_factory.mktemp("tiny-model") / "tiny.yaml")


@pytest.fixture(scope="session")
def tiny_ensemble(tmp_path_factory, tiny_data, tiny_model, _sotif_cache) -> Path:
    """Two members, one epoch each at 64 px, through the CLI; returns the ensemble folder."""
    if requires_ultralytics.args[0]:
        pytest.skip(requires_ultralytics.kwargs["reason"])
    from sotif.cli import main

    out = tmp_path_factory.mktemp("tiny-ensemble")
    rc = main(["ensemble", "train", "--model", str(tiny_model), "--data", str(tiny_data), "--out", str(out),
               "--members", "2", "--seed", "7", "--epochs", "1", "--imgsz", "64", "--batch", "4"])
    assert rc == 0
    return out

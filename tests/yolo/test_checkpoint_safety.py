"""Checkpoints are inspected without unpickling; loading needs --trust-checkpoint; damage is exit 2."""

from __future__ import annotations

import os
import pickle
import sys
import types
import zipfile

import pytest

from sotif.cli import main
from sotif.errors import InputError
from sotif.training.checkpoint import inspect_checkpoint, require_trust


class _Trap:
    """Unpickling this creates a folder: proof that code in a pickle ran."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (os.mkdir, (self.marker,))


@pytest.fixture
def fake_yolov5_module(monkeypatch):
    """A stand-in ``models.yolo.Model`` so the pickle references what a YOLOv5 checkpoint does."""
    models, yolo = types.ModuleType("models"), types.ModuleType("models.yolo")

    class Model:
        pass

    Model.__module__, Model.__qualname__ = "models.yolo", "Model"
    yolo.Model = Model
    models.yolo = yolo
    monkeypatch.setitem(sys.modules, "models", models)
    monkeypatch.setitem(sys.modules, "models.yolo", yolo)
    return Model


def write_checkpoint(path, payload) -> bytes:
    data = pickle.dumps(payload, protocol=2)
    with zipfile.ZipFile(path, "w", zipfile.ZIP_STORED) as z:  # torch.save stores, it does not deflate
        z.writestr("archive/data.pkl", data)
        z.writestr("archive/version", "3\n")
    return data


@pytest.fixture
def trap_checkpoint(tmp_path, fake_yolov5_module):
    marker = tmp_path / "code-ran"
    path = tmp_path / "evil.pt"
    write_checkpoint(path, {"model": fake_yolov5_module(), "epoch": _Trap(marker)})
    return path, marker


def test_inspection_names_the_framework_and_classes_without_running_code(trap_checkpoint):
    path, marker = trap_checkpoint
    info = inspect_checkpoint(path)
    assert info.framework == "yolov5"
    assert info.classes[0] == "models.yolo.Model"
    assert "posix.mkdir" in info.classes or "nt.mkdir" in info.classes
    assert not marker.exists()


@pytest.mark.parametrize("command", [["ensemble", "export"],
                                     ["ensemble", "train", "--data", "x.yaml", "--out", "o", "--model"]])
def test_cli_refuses_an_untrusted_pickle(trap_checkpoint, tmp_path, capsys, command, monkeypatch):
    monkeypatch.chdir(tmp_path)
    path, marker = trap_checkpoint
    assert main(command + [str(path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "refusing to load" in err and "--trust-checkpoint" in err
    assert "models.yolo.Model" in err and str(path) in err
    assert not marker.exists()
    assert not (tmp_path / "evil.onnx").exists() and not (tmp_path / "o").exists()


def test_require_trust_passes_only_with_the_flag(trap_checkpoint):
    info = inspect_checkpoint(trap_checkpoint[0])
    require_trust(info, True)
    with pytest.raises(InputError, match="refusing"):
        require_trust(info, False)


def test_truncated_checkpoint_is_bad_input(trap_checkpoint, tmp_path, capsys):
    whole = trap_checkpoint[0].read_bytes()
    cut = tmp_path / "cut.pt"
    cut.write_bytes(whole[: len(whole) // 2])
    assert main(["ensemble", "export", str(cut), "--trust-checkpoint"]) == 2
    assert f"{cut}: corrupt or truncated checkpoint" in capsys.readouterr().err


def test_corrupt_checkpoint_fails_its_checksum(tmp_path, fake_yolov5_module, capsys):
    path = tmp_path / "flipped.pt"
    data = write_checkpoint(path, {"model": fake_yolov5_module(), "note": "x" * 200})
    raw = bytearray(path.read_bytes())
    at = raw.find(data) + len(data) // 2
    raw[at] ^= 0xFF
    path.write_bytes(bytes(raw))
    assert main(["ensemble", "export", str(path), "--trust-checkpoint"]) == 2
    assert "archive/data.pkl fails its checksum" in capsys.readouterr().err


@pytest.mark.parametrize("content, message", [
    (b"just some text", "not a readable zip archive"),
    (None, "holds no data.pkl"),
    ({"model": {"weights": [1, 2]}}, "not a YOLOv5 or ultralytics detection checkpoint"),
])
def test_files_that_are_not_yolo_checkpoints(tmp_path, content, message):
    path = tmp_path / "x.pt"
    if isinstance(content, bytes):
        path.write_bytes(content)
    elif content is None:
        with zipfile.ZipFile(path, "w") as z:
            z.writestr("readme.txt", "hello")
    else:
        write_checkpoint(path, content)
    with pytest.raises(InputError, match=message):
        inspect_checkpoint(path)


def test_missing_checkpoint(tmp_path, capsys):
    assert main(["ensemble", "export", str(tmp_path / "none.pt")]) == 2
    assert "checkpoint not found" in capsys.readouterr().err

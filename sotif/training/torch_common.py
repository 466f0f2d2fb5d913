"""What the two PyTorch YOLO backends share: an offline ultralytics, trusted loading, the raw head.

Imported only by :mod:`yolov5_torch` and :mod:`ultralytics_torch`, which the CLI imports lazily, so
``import sotif`` never pulls in torch.
"""

from __future__ import annotations

import os
import pickle
import shutil
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sotif.cache import cache_dir
from sotif.errors import InputError
from sotif.training.checkpoint import CheckpointInfo, require_trust


def prepare_offline_ultralytics() -> None:
    """Make ``import ultralytics`` (also done by the yolov5 tree) work without network access.

    Must run before ultralytics is first imported: it reads these variables at import time. The
    settings file goes into a sotif-owned folder instead of the user's home, and that folder gets
    an ``Arial.ttf`` (matplotlib's DejaVu Sans under that name) because ultralytics' font check
    downloads one when it finds none.
    """
    os.environ["YOLO_OFFLINE"] = "1"
    os.environ.setdefault("YOLO_VERBOSE", "False")
    config = Path(os.environ.setdefault("YOLO_CONFIG_DIR", str(cache_dir("ultralytics"))))
    font = config / "Arial.ttf"
    if not font.exists():
        import matplotlib

        config.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(Path(matplotlib.get_data_path()) / "fonts" / "ttf" / "DejaVuSans.ttf", font)


def import_ultralytics():
    """``ultralytics``, offline, with PIL left as it was.

    Importing ultralytics replaces ``PIL.Image.open`` process-wide by a wrapper that, on a file PIL
    cannot identify, tries to pip-install an image plugin; sotif's readers rely on PIL's own error
    for a corrupt image, so the original is put back.
    """
    prepare_offline_ultralytics()
    import_torch()
    from PIL import Image

    pil_open = Image.open
    try:
        import ultralytics
    except ImportError as exc:
        raise InputError(f"ultralytics is not installed ({exc}); install sotif[ultralytics]") from None
    finally:
        Image.open = pil_open
    return ultralytics


def import_torch():
    """torch (it sizes its thread pool from OMP_NUM_THREADS), or an InputError saying what to install."""
    try:
        import torch
    except ImportError:
        raise InputError("PyTorch is not installed: install sotif[ultralytics] or sotif[yolov5]") from None
    return torch


def load_trusted(info: CheckpointInfo, trusted: bool, pickle_module: Any = pickle) -> dict:
    """Unpickle a checkpoint the caller has explicitly trusted; damage becomes an InputError."""
    require_trust(info, trusted)
    torch = import_torch()
    try:
        ckpt = torch.load(info.path, map_location="cpu", weights_only=False, pickle_module=pickle_module)
    except (RuntimeError, EOFError, pickle.UnpicklingError, zipfile.BadZipFile, AttributeError,
            ModuleNotFoundError, ImportError) as exc:
        raise InputError(f"cannot load checkpoint ({exc.__class__.__name__}: {exc})", source=str(info.path)) from None
    if not isinstance(ckpt, dict) or (ckpt.get("ema") is None and ckpt.get("model") is None):
        raise InputError("checkpoint holds no model (expected a dict with 'model' or 'ema')", source=str(info.path))
    return ckpt


def checkpoint_model(ckpt: dict):
    """The network a training checkpoint carries: the EMA weights when present, as the frameworks do."""
    model = ckpt.get("ema") or ckpt["model"]
    return model.float().eval()


def class_names(names: Any, count: int) -> dict[int, str]:
    """``{index: name}`` from a framework's list or dict; numbered names where it has none."""
    if isinstance(names, dict):
        out = {int(k): str(v) for k, v in names.items()}
    elif isinstance(names, (list, tuple)):
        out = dict(enumerate(map(str, names)))
    else:
        out = {}
    return {i: out.get(i, f"class{i}") for i in range(count)}


@dataclass
class LoadedModel:
    """A detection network in eval mode with what the ONNX metadata needs."""

    module: Any               # torch.nn.Module returning the framework's raw inference tensor
    names: dict[int, str]
    stride: int
    layout: str               # "ultralytics" (B, 4+C, N) or "yolov5" (B, N, 5+C)
    framework: str
    source: str


def raw_output(torch):
    """A module wrapper keeping only the decoded dense tensor of a YOLO model's eval output.

    Both frameworks return ``(decoded, raw feature maps)`` in eval mode; the decoded tensor is the
    one every detect pipeline feeds to NMS, with each class probability kept.
    """

    class RawOutput(torch.nn.Module):
        def __init__(self, model):
            super().__init__()
            self.model = model

        def forward(self, images):
            out = self.model(images)
            return out[0] if isinstance(out, (tuple, list)) else out

    return RawOutput

"""Ultralytics YOLO (YOLOv5u, v8, 11, ...) in PyTorch: load a checkpoint, train with its trainer.

The raw inference output, ``(B, 4 + C, N)``, is the Detect head in eval mode: box centre and size in
input pixels, then the C class probabilities (sigmoid-ed; there is no objectness). End-to-end
(NMS-free) heads are switched to their one-to-many branch, the dense output with every candidate.
"""

from __future__ import annotations

import shutil
from collections.abc import Callable
from pathlib import Path

from sotif.errors import InputError
from sotif.training.checkpoint import CheckpointInfo, inspect_checkpoint, require_trust
from sotif.training.torch_common import (
    LoadedModel,
    checkpoint_model,
    class_names,
    import_ultralytics,
    load_trusted,
)

LAYOUT = "ultralytics"
RECIPE = "ultralytics trainer defaults; amp and plots off"


def _dense_detect_head(model, source: str):
    from ultralytics.nn.modules.head import OBB, Detect, Pose, Segment

    head = model.model[-1]
    if not isinstance(head, Detect) or isinstance(head, (Segment, Pose, OBB)):
        raise InputError(f"not a detection model (its head is {type(head).__name__})", source=source)
    if getattr(head, "one2one_cv2", None) is not None and head.cv2 is not None:
        head.end2end = False  # the one-to-many branch keeps every candidate and its class vector
    return head


def load(info: CheckpointInfo, trusted: bool) -> LoadedModel:
    """The checkpoint as ultralytics predicts with it: EMA weights, fused, eval mode."""
    import_ultralytics()
    model = checkpoint_model(load_trusted(info, trusted))
    head = _dense_detect_head(model, str(info.path))
    model = model.fuse(verbose=False).eval() if hasattr(model, "fuse") else model
    names = class_names(getattr(model, "names", None), int(head.nc))
    return LoadedModel(model, names, int(model.stride.max()), LAYOUT, "ultralytics", str(info.path))


def train(*, start: Path, trusted: bool, data_yaml: Path, out: Path,
          seed: int, epochs: int, imgsz: int, batch: int, progress: Callable[[str], None]) -> dict:
    """Train one member with the ultralytics trainer (its default recipe); writes ``out``, returns stats.

    ``start`` is a model ``.yaml`` (from scratch) or a checkpoint (fine-tune; trust-checked here, since
    the trainer unpickles it). AMP and plots are off: both would fetch files on first use.
    """
    ultralytics = import_ultralytics()
    if start.suffix.lower() == ".pt":
        require_trust(inspect_checkpoint(start), trusted)
    try:
        model = ultralytics.YOLO(str(start), task="detect")
    except (FileNotFoundError, KeyError, TypeError, ValueError, AttributeError) as exc:
        raise InputError(f"cannot build an ultralytics model ({exc.__class__.__name__}: {exc})",
                         source=str(start)) from None

    def report(trainer) -> None:
        losses = "  ".join(f"{k.split('/')[-1]} {float(v):.4f}"
                           for k, v in trainer.label_loss_items(trainer.tloss, prefix="train").items())
        progress(f"epoch {trainer.epoch + 1}/{trainer.epochs}  {losses}")

    model.add_callback("on_train_epoch_end", report)
    run_dir = out.with_suffix(".run")
    model.train(data=str(data_yaml), epochs=epochs, imgsz=imgsz, batch=batch, seed=seed, deterministic=True,
                workers=0, amp=False, plots=False, project=str(run_dir.parent), name=run_dir.name,
                exist_ok=True, verbose=False)
    trainer = model.trainer
    shutil.copyfile(trainer.last, out)
    losses = trainer.label_loss_items(trainer.tloss, prefix="train")
    return {"train_images": len(trainer.train_loader.dataset),
            "final_loss": {k.split("/")[-1]: round(float(v), 5) for k, v in losses.items()}}

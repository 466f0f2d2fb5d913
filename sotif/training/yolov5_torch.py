"""Original YOLOv5 (the paper's family) in PyTorch: load, build, fine-tune with its own recipe.

Official checkpoints such as ``yolov5n.pt`` pickle classes of the YOLOv5 repository's top-level
``models``/``utils`` packages. The ``yolov5`` PyPI package ships that tree as ``yolov5.models`` /
``yolov5.utils``; the unpickler here maps the one onto the other instead of putting the tree on
``sys.path`` (which would shadow any other top-level ``utils`` and import every module twice).

The raw inference output, ``(B, N, 5 + C)``, is YOLOv5's Detect head in eval mode: box centre and
size in input pixels, objectness, then the C class probabilities, all already sigmoid-ed.
"""

from __future__ import annotations

import copy
import pickle
import time
import warnings
from collections.abc import Callable
from datetime import datetime
from pathlib import Path

import numpy as np

from sotif.errors import InputError
from sotif.training.checkpoint import CheckpointInfo, inspect_checkpoint
from sotif.training.torch_common import (
    LoadedModel,
    checkpoint_model,
    class_names,
    import_torch,
    import_ultralytics,
    load_trusted,
)

LAYOUT = "yolov5"
RECIPE = "YOLOv5 train.py loop: hyp.scratch-low.yaml, SGD, warm-up, linear LR, EMA; no auto-anchor"
NOMINAL_BATCH = 64  # YOLOv5 accumulates gradients up to this many images per optimiser step


def import_tree():
    """The ``yolov5`` package's model tree (it imports ultralytics, which is set up first)."""
    import_ultralytics()
    try:
        with warnings.catch_warnings():  # the tree imports pkg_resources, deprecated by setuptools
            warnings.filterwarnings("ignore", message="pkg_resources is deprecated", category=UserWarning)
            import yolov5.models.yolo as yolo
    except ImportError as exc:
        raise InputError(
            f"original YOLOv5 checkpoints need the 'yolov5' package's source tree ({exc}); "
            "install sotif[yolov5]"
        ) from None
    return yolo


class _TreeUnpickler(pickle.Unpickler):
    def find_class(self, module: str, name: str):
        if module.split(".", 1)[0] in ("models", "utils"):
            module = "yolov5." + module
        return super().find_class(module, name)


class _TreePickle:
    """``pickle`` with the YOLOv5-tree mapping, in the shape ``torch.load(pickle_module=)`` takes."""

    Unpickler = _TreeUnpickler
    load = staticmethod(pickle.load)
    __name__ = "sotif_yolov5_pickle"


def _upgrade(model, yolo) -> None:
    """The compatibility fixes YOLOv5's own loader applies to checkpoints from older torch releases."""
    torch = import_torch()
    for m in model.modules():
        if isinstance(m, yolo.Detect) and not isinstance(m.anchor_grid, list):
            delattr(m, "anchor_grid")
            m.anchor_grid = [torch.zeros(1)] * m.nl
        elif isinstance(m, torch.nn.Upsample) and not hasattr(m, "recompute_scale_factor"):
            m.recompute_scale_factor = None
    if not hasattr(model, "stride"):
        model.stride = torch.tensor([32.0])


def _detection_model(model, yolo, source: str):
    if not isinstance(model.model[-1], yolo.Detect) or isinstance(model.model[-1], yolo.Segment):
        raise InputError(f"not a detection model (its head is {type(model.model[-1]).__name__})", source=source)
    return model


def load_network(info: CheckpointInfo, trusted: bool):
    """The checkpoint's network in train-ready form (float, not fused), after the trust check."""
    yolo = import_tree()
    ckpt = load_trusted(info, trusted, pickle_module=_TreePickle)
    model = _detection_model(checkpoint_model(ckpt), yolo, str(info.path))
    _upgrade(model, yolo)
    return model


def load(info: CheckpointInfo, trusted: bool) -> LoadedModel:
    """The checkpoint as YOLOv5's ``detect.py`` runs it: EMA weights, Conv+BN fused, eval mode."""
    torch = import_torch()
    yolo = import_tree()
    model = load_network(info, trusted).fuse().eval()
    for m in model.modules():
        if isinstance(m, (yolo.Detect, torch.nn.SiLU, torch.nn.Hardswish, torch.nn.LeakyReLU)):
            m.inplace = False  # in-place slice writes do not trace cleanly into ONNX
    names = class_names(getattr(model, "names", None), int(model.model[-1].nc))
    return LoadedModel(model, names, int(model.stride.max()), LAYOUT, "yolov5", str(info.path))


def build(cfg: str | Path, num_classes: int):
    """A fresh network from a YOLOv5 ``.yaml`` (a path, or a name in the package such as ``yolov5n.yaml``)."""
    yolo = import_tree()
    path = Path(cfg)
    if not path.is_file():
        packaged = Path(yolo.__file__).parent / path.name
        if not packaged.is_file():
            raise InputError("YOLOv5 model config not found (neither a file nor a config of the yolov5 package)",
                             source=str(cfg))
        path = packaged
    try:
        return yolo.Model(str(path), ch=3, nc=num_classes)
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise InputError(f"not a YOLOv5 model config ({exc.__class__.__name__}: {exc})", source=str(cfg)) from None


def _with_classes(model, num_classes: int):
    """``model`` itself when it already predicts ``num_classes``; else a copy with a new head.

    Mirrors YOLOv5's ``train.py``: rebuild from the model's yaml with the new class count and keep
    every weight whose name and shape still match (all but the head's output convolutions).
    """
    yolo = import_tree()
    if int(model.model[-1].nc) == num_classes:
        return model
    from yolov5.utils.general import intersect_dicts

    fresh = yolo.Model(copy.deepcopy(model.yaml), ch=3, nc=num_classes)
    fresh.load_state_dict(intersect_dicts(model.float().state_dict(), fresh.state_dict()), strict=False)
    return fresh


def _hyperparameters(num_layers: int, num_classes: int, imgsz: int, batch: int, accumulate: int) -> dict:
    """``hyp.scratch-low.yaml`` (the recipe of the n and s models) scaled as ``train.py`` scales it."""
    import yaml
    from yolov5.utils.general import ROOT as tree_root

    hyp = yaml.safe_load((Path(tree_root) / "data" / "hyps" / "hyp.scratch-low.yaml").read_text())
    hyp["box"] *= 3 / num_layers
    hyp["cls"] *= num_classes / 80 * 3 / num_layers
    hyp["obj"] *= (imgsz / 640) ** 2 * 3 / num_layers
    hyp["label_smoothing"] = 0.0
    hyp["weight_decay"] *= batch * accumulate / NOMINAL_BATCH
    return hyp


def train(*, start: Path, trusted: bool, data_yaml: Path, out: Path, seed: int, epochs: int, imgsz: int,
          batch: int, progress: Callable[[str], None]) -> dict:
    """Train one member with YOLOv5's recipe; writes ``out`` (a YOLOv5 checkpoint) and returns metrics.

    ``start`` is a checkpoint (fine-tune; loaded only if ``trusted``) or a model ``.yaml`` (from
    scratch); ``data_yaml`` a staged dataset (:func:`sotif.data.train_data.stage`). The loop is
    YOLOv5 ``train.py``'s, kept to what a CPU fine-tune needs: its data loader with mosaic and
    HSV/flip augmentation, SGD with its three parameter groups, warm-up, linear LR decay, gradient
    accumulation to 64 images and EMA. Auto-anchor, multi-scale, AMP, DDP, the loggers and the
    validator are left out (members are scored on their ONNX export, like every detector here).
    The seed drives every random choice: weights of a new head, data order, augmentation.
    """
    torch = import_torch()
    import_tree()
    import yaml
    from torch.optim import lr_scheduler
    from yolov5.utils.dataloaders import create_dataloader
    from yolov5.utils.general import check_img_size, init_seeds
    from yolov5.utils.loss import ComputeLoss
    from yolov5.utils.torch_utils import ModelEMA, smart_optimizer

    spec = yaml.safe_load(data_yaml.read_text())
    names = [spec["names"][i] for i in range(len(spec["names"]))]
    num_classes = len(names)
    train_dir = data_yaml.parent / spec["train"]
    init_seeds(seed, deterministic=True)
    network = load_network(inspect_checkpoint(start), trusted) if start.suffix.lower() == ".pt" \
        else build(start, num_classes)
    model = _with_classes(network, num_classes).float().train()
    head = model.model[-1]
    stride = max(int(model.stride.max()), 32)
    imgsz = check_img_size(imgsz, stride)
    accumulate = max(round(NOMINAL_BATCH / batch), 1)
    hyp = _hyperparameters(head.nl, num_classes, imgsz, batch, accumulate)
    model.nc, model.hyp, model.names = num_classes, hyp, dict(enumerate(names))
    for p in model.parameters():
        p.requires_grad_(True)

    train_loader, dataset = create_dataloader(
        str(train_dir), imgsz, batch, stride, hyp=hyp, augment=True, workers=0, shuffle=True, seed=seed,
        prefix="train: ")
    optimizer = smart_optimizer(model, "SGD", hyp["lr0"], hyp["momentum"], hyp["weight_decay"])

    def lf(x: float) -> float:  # train.py's linear schedule
        return (1 - x / epochs) * (1.0 - hyp["lrf"]) + hyp["lrf"]

    scheduler = lr_scheduler.LambdaLR(optimizer, lr_lambda=lf)
    ema = ModelEMA(model)
    compute_loss = ComputeLoss(model)
    batches = len(train_loader)
    warmup = max(round(hyp["warmup_epochs"] * batches), 100)
    step_at = -1
    started = time.perf_counter()
    for epoch in range(epochs):
        model.train()
        mean_loss = torch.zeros(3)
        optimizer.zero_grad()
        for i, (imgs, targets, _, _) in enumerate(train_loader):
            ni = i + batches * epoch
            imgs = imgs.float() / 255
            if ni <= warmup:
                xi = [0, warmup]
                accumulate = max(1, np.interp(ni, xi, [1, NOMINAL_BATCH / batch]).round())
                for j, group in enumerate(optimizer.param_groups):
                    group["lr"] = np.interp(ni, xi, [hyp["warmup_bias_lr"] if j == 0 else 0.0,
                                                     group["initial_lr"] * lf(epoch)])
                    if "momentum" in group:
                        group["momentum"] = np.interp(ni, xi, [hyp["warmup_momentum"], hyp["momentum"]])
            loss, loss_items = compute_loss(model(imgs), targets)
            if not torch.isfinite(loss):
                raise InputError(f"training diverged (loss {loss.item()}) at epoch {epoch + 1}", source=str(out))
            loss.backward()
            if ni - step_at >= accumulate:
                torch.nn.utils.clip_grad_norm_(model.parameters(), max_norm=10.0)
                optimizer.step()
                optimizer.zero_grad()
                ema.update(model)
                step_at = ni
            mean_loss = (mean_loss * i + loss_items) / (i + 1)
        scheduler.step()
        box, obj, cls = (float(v) for v in mean_loss)
        progress(f"epoch {epoch + 1}/{epochs}  box {box:.4f}  obj {obj:.4f}  cls {cls:.4f}  "
                 f"{time.perf_counter() - started:.0f} s")

    torch.save({"epoch": epochs - 1, "best_fitness": None, "model": None,
                "ema": copy.deepcopy(ema.ema).half(), "updates": ema.updates, "optimizer": None,
                "date": datetime.now().isoformat(), "seed": seed}, out)
    return {"train_images": len(dataset), "final_loss": {"box": box, "obj": obj, "cls": cls}}

"""The built-in Deep Ensemble's recipe: one synthetic training set, T members trained from seeds.

As in the paper (and Lakshminarayanan et al.), every member sees the same data with the same
procedure; only the seed differs, which sets the initial weights and the order of the batches.
The training set is rendered once (cached in the work folder) and its dense targets assigned once,
so training is pure tensor work. Each member is exported to ONNX in the ultralytics layout with
its metadata (``names``, ``imgsz``, ``preprocess``, ``layout``) so the core backend reads it as is.

Needs torch and onnx (the ``torch`` and ``test`` extras).
"""

from __future__ import annotations

import hashlib
import json
import math
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np

from sotif.errors import InputError
from sotif.quantify.types import PESOTIF_CLASSES
from sotif.synth.camera import Camera
from sotif.synth.dataset import frame_rng, sample_frame
from sotif.synth.scenes import profile as get_profile

STRIDE = 8
Log = Callable[[str], None]
# Bump whenever the renderer or the scene sampler changes what a seed renders, so that cached
# training sets and members of the old world are not reused.
WORLD_VERSION = 2


@dataclass(frozen=True)
class Recipe:
    """Everything that determines the trained members (hashed to name caches and to check them)."""

    frames: int = 4000              # training images
    epochs: int = 5
    batch: int = 32
    lr: float = 2e-3
    weight_decay: float = 5e-4
    width: int = 320                # model input (W, H): the 5:3 shape of the rendered frames, so
    height: int = 192               # letterbox and plain resize agree on synthetic images
    widths: tuple[int, ...] = (16, 32, 48, 96, 128)
    neck: int = 48
    data_seed: int = 1000
    profile: str = "train"
    box_weight: float = 4.0
    centre_radius: float = 1.5      # positive cells lie within this many strides of the box centre

    def data_key(self) -> str:
        """Names the cached training set: what is rendered, by which world and scene distribution."""
        data = {k: v for k, v in asdict(self).items() if k in ("frames", "width", "height", "data_seed")}
        data.update(world=WORLD_VERSION, profile=asdict(get_profile(self.profile)))
        return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()[:12]

    def key(self) -> str:
        """Names the trained members: the data and every training setting."""
        data = {**asdict(self), "data": self.data_key()}
        return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()[:12]

    def validate(self) -> None:
        if self.frames < 1 or self.epochs < 1 or self.batch < 1:
            raise InputError("frames, epochs and batch must each be at least 1")
        if self.width % 32 or self.height % 32:
            raise InputError(f"model input {self.width}x{self.height} must be a multiple of 32 on both sides")
        if not self.lr > 0:
            raise InputError(f"learning rate must be positive, got {self.lr}")


# ----------------------------------------------------------------------------- training set
@dataclass
class TrainingSet:
    """The rendered training frames and their objects (ragged: frame i owns rows
    ``offsets[i]:offsets[i + 1]`` of ``boxes``/``classes``/``key``)."""

    images: np.ndarray        # (N, H, W, 3) uint8 RGB
    boxes: np.ndarray         # (M, 4) float32 xyxy px at the model's input size
    classes: np.ndarray       # (M,) int8
    key: np.ndarray           # (M,) bool
    offsets: np.ndarray       # (N + 1,) int64

    def objects(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        lo, hi = self.offsets[i], self.offsets[i + 1]
        return self.boxes[lo:hi], self.classes[lo:hi]


def cell_grid(height: int, width: int) -> np.ndarray:
    gy, gx = np.mgrid[0:height // STRIDE, 0:width // STRIDE]
    return np.stack([(gx.ravel() + 0.5) * STRIDE, (gy.ravel() + 0.5) * STRIDE], axis=1)


def assign_cells(boxes: np.ndarray, classes: np.ndarray, centres: np.ndarray,
                 radius: float) -> tuple[np.ndarray, np.ndarray]:
    """Centre sampling: each object claims the cells inside its box within ``radius`` strides of
    its centre (at least the cell holding its centre); contested cells go to the smallest object."""
    cells = centres.shape[0]
    cls_t = np.full(cells, -1, np.int8)
    box_t = np.zeros((cells, 4), np.float32)
    if len(boxes) == 0:
        return cls_t, box_t
    b = np.asarray(boxes, np.float64)
    c = (b[:, :2] + b[:, 2:]) / 2
    inside = ((centres[:, None, 0] >= b[None, :, 0]) & (centres[:, None, 0] <= b[None, :, 2])
              & (centres[:, None, 1] >= b[None, :, 1]) & (centres[:, None, 1] <= b[None, :, 3]))
    near = (np.abs(centres[:, None, :] - c[None, :, :]) <= radius * STRIDE).all(axis=2)
    pos = inside & near
    gw = int(round(centres[:, 0].max() + STRIDE / 2)) // STRIDE
    for j in np.flatnonzero(~pos.any(axis=0)):
        col = min(int(c[j, 0] // STRIDE), gw - 1)
        row = min(int(c[j, 1] // STRIDE), cells // gw - 1)
        pos[row * gw + col, j] = True
    area = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
    cost = np.where(pos, area[None, :], np.inf)
    owner = np.where(np.isfinite(cost.min(axis=1)), cost.argmin(axis=1), -1)
    # An object whose cells all went to a smaller one in front of it (a person before a bus)
    # takes the free cell inside its box nearest its centre, so no object goes untrained.
    for j in np.setdiff1d(np.arange(len(b)), owner):
        free = np.flatnonzero(inside[:, j] & (owner < 0))
        if free.size:
            owner[free[np.argmin(np.abs(centres[free] - c[j]).sum(axis=1))]] = j
    hit = owner >= 0
    cls_t[hit] = classes[owner[hit]]
    box_t[hit] = b[owner[hit]]
    return cls_t, box_t


def build_training_set(recipe: Recipe, log: Log = print) -> TrainingSet:
    """Render the training frames at the model's input size.

    Half are rendered at that size, half at twice it and resized with the backend's own
    interpolation (what a 640x384 frame goes through at inference); half of each pass a JPEG
    round trip, like the files of a generated split.
    """
    prof = get_profile(recipe.profile)
    w, h = recipe.width, recipe.height
    small = Camera().scaled(w, h)
    large = Camera().scaled(2 * w, 2 * h)
    images = np.zeros((recipe.frames, h, w, 3), np.uint8)
    boxes, classes, key, offsets = [], [], [], [0]
    started = time.process_time()
    for i in range(recipe.frames):
        rng = frame_rng(recipe.data_seed, i)
        big = i % 2 == 1
        frame = sample_frame(large if big else small, prof, rng)
        image, scale = frame.image, 0.5 if big else 1.0
        if big:
            image = cv2.resize(image, (w, h), interpolation=cv2.INTER_LINEAR)
        if (i // 2) % 2 == 1:
            ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 92])
            image = cv2.imdecode(buf, cv2.IMREAD_COLOR)
        images[i] = image[..., ::-1]
        boxes += [np.asarray(lab.box) * scale for lab in frame.labels]
        classes += [lab.cls for lab in frame.labels]
        key += [lab.key for lab in frame.labels]
        offsets.append(len(classes))
        if (i + 1) % 500 == 0:
            log(f"rendered {i + 1}/{recipe.frames} training frames ({time.process_time() - started:.0f} s CPU)")
    return TrainingSet(images, np.asarray(boxes, np.float32).reshape(-1, 4), np.asarray(classes, np.int8),
                       np.asarray(key, bool), np.asarray(offsets, np.int64))


def dense_targets(ts: TrainingSet, recipe: Recipe) -> tuple[np.ndarray, np.ndarray]:
    """Per frame and cell: the class of the object it is assigned to (-1 = background) and its box."""
    centres = cell_grid(recipe.height, recipe.width)
    n = ts.images.shape[0]
    cls_t = np.zeros((n, centres.shape[0]), np.int8)
    box_t = np.zeros((n, centres.shape[0], 4), np.float32)
    for i in range(n):
        cls_t[i], box_t[i] = assign_cells(*ts.objects(i), centres, recipe.centre_radius)
    return cls_t, box_t


def load_or_build_training_set(recipe: Recipe, work: Path, log: Log = print) -> tuple[TrainingSet, float | None]:
    """The cached training set for ``recipe`` (built and cached if absent); returns it and the CPU
    seconds its rendering took (None if a cache came without that record)."""
    path = work / f"trainset-{recipe.data_key()}.npz"
    seconds_file = path.with_suffix(".seconds")
    fields = ("images", "boxes", "classes", "key", "offsets")
    if path.is_file():
        with np.load(path, allow_pickle=False) as z:
            log(f"training set from cache {path}")
            ts = TrainingSet(*(z[f] for f in fields))
        return ts, float(seconds_file.read_text()) if seconds_file.is_file() else None
    started = time.process_time()
    ts = build_training_set(recipe, log)
    seconds = round(time.process_time() - started, 1)
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez(tmp, **{f: getattr(ts, f) for f in fields})
    tmp.replace(path)
    seconds_file.write_text(f"{seconds}\n")
    return ts, seconds


# ----------------------------------------------------------------------------- training
def train_member(ts: TrainingSet, recipe: Recipe, seed: int, threads: int = 1, log: Log = print):
    """One member from ``seed`` (initial weights and batch order); returns the model in eval mode."""
    import torch

    from sotif.training.tiny_detector import TinyDetector, cell_centres, decode_boxes, giou_loss

    torch.set_num_threads(threads)
    torch.manual_seed(seed)
    order_rng = np.random.default_rng(seed)
    model = TinyDetector(len(PESOTIF_CLASSES), recipe.widths, recipe.neck)
    opt = torch.optim.AdamW(model.parameters(), lr=recipe.lr, weight_decay=recipe.weight_decay)
    n = ts.images.shape[0]
    steps_per_epoch = max(1, math.ceil(n / recipe.batch))
    total = steps_per_epoch * recipe.epochs
    warmup = min(100, total // 10 + 1)
    def lr_factor(s: int) -> float:   # linear warm-up, then cosine decay to 5 %
        return min(1.0, (s + 1) / warmup) * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * min(s, total) / total)))

    sched = torch.optim.lr_scheduler.LambdaLR(opt, lr_factor)
    centres = cell_centres(recipe.height, recipe.width)
    num_classes = len(PESOTIF_CLASSES)
    all_cls, all_boxes = dense_targets(ts, recipe)
    model.train()
    step = 0
    for epoch in range(recipe.epochs):
        perm = order_rng.permutation(n)
        sums = np.zeros(2)
        for start in range(0, n, recipe.batch):
            idx = np.sort(perm[start:start + recipe.batch])
            x = torch.from_numpy(ts.images[idx]).permute(0, 3, 1, 2).float().div_(255.0)
            cls_t = torch.from_numpy(all_cls[idx].astype(np.int64))
            box_t = torch.from_numpy(all_boxes[idx])
            distances, logits = model(x)
            logits = logits.flatten(2).transpose(1, 2)                  # (B, N, C)
            positive = cls_t >= 0
            target = torch.zeros_like(logits)
            target[positive] = torch.nn.functional.one_hot(cls_t[positive], num_classes).float()
            num_pos = max(1.0, float(positive.sum()))
            loss_cls = torch.nn.functional.binary_cross_entropy_with_logits(logits, target, reduction="sum") / num_pos
            if positive.any():
                pred = decode_boxes(distances, centres)[positive]
                loss_box = giou_loss(pred, box_t[positive]).mean()
            else:
                loss_box = logits.sum() * 0.0
            loss = loss_cls + recipe.box_weight * loss_box
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
            step += 1
            sums += (loss_cls.item(), loss_box.item())
        log(f"seed {seed} epoch {epoch + 1}/{recipe.epochs}: class loss {sums[0] / steps_per_epoch:.3f}, "
            f"box loss {sums[1] / steps_per_epoch:.3f}")
    model.eval()
    return model


def export_onnx(model, path: Path, recipe: Recipe, seed: int) -> Path:
    """The member as ONNX in the ultralytics layout, with the metadata the core backend reads."""
    import onnx
    import torch

    from sotif.training.tiny_detector import UltralyticsHead

    head = UltralyticsHead(model, recipe.height, recipe.width).eval()
    dummy = torch.zeros(1, 3, recipe.height, recipe.width)
    tmp = path.with_name(path.name + ".tmp")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the TorchScript exporter announces its deprecation
        torch.onnx.export(head, dummy, str(tmp), input_names=["images"], output_names=["output0"],
                          opset_version=17, dynamo=False)
    proto = onnx.load(str(tmp))
    meta = {
        "names": repr({i: n for i, n in enumerate(PESOTIF_CLASSES)}),
        "imgsz": repr([recipe.height, recipe.width]),
        "stride": str(STRIDE),
        "task": "detect",
        "batch": "1",
        "layout": "ultralytics",
        "preprocess": "resize",
        "description": f"sotif built-in ensemble member, seed {seed} (recipe {recipe.key()})",
        "seed": str(seed),
        "recipe": recipe.key(),
    }
    del proto.metadata_props[:]
    for k, v in meta.items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = k, v
    onnx.save(proto, str(tmp))
    tmp.replace(path)
    return path


def member_recipe_key(path: Path) -> str | None:
    """The recipe key stored in a member's metadata (to decide whether it can be reused)."""
    import onnx

    try:
        proto = onnx.load(str(path), load_external_data=False)
    except Exception:  # noqa: BLE001 - a half-written or foreign file is simply not reusable
        return None
    return {p.key: p.value for p in proto.metadata_props}.get("recipe")


def train_members(recipe: Recipe, seeds: Sequence[int], work: Path, threads: int = 1,
                  log: Log = print) -> dict:
    """Train (or reuse from ``work``) one ONNX member per seed; returns paths and CPU seconds."""
    recipe.validate()
    work.mkdir(parents=True, exist_ok=True)
    ts, data_seconds = load_or_build_training_set(recipe, work, log)
    log(f"training set: {ts.images.shape[0]} frames, {len(ts.classes)} objects ({int(ts.key.sum())} key)")
    members = []
    for seed in seeds:
        path = work / f"member{seed}.onnx"
        seconds_file = path.with_suffix(".seconds")
        if path.is_file() and member_recipe_key(path) == recipe.key():
            log(f"seed {seed}: reusing {path}")
            seconds = float(seconds_file.read_text()) if seconds_file.is_file() else None
        else:
            started = time.process_time()
            model = train_member(ts, recipe, seed, threads, log)
            seconds = round(time.process_time() - started, 1)
            export_onnx(model, path, recipe, seed)
            seconds_file.write_text(f"{seconds}\n")
        members.append({"seed": int(seed), "onnx": path, "train_cpu_s": seconds})
    return {"members": members, "data_cpu_s": data_seconds, "training_set": {
        "frames": int(ts.images.shape[0]), "objects": len(ts.classes), "key_objects": int(ts.key.sum())}}

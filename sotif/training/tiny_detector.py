"""The built-in ensemble's member: a tiny anchor-free detector with per-class sigmoid outputs.

One stride-8 head over a three-level feature pyramid. Each cell predicts its distances to the four
box sides (softplus, in strides) and C independent class logits — like YOLOv8, no objectness — so
eq 3's binary entropies apply to the outputs as they are. The exported graph decodes to the
ultralytics layout: (1, 4 + C, N) with cx, cy, w, h in input pixels, then C sigmoid probabilities.

Needs torch (the ``torch`` extra); nothing else in sotif imports this module.
"""

from __future__ import annotations

import math

import torch
from torch import nn
from torch.nn import functional as F

STRIDE = 8


def _conv(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class TinyDetector(nn.Module):
    """Backbone to stride 32, top-down fusion back to stride 8, one shared-cell head."""

    def __init__(self, num_classes: int = 11, widths: tuple[int, ...] = (16, 32, 48, 96, 128), neck: int = 48):
        super().__init__()
        a, b, c, d, e = widths
        self.num_classes = num_classes
        self.stem = nn.Sequential(_conv(3, a, 2), _conv(a, b, 2))
        self.c8 = nn.Sequential(_conv(b, c, 2), _conv(c, c))
        self.c16 = nn.Sequential(_conv(c, d, 2), _conv(d, d))
        self.c32 = nn.Sequential(_conv(d, e, 2), _conv(e, e))
        self.lat32, self.lat16, self.lat8 = nn.Conv2d(e, neck, 1), nn.Conv2d(d, neck, 1), nn.Conv2d(c, neck, 1)
        self.fuse16, self.fuse8 = _conv(neck, neck), _conv(neck, neck)
        self.tower = _conv(neck, neck)
        self.box = nn.Conv2d(neck, 4, 1)
        self.cls = nn.Conv2d(neck, num_classes, 1)
        # Start every class near a 1 % prior so the flood of background cells does not swamp the
        # first steps (the usual dense-detector initialisation).
        nn.init.constant_(self.cls.bias, -math.log(99.0))

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, 3, H, W) RGB in [0, 1] → side distances (B, 4, H/8, W/8) in strides, class logits."""
        f8 = self.c8(self.stem(x))
        f16 = self.c16(f8)
        f32 = self.c32(f16)
        p = self.lat32(f32)
        p = self.fuse16(self.lat16(f16) + F.interpolate(p, scale_factor=2.0, mode="nearest"))
        p = self.fuse8(self.lat8(f8) + F.interpolate(p, scale_factor=2.0, mode="nearest"))
        p = self.tower(p)
        return F.softplus(self.box(p)), self.cls(p)


def cell_centres(height: int, width: int, device=None) -> torch.Tensor:
    """(N, 2) pixel centres of the stride-8 cells, row-major (the order of the output's N)."""
    gy, gx = torch.meshgrid(torch.arange(height // STRIDE, device=device), torch.arange(width // STRIDE, device=device),
                            indexing="ij")
    return torch.stack([(gx.reshape(-1) + 0.5) * STRIDE, (gy.reshape(-1) + 0.5) * STRIDE], dim=1).float()


def decode_boxes(distances: torch.Tensor, centres: torch.Tensor) -> torch.Tensor:
    """(B, 4, h, w) side distances in strides → (B, N, 4) xyxy pixels."""
    d = distances.flatten(2).transpose(1, 2) * STRIDE
    return torch.cat([centres - d[..., :2], centres + d[..., 2:]], dim=-1)


class UltralyticsHead(nn.Module):
    """The detector with its decoding, as exported: (1, 3, H, W) → (1, 4 + C, N)."""

    def __init__(self, model: TinyDetector, height: int, width: int):
        super().__init__()
        self.model = model
        self.register_buffer("centres", cell_centres(height, width))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        distances, logits = self.model(x)
        xyxy = decode_boxes(distances, self.centres)
        cxcywh = torch.cat([(xyxy[..., :2] + xyxy[..., 2:]) / 2, xyxy[..., 2:] - xyxy[..., :2]], dim=-1)
        probs = torch.sigmoid(logits.flatten(2)).transpose(1, 2)
        return torch.cat([cxcywh, probs], dim=-1).transpose(1, 2)


def giou_loss(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """1 − GIoU of matching xyxy rows."""
    lt = torch.maximum(pred[:, :2], target[:, :2])
    rb = torch.minimum(pred[:, 2:], target[:, 2:])
    inter = (rb - lt).clamp(min=0).prod(dim=1)
    area_p = (pred[:, 2:] - pred[:, :2]).clamp(min=0).prod(dim=1)
    area_t = (target[:, 2:] - target[:, :2]).clamp(min=0).prod(dim=1)
    union = area_p + area_t - inter + 1e-7
    hull = (torch.maximum(pred[:, 2:], target[:, 2:]) - torch.minimum(pred[:, :2], target[:, :2])).prod(dim=1) + 1e-7
    return 1.0 - inter / union + (hull - union) / hull

"""``ensemble.json``: the manifest of a Deep Ensemble (members, seeds, classes, recipe, metrics).

Member paths are stored relative to the manifest so an ensemble folder can be moved as a whole.

    {"format": "sotif-ensemble/1", "name": "...", "classes": ["car", ...],
     "image_size": [H, W] | null, "layout": "ultralytics" | "yolov5" | ... | null,
     "recipe": {...}, "postprocess": {"affinity_threshold": 0.5, "thresholds": [LM, MH]},
     "members": [{"onnx": "member0.onnx", "weights": "member0.pt" | null,
                  "seed": 0, "metrics": {...},
                  "layout": "yolox",                            (optional: the member's own layout)
                  "preprocess": {"resize": "letterbox", ...}},  (optional: over its layout's)
                 ...]}

A member's ``layout`` overrides the manifest's; its ``preprocess`` keys (resize, channels, scale,
mean, std, pad, align: :class:`~sotif.perception.detector.InputSpec`) override its model's metadata
and its layout's defaults, and are checked when the ensemble opens the member.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from sotif.errors import InputError

FORMAT = "sotif-ensemble/1"


@dataclass
class MemberEntry:
    onnx: str
    seed: int | None = None
    weights: str | None = None
    metrics: dict[str, Any] = field(default_factory=dict)
    layout: str | None = None
    preprocess: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        data = asdict(self)
        for key in ("layout", "preprocess"):   # written only where stated: older manifests read the same
            if not data[key]:
                data.pop(key)
        return data


@dataclass
class EnsembleManifest:
    classes: list[str]
    members: list[MemberEntry]
    image_size: list[int] | None = None
    layout: str | None = None
    name: str = ""
    recipe: dict[str, Any] = field(default_factory=dict)
    # Post-processing this ensemble was calibrated for (keys of PostprocessConfig, e.g.
    # affinity_threshold, thresholds); command-line options override it, Table II fills the rest.
    postprocess: dict[str, Any] = field(default_factory=dict)
    path: Path | None = None  # where it was read from / written to; not serialised

    def member_layout(self, index: int) -> str | None:
        return self.members[index].layout or self.layout

    def member_paths(self) -> list[Path]:
        """Absolute ONNX paths of the members (relative entries resolve against the manifest)."""
        base = self.path.parent if self.path is not None else Path.cwd()
        return [(base / m.onnx).resolve() for m in self.members]

    def to_json(self) -> dict[str, Any]:
        data = asdict(self)
        data.pop("path")
        data["members"] = [m.to_json() for m in self.members]
        return {"format": FORMAT, **data}

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        tmp = path.with_suffix(path.suffix + ".tmp")
        tmp.write_text(json.dumps(self.to_json(), indent=2) + "\n", encoding="utf-8")
        tmp.replace(path)  # atomic: a resumed training never sees a half-written manifest
        self.path = path
        return path


def load_manifest(path: str | Path) -> EnsembleManifest:
    path = Path(path)
    if not path.is_file():
        raise InputError("ensemble manifest not found", source=str(path))
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"not a valid JSON manifest ({exc})", source=str(path)) from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise InputError(f"not a sotif ensemble manifest (expected format {FORMAT!r})", source=str(path))
    try:
        members = [MemberEntry(**m) for m in data["members"]]
        manifest = EnsembleManifest(
            classes=list(data["classes"]), members=members, image_size=data.get("image_size"),
            layout=data.get("layout"), name=data.get("name", ""), recipe=data.get("recipe", {}),
            postprocess=dict(data.get("postprocess", {})), path=path,
        )
    except (KeyError, TypeError) as exc:
        raise InputError(f"malformed manifest ({exc})", source=str(path)) from None
    if not manifest.members:
        raise InputError("manifest lists no members", source=str(path))
    for index, member in enumerate(manifest.members):
        if member.layout is not None and not isinstance(member.layout, str):
            raise InputError(f"members[{index}].layout must be a layout name, got {member.layout!r}", source=str(path))
        if not isinstance(member.preprocess, dict):
            raise InputError(f"members[{index}].preprocess must be an object of pre-processing keys, "
                             f"got {member.preprocess!r}", source=str(path))
    known = {"conf_threshold", "iou_threshold", "affinity_threshold", "penalty", "thresholds", "max_det"}
    unknown = sorted(set(manifest.postprocess) - known)
    if unknown:
        raise InputError(f"unknown postprocess setting(s) {', '.join(unknown)} (expected {', '.join(sorted(known))})",
                         source=str(path))
    if "thresholds" in manifest.postprocess:
        manifest.postprocess["thresholds"] = tuple(manifest.postprocess["thresholds"])
    for member_path in manifest.member_paths():
        if not member_path.is_file():
            raise InputError(f"member model {member_path} is missing", source=str(path))
    return manifest

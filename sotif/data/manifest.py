"""``ensemble.json``: the manifest of a Deep Ensemble (members, seeds, classes, recipe, metrics).

Member paths are stored relative to the manifest so an ensemble folder can be moved as a whole.

    {"format": "sotif-ensemble/1", "name": "...", "classes": ["car", ...],
     "image_size": [H, W] | null, "layout": "ultralytics" | "yolov5" | ... | null,
     "recipe": {...}, "postprocess": {"affinity_threshold": 0.5, "thresholds": [LM, MH]},
     "members": [{"onnx": "member0.onnx", "weights": "member0.pt" | null,
                  "seed": 0, "metrics": {...},
                  "layout": "yolox",                            (optional: the member's own layout)
                  "preprocess": {"resize": "letterbox", ...},   (optional: over its layout's)
                  "calibration": {"pooled": {"score": [0, ..., 1], "probability": [0, ...]},
                                  "classes": {"person": {...}}, ...}},  (optional, see below)
                 ...]}

A member's ``layout`` overrides the manifest's; its ``preprocess`` keys (resize, channels, scale,
mean, std, pad, align: :class:`~sotif.perception.detector.InputSpec`) override its model's metadata
and its layout's defaults, and are checked when the ensemble opens the member.

A member's ``calibration`` (written by ``sotif ensemble calibrate``) maps its raw class scores onto
the probability that a box is a correct detection of that class, before NMS: ``classes`` holds a
map for each class the calibration data had enough of, ``pooled`` serves every other class. A map
is monotone and piecewise linear through its knots: ``score`` rises strictly from 0 to 1,
``probability`` never falls and stays in [0, 1]. ``method``, ``fit`` and ``ece`` say how it was
fitted and how well it did on held-out frames.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from sotif.data.files import read_json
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
    calibration: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        data = asdict(self)
        for key in ("layout", "preprocess", "calibration"):   # written only where stated: older manifests read the same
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
        """Write the manifest to ``path``; a manifest read from another folder keeps pointing at
        its member files (their relative paths are rewritten against the new folder)."""
        path = Path(path)
        if self.path is not None and path.resolve().parent != self.path.resolve().parent:
            for entry, member_path in zip(self.members, self.member_paths()):
                entry.onnx = os.path.relpath(member_path, path.resolve().parent)
                if entry.weights is not None:
                    entry.weights = os.path.relpath(self.path.parent / entry.weights, path.resolve().parent)
        tmp = path.with_suffix(path.suffix + ".tmp")
        tmp.write_text(json.dumps(self.to_json(), indent=2) + "\n", encoding="utf-8")
        tmp.replace(path)  # atomic: a resumed training never sees a half-written manifest
        self.path = path
        return path


def load_manifest(path: str | Path, *, allow_outside_paths: bool = False) -> EnsembleManifest:
    """The manifest at ``path``, every field checked. A member's files must lie in the manifest's
    folder (or below it) unless ``allow_outside_paths`` (``--allow-outside-paths``): a manifest
    from elsewhere could otherwise make sotif open and parse any file on the machine."""
    path = Path(path)
    source = str(path)
    if not path.is_file():
        raise InputError("ensemble manifest not found", source=source)
    data = read_json(path, "ensemble manifest")
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise InputError(f"not a sotif ensemble manifest (expected format {FORMAT!r})", source=source)
    _check_fields(data, source)
    try:
        members = [MemberEntry(**m) for m in data["members"]]
        manifest = EnsembleManifest(
            classes=list(data["classes"]), members=members, image_size=data.get("image_size"),
            layout=data.get("layout"), name=data.get("name", ""), recipe=data.get("recipe", {}),
            postprocess=dict(data.get("postprocess", {})), path=path,
        )
    except (KeyError, TypeError) as exc:
        raise InputError(f"malformed manifest ({exc})", source=source) from None
    if not manifest.members:
        raise InputError("manifest lists no members", source=source)
    for index, member in enumerate(manifest.members):
        if member.layout is not None and not isinstance(member.layout, str):
            raise InputError(f"members[{index}].layout must be a layout name, got {member.layout!r}", source=source)
        if not isinstance(member.preprocess, dict):
            raise InputError(f"members[{index}].preprocess must be an object of pre-processing keys, "
                             f"got {member.preprocess!r}", source=source)
        validate_calibration(member.calibration, source, f"members[{index}].calibration")
    known = {"conf_threshold", "iou_threshold", "affinity_threshold", "penalty", "thresholds", "max_det"}
    unknown = sorted(set(manifest.postprocess) - known)
    if unknown:
        raise InputError(f"unknown postprocess setting(s) {', '.join(unknown)} (expected {', '.join(sorted(known))})",
                         source=source)
    if "thresholds" in manifest.postprocess:
        manifest.postprocess["thresholds"] = tuple(manifest.postprocess["thresholds"])
    folder = os.path.normpath(path.parent.absolute())
    for index, member in enumerate(manifest.members):
        for key in ("onnx", "weights"):
            named = getattr(member, key)
            where = os.path.normpath(os.path.join(folder, named)) if named is not None else folder
            if not allow_outside_paths and os.path.commonpath([folder, where]) != folder:
                raise InputError(f"members[{index}].{key} {named!r} lies outside the manifest's folder "
                                 "(pass --allow-outside-paths if you trust this manifest)", source=source)
    for member_path in manifest.member_paths():
        if not member_path.is_file():
            raise InputError(f"member model {member_path} is missing", source=source)
    return manifest


def _check_fields(data: dict, source: str) -> None:
    """The types of the manifest's fields, before anything is built from them."""
    def require(ok: bool, key: str, expected: str, value: Any) -> None:
        if not ok:
            raise InputError(f"{key} must be {expected}, got {value!r}"[:300], source=source)

    classes, members = data.get("classes"), data.get("members")
    require(isinstance(classes, list) and all(isinstance(c, str) for c in classes), "classes",
            "a list of class names", classes)
    require(isinstance(members, list), "members", "a list of member objects", members)
    for index, member in enumerate(members):
        key = f"members[{index}]"
        require(isinstance(member, dict), key, "an object", member)
        require(isinstance(member.get("onnx"), str), f"{key}.onnx", "a path (text)", member.get("onnx"))
        for name in ("weights",):
            require(member.get(name) is None or isinstance(member[name], str), f"{key}.{name}", "a path or null",
                    member.get(name))
        seed = member.get("seed")
        require(seed is None or (isinstance(seed, int) and not isinstance(seed, bool)), f"{key}.seed",
                "an integer or null", seed)
        require(isinstance(member.get("metrics", {}), dict), f"{key}.metrics", "an object", member.get("metrics"))
    size = data.get("image_size")
    require(size is None or (isinstance(size, list) and len(size) == 2 and all(
        isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in size)), "image_size",
        "[H, W] of positive integers or null", size)
    for name in ("layout", "name"):
        require(data.get(name) is None or isinstance(data[name], str), name, "text", data.get(name))
    for name in ("recipe", "postprocess"):
        require(isinstance(data.get(name, {}), dict), name, "an object", data.get(name))


CALIBRATION_KEYS = ("method", "pooled", "classes", "fit", "ece")


def validate_calibration(record: Any, source: str | None, key: str) -> None:
    """A member's ``calibration`` record as the module docstring describes it (empty: none);
    an :class:`InputError` names ``source`` and the key at fault, spelt from ``key``."""
    if not isinstance(record, dict):
        raise InputError(f"{key} must be an object, got {record!r}", source=source)
    if not record:
        return
    unknown = sorted(set(record) - set(CALIBRATION_KEYS))
    if unknown:
        raise InputError(f"{key}.{unknown[0]}: unknown calibration key (known: {', '.join(CALIBRATION_KEYS)})",
                         source=source)
    if "pooled" not in record:
        raise InputError(f"{key}.pooled is missing: the map of every class without its own", source=source)
    _check_knots(record["pooled"], source, f"{key}.pooled")
    classes = record.get("classes", {})
    if not isinstance(classes, dict):
        raise InputError(f"{key}.classes must be an object of class name → map, got {classes!r}", source=source)
    for name, knots in classes.items():
        _check_knots(knots, source, f"{key}.classes.{name}")
    for info in ("fit", "ece"):
        if info in record and not isinstance(record[info], dict):
            raise InputError(f"{key}.{info} must be an object, got {record[info]!r}", source=source)


def _check_knots(knots: Any, source: str | None, key: str) -> None:
    if not isinstance(knots, dict) or set(knots) != {"score", "probability"}:
        raise InputError(f"{key} must be an object with exactly the lists score and probability, got {knots!r}",
                         source=source)
    lists = [knots["score"], knots["probability"]]
    for name, values in zip(("score", "probability"), lists):
        if not isinstance(values, list) or not all(isinstance(v, (int, float)) and not isinstance(v, bool)
                                                   for v in values):
            raise InputError(f"{key}.{name} must be a list of numbers, got {values!r}", source=source)
        if not all(math.isfinite(v) and 0.0 <= v <= 1.0 for v in values):
            raise InputError(f"{key}.{name}: every value must lie in [0, 1]", source=source)
    score, probability = lists
    if len(score) < 2 or len(score) != len(probability):
        raise InputError(f"{key}: score and probability must be lists of one length >= 2 "
                         f"(got {len(score)} and {len(probability)})", source=source)
    if score[0] != 0.0 or score[-1] != 1.0 or any(b <= a for a, b in zip(score, score[1:])):
        raise InputError(f"{key}.score must rise strictly from 0 to 1", source=source)
    if any(b < a for a, b in zip(probability, probability[1:])):
        raise InputError(f"{key}.probability must never fall (the map is monotone)", source=source)

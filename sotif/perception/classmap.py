"""Class maps: let a detector trained on one taxonomy report in another (e.g. COCO → PeSOTIF).

A target class takes the highest probability among its source classes; a target with no source
gets probability 0. Names match case-insensitively with spaces, dashes and underscores ignored,
plus the aliases below, so `motorcycle` feeds PeSOTIF's `motor` and `stop sign` its `traffic_sign`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from sotif.data.files import read_json
from sotif.errors import InputError
from sotif.quantify.types import PESOTIF_CLASSES

# Source-class names (normalised) that feed each PeSOTIF class besides its own name.
ALIASES: dict[str, tuple[str, ...]] = {
    "bike": ("bicycle",),
    "motor": ("motorcycle", "motorbike"),
    "person": ("pedestrian",),
    "trafficsign": ("stopsign",),
    "trafficcone": ("cone",),
}

NAMED_TAXONOMIES: dict[str, tuple[str, ...]] = {"pesotif": PESOTIF_CLASSES}


def _norm(name: str) -> str:
    return "".join(ch for ch in name.lower() if ch.isalnum())


class ClassMap:
    """``apply`` turns ``(N, C_source)`` probabilities into ``(N, C_target)``."""

    def __init__(self, source_names: Sequence[str], target_names: Sequence[str],
                 sources_of: Mapping[str, Sequence[str]]):
        self.source_names = tuple(source_names)
        self.target_names = tuple(target_names)
        index = {name: i for i, name in enumerate(self.source_names)}
        self.sources: list[np.ndarray] = []
        for target in self.target_names:
            cols = [index[s] for s in sources_of.get(target, ()) if s in index]
            self.sources.append(np.asarray(sorted(set(cols)), dtype=np.int64))

    @classmethod
    def by_name(cls, source_names: Sequence[str], target_names: Sequence[str]) -> ClassMap:
        """Match target classes to source classes by (normalised) name and the alias table."""
        by_norm: dict[str, list[str]] = {}
        for s in source_names:
            by_norm.setdefault(_norm(s), []).append(s)
        sources_of = {}
        for t in target_names:
            keys = (_norm(t),) + ALIASES.get(_norm(t), ())
            sources_of[t] = [s for k in keys for s in by_norm.get(k, [])]
        return cls(source_names, target_names, sources_of)

    @classmethod
    def from_file(cls, path: str | Path, source_names: Sequence[str]) -> ClassMap:
        """A JSON object ``{"target class": ["source class", ...], ...}`` in target order."""
        path = Path(path)
        data = read_json(path, "class map")
        if not isinstance(data, dict) or not all(
                isinstance(v, list) and all(isinstance(s, str) for s in v) for v in data.values()):
            raise InputError('class map must be a JSON object {"target": ["source", ...]}', source=str(path))
        if not data or not all(data.values()):
            raise InputError('class map needs at least one target class, each with at least one source class',
                             source=str(path))
        unknown = sorted({s for v in data.values() for s in v} - set(source_names))
        if unknown:
            raise InputError(f"class map names source classes the model lacks: {', '.join(unknown)}",
                             source=str(path))
        return cls(source_names, list(data), data)

    def apply(self, probs: np.ndarray) -> np.ndarray:
        out = np.zeros((probs.shape[0], len(self.target_names)), dtype=probs.dtype)
        for t, cols in enumerate(self.sources):
            if cols.size == 1:
                out[:, t] = probs[:, cols[0]]
            elif cols.size:
                out[:, t] = probs[:, cols].max(axis=1)
        return out

    def describe(self) -> dict[str, list[str]]:
        return {t: [self.source_names[c] for c in cols] for t, cols in zip(self.target_names, self.sources)}


def resolve_target_classes(spec: str) -> tuple[str, ...]:
    """``pesotif`` or a comma-separated list of class names."""
    if _norm(spec) in NAMED_TAXONOMIES:
        return NAMED_TAXONOMIES[_norm(spec)]
    names = tuple(n.strip() for n in spec.split(",") if n.strip())
    if not names:
        raise InputError(f"--classes needs 'pesotif' or a comma-separated list, got {spec!r}")
    return names

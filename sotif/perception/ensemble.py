"""The Deep Ensemble runner: one frame in, T members' detections and the ensemble objects out.

A member is anything that satisfies :class:`~sotif.perception.detector.Detector`. Pre-processing
is done once per distinct input spec, the members run concurrently (ONNX Runtime releases the GIL
during inference), all at once unless told how many at once (``concurrency``, :meth:`Ensemble.with_pool`),
and each member's candidates go through its calibration (if it has one), class mapping and NMS
before BSAS-excl merges them. A :class:`~sotif.perception.detector.TwoPhaseDetector` (an ONNX
member) runs only its forward pass on the pool's threads; its outputs are decoded on the thread
that collects the members. An ensemble is a context manager: leaving it
closes its thread pool and the sessions it opened.
"""

from __future__ import annotations

import copy
import hashlib
import pickle
import threading
import time
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor, TimeoutError as FutureTimeout
from contextlib import ExitStack
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np

from sotif.data.files import read_text
from sotif.data.manifest import EnsembleManifest, load_manifest
from sotif.errors import InputError
from sotif.perception.backends.onnx import OnnxDetector, resolve_providers
from sotif.perception.calibration import MemberCalibration
from sotif.perception.classmap import ClassMap
from sotif.perception.detector import (
    Detector,
    InputSpec,
    Transform,
    TwoPhaseDetector,
    preprocess,
    preprocess_settings,
)
from sotif.perception.layouts import LAYOUTS
from sotif.quantify.entropy import DEFAULT_PENALTY, DEFAULT_THRESHOLDS, validate_thresholds
from sotif.quantify.merge import DEFAULT_AFFINITY, Assignment, Representative, merge_members
from sotif.quantify.nms import nms_members
from sotif.quantify.scores import DEFAULT_SCORE, LogisticScore, risk_score
from sotif.quantify.types import EnsembleObjects, MemberDetections


@dataclass(frozen=True)
class PostprocessConfig:
    """Everything between raw candidates and ensemble objects (Table II defaults)."""

    conf_threshold: float = 0.25
    iou_threshold: float = 0.45
    agnostic: bool = False
    max_det: int = 300
    affinity_threshold: float = DEFAULT_AFFINITY
    penalty: float = DEFAULT_PENALTY
    thresholds: tuple[float, float] = DEFAULT_THRESHOLDS
    representative: Representative = "mean"
    assignment: Assignment = "first"
    score: str = DEFAULT_SCORE          # the risk score the levels follow; thresholds are on its scale
    learned: LogisticScore | None = None  # the fitted model of the "learned" score

    def __post_init__(self) -> None:
        for name in ("conf_threshold", "iou_threshold", "affinity_threshold"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise InputError(f"{name.replace('_', ' ')} must lie in [0, 1], got {value}")
        if not 0.0 <= self.penalty < float("inf"):
            raise InputError(f"penalty factor must be a finite number >= 0, got {self.penalty}")
        if isinstance(self.max_det, bool) or not isinstance(self.max_det, int) or self.max_det < 1:
            raise InputError(f"max_det must be an integer >= 1, got {self.max_det!r}")
        spec = risk_score(self.score)
        try:
            # An unbounded score's sensible range depends on C and T (E* ≤ C·ln 2·(1 + f_p·(T − 1))),
            # which the merge and the config check where they know them; a bounded score's range is
            # fixed, so thresholds it can never reach are refused here.
            (spec.validate_thresholds if spec.upper is not None else validate_thresholds)(self.thresholds)
        except ValueError as exc:
            raise InputError(str(exc)) from None
        if spec.fitted and self.learned is None:
            raise InputError(f"the {self.score} score needs its fitted model (a thresholds file written by "
                             "`sotif evaluate calibrate --fit-score`)")


@dataclass(frozen=True)
class MemberFault:
    member: int
    name: str
    kind: str       # "raised", "invalid_output" (NaN, out-of-range) or "deadline"
    message: str


# The ensembles the package ships, by name: their folders under sotif/assets/.
SHIPPED_ENSEMBLES = {
    "builtin": "builtin",        # synthetic world only (sotif synth train-builtin)
    "coco-mixed": "coco_mixed",  # four public COCO-80 detectors of four architectures, for real images
}


def shipped_manifest_path(name: str) -> Path:
    if name not in SHIPPED_ENSEMBLES:
        raise InputError(f"no shipped ensemble {name!r}; choose from {', '.join(SHIPPED_ENSEMBLES)}")
    return Path(str(resources.files("sotif") / "assets" / SHIPPED_ENSEMBLES[name] / "ensemble.json"))


def builtin_manifest_path() -> Path:
    return shipped_manifest_path("builtin")


class Ensemble:
    """T detectors reporting in one taxonomy.

    ``class_names`` sets the output taxonomy (e.g. PeSOTIF's 11 classes); each member's classes are
    mapped onto it by name (:class:`ClassMap`), or by ``class_map_file``. Without it, all members
    must share their class list. ``calibrations`` (one per member, None for a member without)
    map each member's raw class scores before anything else sees them. Members passed in stay
    their caller's to close; those :meth:`from_paths` opens are closed with the ensemble.
    """

    def __init__(self, members: Sequence[Detector], *, class_names: Sequence[str] | None = None,
                 class_map_file: str | Path | None = None, config: PostprocessConfig = PostprocessConfig(),
                 concurrency: int | None = None, calibrations: Sequence[MemberCalibration | None] | None = None):
        if not members:
            raise InputError("an ensemble needs at least one member model")
        _check_detectors(members)
        self.members = list(members)
        self.member_names = [m.name for m in self.members]
        self.config = config
        calibrations = list(calibrations) if calibrations is not None else [None] * len(self.members)
        if len(calibrations) != len(self.members):
            raise ValueError(f"{len(calibrations)} calibrations for {len(self.members)} members")
        self.calibrations = [None if c is None else c.columns(m.class_names)
                             for c, m in zip(calibrations, self.members)]
        self.class_maps: list[ClassMap | None] = []
        if class_map_file is not None:
            maps = [ClassMap.from_file(class_map_file, m.class_names) for m in self.members]
            self.class_names = maps[0].target_names
            self.class_maps = maps
        elif class_names is not None:
            self.class_names = tuple(class_names)
            for m in self.members:
                cmap = ClassMap.by_name(m.class_names, self.class_names)
                if not any(cols.size for cols in cmap.sources):
                    raise InputError(f"none of the classes {', '.join(self.class_names)} exists in the model",
                                     source=m.name)
                identity = m.class_names == self.class_names
                self.class_maps.append(None if identity else cmap)
        else:
            self.class_names = self.members[0].class_names
            for m in self.members:
                if len(m.class_names) != len(self.class_names):
                    raise InputError(f"has {len(m.class_names)} classes but {self.members[0].name} has "
                                     f"{len(self.class_names)}; use --classes to map them onto one taxonomy",
                                     source=m.name)
            self.class_maps = [None] * len(self.members)
        # All at once by default. On two cores, two at a time finished the loop's frames about
        # 0.4 ms sooner while the machine was quiet, but 0.9 ms later (median of 25 paired runs)
        # while it was busy: with a member per core, a core that the host slows holds up its members
        # alone, where five threads move to whichever core is free (sotif bench ensemble compares).
        self._concurrency = concurrency or len(self.members)
        self._start_pool()

    def _start_pool(self) -> None:
        # Twice the members: a member stuck past its deadline keeps its thread, not the next frame's.
        self._pool = ThreadPoolExecutor(max_workers=2 * len(self.members))
        self._slots = _Slots(self._concurrency)
        self._resources = ExitStack()
        self._resources.callback(self._pool.shutdown, wait=False)

    def __getstate__(self) -> dict:
        """Everything but the thread pool: an ensemble pickles (its ONNX members with their model
        bytes) to be rebuilt in a worker process or on another machine."""
        return {k: v for k, v in self.__dict__.items() if k not in ("_pool", "_slots", "_resources")}

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._start_pool()
        for member in {id(m): m for m in self.members}.values():   # the copy owns its unpickled members
            if hasattr(member, "close"):
                self._resources.callback(member.close)

    @classmethod
    def from_paths(cls, paths: Sequence[str | Path], *, layout=None, names_file: str | Path | None = None,
                   device: str = "cpu", threads: int = 1, **kwargs) -> Ensemble:
        return cls._open([(path, layout, {}) for path in paths], names_file=names_file, device=device,
                         threads=threads, **kwargs)

    @classmethod
    def _open(cls, members: Sequence[tuple[str | Path, str | None, dict]], *, names_file: str | Path | None = None,
              device: str = "cpu", threads: int = 1, **kwargs) -> Ensemble:
        """Members given as (ONNX path, layout or None, checked pre-processing keys)."""
        providers = resolve_providers(device)
        names = None
        if names_file is not None:
            names = [ln.strip() for ln in read_text(names_file, "class names file").splitlines() if ln.strip()]
            if not names:
                raise InputError("class names file is empty", source=str(names_file))
        loaded: dict[tuple, OnnxDetector] = {}
        detectors = []
        for path, layout, stated in members:
            key = (Path(path).resolve(), layout, tuple(sorted(stated.items())))
            # The same file listed T times is still T members, but one session serves them all.
            det = loaded.get(key) or OnnxDetector(path, layout=layout, class_names=names, preprocessing=stated,
                                                  providers=providers, threads=threads, name=str(path))
            loaded[key] = det
            detectors.append(det)
        ensemble = cls(detectors, **kwargs)
        for det in loaded.values():
            ensemble._resources.callback(det.close)
        ensemble.member_names = [f"member {t} ({path})" for t, (path, _, _) in enumerate(members)]
        return ensemble

    @classmethod
    def from_manifest(cls, manifest: str | Path | EnsembleManifest, **kwargs) -> Ensemble:
        """The manifest's members, each with its own layout and pre-processing where it states them."""
        m = manifest if isinstance(manifest, EnsembleManifest) else load_manifest(manifest)
        if kwargs.get("config") is None:
            kwargs["config"] = PostprocessConfig(**m.postprocess)   # what the ensemble was calibrated for
        kwargs.setdefault("class_names", None)
        if kwargs["class_names"] is None:
            kwargs["class_names"] = m.classes
        source = str(m.path) if m.path is not None else None
        members = []
        for t, (path, entry) in enumerate(zip(m.member_paths(), m.members)):
            layout = m.member_layout(t)
            if layout is not None and layout not in LAYOUTS:
                raise InputError(f"members[{t}].layout: unknown layout {layout!r}; choose from {', '.join(LAYOUTS)}",
                                 source=source)
            stated = preprocess_settings(entry.preprocess, source, lambda key, t=t: f"members[{t}].preprocess.{key}")
            members.append((path, layout, stated))
        kwargs["calibrations"] = [MemberCalibration.from_record(entry.calibration, source, f"members[{t}].calibration")
                                  for t, entry in enumerate(m.members)]
        return cls._open(members, **kwargs)

    @classmethod
    def named(cls, name: str, **kwargs) -> Ensemble:
        """A shipped ensemble (:data:`SHIPPED_ENSEMBLES`): ``builtin`` or ``coco-mixed``."""
        path = shipped_manifest_path(name)
        if not path.is_file():
            raise InputError(f"the shipped ensemble {name!r} is not installed; pass --models or --ensemble",
                             source=str(path))
        return cls.from_manifest(path, **kwargs)

    @classmethod
    def builtin(cls, **kwargs) -> Ensemble:
        return cls.named("builtin", **kwargs)

    def with_members(self, members: Sequence[Detector]) -> Ensemble:
        """This ensemble with ``members`` in place of its own, one for one (e.g. members wrapped for
        fault injection), sharing its taxonomy, class maps, member names, settings and thread pool.
        Closing the result closes nothing: this ensemble still owns the pool and the sessions."""
        if len(members) != len(self.members):
            raise ValueError(f"{len(members)} members in place of {len(self.members)}")
        _check_detectors(members)
        for new, old in zip(members, self.members):
            if tuple(new.class_names) != tuple(old.class_names):
                raise ValueError(f"{new.name} reports other classes than the member it replaces")
        view = copy.copy(self)
        view.members = list(members)
        view._resources = ExitStack()
        return view

    def fingerprint(self) -> str:
        """A digest of what decides the objects (the members' models, taxonomy, class maps,
        calibrations, post-processing), not of how many members run at once: two runs whose
        ensembles have the same fingerprint give the same detections."""
        state = self.__getstate__()
        state.pop("_concurrency")
        return hashlib.sha256(pickle.dumps(state, protocol=5)).hexdigest()

    def with_pool(self, size: int) -> Ensemble:
        """This ensemble running at most ``size`` members at once, in a pool of its own (a copy
        pickled to a worker keeps the size): a worker given its share of the cores does not
        oversubscribe them. Closing the result shuts that pool only."""
        view = copy.copy(self)
        view._concurrency = size
        view._start_pool()
        return view

    def __len__(self) -> int:
        return len(self.members)

    def member_candidates(self, image: np.ndarray) -> list[MemberDetections]:
        """Every member's candidates, calibrated and class-mapped, before NMS; a failing member raises."""
        return self._run_members(image, deadline_s=None, tolerate_faults=False)[0]

    def tolerant_member_candidates(self, image: np.ndarray, deadline_s: float | None = None
                                   ) -> tuple[list[MemberDetections], list[MemberFault]]:
        """As :meth:`member_candidates`, but a member that raises, returns invalid values or misses
        the deadline contributes no detections (so every object's d drops and eq 4 penalises it)
        and is reported as a fault instead."""
        return self._run_members(image, deadline_s, tolerate_faults=True)

    def _run_members(self, image, deadline_s, tolerate_faults):
        if image is None or image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
            raise InputError("expected a BGR uint8 image of shape (H, W, 3)")
        tensors: dict[InputSpec, tuple[np.ndarray, Transform]] = {}
        for m in self.members:
            if m.spec not in tensors:
                tensors[m.spec] = preprocess(image, m.spec)
        start = time.perf_counter()
        # A class map can only lower the winning score (it keeps a subset of classes), so filtering
        # at the confidence threshold before mapping drops nothing NMS would have kept; a calibrated
        # member filters where its maps reach the threshold.
        conf = self.config.conf_threshold
        floors = [conf if c is None else c.raw_floor(conf) for c in self.calibrations]
        tickets = [_Ticket() for _ in self.members]
        two_phase = [_two_phase(m) for m in self.members]
        futures = [self._pool.submit(self._slots.run, ticket, m.infer, tensors[m.spec][0]) if apart else
                   self._pool.submit(self._slots.run, ticket, m.candidates, *tensors[m.spec], t, self.member_names[t],
                                     floor)
                   for t, (m, floor, ticket, apart) in enumerate(zip(self.members, floors, tickets, two_phase))]
        out: list[MemberDetections] = []
        faults: list[MemberFault] = []
        for t, (future, cmap, calibration) in enumerate(zip(futures, self.class_maps, self.calibrations)):
            try:
                left = None if deadline_s is None else max(0.0, deadline_s - (time.perf_counter() - start))
                dets = future.result(timeout=left)
                if two_phase[t]:
                    m = self.members[t]
                    dets = m.decode(dets, tensors[m.spec][1], t, self.member_names[t], floors[t])
            except Exception as exc:
                if not tolerate_faults:
                    raise
                self._slots.give_back(tickets[t])   # given up on: a stuck member keeps no slot
                kind = "deadline" if isinstance(exc, FutureTimeout) else (
                    "invalid_output" if isinstance(exc, InputError) else "raised")
                faults.append(MemberFault(t, self.member_names[t], kind, str(exc) or type(exc).__name__))
                out.append(MemberDetections.empty(len(self.class_names), t, self.member_names[t]))
                continue
            if calibration is not None:
                dets = MemberDetections.validated(dets.boxes, calibration.apply(dets.probs), t, dets.name)
            if cmap is not None:
                dets = MemberDetections(dets.boxes, cmap.apply(dets.probs), t, dets.name)
            out.append(dets)
        return out, faults

    def member_detections(self, image: np.ndarray) -> list[MemberDetections]:
        return self.suppress(self.member_candidates(image))

    def suppress(self, candidates: Sequence[MemberDetections]) -> list[MemberDetections]:
        """Per-member NMS with this ensemble's settings."""
        c = self.config
        return nms_members(candidates, c.iou_threshold, c.conf_threshold, c.agnostic, c.max_det)

    def merge(self, members: Sequence[MemberDetections]) -> EnsembleObjects:
        c = self.config
        return merge_members(members, affinity_threshold=c.affinity_threshold, penalty=c.penalty,
                             thresholds=c.thresholds, representative=c.representative,
                             assignment=c.assignment, class_names=self.class_names, score=c.score,
                             learned=c.learned)

    def __call__(self, image: np.ndarray) -> EnsembleObjects:
        return self.merge(self.member_detections(image))

    def close(self) -> None:
        """Shut the thread pool down and close the sessions :meth:`from_paths` opened; idempotent.
        A member stuck past its deadline is not waited for."""
        self._resources.close()

    def __enter__(self) -> Ensemble:
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()


class _Ticket:
    """One member's claim on a slot for one frame: waiting, running (holding a slot) or done."""

    __slots__ = ("state",)

    def __init__(self) -> None:
        self.state = "waiting"


class _Slots:
    """At most ``count`` members running at once. A member the frame has given up on (past its
    deadline) gives its slot back then, so a stuck member cannot starve the frames after it, and
    one given up on before it started never runs."""

    def __init__(self, count: int):
        if count < 1:
            raise ValueError(f"at least one member must run at a time, got {count}")
        self._free = threading.Semaphore(count)
        self._lock = threading.Lock()

    def run(self, ticket: _Ticket, work, *args):
        self._free.acquire()
        with self._lock:
            starts = ticket.state == "waiting"
            if starts:
                ticket.state = "running"
        if not starts:
            self._free.release()
            raise FutureTimeout("given up on before it started")
        try:
            return work(*args)
        finally:
            self.give_back(ticket)

    def give_back(self, ticket: _Ticket) -> None:
        """``ticket``'s slot, once, whoever asks first (the member when done, the frame when it
        gives up on it)."""
        with self._lock:
            held = ticket.state == "running"
            ticket.state = "done"
        if held:
            self._free.release()


_TWO_PHASE: dict[type, bool] = {}


def _two_phase(member: Detector) -> bool:
    """Whether ``member`` is a :class:`TwoPhaseDetector`, asked once per class: the protocol's
    own check takes some 25 µs, too long to ask of every member on every frame."""
    kind = type(member)
    if kind not in _TWO_PHASE:
        _TWO_PHASE[kind] = isinstance(member, TwoPhaseDetector)
    return _TWO_PHASE[kind]


def _check_detectors(members: Sequence[Detector]) -> None:
    for m in members:
        if not isinstance(m, Detector):
            raise TypeError(f"{m!r} is not a Detector (name, class_names, spec, candidates)")

"""One configuration tree for every command, with one precedence rule and the origin of every value.

    RunConfig
      ensemble     EnsembleConfig      the members (models, a manifest, or the built-in), taxonomy, device
      postprocess  PostprocessConfig   NMS, BSAS-excl θ_aff, eq 4's f_p, eq 5's θ_lm/θ_mh
      evaluation   MatchRule           PeSOTIF matching and which levels count as warned
      calibration  CalibrationConfig   the FAR ceiling of `sotif evaluate calibrate`
      loop         LoopConfig          tracker, ranging, risk, stage budgets, potential field, relevance
      mpc          MPCConfig           eq 20's horizons, weights and actuator bounds
      planning     PlanningConfig      planner(s), solver(s), the scripted cases' time budget
      scenario     ScenarioConfig      {"name": ..., <that scenario's parameters>}
      sweep        SweepConfig         `sotif sweep`: the grid, the heat maps' axes, the backend and workers
      parallel     ParallelConfig      where detect/evaluate/ensemble evaluate run frames: local, processes, ray
      world        WorldConfig         the rendered world's seed and trigger conditions
      faults       FaultsConfig        faults to inject, KIND@START[-STOP][:ARG]
      plant        PlantSetup          the vehicle plant: the model in process, or over CAN (bus, channel, DBC, clock)
      limits       ResourceLimits      image and model-input pixels, scenario steps, MPC horizon (README: Limits)

Every field follows one rule: code defaults (Table II) < the ensemble manifest's recommended
post-processing < the config file (JSON or TOML) < command-line options. θ_lm/θ_mh live once, in
``postprocess.thresholds``; the tracker's levels follow them (``loop.tracker.thresholds`` is derived,
not a key). Loading and writing back are generic over dataclass fields: an unknown key, a value of
the wrong type, a NaN or infinite number, or a value a stage's own constructor rejects is an
:class:`InputError` naming the layer it came from (a file, an option) and the dotted key.
"""

from __future__ import annotations

import dataclasses
import json
import math
import tomllib
import types
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any, Literal, Union, get_args, get_origin, get_type_hints

from sotif.data.files import parse_json, read_text
from sotif.data.limits import ResourceLimits, check_threads
from sotif.data.manifest import EnsembleManifest, load_manifest
from sotif.errors import InputError
from sotif.evaluation.calibration import read_thresholds
from sotif.evaluation.protocol import MatchRule
from sotif.outputs import write_text_atomic
from sotif.parallel import ParallelConfig
from sotif.perception.ensemble import SHIPPED_ENSEMBLES, Ensemble, PostprocessConfig, shipped_manifest_path
from sotif.planning.mpc import MPCConfig
from sotif.quantify.entropy import max_entropy
from sotif.quantify.scores import DEFAULT_SCORE, risk_score
from sotif.runtime.faults import Fault
from sotif.runtime.loop import LoopConfig
from sotif.runtime.plant import PlantSetup
from sotif.runtime.session import MAX_PLANNING_OBJECTS, RunOptions
from sotif.scenario.registry import DEFAULT_SCENARIO, get_scenario
from sotif.scenario.sweep import SweepConfig
from sotif.sil import InterfaceFault
from sotif.synth.triggers import Trigger

DEFAULT_ORIGIN = "default"
CONFIG_FILE = "config.json"
# Keys that follow another one instead of being set: one value drives every level of a run.
DERIVED = {"loop.tracker.thresholds": "postprocess.thresholds"}


# --------------------------------------------------------------------- the sections sotif owns
@dataclass(frozen=True)
class EnsembleConfig:
    """Which members run: ``models`` (ONNX files), else ``manifest`` (an ensemble.json, or the name of
    a shipped one: ``builtin``, ``coco-mixed``), else the command's default (``coco-mixed`` for real
    images, ``builtin`` for the synthetic world). ``classes`` is the output taxonomy (default: the
    members' own; the dataset's when evaluating), ``class_map`` a JSON file of target → source
    classes; ``names`` and ``layout`` apply to ``models`` (a manifest names its own)."""

    models: tuple[str, ...] = ()
    manifest: str | None = None
    classes: tuple[str, ...] | None = None
    class_map: str | None = None
    names: str | None = None
    layout: str | None = None
    device: str = "cpu"
    threads: int = 1
    allow_outside_paths: bool = False   # a manifest's members may lie outside its folder

    def __post_init__(self) -> None:
        if self.models and self.manifest is not None:
            raise InputError("give models or manifest, not both")
        if self.classes is not None and not self.classes:
            raise InputError("classes needs at least one class name")
        check_threads(self.threads)


@dataclass(frozen=True)
class CalibrationConfig:
    far_ceiling: float = 0.15   # highest acceptable FAR of high-level warnings

    def __post_init__(self) -> None:
        if not 0.0 <= self.far_ceiling <= 1.0:
            raise InputError(f"far_ceiling must lie in [0, 1], got {self.far_ceiling}")


PlannerChoice = Literal["puadm", "baseline", "both"]
SolverChoice = Literal["realtime", "reference", "both"]


@dataclass(frozen=True)
class PlanningConfig:
    """``both`` runs both planners (``simulate``, ``demo``) or both solvers and their deviation
    (``simulate``). ``time_budget_ms`` is the scripted cases' per-step budget (``null``: none, so
    results do not depend on machine load); the online loop's is ``loop.budgets.planning_ms``."""

    planner: PlannerChoice = "puadm"
    solver: SolverChoice = "realtime"
    time_budget_ms: float | None = None

    def __post_init__(self) -> None:
        if self.time_budget_ms is not None and not self.time_budget_ms > 0:
            raise InputError(f"time_budget_ms must be > 0, got {self.time_budget_ms}")


@dataclass(frozen=True)
class WorldConfig:
    seed: int = 0                       # backdrop and per-frame noise of the rendered world
    triggers: tuple[Trigger, ...] = ()  # trigger conditions over the whole run

    def __post_init__(self) -> None:
        if self.seed < 0:
            raise InputError(f"seed must be >= 0, got {self.seed}")


@dataclass(frozen=True)
class FaultsConfig:
    inject: tuple[str, ...] = ()   # e.g. "member_raise@10-20:2", "corrupt_frame@40-44", "can_drop@10-19"

    def __post_init__(self) -> None:
        self.parsed()   # a spec that does not parse is refused here, with its key, not mid-run

    def parsed(self) -> tuple[Fault | InterfaceFault, ...]:
        return tuple(Fault.parse(text) for text in self.inject)


@dataclass(frozen=True)
class ScenarioConfig:
    """A registered scenario and its parameters, written flat: ``{"name": ..., <params>}``."""

    name: str = DEFAULT_SCENARIO
    params: Any = field(default_factory=lambda: get_scenario(DEFAULT_SCENARIO)())

    def to_config(self) -> dict[str, Any]:
        return {"name": self.name, **to_dict(self.params)}

    @classmethod
    def from_config(cls, value: Any, key: str, loader: _Loader) -> ScenarioConfig:
        loader.expect_table(value, key)
        name = loader.load(str, value.get("name", DEFAULT_SCENARIO), f"{key}.name")
        try:
            params_type = get_scenario(name)
        except InputError as exc:
            raise InputError(f"{key}.name: {exc}", source=loader.origin(f"{key}.name")) from None
        params = {k: v for k, v in value.items() if k != "name"}
        return cls(name, loader.load(params_type, params, key))


@dataclass(frozen=True)
class RunConfig:
    ensemble: EnsembleConfig = field(default_factory=EnsembleConfig)
    postprocess: PostprocessConfig = field(default_factory=PostprocessConfig)
    evaluation: MatchRule = field(default_factory=MatchRule)
    calibration: CalibrationConfig = field(default_factory=CalibrationConfig)
    loop: LoopConfig = field(default_factory=LoopConfig)
    # The loop builds a solver for every object count up to this before the run starts.
    mpc: MPCConfig = field(default_factory=lambda: MPCConfig(max_objects=MAX_PLANNING_OBJECTS))
    planning: PlanningConfig = field(default_factory=PlanningConfig)
    scenario: ScenarioConfig = field(default_factory=ScenarioConfig)
    sweep: SweepConfig = field(default_factory=SweepConfig)
    parallel: ParallelConfig = field(default_factory=ParallelConfig)
    world: WorldConfig = field(default_factory=WorldConfig)
    faults: FaultsConfig = field(default_factory=FaultsConfig)
    plant: PlantSetup = field(default_factory=PlantSetup)
    limits: ResourceLimits = field(default_factory=ResourceLimits)

    def __post_init__(self) -> None:
        self.limits.check_run(self.scenario.params.max_steps, self.mpc.horizon)
        tracker = replace(self.loop.tracker, thresholds=self.postprocess.thresholds)
        object.__setattr__(self, "loop", replace(self.loop, tracker=tracker))


# ------------------------------------------------------------------ generic loading and dumping
def to_dict(obj: Any, key: str = "") -> Any:
    """A config object as JSON-ready data (tables, lists, numbers, strings, null), derived keys left out."""
    if hasattr(obj, "to_config"):
        return obj.to_config()
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_dict(getattr(obj, f.name), _join(key, f.name)) for f in fields(obj)
                if f.init and _join(key, f.name) not in DERIVED}
    if isinstance(obj, Mapping):
        return {str(k): to_dict(v) for k, v in obj.items()}
    if isinstance(obj, (tuple, list)):
        return [to_dict(v) for v in obj]
    if obj is None or isinstance(obj, (bool, int, float, str)):
        return obj
    raise TypeError(f"{key or 'config'}: {type(obj).__name__} is not a config value")


def from_mapping(cls: type, data: Mapping[str, Any], source: str = DEFAULT_ORIGIN) -> Any:
    """``cls`` (a config dataclass) built from nested ``data`` that came from ``source``."""
    origins = {key: (0, source) for key in _flatten(data)}
    return _Loader(origins).load(cls, data, "")


def _join(key: str, name: str) -> str:
    return f"{key}.{name}" if key else name


class _Loader:
    """Converts nested data into a type, naming the key and its origin in every error."""

    def __init__(self, origins: Mapping[str, tuple[int, str]]):
        self.origins = origins

    def origin(self, key: str) -> str:
        """The layer(s) that set ``key`` or anything below it, lowest precedence first."""
        key = key.split("[")[0]   # an item of a list comes from where the list came from
        found = sorted({o for k, o in self.origins.items() if k == key or k.startswith(f"{key}.") or not key})
        named = [name for _, name in found if name != DEFAULT_ORIGIN] or [DEFAULT_ORIGIN]
        return ", ".join(dict.fromkeys(named))

    def error(self, key: str, message: str) -> InputError:
        return InputError(f"{key}: {message}" if key else message, source=self.origin(key))

    def expect_table(self, value: Any, key: str) -> None:
        if not isinstance(value, Mapping):
            raise self.error(key, f"expected a table of settings, got {value!r}")

    def load(self, tp: Any, value: Any, key: str) -> Any:
        if isinstance(tp, type) and hasattr(tp, "from_config"):
            return tp.from_config(value, key, self)
        if dataclasses.is_dataclass(tp):
            return self._dataclass(tp, value, key)
        origin, args = get_origin(tp), get_args(tp)
        if origin is Literal:
            if value not in args:
                raise self.error(key, f"expected one of {', '.join(map(repr, args))}, got {value!r}")
            return value
        if origin in (Union, types.UnionType):
            if value is None and type(None) in args:
                return None
            (inner,) = [a for a in args if a is not type(None)]
            return self.load(inner, value, key)
        if tp is Any:
            return value
        if tp is bool:
            if not isinstance(value, bool):
                raise self.error(key, f"expected true or false, got {value!r}")
            return value
        if tp is int:
            if isinstance(value, bool) or not isinstance(value, int):
                raise self.error(key, f"expected an integer, got {value!r}")
            return value
        if tp is float:
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise self.error(key, f"expected a number, got {value!r}")
            if not math.isfinite(value):
                raise self.error(key, f"must be a finite number, got {value!r}")
            return float(value)
        if tp is str:
            if not isinstance(value, str):
                raise self.error(key, f"expected a string, got {value!r}")
            return value
        if origin is tuple:
            return self._tuple(args, value, key)
        if origin is Mapping or origin is dict:
            self.expect_table(value, key)
            return types.MappingProxyType({self.load(args[0], k, key): self.load(args[1], v, _join(key, k))
                                           for k, v in value.items()})
        raise TypeError(f"{key}: config type {tp!r} is not supported")

    def _tuple(self, args: tuple, value: Any, key: str) -> tuple:
        if not isinstance(value, (list, tuple)):
            raise self.error(key, f"expected a list, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(self.load(args[0], v, f"{key}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise self.error(key, f"expected {len(args)} values, got {len(value)}")
        return tuple(self.load(a, v, f"{key}[{i}]") for i, (a, v) in enumerate(zip(args, value)))

    def _dataclass(self, cls: type, value: Any, key: str) -> Any:
        self.expect_table(value, key)
        hints = get_type_hints(cls)
        names = [f.name for f in fields(cls) if f.init and _join(key, f.name) not in DERIVED]
        for name in value:
            if _join(key, name) in DERIVED:
                raise self.error(_join(key, name), f"follows {DERIVED[_join(key, name)]}; set that instead")
            if name not in names:
                raise self.error(_join(key, name), f"unknown key (expected one of {', '.join(names)})")
        kwargs = {name: self.load(hints[name], value[name], _join(key, name)) for name in names if name in value}
        try:
            return cls(**kwargs)
        except ValueError as exc:   # the stage's own range checks
            raise self.error(key, str(exc)) from None


# ------------------------------------------------------------------------- layers and precedence
@dataclass(frozen=True)
class Layer:
    """One source of settings: a file, a command-line option, a manifest, the defaults."""

    name: str
    values: Mapping[str, Any]   # nested, as in a config file


def nest(dotted: Mapping[str, Any]) -> dict[str, Any]:
    """``{"a.b": 1}`` → ``{"a": {"b": 1}}``."""
    out: dict[str, Any] = {}
    for key, value in dotted.items():
        *parents, leaf = key.split(".")
        node = out
        for part in parents:
            node = node.setdefault(part, {})
        node[leaf] = value
    return out


def _flatten(values: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """Dotted leaves; an empty table sets nothing (a bare ``[postprocess]`` keeps the manifest's)."""
    out: dict[str, Any] = {}
    for name, value in values.items():
        key = _join(prefix, str(name))
        if isinstance(value, Mapping):
            out.update(_flatten(value, key))
        else:
            out[key] = value
    return out


def _merge(layers: Sequence[Layer]) -> tuple[dict[str, Any], dict[str, tuple[int, str]]]:
    """Dotted leaves, each from the last layer that sets it, with (rank, layer name) per leaf."""
    merged: dict[str, Any] = {}
    origins: dict[str, tuple[int, str]] = {}
    for rank, layer in enumerate(layers):
        for key, value in _flatten(layer.values).items():
            # A leaf replaces a table of the same name and the other way round.
            parts = key.split(".")
            replaced = [k for k in merged if k.startswith(f"{key}.")]
            replaced += [p for p in (".".join(parts[:i]) for i in range(1, len(parts))) if p in merged]
            for k in replaced:
                del merged[k], origins[k]
            merged[key] = value
            origins[key] = (rank, layer.name)
    return merged, origins


@dataclass(frozen=True)
class ResolvedConfig:
    """The config of one command, the manifest it read (once), and where every value came from."""

    config: RunConfig
    manifest: EnsembleManifest | None
    origins: Mapping[str, str]

    def origin(self, key: str) -> str:
        return self.origins.get(key, DEFAULT_ORIGIN)

    def to_dict(self) -> dict[str, Any]:
        return to_dict(self.config)


def resolve(layers: Sequence[Layer], *, defaults: Mapping[str, Any] | None = None,
            use_manifest: bool = True, default_ensemble: Mapping[str, Any] | None = None) -> ResolvedConfig:
    """The config of ``layers`` (lowest precedence first: the config file, then options) over the
    ensemble manifest's recommended post-processing over ``defaults`` (a command's own, dotted
    keys) over the tree's. ``use_manifest``: read the manifest (when no models are named), once.
    ``default_ensemble`` (dotted ``ensemble.*`` keys, e.g. a shipped manifest and its taxonomy)
    applies as one bundle, only when the layers name neither models nor a manifest.

    Thresholds are on the selected score's scale: unless a layer above the manifest sets them, or
    the manifest recommends them for that same score, they are the score's defaults."""
    user, _ = _merge(layers)
    defaults = dict(defaults or {})
    if use_manifest and not user.get("ensemble.models") and user.get("ensemble.manifest") is None:
        defaults.update(default_ensemble or {"ensemble.manifest": "builtin"})
    name = user.get("scenario.name", (defaults or {}).get("scenario.name", DEFAULT_SCENARIO))
    base = RunConfig()
    if isinstance(name, str) and name != base.scenario.name:
        try:
            base = RunConfig(scenario=ScenarioConfig(name, get_scenario(name)()))
        except InputError:
            pass   # the loader reports the unknown name with its origin
    below = [Layer(DEFAULT_ORIGIN, to_dict(base)), Layer(DEFAULT_ORIGIN, nest(defaults or {}))]
    manifest = _read_manifest({**defaults, **user}) if use_manifest else None
    if manifest is not None:
        below.append(Layer(str(manifest.path), {"postprocess": dict(manifest.postprocess)}))
    merged, origins = _merge(below + list(layers))
    score = merged.get("postprocess.score", DEFAULT_SCORE)
    set_by = origins.get("postprocess.thresholds", (0, DEFAULT_ORIGIN))[1]
    recommended_for = (manifest.postprocess.get("score", DEFAULT_SCORE) if manifest is not None
                       and set_by == str(manifest.path) else None)
    if set_by == DEFAULT_ORIGIN or (recommended_for is not None and recommended_for != score):
        merged["postprocess.thresholds"] = list(risk_score(score).default_thresholds)
        origins["postprocess.thresholds"] = (0, DEFAULT_ORIGIN)
    config = _Loader(origins).load(RunConfig, nest(merged), "")
    resolved = ResolvedConfig(config, manifest, {key: layer for key, (_, layer) in origins.items()})
    check_thresholds(resolved)
    return resolved


def _read_manifest(settings: Mapping[str, Any]) -> EnsembleManifest | None:
    """The named manifest (a path, or a shipped ensemble's name); none when models are named."""
    if settings.get("ensemble.models"):
        return None
    path = settings.get("ensemble.manifest")
    if not isinstance(path, str):
        return None   # a non-string: the loader reports it with its origin
    if path in SHIPPED_ENSEMBLES:
        shipped = shipped_manifest_path(path)
        if not shipped.is_file():
            raise InputError(f"the shipped ensemble {path!r} is not installed; pass --models or --ensemble FILE",
                             source=str(shipped))
        return load_manifest(shipped)
    return load_manifest(path, allow_outside_paths=settings.get("ensemble.allow_outside_paths") is True)


def check_thresholds(resolved: ResolvedConfig, num_classes: int | None = None, members: int | None = None) -> None:
    """θ_lm and θ_mh that were set (Table II's hold for any C) must lie in [0, max E*]: E* is never
    negative, and by eqs 3-4 it never exceeds C·ln 2·(1 + f_p·(T − 1)), so a threshold above that
    would switch its level off."""
    thresholds = resolved.config.postprocess.thresholds
    origin = resolved.origin("postprocess.thresholds")
    if origin == DEFAULT_ORIGIN or resolved.config.postprocess.score != DEFAULT_SCORE:
        return   # the defaults hold for any C; other scores' ranges are PostprocessConfig's to check
    top = math.inf
    if num_classes is not None and members is not None:
        top = max_entropy(num_classes) * (1.0 + resolved.config.postprocess.penalty * (members - 1))
    if not all(0.0 <= t <= top for t in thresholds):
        bound = ("[0, C·ln 2·(1 + f_p·(T − 1))]" if math.isinf(top) else
                 f"[0, {top:.4g}] (C·ln 2·(1 + f_p·(T − 1)), C = {num_classes} classes, T = {members} members)")
        raise InputError(f"postprocess.thresholds: θ_lm and θ_mh must lie in {bound}, got {list(thresholds)}",
                         source=origin)


# ----------------------------------------------------------------------------------- files
def read_config_file(path: str | Path) -> dict[str, Any]:
    """A config file: JSON (``.json``) or TOML (``.toml``), the tree's sections at the top level.

    A JSON object of scenario parameters alone (what ``sotif simulate --config`` read before the
    tree existed) is the ``scenario`` section.
    """
    path = Path(path)
    if path.suffix.lower() not in (".json", ".toml"):
        raise InputError("expected a .json or .toml config file", source=str(path))
    text = read_text(path, "config file")
    if path.suffix.lower() == ".toml":
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise InputError(f"not valid TOML ({exc})", source=str(path)) from None
    else:
        data = parse_json(text, str(path), "config file")
    if not isinstance(data, dict):
        raise InputError("a config file must hold a table of sections", source=str(path))
    sections = {f.name for f in fields(RunConfig)}
    scenario_keys = {f.name for f in fields(get_scenario(DEFAULT_SCENARIO))}
    if data and not set(data) & sections and set(data) <= scenario_keys:
        return {"scenario": data}
    return data


def thresholds_file_layer(path: str | Path, score: str | None) -> Layer:
    """What ``sotif evaluate calibrate`` wrote, as settings: the thresholds, their score and, for
    ``learned``, its model. ``score`` is the one asked for (None: the file's); a file calibrated
    for another score would put its thresholds on the wrong scale, so it is refused."""
    calibrated = read_thresholds(path)
    if score is not None and score != calibrated.score:
        raise InputError(f"holds thresholds of the {calibrated.score!r} score, but {score!r} is selected",
                         source=str(path))
    values: dict[str, Any] = {"postprocess.thresholds": list(calibrated.thresholds),
                              "postprocess.score": calibrated.score}
    if calibrated.model is not None:
        values["postprocess.learned"] = to_dict(calibrated.model)
    return Layer(str(path), nest(values))


def write_config(resolved: ResolvedConfig, out: str | Path) -> Path:
    """``out/config.json``: the whole tree, every value pinned, readable back with ``--config``."""
    return write_text_atomic(Path(out) / CONFIG_FILE, json.dumps(resolved.to_dict(), indent=2) + "\n")


# -------------------------------------------------------------------------- building the stages
def open_ensemble(resolved: ResolvedConfig, taxonomy: Iterable[str] | None = None) -> Ensemble:
    """The configured ensemble; ``taxonomy`` is the output classes when none are configured
    (evaluation scores in the dataset's). Thresholds are checked against its classes and members."""
    c = resolved.config
    e = c.ensemble
    classes = e.classes if e.classes is not None else (None if e.class_map or taxonomy is None else tuple(taxonomy))
    common = dict(device=e.device, threads=e.threads, config=c.postprocess, class_names=classes,
                  class_map_file=e.class_map)
    if e.models:
        ensemble = Ensemble.from_paths(list(e.models), layout=e.layout, names_file=e.names, **common)
    elif resolved.manifest is not None:
        ensemble = Ensemble.from_manifest(resolved.manifest, **common)
    else:
        raise InputError("no ensemble configured: pass --models or --ensemble")
    try:
        check_thresholds(resolved, len(ensemble.class_names), len(ensemble))
    except InputError:
        ensemble.close()
        raise
    return ensemble


def require_choice(resolved: ResolvedConfig, key: str, allowed: Sequence[str], command: str) -> str:
    """A value the tree allows but this command does not (e.g. ``planner = "both"`` for ``run``)."""
    section, name = key.split(".")
    value = getattr(getattr(resolved.config, section), name)
    if value not in allowed:
        raise InputError(f"{key}: {command} takes one of {', '.join(map(repr, allowed))}, got {value!r}",
                         source=resolved.origin(key))
    return value


def run_options(resolved: ResolvedConfig, planner: str, *, source: str | None = None,
                progress: bool = True) -> RunOptions:
    """What :func:`sotif.runtime.session.run_loop` needs, the whole tree included for the log."""
    c = resolved.config
    return RunOptions(planner=planner, solver=c.planning.solver, scenario=c.scenario.params,
                      triggers=c.world.triggers, seed=c.world.seed, faults=c.faults.parsed(), plant=c.plant,
                      loop=c.loop, mpc=c.mpc, source=source, progress=progress, config=resolved.to_dict())

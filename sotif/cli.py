"""The ``sotif`` command. Library modules never import this file.

Each subcommand is one ``_add_<name>`` function that builds its parser and sets ``func``; bad
input anywhere below raises :class:`sotif.errors.InputError`, which becomes one line on stderr
and exit status 2.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import signal
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path

from sotif.errors import InputError
from sotif.interrupts import Terminated, raise_if_interrupted, signals_as_interrupts

EXIT_BAD_INPUT = 2
# A batch command (over frames or images) that processed some of its input but not all: the
# results are written, the failures listed. None processed is bad input (exit 2, nothing written).
EXIT_PARTIAL = 3


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # argparse's own usage errors also exit 2, on one line
        self.exit(EXIT_BAD_INPUT, f"{self.prog}: error: {message}\n")


def _at_least(low: int) -> Callable[[str], int]:
    """An argparse type: an integer >= ``low`` (a count, a seed), refused on one line otherwise."""
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer >= {low}, got {text!r}") from None
        if value < low:
            raise argparse.ArgumentTypeError(f"must be >= {low}, got {value}")
        return value
    parse.__name__ = f"integer >= {low}"
    return parse


def _batch_code(failed: int) -> int:
    """The exit status of a batch command that produced its results: 0, or EXIT_PARTIAL when
    ``failed`` of its frames (or images) could not be processed."""
    return EXIT_PARTIAL if failed else 0


def _print_json(data) -> None:
    print(json.dumps(data, indent=2, sort_keys=False))


# ------------------------------------------------------------------------------ configuration
# Options that set a key of the config tree (sotif.config.RunConfig), by dest: given, they win
# over the config file; left out (None), the file, the ensemble manifest or the defaults decide.
_CONFIG_OPTIONS: dict[str, tuple[str, Callable | None]] = {}


def _config_option(p, flag: str, key: str, to_values: Callable | None = None, **kwargs) -> None:
    """``flag`` sets ``key``; ``to_values`` turns its value into ``{dotted key: value}``."""
    registered = _CONFIG_OPTIONS.setdefault(key, (flag, to_values))
    assert registered == (flag, to_values), f"{key} is set by {registered[0]} already"
    if kwargs.get("action") is None and "choices" not in kwargs and "metavar" not in kwargs:
        kwargs["metavar"] = flag.lstrip("-").replace("-", "_").upper()
    p.add_argument(flag, dest=key, default=None, **kwargs)


def add_config_argument(p: argparse.ArgumentParser, text: str = "") -> None:
    p.add_argument("--config", metavar="FILE", help="settings as JSON or TOML (see README: Configuration); "
                                                    "command-line options override it" + text)
    g = p.add_argument_group("limits (README: Limits; checked before anything is allocated)")
    _config_option(g, "--max-image-pixels", "limits.max_image_pixels", type=_at_least(1),
                   help="largest image or video frame, pixels (50000000)")
    _config_option(g, "--max-input-pixels", "limits.max_input_pixels", type=_at_least(1),
                   help="largest model input H×W, pixels (16777216)")
    _config_option(g, "--max-steps", "limits.max_steps", type=_at_least(1),
                   help="most scenario steps, duration / dt (20000)")
    _config_option(g, "--max-horizon", "limits.max_horizon", type=_at_least(1),
                   help="longest MPC prediction horizon, steps (200)")
    _config_option(g, "--max-pickle-bytes", "limits.max_pickle_bytes", type=_at_least(1),
                   help="largest checkpoint pickle (data.pkl), decompressed bytes (67108864)")


def _config_layers(a: argparse.Namespace) -> list:
    """The config file, then every option given; :func:`sotif.config.resolve` puts them over the
    manifest and the defaults."""
    from sotif.config import Layer, nest, read_config_file, thresholds_file_layer

    layers = [Layer(a.config, read_config_file(a.config))] if getattr(a, "config", None) else []
    for key, (flag, to_values) in _CONFIG_OPTIONS.items():
        value = getattr(a, key, None)
        if value is not None:
            layers.append(Layer(flag, nest(to_values(value) if to_values else {key: value})))
    if getattr(a, "thresholds_file", None):   # last: it wins over --thresholds, as it always did
        layers.append(thresholds_file_layer(a.thresholds_file, getattr(a, "postprocess.score", None)))
    return layers


# The shipped ensemble a command runs when none is named: real images get the COCO detectors (in
# PeSOTIF's taxonomy, the one the thresholds and the planner's fields are for), the synthetic
# world the built-in ensemble trained on it.
REAL_IMAGES = {"ensemble.manifest": "coco-mixed"}
SYNTHETIC_WORLD = {"ensemble.manifest": "builtin"}


def _real_images_in_pesotif() -> dict:
    return {**REAL_IMAGES, **_target_classes("pesotif")}


def resolve_config(a: argparse.Namespace, *, defaults: dict | None = None, use_manifest: bool = True,
                   default_ensemble: dict | None = None):
    """The command's configuration; its resource limits apply from here on."""
    from sotif.config import resolve
    from sotif.data.limits import apply_limits

    resolved = resolve(_config_layers(a), defaults=defaults, use_manifest=use_manifest,
                       default_ensemble=default_ensemble)
    apply_limits(resolved.config.limits)
    return resolved


def _target_classes(spec: str) -> dict:
    from sotif.perception.classmap import resolve_target_classes

    return {"ensemble.classes": list(resolve_target_classes(spec))}


def _member_models(paths: list[str]) -> dict:
    return {"ensemble.models": paths, "ensemble.manifest": None}


def _member_manifest(path: str) -> dict:
    return {"ensemble.manifest": path, "ensemble.models": []}


def _triggers(texts: list[str]) -> dict:
    from sotif.synth.triggers import parse_trigger

    parsed = [parse_trigger(text) for text in texts]
    return {"world.triggers": [{"name": name, "severity": 0.5 if severity is None else severity}
                               for name, severity in parsed]}


# ---------------------------------------------------------------------------- ensemble options
def add_ensemble_arguments(p: argparse.ArgumentParser, config_text: str = "") -> None:
    """The options that pick the models and the post-processing; shared by every model-running command."""
    from sotif.perception.layouts import layout_names

    add_config_argument(p, config_text)
    g = p.add_argument_group("ensemble")
    pick = g.add_mutually_exclusive_group()
    _config_option(pick, "--models", "ensemble.models", _member_models, nargs="+", metavar="MODEL.onnx",
                   help="member ONNX models (one model listed T times is a valid ensemble)")
    _config_option(pick, "--ensemble", "ensemble.manifest", _member_manifest, metavar="ensemble.json|NAME",
                   help="an ensemble manifest, or a shipped ensemble: coco-mixed (four COCO detectors, the "
                        "default for real images: detect, evaluate, run --source) or builtin (trained on the "
                        "synthetic world, the default of run and demo)")
    _config_option(g, "--allow-outside-paths", "ensemble.allow_outside_paths", action="store_true",
                   help="let the manifest's members lie outside its folder (only for a manifest you trust)")
    _config_option(g, "--classes", "ensemble.classes", _target_classes,
                   help="report in this taxonomy: 'pesotif' or a comma-separated list")
    _config_option(g, "--class-map", "ensemble.class_map", metavar="MAP.json",
                   help='{"target": ["source", ...]} per output class')
    _config_option(g, "--names", "ensemble.names", metavar="FILE", help="class names of the models, one per line")
    _config_option(g, "--layout", "ensemble.layout", choices=layout_names(),
                   help="model output layout")
    _config_option(g, "--device", "ensemble.device", help="cpu (default), cuda, tensorrt or auto")
    _config_option(g, "--threads", "ensemble.threads", type=int, help="ONNX Runtime intra-op threads per member (1)")
    _config_option(g, "--conf", "postprocess.conf_threshold", type=float,
                   help="confidence threshold before NMS (0.25)")
    _config_option(g, "--iou", "postprocess.iou_threshold", type=float, help="NMS IoU threshold (0.45)")
    _config_option(g, "--agnostic", "postprocess.agnostic", action="store_true", help="class-agnostic NMS")
    _config_option(g, "--affinity", "postprocess.affinity_threshold", type=float,
                   help="BSAS-excl IoU threshold θ_aff (0.95, Table II)")
    _config_option(g, "--representative", "postprocess.representative", choices=["mean", "seed"],
                   help="box of a merged object (default: mean)")
    _config_option(g, "--assignment", "postprocess.assignment", choices=["first", "best"],
                   help="BSAS-excl cluster assignment (default: first)")
    from sotif.quantify.scores import SCORE_NAMES

    _config_option(g, "--score", "postprocess.score", choices=list(SCORE_NAMES),
                   help="risk score the levels follow: sotif (the paper's E*, default), epistemic (the members' "
                        "mutual information), confidence (1 - max p) or learned (fitted by `evaluate calibrate "
                        "--fit-score`); every object carries all of them")
    _config_option(g, "--penalty", "postprocess.penalty", type=float,
                   help="partial-detection penalty f_p, eq 4 (0.1)")
    _config_option(g, "--thresholds", "postprocess.thresholds", type=float, nargs=2, metavar=("LM", "MH"),
                   help="level thresholds θ_lm θ_mh, eq 5, on the selected score's scale (sotif: 1.2 1.6)")
    g.add_argument("--thresholds-file", metavar="FILE.json",
                   help='thresholds written by `sotif evaluate calibrate` ({"thresholds": [LM, MH]})')


def add_parallel_arguments(p: argparse.ArgumentParser, section: str, unit: str) -> None:
    """``--backend``, ``--workers`` and ``--ray-address``: where the command's ``unit``s run."""
    from sotif.parallel import BACKENDS, RAY_CONNECT_TIMEOUT_S

    g = p.add_argument_group("parallel")
    _config_option(g, "--backend", f"{section}.backend", choices=list(BACKENDS),
                   help=f"run the {unit} here (local), in a process pool (processes) or on Ray (ray: a private "
                        f"cluster on 127.0.0.1, or the one at --ray-address; needs pip install 'sotif[ray]')")
    _config_option(g, "--workers", f"{section}.workers", type=int,
                   help="the pool's size (default: every available core; with --ray-address, the cluster's CPUs)")
    _config_option(g, "--ray-address", f"{section}.ray_address", metavar="auto|HOST:PORT",
                   help=f"an existing Ray cluster (`ray start --head`); unreachable: exit 2 within "
                        f"{RAY_CONNECT_TIMEOUT_S:.0f} s")


# ------------------------------------------------------------------------------------- detect
def _add_detect(sub) -> None:
    p = sub.add_parser("detect", help="run the Deep Ensemble on an image, folder or video")
    add_ensemble_arguments(p)
    p.add_argument("--source", required=True, help="an image, a folder of images, or a video")
    p.add_argument("--out", required=True, help="output folder (detections.jsonl, annotated frames, config.json)")
    p.add_argument("--no-render", action="store_true", help="skip the annotated images/video")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    add_parallel_arguments(p, "parallel", "images of a folder")

    def run(a):
        from sotif.config import open_ensemble, write_config
        from sotif.outputs import prepare_out_dir
        from sotif.parallel import Throughput
        from sotif.perception.detect import run_detect

        resolved = resolve_config(a, default_ensemble=_real_images_in_pesotif())
        parallel = resolved.config.parallel
        executor = parallel.executor()
        ensemble = open_ensemble(resolved)
        out = prepare_out_dir(a.out)
        throughput, started = Throughput(), time.perf_counter()
        summary = run_detect(ensemble, a.source, out, render=not a.no_render, progress=not a.quiet,
                             executor=executor, throughput=throughput)
        throughput.wall_s = time.perf_counter() - started
        write_config(resolved, out)
        print(f"{summary['frames']} frames, {summary['objects']} objects, {len(summary['errors'])} "
              f"skipped -> {out / 'detections.jsonl'}")
        if throughput.by_worker:
            print(f"detection ({parallel.backend}): {throughput.summary('frames')}", file=sys.stderr)
        for err in summary["errors"]:
            print(f"skipped {err['source']}: {err['error']}", file=sys.stderr)
        return _batch_code(len(summary["errors"]))
    p.set_defaults(func=run)


# ----------------------------------------------------------------------------------- evaluate
def _evaluation_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--dataset", required=True,
                   help="a PeSOTIF-style folder (images/ + labels/ with the key column) or a COCO .json")
    p.add_argument("--detections", metavar="detections.jsonl",
                   help="score saved detections instead of running the models")
    p.add_argument("--out", required=True, help="output folder")
    _config_option(p, "--match-iou", "evaluation.iou_threshold", type=float,
                   help="IoU for a result to match ground truth (0.5)")
    _config_option(p, "--misses", "evaluation.misses", choices=["inaccurate", "ignore"],
                   help="count a missed ground-truth object as an inaccurate, certain result (default)")
    p.add_argument("--lenient", action="store_true",
                   help="skip bad frames (label lines, images, annotations) and list them in the report")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    add_ensemble_arguments(p)
    add_parallel_arguments(p, "parallel", "frames")


def _reject_detections_with_models(a) -> None:
    if a.detections and (getattr(a, "ensemble.models") or getattr(a, "ensemble.manifest")):
        raise InputError("--detections scores saved results; it cannot be combined with --models/--ensemble")


def _score(a, *, require_labels: bool = False):
    """The dataset scored as the configuration says (saved detections, or the ensemble run on it)."""
    from sotif.config import DEFAULT_ORIGIN, open_ensemble, write_config
    from sotif.evaluation.pesotif import score_dataset
    from sotif.outputs import prepare_out_dir
    from sotif.parallel import Throughput

    _reject_detections_with_models(a)
    resolved = resolve_config(a, default_ensemble=REAL_IMAGES)
    config = resolved.config
    executor = None if a.detections else config.parallel.executor()
    out = prepare_out_dir(a.out)
    source = resolved.origin("postprocess.thresholds")
    throughput, started = Throughput(), time.perf_counter()
    ev = score_dataset(a.dataset, detections=a.detections,
                       # Report in the dataset's taxonomy unless told otherwise, so entropy is over its classes.
                       ensemble=lambda ground_truth: open_ensemble(resolved, ground_truth.class_names),
                       detections_out=out / "detections.jsonl", rule=config.evaluation,
                       thresholds=config.postprocess.thresholds,
                       thresholds_source="paper default (Table II)" if source == DEFAULT_ORIGIN else source,
                       lenient=a.lenient, progress=not a.quiet, score=config.postprocess.score,
                       require_labels=require_labels, executor=executor, throughput=throughput)
    throughput.wall_s = time.perf_counter() - started
    write_config(resolved, out)
    if throughput.by_worker:
        print(f"detection ({config.parallel.backend}): {throughput.summary('frames')}", file=sys.stderr)
    e = config.ensemble
    models = None if a.detections else (list(e.models) or e.manifest or "built-in ensemble")
    inputs = {k: v for k, v in (("dataset", a.dataset), ("detections", a.detections), ("models", models))
              if v is not None}
    return ev, out, inputs, config


def _add_evaluate(sub) -> None:
    p = sub.add_parser("evaluate", help="score an ensemble on a labelled dataset (PeSOTIF protocol)")
    ev = p.add_subparsers(dest="evaluation", required=True, parser_class=_Parser)

    q = ev.add_parser("pesotif", help="ACR, FAR, CQS, UQS, mAP and AUROC with a report")
    _evaluation_arguments(q)
    _config_option(q, "--warn", "evaluation.warn", choices=["medium", "high"],
                   help="lowest uncertainty level that counts as warned (default: medium, i.e. medium+high)")
    q.add_argument("--worst", type=_at_least(0), default=12, help="worst frames drawn in the report")

    def pesotif(a):
        from sotif.evaluation.pesotif import HEADLINE
        from sotif.evaluation.report import write_report

        evaluation, out, inputs, _ = _score(a)
        paths = write_report(evaluation, out, worst=a.worst, inputs=inputs)
        m = evaluation.metrics
        print(" ".join(f"{k}={'null' if m[k] is None else format(m[k], '.4f')}" for k in HEADLINE))
        print(f"{m['counts']['frames_scored']} frames scored, {len(m['problems'])} problems -> "
              f"{paths['metrics']}, {paths['html']}")
        return _batch_code(m["counts"]["frames_skipped"])
    q.set_defaults(func=pesotif)

    c = ev.add_parser("calibrate", help="θ_lm/θ_mh that maximise CQS, with a FAR ceiling on high warnings")
    _evaluation_arguments(c)
    _config_option(c, "--far-ceiling", "calibration.far_ceiling", type=float,
                   help="highest acceptable FAR of high-level warnings (default 0.15)")
    c.add_argument("--fit-score", action="store_true",
                   help="fit the learned score (logistic over E, MI, 1 - max p, d/T, box spread and size) and "
                        "calibrate its thresholds; its model is stored in thresholds.json (use --score learned)")

    def calibrate(a):
        from sotif.evaluation.calibration import calibrate_evaluation
        from sotif.evaluation.report import plot_acr_far

        evaluation, out, _, config = _score(a, require_labels=True)
        result = calibrate_evaluation(evaluation, config.calibration.far_ceiling, fit=a.fit_score)
        for warning in result.get("warnings", []):
            print(f"sotif: warning: {warning}", file=sys.stderr)
        from sotif.outputs import write_text_atomic

        path = write_text_atomic(out / "thresholds.json", json.dumps(result, indent=2) + "\n")
        lm, mh = result["thresholds"]
        plot_acr_far(result["curve"], {f"θ_lm = {lm:.4g}": result["at_theta_lm"],
                                       f"θ_mh = {mh:.4g}": result["at_theta_mh"]}, out / "acr_far_curve.png")
        print(f"theta_lm={lm:.6g} theta_mh={mh:.6g} -> {path} (sotif detect --thresholds-file {path})")
        return _batch_code(evaluation.metrics["counts"]["frames_skipped"])
    c.set_defaults(func=calibrate)

    v = ev.add_parser("video", help="warning accuracy (Fig. 5) on your own labelled frame sequence")
    v.add_argument("--source", required=True, help="a video or a folder of images (frames counted from 0)")
    v.add_argument("--labels", required=True, metavar="FILE",
                   help="CSV (frame,should_warn[,x1,y1,x2,y2]) or JSONL ({\"frame\", \"should_warn\", \"box\"}) "
                        "per labelled frame; see sotif.evaluation.video")
    v.add_argument("--out", required=True, help="output folder (warning_accuracy.json, config.json)")
    _config_option(v, "--warn", "evaluation.warn", choices=["medium", "high"],
                   help="lowest uncertainty level that counts as warned (default: medium)")
    _config_option(v, "--match-iou", "evaluation.iou_threshold", type=float,
                   help="IoU for an object to be the labelled box's (0.5)")
    add_ensemble_arguments(v)

    def video(a):
        from sotif.config import open_ensemble, write_config
        from sotif.evaluation.video import evaluate_video
        from sotif.outputs import prepare_out_dir, write_text_atomic

        resolved = resolve_config(a, default_ensemble=_real_images_in_pesotif())
        rule = resolved.config.evaluation
        out = prepare_out_dir(a.out)
        with open_ensemble(resolved) as ensemble:
            result = evaluate_video(ensemble, a.source, a.labels, warn=rule.warn, iou_threshold=rule.iou_threshold)
        write_text_atomic(out / "warning_accuracy.json", json.dumps(result, indent=2) + "\n")
        write_config(resolved, out)
        w = result["warning_accuracy"]
        print(f"warning_accuracy={w['accuracy']:.4f} over {w['frames']} frames (TP {w['true_positive']}, "
              f"FP {w['false_positive']}, FN {w['false_negative']}, TN {w['true_negative']}) -> "
              f"{out / 'warning_accuracy.json'}")
    v.set_defaults(func=video)


# -------------------------------------------------------------------------------------- synth
def _add_synth(sub) -> None:
    p = sub.add_parser("synth", help="the synthetic SOTIF world and the built-in ensemble")
    synth = p.add_subparsers(dest="synth_command", required=True, parser_class=_Parser)

    g = synth.add_parser("generate", help="render a PeSOTIF-style labelled dataset")
    g.add_argument("--out", required=True, help="output folder (new or empty)")
    g.add_argument("--n", type=int, required=True, help="number of frames")
    g.add_argument("--seed", type=_at_least(0), default=0)
    g.add_argument("--triggers", nargs="+", metavar="NAME[:SEVERITY]",
                   help="every frame gets these triggers (severity in [0, 1]; drawn per frame when "
                        "omitted); default: the profile's mixture, some frames clear")
    g.add_argument("--profile", default="test", help="scene distribution: test (default) or train")
    g.add_argument("--size", default="640x384", help="image size WxH (default 640x384)")
    g.add_argument("--quiet", action="store_true", help="no progress bar")

    def generate(a):
        from sotif.synth.dataset import generate_dataset, parse_size
        from sotif.synth.triggers import parse_trigger

        triggers = [parse_trigger(t) for t in a.triggers] if a.triggers else None
        if triggers and len({name for name, _ in triggers}) != len(triggers):
            raise InputError("each trigger may be given once")
        size = parse_size(a.size)
        bars = []   # opened with the first frame: a refused run prints its one line, no bar

        def progress(done: int, total: int) -> None:
            if not bars:
                from tqdm import tqdm
                bars.append(tqdm(total=total, desc="generate", unit="frame"))
            bars[0].update(1)
        try:
            summary = generate_dataset(a.out, a.n, a.seed, profile=a.profile, triggers=triggers, size=size,
                                       progress=None if a.quiet else progress)
        finally:
            for bar in bars:
                bar.close()
        print(f"{summary['frames']} frames, {summary['objects']} objects ({summary['key_objects']} key) -> {a.out}")
        for fail in summary["failed"]:
            print(f"frame {fail['frame']} failed: {fail['error']}", file=sys.stderr)
        return _batch_code(len(summary["failed"]))
    g.set_defaults(func=generate)

    w = synth.add_parser("sweep", help="the sanitation worker ahead in each posture before an ensemble (default "
                                       "builtin): the mean of every risk score, the share labelled traffic_cone, "
                                       "the share warned, as JSON")
    w.add_argument("--frames", type=int, default=40, help="frames per posture, differing in the surroundings (40)")
    w.add_argument("--distance", type=float, default=20.0, help="the worker's distance ahead, m (20)")
    w.add_argument("--seed", type=_at_least(0), default=7)
    w.add_argument("--postures", nargs="+", metavar="POSTURE",
                   help="facing, sideways, back, bending, squatting, sitting (default: all)")
    add_ensemble_arguments(w)

    def sweep(a):
        from dataclasses import asdict

        from sotif.config import open_ensemble
        from sotif.quantify.types import PESOTIF_CLASSES
        from sotif.synth.world import POSTURES
        from sotif.training.model_card import posture_sweep

        resolved = resolve_config(a, default_ensemble=SYNTHETIC_WORLD)
        e, post = resolved.config.ensemble, resolved.config.postprocess
        # In PeSOTIF's taxonomy unless told otherwise: the one with a traffic_cone and the thresholds' scale.
        with open_ensemble(resolved, PESOTIF_CLASSES) as ensemble:
            rows = posture_sweep(ensemble, a.frames, a.seed, a.distance, postures=a.postures or POSTURES)
            classes = len(ensemble.class_names)
        _print_json({"ensemble": list(e.models) or e.manifest, "classes": classes, "score": post.score,
                     "thresholds": list(post.thresholds), "distance_m": a.distance, "frames_per_posture": a.frames,
                     "seed": a.seed, "postures": [asdict(r) for r in rows]})
    w.set_defaults(func=sweep)

    t = synth.add_parser("train-builtin", help="train, export and document the built-in ensemble (CPU)")
    t.add_argument("--out", help="where the members, ensemble.json and README.md go "
                                 "(default: the package's assets/builtin)")
    t.add_argument("--work", default="out/train-builtin", help="cache folder (training set, members, test split)")
    t.add_argument("--seeds", type=_at_least(0), nargs="+", default=[0, 1, 2, 3, 4])
    t.add_argument("--frames", type=int, help="training frames")
    t.add_argument("--epochs", type=_at_least(1))
    t.add_argument("--batch", type=_at_least(1))
    t.add_argument("--threads", type=_at_least(1), default=1, help="torch threads (default 1)")
    t.add_argument("--test-frames", type=_at_least(0), default=300,
                   help="test split size for the model card (0: skip)")
    t.add_argument("--test-seed", type=_at_least(0), default=2024)
    t.add_argument("--sweep-frames", type=_at_least(0), default=40, help="frames per posture in the worker sweep")

    def train(a):
        from dataclasses import replace

        from sotif.data.limits import check_threads
        from sotif.training.builtin import DEFAULT_OUT, train_builtin
        from sotif.training.builtin_recipe import Recipe

        check_threads(a.threads, "--threads")
        try:   # before the training set is generated, not after
            import torch  # noqa: F401
        except ImportError:
            raise InputError("synth train-builtin trains with PyTorch, which is not installed: "
                             "install sotif[torch]") from None

        overrides = {k: getattr(a, k) for k in ("frames", "epochs", "batch") if getattr(a, k) is not None}
        manifest = train_builtin(Path(a.out) if a.out else DEFAULT_OUT, Path(a.work), replace(Recipe(), **overrides),
                                 a.seeds, threads=a.threads, test_frames=a.test_frames, test_seed=a.test_seed,
                                 sweep_frames=a.sweep_frames, log=lambda msg: print(msg, flush=True))
        print(f"{len(manifest.members)} members -> {manifest.path}")
    t.set_defaults(func=train)


# ------------------------------------------------------------------------- run / demo / replay
def _add_bus_arguments(g) -> None:
    """Where the plant over CAN and the loop meet, and on which terms (the config's plant section)."""
    _config_option(g, "--bus", "plant.bus",
                   help="python-can interface: sotif-loopback (between processes of this machine), socketcan, ...")
    _config_option(g, "--channel", "plant.channel",
                   help="its channel: a folder or a name for sotif-loopback (sil0), a network interface for socketcan")
    _config_option(g, "--dbc", "plant.dbc", metavar="FILE.dbc",
                   help="the vehicle interface's DBC (default: the shipped sotif_vehicle.dbc)")
    _config_option(g, "--clock", "plant.clock", choices=["lockstep", "realtime"],
                   help="the plant's clock: lockstep (default; a period per command, results independent of "
                        "load) or realtime (its own 33 ms)")


def _add_loop_arguments(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("online loop")
    _config_option(g, "--solver", "planning.solver", choices=["realtime", "reference"],
                   help="MPC solver (default: realtime)")
    _config_option(g, "--inject", "faults.inject", nargs="+", metavar="FAULT",
                   help="faults to inject, KIND@START[-STOP][:ARG] (steps), e.g. member_raise@10-20:2, "
                        "member_nan@30:0, member_slow@5-6:1, corrupt_frame@40-44, mpc_failure@60-62, "
                        "stage_overrun@70:tracking; with --plant can also at the vehicle interface "
                        "(docs/sil.md): can_drop@10-19, can_delay@10, can_freeze@10-14[:command], "
                        "can_checksum@10[:command], plant_kill@40")
    _config_option(g, "--trigger", "world.triggers", _triggers, nargs="+", metavar="NAME:SEVERITY",
                   help="trigger conditions over the whole run, e.g. rain:0.5")
    _config_option(g, "--seed", "world.seed", type=int, help="the world's random seed (backdrop, noise; 0)")
    _config_option(g, "--duration", "scenario.duration", type=float,
                   help="simulated time, s (default: until the outcome is settled, 5-20 s)")
    _config_option(g, "--realtime", "loop.realtime", action="store_const", const=True,
                   help="judge member deadlines, stage budgets and the planner's time budget on the wall clock, "
                        "as on a vehicle (default: simulated time, so a run reproduces whatever the machine load)")
    g.add_argument("--quiet", action="store_true", help="no progress bar")
    v = p.add_argument_group("vehicle plant")
    _config_option(v, "--plant", "plant.kind", choices=["model", "can"],
                   help="model (default): in process; can: in its own process over CAN, the loop using only the "
                        "state it receives. Without --bus/--channel each run starts a private plant process")
    _add_bus_arguments(v)


_ONE_SOLVER = ("realtime", "reference")


def _add_run(sub) -> None:
    p = sub.add_parser("run", help="the online loop: perception in the loop, risk, degradation, planning")
    from sotif.scenario.registry import scenario_names

    _config_option(p, "--scenario", "scenario.name", help=f"scenario ({', '.join(scenario_names())})")
    _config_option(p, "--planner", "planning.planner", choices=["puadm", "baseline"], help="default: puadm")
    p.add_argument("--source", help="a video or image folder instead of the synthetic world (open loop)")
    p.add_argument("--out", required=True,
                   help="output folder (run.mcap, report.html, annotated.mp4, summary.json, config.json)")
    add_ensemble_arguments(p)
    _add_loop_arguments(p)
    _add_scenario_options(p.add_argument_group("scenario (its parameters; see README: Scenario variables)"))

    def run(a):
        from sotif.config import open_ensemble, require_choice, run_options, write_config
        from sotif.outputs import prepare_out_dir
        from sotif.planning.planner import PLANNERS
        from sotif.runtime.log import RunLog, load_runs
        from sotif.runtime.report import write_outputs
        from sotif.runtime.session import run_loop

        recorded = a.source is not None
        resolved = resolve_config(a, default_ensemble=_real_images_in_pesotif() if recorded else SYNTHETIC_WORLD)
        planner = require_choice(resolved, "planning.planner", PLANNERS, "run")
        require_choice(resolved, "planning.solver", _ONE_SOLVER, "run")
        options = run_options(resolved, planner, source=a.source, progress=not a.quiet)
        ensemble = open_ensemble(resolved)
        out = prepare_out_dir(a.out)
        write_config(resolved, out)
        title = f"sotif run: {resolved.config.scenario.name} ({planner})"
        with RunLog(out / "run.mcap", title=title) as log:
            run_loop(ensemble, options, log, topic_prefix=f"/{planner}")
        summary = write_outputs(load_runs(out / "run.mcap"), out, title=title)
        _print_json(summary["runs"])
    p.set_defaults(func=run)


def _add_demo(sub) -> None:
    p = sub.add_parser("demo", help="what `make demo` runs: the demo's closed-loop runs (PUADM and the baseline "
                                    "on Table II's scenario), the four scripted cases, and the report")
    p.add_argument("--out", required=True, help="output folder")
    add_ensemble_arguments(p)
    _add_loop_arguments(p)
    _add_scenario_options(p.add_argument_group("scenario (its parameters; see README: Scenario variables)"))

    def run(a):
        from sotif.config import open_ensemble, require_choice, run_options, write_config
        from sotif.outputs import prepare_out_dir
        from sotif.runtime.demo import DEMO_RUNS, run_demo

        resolved = resolve_config(a, defaults={"planning.planner": "both"}, default_ensemble=SYNTHETIC_WORLD)
        planner = require_choice(resolved, "planning.planner", ("both", "puadm", "baseline"), "demo")
        runs = [r for r in DEMO_RUNS if planner in ("both", r.planner)]
        if resolved.config.plant.external and len(runs) > 1:
            raise InputError("demo makes several runs from the start, but a plant on a named bus serves one run: "
                             "leave out --bus and --channel (each run then starts its own plant process)")
        require_choice(resolved, "planning.solver", _ONE_SOLVER, "demo")
        options = run_options(resolved, runs[0].planner, progress=not a.quiet)
        out = prepare_out_dir(a.out)
        write_config(resolved, out)
        with open_ensemble(resolved) as ensemble:
            summary = run_demo(out, ensemble, options=options, runs=runs, progress=not a.quiet)
        for name, s in summary["runs"].items():
            print(f"{name:9s} {s['verdict']}")
        print(f"report: {out / 'report.html'}  video: {out / 'annotated.mp4'}  log: {out / 'run.mcap'}")
    p.set_defaults(func=run)


def _add_plant(sub) -> None:
    from sotif.scenario.registry import scenario_names

    p = sub.add_parser("plant", help="the vehicle plant in its own process, serving the vehicle interface on a CAN "
                                     "bus (for `sotif run --plant can --bus ... --channel ...`)")
    add_config_argument(p)
    _config_option(p, "--scenario", "scenario.name",
                   help=f"whose start and time step the plant takes ({', '.join(scenario_names())})")
    p.add_argument("--periods", type=int,
                   help="stop after this many periods of motion (default: until interrupted)")
    _add_bus_arguments(p.add_argument_group("vehicle interface (default bus: vcan0 or can0 if the machine has one, "
                                            "else sotif-loopback sil0)"))

    def run(a):
        import signal

        from sotif.config import require_choice
        from sotif.runtime.plant import serve_plant

        resolved = resolve_config(a, defaults={"plant.kind": "can"}, use_manifest=False)
        require_choice(resolved, "plant.kind", ("can",), "plant")
        config = resolved.config
        bus = config.plant.bus_config()
        stop: list[int] = []
        previous = {s: signal.signal(s, lambda signum, _: stop.append(signum)) for s in (signal.SIGINT, signal.SIGTERM)}

        def ready() -> None:
            print(f"plant of {config.scenario.name} on CAN bus {bus} ({config.plant.clock}); Ctrl-C stops it",
                  file=sys.stderr, flush=True)
        try:
            stats = serve_plant(config.plant, bus, config.scenario.params, periods=a.periods,
                                should_stop=lambda: bool(stop), on_ready=ready)
        finally:
            for s, handler in previous.items():
                signal.signal(s, handler)
        _print_json(stats.record())
    p.set_defaults(func=run)


def _add_replay(sub) -> None:
    p = sub.add_parser("replay", help="regenerate the plots, annotated video and report from a run log")
    p.add_argument("log", help="a run.mcap written by `sotif run` or `sotif demo`, or the run.partial.mcap "
                               "a killed run left")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--repair", action="store_true",
                   help="also write the log's complete messages as OUT/run.mcap, finished and indexed so that "
                        "any MCAP reader opens it (a killed run's log has no index), with its Foxglove layout")

    def run(a):
        from sotif.outputs import prepare_out_dir
        from sotif.runtime.demo import scripted_cases
        from sotif.runtime.log import load_runs, log_scripted_cases, log_title, repair_log
        from sotif.runtime.report import write_outputs

        runs = load_runs(a.log)
        recorded = log_scripted_cases(a.log)
        out = prepare_out_dir(a.out)
        if a.repair:
            repair_log(a.log, out / "run.mcap")
        cases, figures = scripted_cases(recorded, out) if recorded is not None else (None, None)
        summary = write_outputs(runs, out, title=log_title(a.log) or f"sotif replay: {Path(a.log).name}",
                                cases=cases, case_figures=figures)
        logged = next((run.info.config for run in runs.values() if run.info.config), None)
        if logged is not None:   # the run reproduces from the replayed folder as from the original
            (out / "config.json").write_text(json.dumps(logged, indent=2) + "\n", encoding="utf-8")
        _print_json(summary["runs"])
    p.set_defaults(func=run)


# --------------------------------------------------------------------------------------- bench
# Each benchmark adds its own parser under `sotif bench`; its func returns a JSON-ready dict.
def _bench_postprocess(bench) -> None:
    p = bench.add_parser("postprocess", help="NMS + BSAS-excl + entropy vs weighted boxes fusion")
    p.add_argument("--members", type=_at_least(1), default=5)
    p.add_argument("--boxes", type=_at_least(1), default=100, help="candidate boxes per member")
    p.add_argument("--classes", type=_at_least(1), default=11)
    p.add_argument("--repeats", type=_at_least(1), default=200)

    def run(a):
        from sotif.benchmarks.postprocess import run
        return run(members=a.members, boxes=a.boxes, classes=a.classes, repeats=a.repeats)
    p.set_defaults(bench=run)


def _bench_ensemble(bench) -> None:
    from sotif.benchmarks.ensemble import CORES

    p = bench.add_parser("ensemble", help="per-member and per-frame latency of an ensemble on 2 cores (default: "
                                          "coco-mixed); with --onnx, T copies of one model vs one, and a fused graph")
    p.add_argument("--onnx", help="instead of an ensemble: an exported member replicated --members times (e.g. "
                                  "from `sotif ensemble export ../shared/models/yolov5n.pt`)")
    p.add_argument("--members", type=_at_least(1), help="with --onnx: the copies (default 5)")
    p.add_argument("--imgsz", type=_at_least(1), help="with --onnx: the model's input size, checked (default 640)")
    p.add_argument("--image", help="frame to run on (default: random 1280x720 pixels)")
    p.add_argument("--repeats", type=_at_least(1), default=20)
    p.add_argument("--cores", type=int, default=CORES,
                   help=f"the CPUs the ensemble's timings are pinned to (default {CORES})")
    add_ensemble_arguments(p)

    def run(a):
        from sotif.benchmarks.ensemble import run, run_configured

        if a.onnx is None:
            if a.members is not None or a.imgsz is not None:
                raise InputError("--members and --imgsz go with --onnx (an ensemble has its own)")
            resolved = resolve_config(a, default_ensemble=_real_images_in_pesotif())
            return run_configured(resolved, image=a.image, repeats=a.repeats, cores=a.cores)
        if getattr(a, "ensemble.models") or getattr(a, "ensemble.manifest"):
            raise InputError("--onnx replicates one model; it cannot be combined with --models/--ensemble")
        return run(a.onnx, members=5 if a.members is None else a.members, imgsz=640 if a.imgsz is None else a.imgsz,
                   image=a.image, repeats=a.repeats, threads=getattr(a, "ensemble.threads") or 1,
                   device=getattr(a, "ensemble.device") or "cpu")
    p.set_defaults(bench=run)


def _bench_evaluate(bench) -> None:
    p = bench.add_parser("evaluate", help="PeSOTIF scoring of synthetic frames from saved detections")
    p.add_argument("--frames", type=_at_least(1), default=1000)
    p.add_argument("--repeats", type=_at_least(1), default=3)
    p.add_argument("--no-report", action="store_true", help="time the scoring only")

    def run(a):
        from sotif.benchmarks.evaluate import run
        return run(frames=a.frames, repeats=a.repeats, report=not a.no_report)
    p.set_defaults(bench=run)


def _bench_mpc(bench) -> None:
    p = bench.add_parser("mpc", help="MPC solve time per step: real-time (DAQP) vs reference (IPOPT) solver")
    p.add_argument("--horizon", type=_at_least(1), default=30, help="prediction horizon N_p (steps)")
    p.add_argument("--control-horizon", type=_at_least(1), default=10, help="control horizon N_c (steps)")
    p.add_argument("--cases", type=int, nargs="+", choices=[1, 2, 3, 4], default=[1, 2, 3, 4],
                   help="sanitation-worker cases to run")

    def run(a):
        from sotif.benchmarks.mpc import run
        from sotif.data.limits import active_limits

        active_limits().check_run(0, a.horizon)
        if a.control_horizon > a.horizon:
            raise InputError(f"--control-horizon N_c must lie in [1, --horizon N_p = {a.horizon}], "
                             f"got {a.control_horizon}")
        return run(horizon=a.horizon, control_horizon=a.control_horizon, cases=a.cases)
    p.set_defaults(bench=run)


def _bench_render(bench) -> None:
    p = bench.add_parser("render", help="synthetic-world frame rendering time (closed-loop scene)")
    p.add_argument("--size", default="320x192", help="WxH (default 320x192, the built-in model's input)")
    p.add_argument("--repeats", type=_at_least(1), default=50)
    p.add_argument("--trigger", help="NAME[:SEVERITY] applied to every frame")
    p.add_argument("--baseline", metavar="TREE", help="also time the renderer of this sotif source tree (e.g. the "
                                                      "main branch's checkout) on the same frames, interleaved")

    def run(a):
        from sotif.benchmarks.render import run
        from sotif.synth.dataset import parse_size
        from sotif.synth.triggers import parse_trigger

        name, severity = parse_trigger(a.trigger) if a.trigger else (None, None)
        return run(*parse_size(a.size), repeats=a.repeats, trigger=name,
                   severity=0.5 if severity is None else severity, baseline=a.baseline)
    p.set_defaults(bench=run)


def _bench_builtin(bench) -> None:
    p = bench.add_parser("builtin", help="built-in members: size and 1-thread latency; whole ensemble per frame")
    p.add_argument("--ensemble", metavar="ensemble.json", help="another manifest (default: the built-in)")
    p.add_argument("--repeats", type=_at_least(1), default=100)

    def run(a):
        from sotif.benchmarks.builtin import run
        return run(a.ensemble, repeats=a.repeats)
    p.set_defaults(bench=run)


def _bench_loop(bench) -> None:
    p = bench.add_parser("loop", help="the whole online loop: steps per second and per-stage medians")
    add_ensemble_arguments(p)
    p.add_argument("--duration", type=float, default=3.0, help="simulated seconds (default 3)")
    p.add_argument("--log", metavar="RUN.mcap", help="also run with the run log written here, alternating with "
                                                     "runs without it (measures logging)")
    p.add_argument("--runs", "--repeats", dest="runs", type=int, default=5,
                   help="runs (of each, with --log) for median and min-max (5)")

    def run(a):
        from sotif.benchmarks.loop import run
        from sotif.config import open_ensemble
        from sotif.scenario.registry import build_scenario

        resolved = resolve_config(a, default_ensemble=SYNTHETIC_WORLD)
        timed = build_scenario(resolved.config.scenario.name, {"duration": a.duration}, source="--duration")
        resolved.config.limits.check_run(timed.steps, 0)
        ensemble = open_ensemble(resolved)
        try:
            return run(ensemble, duration_s=a.duration, log_path=a.log, runs=a.runs)
        finally:
            ensemble.close()
    p.set_defaults(bench=run)


def _bench_can(bench) -> None:
    p = bench.add_parser("can", help="vehicle interface over the cross-process CAN bus: round trip median, p99, "
                                     "share within 33 ms")
    p.add_argument("--periods", type=_at_least(1), default=1000)
    p.add_argument("--clock", choices=["lockstep", "realtime"], default="lockstep", help="the plant's clock")
    p.add_argument("--bus", help="python-can interface (default: a private sotif-loopback channel)")
    p.add_argument("--channel", help="its channel")
    p.add_argument("--unpaced", action="store_true", help="each command as soon as the last state is in, not "
                                                          "every 33 ms")

    def run(a):
        from sotif.benchmarks.can import run
        from sotif.sil import BusConfig

        bus = BusConfig.resolve(a.bus, a.channel) if a.bus or a.channel else None
        return run(periods=a.periods, bus=bus, lockstep=a.clock == "lockstep", paced=not a.unpaced)
    p.set_defaults(bench=run)


def _bench_sweep(bench) -> None:
    p = bench.add_parser("sweep", help="sotif sweep's scripted runs per second with 1 worker and with every core")
    p.add_argument("--runs", type=int, default=16, help="parameter sets per sweep (default 16)")
    p.add_argument("--repeats", type=int, default=3, help="sweeps of each kind; the medians are reported (3)")
    p.add_argument("--workers", type=int, help="the pool's size (default: every available core)")

    def run(a):
        from sotif.benchmarks.sweep import run
        if a.runs < 1 or a.repeats < 1 or (a.workers is not None and a.workers < 1):
            raise InputError("--runs, --repeats and --workers must be >= 1")
        return run(runs=a.runs, repeats=a.repeats, workers=a.workers)
    p.set_defaults(bench=run)


def _bench_scale(bench) -> None:
    from sotif.parallel import BACKENDS

    p = bench.add_parser("scale", help="evaluate's frames/s and sweep's points/s in-process, over a process pool and "
                                       "on a private Ray cluster; speedup and efficiency against local")
    p.add_argument("--frames", type=_at_least(1), default=200, help="synthetic frames evaluated (default 200)")
    p.add_argument("--points", type=_at_least(1), default=8, help="sweep points (default 8)")
    p.add_argument("--repeats", type=_at_least(1), default=3, help="runs of each way; medians and min-max (3)")
    p.add_argument("--workers", type=_at_least(2), default=2, help="processes and Ray CPUs (default 2)")
    p.add_argument("--backends", nargs="+", choices=list(BACKENDS), default=list(BACKENDS),
                   help="the ways to time (local always; default: all three)")

    def run(a):
        from sotif.benchmarks.scale import run
        return run(frames=a.frames, points=a.points, repeats=a.repeats, workers=a.workers,
                   backends=tuple(dict.fromkeys(["local", *a.backends])))
    p.set_defaults(bench=run)


BENCHMARKS: list[Callable] = [_bench_postprocess, _bench_evaluate, _bench_mpc, _bench_render, _bench_builtin,
                              _bench_loop, _bench_ensemble, _bench_can, _bench_sweep, _bench_scale]


def _add_bench(sub) -> None:
    p = sub.add_parser("bench", help="benchmarks that print JSON (medians, ratios)")
    bench = p.add_subparsers(dest="benchmark", required=True, parser_class=_Parser)
    for add in BENCHMARKS:
        add(bench)
    p.set_defaults(func=lambda a: _print_json(a.bench(a)))


# ------------------------------------------------------------------------------------ ensemble
def _add_trust(p) -> None:
    p.add_argument("--trust-checkpoint", action="store_true",
                   help="allow unpickling the checkpoint; a pickle runs code, so only for files you trust")


def _add_ensemble(sub) -> None:
    p = sub.add_parser("ensemble", help="YOLO Deep Ensembles: export checkpoints to ONNX, train members")
    ens = p.add_subparsers(dest="ensemble_command", required=True, parser_class=_Parser)

    e = ens.add_parser("export", help="YOLOv5 or ultralytics .pt -> ONNX (dense output, no NMS), verified")
    e.add_argument("checkpoint", help="original YOLOv5 or ultralytics detection checkpoint (.pt)")
    e.add_argument("-o", "--output", help="ONNX file to write (default: the checkpoint's name with .onnx)")
    e.add_argument("--imgsz", type=_at_least(1), nargs="+", default=[640], metavar="PX",
                   help="input size: one value (square) or H W; multiples of the model's stride")
    _add_trust(e)

    def export(a):
        from pathlib import Path

        from sotif.data.limits import check_input_size
        from sotif.training.export import export_onnx

        if len(a.imgsz) > 2:
            raise InputError("--imgsz takes one value or two (H W)")
        size = a.imgsz[0] if len(a.imgsz) == 1 else a.imgsz
        check_input_size(a.imgsz[0], a.imgsz[-1], source="--imgsz")
        _print_json(export_onnx(a.checkpoint, a.output or Path(a.checkpoint).with_suffix(".onnx"),
                                imgsz=size, trusted=a.trust_checkpoint))
    e.set_defaults(func=export)

    t = ens.add_parser("train", help="train T members (seeds s, s+1, ...), export each, write ensemble.json")
    t.add_argument("--model", required=True,
                   help="checkpoint to fine-tune (.pt) or model config to train from scratch (.yaml)")
    t.add_argument("--data", required=True, help="dataset .yaml in YOLO format (path, train, val, names)")
    t.add_argument("--out", required=True, help="folder for members, ONNX exports and ensemble.json")
    t.add_argument("--members", type=_at_least(1), default=5, help="ensemble size T (default 5, as in the paper)")
    t.add_argument("--seed", type=_at_least(0), default=0, help="seed of the first member; member i gets seed + i")
    t.add_argument("--epochs", type=_at_least(1), default=10)
    t.add_argument("--imgsz", type=_at_least(32), default=640, help="training image size")
    t.add_argument("--batch", type=_at_least(1), default=16)
    t.add_argument("--export-imgsz", type=_at_least(32), help="ONNX input size (default: the training size)")
    t.add_argument("--framework", choices=("yolov5", "ultralytics"),
                   help="trainer for a .yaml model (default ultralytics); a .pt names its own")
    _add_trust(t)

    def train(a):
        from sotif.training.ensemble_train import train_ensemble
        manifest = train_ensemble(model=a.model, data=a.data, out=a.out, members=a.members, seed=a.seed,
                                  epochs=a.epochs, imgsz=a.imgsz, batch=a.batch, export_imgsz=a.export_imgsz,
                                  framework=a.framework, trusted=a.trust_checkpoint)
        _print_json({"manifest": str(manifest.path), "members": [
            {"onnx": m.onnx, "seed": m.seed, "metrics": m.metrics} for m in manifest.members]})
    t.set_defaults(func=train)

    v = ens.add_parser("evaluate", help="mAP of each member and of the ensemble; how much the members disagree")
    v.add_argument("--dataset", required=True,
                   help="a dataset .yaml (scores its val split), a PeSOTIF-style folder or a COCO .json")
    v.add_argument("--split", choices=("train", "val"), default="val", help="split of a dataset .yaml")
    v.add_argument("--detections", metavar="detections.jsonl", help="score saved detections instead")
    v.add_argument("--save-detections", metavar="FILE.jsonl", help="write the ensemble's objects here")
    _config_option(v, "--match-iou", "evaluation.iou_threshold", type=float,
                   help="IoU for an object to match a label (0.5)")
    v.add_argument("--quiet", action="store_true", help="no progress bar")
    add_ensemble_arguments(v)
    add_parallel_arguments(v, "parallel", "frames")

    def evaluate(a):
        from sotif.config import open_ensemble
        from sotif.evaluation.members import evaluate_ensemble, evaluate_saved, load_ground_truth
        from sotif.parallel import Throughput

        resolved = resolve_config(a, default_ensemble=REAL_IMAGES)
        config = resolved.config
        ground_truth = load_ground_truth(a.dataset, a.split)
        if a.detections:
            _reject_detections_with_models(a)
            _print_json(evaluate_saved(a.detections, ground_truth, thresholds=config.postprocess.thresholds,
                                       rule=config.evaluation))
            return
        executor = config.parallel.executor()
        ensemble = open_ensemble(resolved, ground_truth.class_names)   # score in the dataset's taxonomy
        throughput, started = Throughput(), time.perf_counter()
        report = evaluate_ensemble(ensemble, ground_truth, rule=config.evaluation, detections_out=a.save_detections,
                                   progress=not a.quiet, executor=executor, throughput=throughput)
        throughput.wall_s = time.perf_counter() - started
        print(f"detection ({config.parallel.backend}): {throughput.summary('frames')}", file=sys.stderr)
        _print_json(report)
        return _batch_code(report["frames"] - report["frames_scored"])
    v.set_defaults(func=evaluate)

    c = ens.add_parser("calibrate", help="fit each member's score calibration and recommend θ_aff; "
                                         "write both into the manifest")
    c.add_argument("--ensemble", required=True, metavar="ensemble.json",
                   help="the manifest to calibrate, or a shipped ensemble's name (coco-mixed)")
    c.add_argument("--dataset", required=True,
                   help="labelled calibration data: a dataset .yaml (its --split), a PeSOTIF-style folder or a "
                        "COCO .json; not the data you evaluate on")
    c.add_argument("--split", choices=("train", "val"), default="val", help="split of a dataset .yaml")
    c.add_argument("--out", metavar="ensemble.json",
                   help="write the calibrated manifest here (default: in place, the original kept as .bak)")
    c.add_argument("--min-positives", type=_at_least(1), default=30,
                   help="correct (and wrong) detections a class needs for its own map; fewer: the member's "
                        "pooled map (30)")
    c.add_argument("--quiet", action="store_true", help="no progress bar")

    def calibrate(a):
        from sotif.evaluation.member_calibration import calibrate_manifest
        from sotif.evaluation.members import load_ground_truth
        from sotif.perception.ensemble import SHIPPED_ENSEMBLES, shipped_manifest_path

        manifest = a.ensemble
        if manifest in SHIPPED_ENSEMBLES and not Path(manifest).exists():
            manifest = shipped_manifest_path(manifest)
        ground_truth = load_ground_truth(a.dataset, a.split)
        _print_json(calibrate_manifest(manifest, ground_truth, out=a.out, min_positives=a.min_positives,
                                       dataset_label=a.dataset, progress=not a.quiet))
    c.set_defaults(func=calibrate)


# ------------------------------------------------------------------------------------ simulate
def _add_scenario_options(p: argparse.ArgumentParser, kinds: Sequence[type] | None = None) -> None:
    """A command-line option ``--NAME`` setting ``scenario.NAME`` for every numeric or text parameter
    of the scenario classes ``kinds`` (default: every registered one), so a new scenario or
    parameter needs no CLI code. Options the parser has already (``--duration``) are left as they are."""
    from dataclasses import MISSING, fields

    from sotif.scenario.registry import get_scenario, scenario_names

    taken = set(p._option_string_actions)
    for kind in kinds if kinds is not None else [get_scenario(name) for name in scenario_names()]:
        for f in fields(kind):
            flag = f"--{f.name.replace('_', '-')}"
            default = f.default if f.default is not MISSING else None
            optional = default is None and f.type == "float | None"   # e.g. an unset duration
            if flag in taken or isinstance(default, bool) or not (optional or isinstance(default, (int, float, str))):
                continue
            text = kind.parameter_help.get(f.name, f"scenario parameter {f.name}")
            text += "" if optional else f" ({default})"
            choices = kind.parameter_choices.get(f.name)
            if choices is not None:
                _config_option(p, flag, f"scenario.{f.name}", choices=choices, help=text)
            else:
                kind_of = {"int": int, int: int, "str": str, str: str}.get(f.type, float)
                _config_option(p, flag, f"scenario.{f.name}", type=kind_of, help=text)
            taken.add(flag)


def _add_simulate(sub) -> None:
    from sotif.scenario.registry import get_scenario, scenario_names

    p = sub.add_parser("simulate", help="closed-loop planning scenarios: PUADM vs the MPC-YOLO baseline")
    scenarios = p.add_subparsers(dest="scenario", required=True, parser_class=_Parser)
    for name in scenario_names():
        kind = get_scenario(name)
        example = kind()
        cases = example.case_numbers
        if not cases:
            continue   # nothing to script: the scenario runs closed-loop only (`sotif run`)
        s = scenarios.add_parser(name, help=f"{example.title}: scripted cases {', '.join(map(str, cases))}")
        s.add_argument("--case", required=True, choices=[str(n) for n in cases],
                       help="; ".join(f"{n} {example.scripted_case(n).description}" for n in cases))
        _config_option(s, "--planner", "planning.planner", choices=["baseline", "puadm", "both"], help="default: both")
        _config_option(s, "--solver", "planning.solver", choices=["realtime", "reference", "both"],
                       help="MPC solver (default: realtime); 'both' also reports the real-time vs reference deviation")
        s.add_argument("--out", required=True, help="output directory (summary.json, fig9_case<N>.png, config.json)")
        add_config_argument(s, "; a JSON object of scenario parameters alone is the scenario section")
        _add_scenario_options(s, (kind,))
        _config_option(s, "--time-budget-ms", "planning.time_budget_ms", type=float,
                       help="per-step planning budget; a slower step brakes in lane (default: no budget, so "
                            "results do not depend on machine load)")
        s.set_defaults(func=_simulate)


def _simulate(a) -> None:
    from sotif.config import require_choice, write_config
    from sotif.outputs import prepare_out_dir
    from sotif.planning.planner import PLANNERS
    from sotif.scenario.experiment import run_experiment

    resolved = resolve_config(a, defaults={"planning.planner": "both", "scenario.name": a.scenario},
                              use_manifest=False)
    require_choice(resolved, "scenario.name", (a.scenario,), f"simulate {a.scenario}")
    config = resolved.config
    planning = config.planning
    planners = PLANNERS if planning.planner == "both" else (planning.planner,)
    budget = None if planning.time_budget_ms is None else planning.time_budget_ms / 1e3
    out = prepare_out_dir(a.out)
    write_config(resolved, out)
    summary = run_experiment(config.scenario.params, int(a.case), planners, out, planning.solver, budget,
                             config.mpc)
    _print_json({name: summary[name] for name in planners})


# --------------------------------------------------------------------------------------- sweep
def _sweep_axes(text: str) -> dict:
    return {"sweep.axes": [name.strip() for name in text.split(",")]}


def _add_sweep(sub) -> None:
    from sotif.scenario.registry import get_scenario, scenario_names

    p = sub.add_parser("sweep", help="a scenario's scripted cases (or, with --closed-loop, its closed loop) over a "
                                     "grid of its parameters, both planners: runs.jsonl, sweep.json, heat maps, "
                                     "report.html")
    scenarios = p.add_subparsers(dest="scenario", required=True, parser_class=_Parser)
    for name in scenario_names():
        example = get_scenario(name)()
        if not example.case_numbers:
            continue   # nothing scripted to sweep
        s = scenarios.add_parser(name, help=f"{example.title}: the grid over its parameters and case")
        _config_option(s, "--grid", "sweep.grid", nargs="+", metavar="NAME=A:B:STEP|NAME=V1,V2",
                       help="any scenario parameter (see `sotif simulate NAME --help`) or case: a range with both "
                            "ends included, or a list; e.g. y0=0.3:1.5:0.1 ego_speed=8:20:2 case=1,2,3,4 (default "
                            "case: every scripted case; a parameter left out keeps its value)")
        _config_option(s, "--axes", "sweep.axes", _sweep_axes, metavar="X,Y",
                       help="the heat maps' two grid variables, every other one worst-case (default: the first "
                            "two swept ones other than case)")
        add_parallel_arguments(s, "sweep", "runs (default: processes; 1 worker process runs in this one)")
        _config_option(s, "--planner", "planning.planner", choices=["baseline", "puadm", "both"], help="default: both")
        s.add_argument("--out", required=True, help="output folder; a rerun into it skips the runs it holds")
        s.add_argument("--quiet", action="store_true", help="no progress bar")
        _config_option(s, "--closed-loop", "sweep.closed_loop", action="store_const", const=True,
                       help="each run the online loop (sotif run: the ensemble in the loop, default the built-in "
                            "one; the supervisor on) instead of the scripted cases; the grid then has no case")
        add_ensemble_arguments(s, "; its scenario section is the point the grid varies")
        s.set_defaults(func=_sweep)


def _sweep(a) -> None:
    from sotif.config import require_choice, write_config
    from sotif.parallel import Throughput
    from sotif.planning.planner import PLANNERS
    from sotif.scenario.sweep import REPORT_FILE, RUNS_FILE, SCRIPTED, SWEEP_FILE, format_tally, run_sweep

    defaults = {"planning.planner": "both", "scenario.name": a.scenario}
    resolved = resolve_config(a, defaults=defaults, use_manifest=False)
    closed_loop = resolved.config.sweep.closed_loop
    if closed_loop:   # the ensemble is read only where the runs need one
        resolved = resolve_config(a, defaults=defaults, default_ensemble=SYNTHETIC_WORLD)
    require_choice(resolved, "scenario.name", (a.scenario,), f"sweep {a.scenario}")
    solver = require_choice(resolved, "planning.solver", _ONE_SOLVER, "sweep")
    config = resolved.config
    planners = PLANNERS if config.planning.planner == "both" else (config.planning.planner,)
    budget = None if config.planning.time_budget_ms is None else config.planning.time_budget_ms / 1e3

    def progress(finished, total):
        from tqdm import tqdm
        return tqdm(finished, total=total, desc=f"sweep {a.scenario}", unit="run", disable=a.quiet)

    start, throughput = time.perf_counter(), Throughput()
    sweep = config.sweep
    with contextlib.ExitStack() as stack:
        runner = SCRIPTED
        if closed_loop:
            from sotif.config import open_ensemble, run_options
            from sotif.runtime.sweep import closed_loop_runner

            ensemble = stack.enter_context(open_ensemble(resolved))
            runner = closed_loop_runner(ensemble, run_options(resolved, planners[0], progress=False))
        result = run_sweep(a.scenario, config.scenario.params.params(), sweep.grid, a.out, planners=planners,
                           workers=sweep.workers, axes=sweep.axes, mpc=config.mpc, solver=solver,
                           time_budget_s=budget, progress=progress, backend=sweep.backend,
                           ray_address=sweep.ray_address, throughput=throughput, runner=runner)
    wall = throughput.wall_s = time.perf_counter() - start
    out = result.out
    write_config(resolved, out)   # after the sweep: a folder of other settings is refused, not overwritten
    s = result.summary
    print(f"{s['runs']} parameter sets ({result.ran} run now, {result.resumed} already in {out / RUNS_FILE}, "
          f"{len(s['errors'])} raised) in {wall:.1f} s on {result.workers} worker(s), "
          f"{result.ran / wall:.2f} runs/s -> {out / SWEEP_FILE}, {out / REPORT_FILE}")
    for planner, by in s["by_planner"].items():
        stats = by["all"]
        print(f"{planner:9s} " + ", ".join(f"{label} {format_tally(stats[key])}" for label, key in (
            ("collisions", "collisions"), ("clearance met", "clearance_met"), ("passed", "passes"),
            ("stopped", "stops"), ("entered occupied lane", "entered_occupied_lane")))
              + "".join(f", ended {k} {n}" for k, n in stats["final_states"].items()))
    if throughput.by_worker:
        print(f"{sweep.backend}: {throughput.summary('runs')}")


SUBCOMMANDS: list[Callable] = [_add_detect, _add_synth, _add_evaluate, _add_simulate, _add_sweep, _add_run, _add_demo,
                               _add_plant, _add_replay, _add_bench, _add_ensemble]


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="sotif", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    for add in SUBCOMMANDS:
        add(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    from sotif.data.limits import ResourceLimits, apply_limits
    from sotif.outputs import command_scope

    args = build_parser().parse_args(argv)
    try:
        with command_scope(), signals_as_interrupts():
            try:
                result = args.func(args)
                raise_if_interrupted()   # a signal whose exception was swallowed still stops the command
            finally:
                apply_limits(ResourceLimits())   # a command's limits end with it (main may run again in-process)
    except InputError as exc:
        return _refuse(str(exc))
    except BrokenPipeError:  # output piped into `head` and the like
        return 0
    except OSError as exc:   # a full disk, a read-only or vanished folder: where the user pointed us
        where = f"{exc.filename}: " if exc.filename is not None else ""
        return _refuse(f"{where}{exc.strerror or exc}")
    except Terminated:
        print("sotif: terminated", file=sys.stderr)
        return 128 + signal.SIGTERM
    except KeyboardInterrupt:
        print("sotif: interrupted", file=sys.stderr)
        return 130
    return int(result or 0)


def _refuse(message: str) -> int:
    print(f"sotif: error: {' '.join(message.split())}", file=sys.stderr)   # one line, always
    return EXIT_BAD_INPUT

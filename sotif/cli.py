"""The ``sotif`` command. Library modules never import this file.

Each subcommand is one ``_add_<name>`` function that builds its parser and sets ``func``; bad
input anywhere below raises :class:`sotif.errors.InputError`, which becomes one line on stderr
and exit status 2.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Callable, Sequence

from sotif.errors import InputError

EXIT_BAD_INPUT = 2


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # argparse's own usage errors also exit 2, on one line
        self.exit(EXIT_BAD_INPUT, f"{self.prog}: error: {message}\n")


def _print_json(data) -> None:
    print(json.dumps(data, indent=2, sort_keys=False))


# ---------------------------------------------------------------------------- ensemble options
def add_ensemble_arguments(p: argparse.ArgumentParser) -> None:
    """The options that pick the models and the post-processing; shared by every model-running command."""
    g = p.add_argument_group("ensemble")
    pick = g.add_mutually_exclusive_group()
    pick.add_argument("--models", nargs="+", metavar="MODEL.onnx",
                      help="member ONNX models (one model listed T times is a valid ensemble)")
    pick.add_argument("--ensemble", metavar="ensemble.json", help="an ensemble manifest")
    g.add_argument("--classes", help="report in this taxonomy: 'pesotif' or a comma-separated list")
    g.add_argument("--class-map", metavar="MAP.json", help='{"target": ["source", ...]} per output class')
    g.add_argument("--names", metavar="FILE", help="class names of the models, one per line")
    g.add_argument("--layout", choices=["ultralytics", "yolov5", "fastestdet"], help="model output layout")
    g.add_argument("--device", default="cpu", help="cpu (default), cuda, tensorrt or auto")
    g.add_argument("--threads", type=int, default=1, help="ONNX Runtime intra-op threads per member")
    g.add_argument("--conf", type=float, default=0.25, help="confidence threshold before NMS")
    g.add_argument("--iou", type=float, default=0.45, help="NMS IoU threshold")
    g.add_argument("--agnostic", action="store_true", help="class-agnostic NMS")
    g.add_argument("--affinity", type=float, default=0.95, help="BSAS-excl IoU threshold θ_aff")
    g.add_argument("--representative", choices=["mean", "seed"], default="mean")
    g.add_argument("--assignment", choices=["first", "best"], default="first")
    g.add_argument("--penalty", type=float, default=0.1, help="partial-detection penalty f_p (eq 4)")
    g.add_argument("--thresholds", type=float, nargs=2, metavar=("LM", "MH"),
                   help="entropy thresholds θ_lm θ_mh (eq 5), default 1.2 1.6")
    g.add_argument("--thresholds-file", metavar="FILE.json",
                   help='thresholds written by `sotif evaluate calibrate` ({"thresholds": [LM, MH]})')


def thresholds_from_args(args: argparse.Namespace) -> tuple[float, float]:
    from sotif.perception.entropy import DEFAULT_THRESHOLDS

    if args.thresholds_file:
        path = Path(args.thresholds_file)
        try:
            data = json.loads(path.read_text(encoding="utf-8"))
            lm, mh = (float(v) for v in data["thresholds"])
        except FileNotFoundError:
            raise InputError("thresholds file not found", source=str(path)) from None
        except (OSError, ValueError, KeyError, TypeError):
            raise InputError('expected {"thresholds": [LM, MH]}', source=str(path)) from None
        return lm, mh
    return tuple(args.thresholds) if args.thresholds else DEFAULT_THRESHOLDS


def ensemble_from_args(args: argparse.Namespace):
    from sotif.perception.classmap import resolve_target_classes
    from sotif.perception.ensemble import Ensemble, PostprocessConfig

    if args.threads < 1:
        raise InputError("--threads must be >= 1")
    config = PostprocessConfig(
        conf_threshold=args.conf, iou_threshold=args.iou, agnostic=args.agnostic,
        affinity_threshold=args.affinity, penalty=args.penalty, thresholds=thresholds_from_args(args),
        representative=args.representative, assignment=args.assignment)
    common = dict(device=args.device, threads=args.threads, config=config,
                  class_names=resolve_target_classes(args.classes) if args.classes else None,
                  class_map_file=args.class_map)
    if args.models:
        return Ensemble.from_paths(args.models, layout=args.layout, names_file=args.names, **common)
    if args.ensemble:
        return Ensemble.from_manifest(args.ensemble, **common)
    return Ensemble.builtin(**common)


# ------------------------------------------------------------------------------------- detect
def _add_detect(sub) -> None:
    p = sub.add_parser("detect", help="run the Deep Ensemble on an image, folder or video")
    add_ensemble_arguments(p)
    p.add_argument("--source", required=True, help="an image, a folder of images, or a video")
    p.add_argument("--out", required=True, help="output folder (detections.jsonl, annotated frames)")
    p.add_argument("--no-render", action="store_true", help="skip the annotated images/video")
    p.add_argument("--quiet", action="store_true", help="no progress bar")

    def run(a):
        from sotif.perception.detect import run_detect

        ensemble = ensemble_from_args(a)
        summary = run_detect(ensemble, a.source, a.out, render=not a.no_render, progress=not a.quiet)
        print(f"{summary['frames']} frames, {summary['objects']} objects, {len(summary['errors'])} "
              f"skipped -> {Path(a.out) / 'detections.jsonl'}")
        for err in summary["errors"]:
            print(f"skipped {err['source']}: {err['error']}", file=sys.stderr)
    p.set_defaults(func=run)


# ----------------------------------------------------------------------------------- evaluate
def _evaluation_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--dataset", required=True,
                   help="a PeSOTIF-style folder (images/ + labels/ with the key column) or a COCO .json")
    p.add_argument("--detections", metavar="detections.jsonl",
                   help="score saved detections instead of running the models")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--match-iou", type=float, default=0.5, help="IoU for a result to match ground truth")
    p.add_argument("--warn", choices=["medium", "high"], default="medium",
                   help="lowest uncertainty level that counts as warned (default: medium, i.e. medium+high)")
    p.add_argument("--misses", choices=["inaccurate", "ignore"], default="inaccurate",
                   help="count a missed ground-truth object as an inaccurate, certain result (default)")
    p.add_argument("--lenient", action="store_true",
                   help="skip bad frames (label lines, images, annotations) and list them in the report")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    add_ensemble_arguments(p)


def _score(a):
    """The dataset scored as the arguments say (saved detections, or the ensemble run on it)."""
    from sotif.evaluation.pesotif import score_dataset
    from sotif.evaluation.protocol import MatchRule
    from sotif.perception.detect import prepare_out_dir
    from sotif.perception.entropy import validate_thresholds

    if a.detections and (a.models or a.ensemble):
        raise InputError("--detections scores saved results; it cannot be combined with --models/--ensemble")
    try:
        rule = MatchRule(a.match_iou, a.warn, a.misses)
    except ValueError as exc:
        raise InputError(str(exc)) from None
    out = prepare_out_dir(a.out)

    def ensemble(ground_truth):
        # Report in the dataset's taxonomy unless told otherwise, so entropy is over its classes.
        if not a.classes and not a.class_map:
            a.classes = ",".join(ground_truth.class_names)
        return ensemble_from_args(a)

    try:
        thresholds = validate_thresholds(thresholds_from_args(a))
    except ValueError as exc:
        raise InputError(str(exc)) from None
    source = a.thresholds_file or ("--thresholds" if a.thresholds else "paper default (Table II)")
    ev = score_dataset(a.dataset, detections=a.detections, ensemble=ensemble,
                       detections_out=out / "detections.jsonl", rule=rule, thresholds=thresholds,
                       thresholds_source=source, lenient=a.lenient, progress=not a.quiet)
    models = a.models or a.ensemble or (None if a.detections else "built-in ensemble")
    inputs = {k: v for k, v in (("dataset", a.dataset), ("detections", a.detections), ("models", models))
              if v is not None}
    return ev, out, inputs


def _add_evaluate(sub) -> None:
    p = sub.add_parser("evaluate", help="score an ensemble on a labelled dataset (PeSOTIF protocol)")
    ev = p.add_subparsers(dest="evaluation", required=True, parser_class=_Parser)

    q = ev.add_parser("pesotif", help="ACR, FAR, CQS, UQS, mAP and AUROC with a report")
    _evaluation_arguments(q)
    q.add_argument("--worst", type=int, default=12, help="worst frames drawn in the report")

    def pesotif(a):
        from sotif.evaluation.report import write_report

        evaluation, out, inputs = _score(a)
        paths = write_report(evaluation, out, worst=a.worst, inputs=inputs)
        m = evaluation.metrics
        print(" ".join(f"{k}={'null' if m[k] is None else format(m[k], '.4f')}"
                       for k in ("ACR", "FAR", "CQS", "UQS", "mAP50", "mAP50_95", "AUROC")))
        print(f"{m['counts']['frames_scored']} frames scored, {len(m['problems'])} problems -> "
              f"{paths['metrics']}, {paths['html']}")
    q.set_defaults(func=pesotif)

    c = ev.add_parser("calibrate", help="θ_lm/θ_mh that maximise CQS under a FAR ceiling")
    _evaluation_arguments(c)
    c.add_argument("--far-ceiling", type=float, default=0.15, help="highest acceptable FAR (default 0.15)")

    def calibrate(a):
        from sotif.evaluation.calibration import calibrate as run_calibration
        from sotif.evaluation.report import plot_acr_far

        evaluation, out, _ = _score(a)
        result = run_calibration(evaluation.results, evaluation.rule, a.far_ceiling)
        path = out / "thresholds.json"
        path.write_text(json.dumps(result, indent=2) + "\n", encoding="utf-8")
        lm, mh = result["thresholds"]
        plot_acr_far(result["curve"], {f"θ_lm = {lm:.4g}": result["at_theta_lm"],
                                       f"θ_mh = {mh:.4g}": result["at_theta_mh"]}, out / "acr_far_curve.png")
        print(f"theta_lm={lm:.6g} theta_mh={mh:.6g} -> {path} (sotif detect --thresholds-file {path})")
    c.set_defaults(func=calibrate)


# --------------------------------------------------------------------------------------- bench
# Each benchmark adds its own parser under `sotif bench`; its func returns a JSON-ready dict.
def _bench_postprocess(bench) -> None:
    p = bench.add_parser("postprocess", help="NMS + BSAS-excl + entropy vs weighted boxes fusion")
    p.add_argument("--members", type=int, default=5)
    p.add_argument("--boxes", type=int, default=100, help="candidate boxes per member")
    p.add_argument("--classes", type=int, default=11)
    p.add_argument("--repeats", type=int, default=200)

    def run(a):
        from sotif.benchmarks.postprocess import run
        return run(members=a.members, boxes=a.boxes, classes=a.classes, repeats=a.repeats)
    p.set_defaults(bench=run)


def _bench_ensemble(bench) -> None:
    p = bench.add_parser("ensemble", help="per-frame latency of T members vs one, and a fused single graph")
    p.add_argument("--onnx", required=True,
                   help="an exported member (e.g. from `sotif ensemble export ../shared/models/yolov5n.pt`)")
    p.add_argument("--members", type=int, default=5)
    p.add_argument("--imgsz", type=int, default=640, help="the model's input size, checked")
    p.add_argument("--image", help="frame to run on (default: random 1280x720 pixels)")
    p.add_argument("--repeats", type=int, default=20)
    p.add_argument("--threads", type=int, default=1, help="ONNX Runtime intra-op threads per member")

    def run(a):
        from sotif.benchmarks.ensemble import run
        return run(a.onnx, members=a.members, imgsz=a.imgsz, image=a.image, repeats=a.repeats, threads=a.threads)
    p.set_defaults(bench=run)


BENCHMARKS: list[Callable] = [_bench_postprocess, _bench_ensemble]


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
    e.add_argument("--imgsz", type=int, nargs="+", default=[640], metavar="PX",
                   help="input size: one value (square) or H W; multiples of the model's stride")
    _add_trust(e)

    def export(a):
        from pathlib import Path

        from sotif.perception.export import export_onnx
        if len(a.imgsz) > 2:
            raise InputError("--imgsz takes one value or two (H W)")
        size = a.imgsz[0] if len(a.imgsz) == 1 else a.imgsz
        _print_json(export_onnx(a.checkpoint, a.output or Path(a.checkpoint).with_suffix(".onnx"),
                                imgsz=size, trusted=a.trust_checkpoint))
    e.set_defaults(func=export)

    t = ens.add_parser("train", help="train T members (seeds s, s+1, ...), export each, write ensemble.json")
    t.add_argument("--model", required=True,
                   help="checkpoint to fine-tune (.pt) or model config to train from scratch (.yaml)")
    t.add_argument("--data", required=True, help="dataset .yaml in YOLO format (path, train, val, names)")
    t.add_argument("--out", required=True, help="folder for members, ONNX exports and ensemble.json")
    t.add_argument("--members", type=int, default=5, help="ensemble size T (default 5, as in the paper)")
    t.add_argument("--seed", type=int, default=0, help="seed of the first member; member i gets seed + i")
    t.add_argument("--epochs", type=int, default=10)
    t.add_argument("--imgsz", type=int, default=640, help="training image size")
    t.add_argument("--batch", type=int, default=16)
    t.add_argument("--export-imgsz", type=int, help="ONNX input size (default: the training size)")
    t.add_argument("--framework", choices=("yolov5", "ultralytics"),
                   help="trainer for a .yaml model (default ultralytics); a .pt names its own")
    _add_trust(t)

    def train(a):
        from sotif.perception.ensemble_train import train_ensemble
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
    v.add_argument("--match-iou", type=float, default=0.5, help="IoU for an object to match a label")
    v.add_argument("--quiet", action="store_true", help="no progress bar")
    add_ensemble_arguments(v)

    def evaluate(a):
        from sotif.evaluation.members import evaluate_ensemble, evaluate_saved, load_ground_truth
        from sotif.evaluation.protocol import MatchRule

        try:
            rule = MatchRule(a.match_iou)
        except ValueError as exc:
            raise InputError(str(exc)) from None
        ground_truth = load_ground_truth(a.dataset, a.split)
        if a.detections:
            if a.models or a.ensemble:
                raise InputError("--detections scores saved results; it cannot be combined with --models/--ensemble")
            _print_json(evaluate_saved(a.detections, ground_truth, thresholds=thresholds_from_args(a), rule=rule))
            return
        if not a.classes and not a.class_map:
            a.classes = ",".join(ground_truth.class_names)  # score in the dataset's taxonomy
        ensemble = ensemble_from_args(a)
        report = evaluate_ensemble(ensemble, ground_truth, rule=rule, detections_out=a.save_detections,
                                   progress=not a.quiet)
        _print_json({"conf": a.conf, "iou": a.iou, **report})
    v.set_defaults(func=evaluate)


SUBCOMMANDS: list[Callable] = [_add_detect, _add_evaluate, _add_bench, _add_ensemble]


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="sotif", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    for add in SUBCOMMANDS:
        add(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        result = args.func(args)
    except InputError as exc:
        print(f"sotif: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except BrokenPipeError:  # output piped into `head` and the like
        return 0
    except KeyboardInterrupt:
        print("sotif: interrupted", file=sys.stderr)
        return 130
    return int(result or 0)

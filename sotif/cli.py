"""The ``sotif`` command. Library modules never import this file.

Each subcommand is one ``_add_<name>`` function that builds its parser and sets ``func``; bad
input anywhere below raises :class:`sotif.errors.InputError`, which becomes one line on stderr
and exit status 2.
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Callable, Sequence

from sotif.errors import InputError

EXIT_BAD_INPUT = 2


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # argparse's own usage errors also exit 2, on one line
        self.exit(EXIT_BAD_INPUT, f"{self.prog}: error: {message}\n")


def _print_json(data) -> None:
    print(json.dumps(data, indent=2, sort_keys=False))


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


BENCHMARKS: list[Callable] = [_bench_postprocess]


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


SUBCOMMANDS: list[Callable] = [_add_bench, _add_ensemble]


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
    except KeyboardInterrupt:
        print("sotif: interrupted", file=sys.stderr)
        return 130
    return int(result or 0)

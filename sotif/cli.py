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


SUBCOMMANDS: list[Callable] = [_add_bench]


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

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


def _bench_mpc(bench) -> None:
    p = bench.add_parser("mpc", help="MPC solve time per step: real-time (OSQP) vs reference (IPOPT) solver")
    p.add_argument("--horizon", type=int, default=30, help="prediction horizon N_p (steps)")
    p.add_argument("--control-horizon", type=int, default=10, help="control horizon N_c (steps)")
    p.add_argument("--cases", default="1,2,3,4", help="comma-separated sanitation-worker cases")

    def run(a):
        from sotif.benchmarks.mpc import run
        return run(horizon=a.horizon, control_horizon=a.control_horizon, cases=_int_list(a.cases, "--cases"))
    p.set_defaults(bench=run)


BENCHMARKS: list[Callable] = [_bench_postprocess, _bench_mpc]


def _add_bench(sub) -> None:
    p = sub.add_parser("bench", help="benchmarks that print JSON (medians, ratios)")
    bench = p.add_subparsers(dest="benchmark", required=True, parser_class=_Parser)
    for add in BENCHMARKS:
        add(bench)
    p.set_defaults(func=lambda a: _print_json(a.bench(a)))


def _int_list(text: str, option: str) -> list[int]:
    try:
        return [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise InputError(f"{option} must be comma-separated integers, got {text!r}") from None


# ------------------------------------------------------------------------------------ simulate
_SCENARIO_OPTIONS = (  # (flag, SanitationScenario field, help)
    ("--ego-speed", "ego_speed", "ego speed and MPC reference speed, m/s (15)"),
    ("--x0", "x0", "worker ahead of the ego vehicle at t = 0, m (30)"),
    ("--y0", "y0", "worker to the right of the lane centre, m (1)"),
    ("--worker-speed", "worker_speed", "worker walking speed along the road, m/s (1)"),
    ("--lane-width", "lane_width", "lane width, m (3.5)"),
    ("--duration", "duration", "simulated time, s (5)"),
)


def _add_simulate(sub) -> None:
    p = sub.add_parser("simulate", help="closed-loop planning scenarios: PUADM vs the MPC-YOLO baseline")
    scenarios = p.add_subparsers(dest="scenario", required=True, parser_class=_Parser)
    s = scenarios.add_parser("sanitation-worker", help="Section V.B / Fig. 9: the sanitation worker, four cases")
    s.add_argument("--case", required=True, choices=["1", "2", "3", "4"],
                   help="1 person→cone, 2 cone→person (both high entropy), 3 person high, 4 person low")
    s.add_argument("--planner", choices=["baseline", "puadm", "both"], default="both")
    s.add_argument("--solver", choices=["realtime", "reference", "both"], default="realtime",
                   help="MPC solver; 'both' also reports the real-time vs reference deviation")
    s.add_argument("--out", required=True, help="output directory (summary.json, fig9_case<N>.png)")
    s.add_argument("--config", help="JSON file of scenario parameters (command-line options override it)")
    for flag, _, text in _SCENARIO_OPTIONS:
        s.add_argument(flag, type=float, help=text)
    s.add_argument("--time-budget-ms", type=float, default=None,
                   help="per-step planning budget; a slower step brakes in lane (default: no budget, so "
                        "results do not depend on machine load)")

    def run(a):
        from sotif.planning.planner import PLANNERS
        from sotif.scenario.experiment import run_experiment
        from sotif.scenario.sanitation import SanitationScenario, get_case
        overrides = {name: getattr(a, name) for _, name, _ in _SCENARIO_OPTIONS if getattr(a, name) is not None}
        scenario = (SanitationScenario.from_file(a.config, overrides) if a.config
                    else SanitationScenario.from_mapping(overrides))
        if a.time_budget_ms is not None and not a.time_budget_ms > 0:
            raise InputError(f"--time-budget-ms must be > 0, got {a.time_budget_ms}")
        budget = None if a.time_budget_ms is None else a.time_budget_ms / 1e3
        planners = PLANNERS if a.planner == "both" else (a.planner,)
        summary = run_experiment(scenario, get_case(a.case), planners, a.out, a.solver, budget)
        _print_json({name: summary[name] for name in planners})
    s.set_defaults(func=run)


SUBCOMMANDS: list[Callable] = [_add_bench, _add_simulate]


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

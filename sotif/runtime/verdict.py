"""What a closed-loop run came to, in numbers and in one sentence (``summary.json``'s ``verdict``).

The numbers are about the scenario's first key actor (the worker): whether the ego vehicle's CG got
past it (``passed``), its speed then, the required clearance d_req the perceived object called for
(:func:`sotif.planning.clearance.required_clearance` of the class and level of the track on the
actor, the largest before the pass), whether the body-to-body clearance kept it, the gap at
standstill when the vehicle stopped before the actor, and where the body came to rest relative to
the ego lane's lines (positive: inside). A scenario's own summary may already hold the same keys
(:meth:`~sotif.scenario.base.Scenario.summarise`); its values win.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from sotif.planning.clearance import required_clearance
from sotif.planning.vehicle import IPHI, IU, IX, IY, VehicleParams
from sotif.quantify.types import PESOTIF_CLASSES
from sotif.scenario.base import Scenario
from sotif.scenario.record import RunRecord
from sotif.scenario.summary import track_on

STANDSTILL_MPS = 0.1


def _round(value, ndigits: int = 3):
    return None if value is None else round(float(value), ndigits)


def run_outcome(run: RunRecord, scenario: Scenario, vehicle: VehicleParams | None = None) -> dict[str, Any]:
    vehicle = vehicle or VehicleParams()
    half_l, half_w = vehicle.length / 2, vehicle.width / 2
    states, t = run.states, run.t
    final = states[-1]
    corners = [final[IY] + a * math.sin(final[IPHI]) + b * math.cos(final[IPHI])
               for a in (-half_l, half_l) for b in (-half_w, half_w)]
    road = scenario.road
    out: dict[str, Any] = {"final_speed_mps": _round(final[IU]),
                           "final_inside_right_line_m": _round(min(corners) - road.lane_line(0)),
                           "final_inside_left_line_m": _round(road.lane_line(1) - max(corners))}
    keys = [a for a in sorted(scenario.actors(0.0), key=lambda a: a.ident) if a.key]
    if not keys:
        return out
    actor = keys[0]
    track = [(a.x, a.radius) for a in (next(x for x in scenario.actors(tk) if x.ident == actor.ident) for tk in t)]
    ax = np.array([x for x, _ in track])
    passed = np.flatnonzero(states[:, IX] >= ax)
    before = len(t) if not passed.size else int(passed[0])
    levels = [(tr.class_name, tr.level) for tr in (track_on(s, actor.ident) for s in run.steps[:before]) if tr]
    # A class the planner has no field for is planned as a person (as the loop does).
    d_req = max((required_clearance(c if c in PESOTIF_CLASSES else "person", lv) for c, lv in levels),
                default=required_clearance(actor.cls, 0))
    out.update(actor=actor.name or actor.cls, passed=bool(passed.size), required_clearance_m=_round(d_req),
               speed_at_pass_mps=_round(states[passed[0], IU]) if passed.size else None,
               stopped_before_m=None)
    if not passed.size and final[IU] <= STANDSTILL_MPS:
        out["stopped_before_m"] = _round(ax[-1] - track[-1][1] - (final[IX] + half_l))
    return out


def verdict(summary: dict[str, Any]) -> str:
    """One sentence from a run's summary numbers."""
    state = summary.get("final_state")
    ending = f"; ended {state}" if state else ""
    if "passed" not in summary:
        return f"{summary.get('steps', 0)} steps on recorded frames{ending}"
    who = summary.get("actor", "key object")
    clearance, d_req = summary.get("min_lateral_clearance_m"), summary.get("required_clearance_m")
    lines = (summary.get("final_inside_right_line_m"), summary.get("final_inside_left_line_m"))
    if summary.get("collision"):
        return f"collided with the {who} (clearance {clearance} m against d_req {d_req} m){ending}"
    if summary["passed"]:
        kept = clearance is not None and d_req is not None and clearance >= d_req
        return (f"passed the {who} at {summary['speed_at_pass_mps']:.1f} m/s with {clearance:.2f} m clearance "
                f"{'≥' if kept else '<'} d_req {d_req:.2f} m{ending}")
    where = ("inside the lane" if None not in lines and min(lines) >= 0 else
             "straddling a lane line" if None not in lines else "")
    if summary.get("stopped_before_m") is not None:
        return (f"stopped {summary['stopped_before_m']:.1f} m before the {who} {where} ({lines[0]:.2f} m and "
                f"{lines[1]:.2f} m inside the right and left lines){ending}")
    return f"neither passed nor stopped before the {who} ({summary.get('final_speed_mps')} m/s at the end){ending}"


"""What a closed-loop run came to, in numbers and in one sentence (``summary.json``'s ``verdict``).

The outcome numbers (``passed``, its speed, d_req, ``clearance_met``, the stop gap, collisions and
what was hit) are the scenario's summary's (:func:`sotif.scenario.summary.clearance_summary`);
this module adds where the body came to rest relative to the lines of the lane it rests in
(positive: inside)
and turns the numbers into one sentence.
"""

from __future__ import annotations

import math
from typing import Any

from sotif.planning.field import Road
from sotif.planning.vehicle import IU, IY, VehicleParams
from sotif.scenario.base import Scenario
from sotif.scenario.record import RunRecord


def _round(value, ndigits: int = 3):
    return None if value is None else round(float(value), ndigits)


def resting_lines(road: Road, y: float) -> tuple[float, float, str]:
    """(right line, left line, name) of the lane the vehicle's centre ``y`` lies in: ``"ego"``, or
    ``"adjacent"`` for the lane left of it (``"lane k"`` beyond), or ``"shoulder"``; the ego lane's
    lines off the road."""
    if road.shoulder > 0 and road.right_edge <= y < road.lane_line(0):
        return road.right_edge, road.lane_line(0), "shoulder"
    lane = min(max(math.floor((y - road.lane_line(0)) / road.lane_width), 0), road.lanes - 1)
    return road.lane_line(lane), road.lane_line(lane + 1), ("ego", "adjacent")[lane] if lane < 2 else f"lane {lane}"


def run_outcome(run: RunRecord, scenario: Scenario, vehicle: VehicleParams | None = None) -> dict[str, Any]:
    """Where the run ended (speed, the lane the body rests in and how far inside its lines it is:
    a manoeuvre begun while the planner was changing lanes may end in the lane it changed to) and
    the key actor's name;
    passing, d_req and the stop gap are the scenario's summary's (``clearance_summary``)."""
    vehicle = vehicle or VehicleParams()
    final = run.states[-1]
    corners = vehicle.corner_ys(final)
    road = scenario.road
    right, left, lane = resting_lines(road, float(final[IY]))
    out: dict[str, Any] = {"final_speed_mps": _round(final[IU]), "final_lane": lane,
                           "final_inside_right_line_m": _round(min(corners) - right),
                           "final_inside_left_line_m": _round(left - max(corners))}
    keys = [a for a in sorted(scenario.actors(0.0), key=lambda a: a.ident) if a.key]
    if keys:
        out["actor"] = keys[0].name or keys[0].cls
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
        hit = " and the ".join(summary.get("collided_with") or [who])
        return f"collided with the {hit} (clearance to the {who} {clearance} m against d_req {d_req} m){ending}"
    if summary["passed"]:
        kept = clearance is not None and d_req is not None and clearance >= d_req
        occupied = ", entering the occupied adjacent lane" if summary.get("entered_occupied_lane") else ""
        return (f"passed the {who} at {summary['speed_at_pass_mps']:.1f} m/s with {clearance:.2f} m clearance "
                f"{'≥' if kept else '<'} d_req {d_req:.2f} m{occupied}{ending}")
    lane = summary.get("final_lane", "ego")
    named = "the lane" if lane == "ego" else f"the {lane}" if lane == "shoulder" else f"the {lane} lane"
    where = (f"inside {named}" if None not in lines and min(lines) >= 0 else
             "straddling a lane line" if None not in lines else "")
    stopped = summary.get("stopped_before_m")
    if stopped is not None:
        at = f"{stopped:.1f} m before the {who}" if stopped >= 0 else f"beside the {who}, {-stopped:.1f} m past it"
        return (f"stopped {at} {where} ({lines[0]:.2f} m and {lines[1]:.2f} m inside the right and left "
                f"lines){ending}")
    return f"neither passed nor stopped before the {who} ({summary.get('final_speed_mps')} m/s at the end){ending}"


"""Fig. 9: trajectory, longitudinal velocity, longitudinal force and steering angle, per case."""

from __future__ import annotations

import textwrap
from pathlib import Path
from typing import Mapping, Sequence

from matplotlib.figure import Figure  # not pyplot: saving a Figure renders it with Agg, no backend switch

from sotif.planning.vehicle import IU, IX, IY
from sotif.scenario.closed_loop import Trace
from sotif.scenario.sanitation import Case, SanitationScenario

_STYLE = {"baseline": dict(color="tab:blue", label="MPC-YOLO (baseline)"),
          "puadm": dict(color="tab:red", label="PUADM")}


def plot_case(traces: Mapping[str, Trace], scenario: SanitationScenario, case: Case, path: str | Path) -> Path:
    """One figure for one case with every planner in ``traces``; returns the written path."""
    switch = case.switch_time(scenario)
    markers = [] if switch is None else [(switch, f"class switch ({case.first_class} → {case.second_class})")]
    return plot_fig9(traces, scenario, path, f"Case {case.number}: {case.description}", markers)


def plot_fig9(traces: Mapping[str, Trace], scenario: SanitationScenario, path: str | Path, title: str,
              markers: Sequence[tuple[float, str]] = ()) -> Path:
    """Fig. 9's four panels (trajectory, longitudinal velocity, longitudinal force, steering angle)
    for every run in ``traces``, with vertical ``markers`` (time, label); returns the written path."""
    fig = Figure(figsize=(8, 10), constrained_layout=True)
    axes = fig.subplots(4, 1)
    traj, speed, force, steer = axes
    road = scenario.road
    x_end = max(float(tr.final_state[IX]) for tr in traces.values())
    for y in (road.right_edge, road.left_edge):
        traj.axhline(y, color="black", lw=1.2)
    for lane in range(1, road.lanes):
        traj.axhline(road.right_edge + lane * road.lane_width, color="gray", lw=1, ls="--")
    wx, wy = scenario.worker_position(next(iter(traces.values())).t)
    traj.plot(wx, wy, color="tab:green", lw=3, alpha=0.6, label="sanitation worker")
    for name, tr in traces.items():
        style = _STYLE.get(name, dict(label=name))
        traj.plot(tr.states[:, IX], tr.states[:, IY], **style)
        speed.plot(tr.t, tr.states[:, IU], **style)
        force.plot(tr.t, tr.commands[:, 0], **style)
        steer.plot(tr.t, tr.commands[:, 1], **style)
    traj.set(xlim=(0, x_end), xlabel="X (m)", ylabel="Y (m)")
    traj.set_title(textwrap.fill(title, 90), fontsize=10)
    speed.set(ylabel="u (m/s)")
    force.set(ylabel="F_xT (N)")
    steer.set(ylabel="δ_f (rad)", xlabel="t (s)")
    for ax in (speed, force, steer):
        for when, label in markers:
            ax.axvline(when, color="gray", ls=":", label=label if ax is speed else None)
        ax.grid(alpha=0.3)
    traj.grid(alpha=0.3)
    traj.legend(loc="upper right", fontsize=8)
    speed.legend(loc="lower left", fontsize=8)
    path = Path(path)
    fig.savefig(path, dpi=110)
    return path

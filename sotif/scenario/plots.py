"""Fig. 9: trajectory, longitudinal velocity, longitudinal force and steering angle, per case."""

from __future__ import annotations

import textwrap
from collections.abc import Mapping, Sequence
from pathlib import Path

from matplotlib.figure import Figure  # not pyplot: saving a Figure renders it with Agg, no backend switch

from sotif.planning.vehicle import IU, IX, IY
from sotif.scenario.base import Scenario, ScriptedCase, on_road
from sotif.scenario.record import RunRecord

_STYLE = {"baseline": dict(color="tab:blue", label="MPC-YOLO (baseline)"),
          "puadm": dict(color="tab:red", label="PUADM")}
_ACTOR_COLOURS = ("tab:green", "tab:olive", "tab:cyan", "tab:brown")
# Runs of other names (the demo's "puadm-oncoming"), in colours neither the planners nor the actors
# use: matplotlib's own cycle would start again at the baseline's blue.
_OTHER_RUN_COLOURS = ("tab:purple", "tab:orange", "tab:pink", "tab:gray")


def plot_case(records: Mapping[str, RunRecord], scenario: Scenario, case: ScriptedCase, path: str | Path) -> Path:
    """One figure for one scripted case with every planner in ``records``; returns the written path."""
    return plot_fig9(records, scenario, path, f"Case {case.number}: {case.description}", case.markers)


def plot_fig9(records: Mapping[str, RunRecord], scenario: Scenario, path: str | Path, title: str,
              markers: Sequence[tuple[float, str]] = ()) -> Path:
    """Fig. 9's four panels (trajectory, longitudinal velocity, longitudinal force, steering angle)
    for every run in ``records``, the paths of the scenario's key actors and of the other road users
    on the road (a car in the adjacent lane), and vertical ``markers``
    (time, label); returns the written path."""
    fig = Figure(figsize=(8, 10), constrained_layout=True)
    axes = fig.subplots(4, 1)
    traj, speed, force, steer = axes
    road = scenario.road
    for y in (road.right_edge, road.left_edge):
        traj.axhline(y, color="black", lw=1.2)
    if road.shoulder > 0:   # the ego lane's right line, the shoulder beyond it
        traj.axhline(road.lane_line(0), color="gray", lw=1)
    for lane in range(1, road.lanes):
        traj.axhline(road.lane_line(lane), color="gray", lw=1, ls="--")
    trails: dict[int, list] = {}   # each key actor's and each other road user's states over the run
    for t in next(iter(records.values())).t:
        for actor in scenario.actors(float(t)):
            if actor.key or (actor.speed > 0 and on_road(actor, road)):
                trails.setdefault(actor.ident, []).append(actor)
    # Far enough to show the key actors when the ego vehicle stopped before them.
    x_end = max([float(r.last_state[IX]) for r in records.values()]
                + [a.x + 5.0 for trail in trails.values() for a in trail if a.key])
    for colour, trail in zip(_ACTOR_COLOURS, trails.values()):
        traj.plot([a.x for a in trail], [a.y for a in trail], color=colour, lw=3, alpha=0.6,
                  label=trail[0].name or trail[0].cls)
    others = iter(_OTHER_RUN_COLOURS * len(records))
    for name, r in records.items():
        style = _STYLE.get(name) or dict(color=next(others), label=name)
        states, commands = r.states, r.commands
        traj.plot(states[:, IX], states[:, IY], **style)
        speed.plot(r.t, states[:, IU], **style)
        force.plot(r.t, commands[:, 0], **style)
        steer.plot(r.t, commands[:, 1], **style)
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

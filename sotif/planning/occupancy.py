"""When traffic in the adjacent lane *occupies* it for the ego vehicle (docs/fidelity.md, Planning).

One definition serves the planner (PUADM keeps its body inside its own lane while the lane left of
it is occupied) and the outcome measure ``entered_occupied_lane`` of ``summary.json``, so that the
measure holds the planner to the rule the planner follows:

    occupied  ⇔  |Δx| ≤ max(D, T · closing)

with Δx the other vehicle's centre ahead of the ego's along the road, ``closing`` the speed at
which that gap shrinks (0 when they move apart), D = 10 m (both bodies, 4.7 m + 4.6 m, and a
margin) and T = 3 s (a time gap like the two-second rule plus a margin; an oncoming car closes at
the sum of both speeds). The planner predicts it (both at constant velocity): at each stage of its
horizon, for the corridor, and over the time a pass would take, for the choice to pass or stop.
"""

from __future__ import annotations

import numpy as np

OCCUPIED_DISTANCE_M = 10.0
OCCUPIED_TIME_GAP_S = 3.0
WINDOW_STEP_S = 0.1     # the look-ahead's sampling: a car closing at 40 m/s moves 4 m between samples


def occupies(dx, other_vx, ego_vx):
    """Whether a vehicle ``dx`` m ahead of the ego along the road (negative: behind), moving at
    ``other_vx`` m/s along the road, occupies the adjacent lane for an ego moving at ``ego_vx``.
    Arrays broadcast."""
    dx = np.asarray(dx, dtype=float)
    closing = np.maximum(-np.sign(dx) * (np.asarray(other_vx, float) - np.asarray(ego_vx, float)), 0.0)
    return np.abs(dx) <= np.maximum(OCCUPIED_DISTANCE_M, OCCUPIED_TIME_GAP_S * closing)


def occupies_at(dx: float, other_vx: float, ego_vx: float, t):
    """:func:`occupies` ``t`` seconds from now (an array of times), both at constant velocity."""
    return occupies(dx + (other_vx - ego_vx) * np.asarray(t, float), other_vx, ego_vx)


def occupies_between(dx: float, other_vx: float, ego_vx: float, start_s: float, end_s: float) -> bool:
    """:func:`occupies_at` at any moment from ``start_s`` to ``end_s`` seconds from now."""
    t = np.append(np.arange(start_s, end_s, WINDOW_STEP_S), end_s)
    return bool(occupies_at(dx, other_vx, ego_vx, t).any())

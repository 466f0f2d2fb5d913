"""When traffic in the adjacent lane *occupies* it for the ego vehicle (docs/fidelity.md, Planning).

One definition serves the planner (PUADM keeps its body inside its own lane while the lane left of
it is occupied) and the outcome measure ``entered_occupied_lane`` of ``summary.json``, so that the
measure holds the planner to the rule the planner follows:

    occupied  ⇔  |Δx| ≤ max(D, T · closing)

with Δx the other vehicle's centre ahead of the ego's along the road, ``closing`` the speed at
which that gap shrinks (0 when they move apart), D = 10 m (both bodies, 4.7 m + 4.6 m, and a
margin) and T = 3 s (a time gap like the two-second rule plus a margin; an oncoming car closes at
the sum of both speeds). The planner looks ahead: it treats the lane as occupied while this holds
at any moment of the next ``window_s`` seconds (both at constant velocity), so that it does not
start a pass it could not finish before the lane fills.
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


def occupies_within(dx: float, other_vx: float, ego_vx: float, window_s: float) -> bool:
    """:func:`occupies` at any moment of the next ``window_s`` seconds, both at constant velocity."""
    t = np.append(np.arange(0.0, window_s, WINDOW_STEP_S), window_s)
    return bool(occupies(dx + (other_vx - ego_vx) * t, other_vx, ego_vx).any())

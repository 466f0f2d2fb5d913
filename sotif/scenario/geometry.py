"""The one road-frame ↔ ego-body-frame transform, used by the loop, ranging, summaries and plots.

The road frame is the planning frame (X along the road, Y to the left, the ego lane centred on
Y = 0); the ego body frame has x ahead of the vehicle's CG and y to its left.
"""

from __future__ import annotations

import numpy as np

from sotif.planning.vehicle import IPHI, IX, IY


def ego_pose(state) -> tuple:
    """(X, Y, heading) of planning states ``(..., 6)``."""
    state = np.asarray(state, dtype=float)
    return state[..., IX], state[..., IY], state[..., IPHI]


def to_ego(x, y, ego_x, ego_y, ego_heading) -> tuple:
    """Road-frame points in the body frame of an ego at (``ego_x``, ``ego_y``) heading
    ``ego_heading``: (ahead, left) in metres. Arrays broadcast."""
    dx, dy = np.subtract(x, ego_x), np.subtract(y, ego_y)
    c, s = np.cos(ego_heading), np.sin(ego_heading)
    return dx * c + dy * s, -dx * s + dy * c


def from_ego(ahead, left, ego_x, ego_y, ego_heading) -> tuple:
    """Inverse of :func:`to_ego`: body-frame points back in the road frame."""
    c, s = np.cos(ego_heading), np.sin(ego_heading)
    return ego_x + ahead * c - left * s, ego_y + ahead * s + left * c


def is_past(along, half_length: float, radius):
    """Whether a body of ``radius`` at ``along`` m ahead of the ego CG (negative: behind) is behind
    the ego's rear end, all of it: the ego has passed it. Arrays broadcast."""
    return np.asarray(along) < -(half_length + np.asarray(radius))

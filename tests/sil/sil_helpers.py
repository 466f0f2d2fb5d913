"""Shared by the SIL tests: the start state (the sanitation scenario's ego at 15 m/s)."""

import numpy as np

X0 = np.array([15.0, 0.0, 0.0, 0.0, 0.0, 0.0])

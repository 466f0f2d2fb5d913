"""``sotif bench can``: the vehicle interface's round trip over the cross-process bus.

The plant runs in its own process; the controller sends one actuation command per period, paced
at the DBC's 33 ms like the loop on a vehicle, and times each period from the command going out to
the period's three state frames being in (decoded and checked). In lock-step (default) that is the
interface's own latency: two bus crossings, encoding, decoding and one plant step. On the plant's
real-time clock it also includes the wait for the plant's next tick, so it shows whether every
command makes the period it was sent in. A period without a valid state counts as not met.
"""

from __future__ import annotations

import math
import os
import tempfile
import time
from collections import Counter

import numpy as np

from sotif.errors import InputError
from sotif.scenario.sanitation import SanitationScenario
from sotif.sil.bus import BusConfig
from sotif.sil.controller import CanPlant
from sotif.sil.dbc import DEFAULT_DBC, VehicleDbc

WARMUP_PERIODS = 20


def run(periods: int = 1000, bus: BusConfig | None = None, lockstep: bool = True, paced: bool = True) -> dict:
    if periods < 1:
        raise InputError(f"periods must be >= 1, got {periods}")
    dt = VehicleDbc(DEFAULT_DBC).period_s
    scenario = SanitationScenario(dt=dt)
    with tempfile.TemporaryDirectory(prefix="sotif-bench-can-") as private:
        config = bus or BusConfig(channel=os.path.join(private, "bus"))
        round_trips: list[float] = []
        events: Counter[str] = Counter()
        frames = 0
        with CanPlant.spawn(config, scenario.initial_state(), dt=dt, lockstep=lockstep) as plant:
            state = plant.state
            start = time.perf_counter()
            for k in range(WARMUP_PERIODS + periods):
                if paced:
                    time.sleep(max(0.0, start + k * dt - time.perf_counter()))
                # A slow weave keeps every signal changing from frame to frame.
                command = (0.0, 0.01 * math.sin(2 * math.pi * k * dt / 4.0))
                state = plant.step(state, command)
                recorded, new_events = plant.take_frames(), plant.take_events()
                if k < WARMUP_PERIODS:
                    continue
                frames += len(recorded)
                events.update(e.kind for e in new_events)
                rt = plant.last_round_trip_s
                round_trips.append(math.inf if rt is None else rt * 1e3)
    values = np.array(round_trips)
    finite = values[np.isfinite(values)]
    return {
        "benchmark": "can",
        "bus": str(bus) if bus else "sotif-loopback (private channel)",
        "plant_clock": "lock-step" if lockstep else "real time",
        "paced": paced,
        "periods": periods,
        "period_ms": round(dt * 1e3, 3),
        "round_trip_ms_median": _ms(values, 50),
        "round_trip_ms_p99": _ms(values, 99),
        "round_trip_ms_max": round(float(finite.max()), 4) if finite.size else None,
        "within_period_share": round(float(np.mean(values <= dt * 1e3)), 4),
        "periods_without_state": int((~np.isfinite(values)).sum()),
        "interface_events": dict(sorted(events.items())),
        "frames_per_period": round(frames / periods, 3),
        "load_average_1min": round(os.getloadavg()[0], 2),
        "cpu_count": os.cpu_count(),
    }


def _ms(values: np.ndarray, q: float) -> float | None:
    value = float(np.percentile(values, q))
    return round(value, 4) if math.isfinite(value) else None

"""``sotif bench render``: time of :func:`sotif.synth.render.render_frame` for a closed loop.

The scene is fixed (one sampled road scene and its backdrop, as a scenario passes them every
frame) while the ego drives along it, one frame every 30th of a second at 8 m/s, with a new seed
per frame, as the loop renders. The goal is ≤ 2 ms median per frame at the built-in ensemble's
input size (320×192).

``baseline`` (a sotif source tree, e.g. the main branch's checkout) times that tree's renderer on
the same frames, each of its calls interleaved with one of this renderer, so that both see the
same machine load; the result has both spreads, their ratio and the largest pixel difference
between the two renderers' frames. ``cpu_median_ms`` is the rendering thread's own CPU time: on a
machine busy with other work it stays near what the wall time is on a quiet one.
"""

from __future__ import annotations

import importlib.util
import statistics
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from sotif.errors import InputError

GOAL_MS = 2.0
STEP_M = 8.0 / 30.0     # the ego's travel per loop step at 8 m/s and 30 Hz


def _baseline_renderer(tree: str | Path):
    """``render_frame`` of the sotif source tree ``tree``, loaded beside this one."""
    path = Path(tree) / "sotif" / "synth" / "render.py"
    if not path.is_file():
        raise InputError("no sotif/synth/render.py in the baseline tree", source=str(tree))
    spec = importlib.util.spec_from_file_location("sotif_baseline_render", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module     # its dataclasses look their module up
    spec.loader.exec_module(module)
    return module.render_frame


def _spread(times: list[float], cpu: list[float]) -> dict:
    return {"median_ms": round(statistics.median(times), 3), "min_ms": round(min(times), 3),
            "max_ms": round(max(times), 3), "cpu_median_ms": round(statistics.median(cpu), 3)}


def run(width: int = 320, height: int = 192, repeats: int = 50, trigger: str | None = None,
        severity: float = 0.5, baseline: str | Path | None = None) -> dict:
    from sotif.synth.camera import Camera
    from sotif.synth.render import Backdrop, render_frame
    from sotif.synth.scenes import profile, sample_scene
    from sotif.synth.triggers import Trigger

    if repeats < 1:
        raise InputError(f"repeats must be at least 1, got {repeats}")
    camera = Camera().scaled(width, height)
    scene = sample_scene(np.random.default_rng(3), profile("test"))
    backdrop = Backdrop.random(np.random.default_rng(4), scene.road, -20.0, 250.0)
    triggers = [Trigger(trigger, severity)] if trigger else []
    renderers = {"this": render_frame}
    if baseline is not None:
        renderers["baseline"] = _baseline_renderer(baseline)
    times: dict[str, list[float]] = {name: [] for name in renderers}
    cpu: dict[str, list[float]] = {name: [] for name in renderers}
    largest_difference = 0
    for k in range(-1, repeats):          # frame -1 warms both up
        ego = replace(scene.ego, x=scene.ego.x + max(k, 0) * STEP_M)
        frames = {}
        for name, render in renderers.items():
            t0, c0 = time.perf_counter(), time.thread_time()
            frames[name] = render(camera, ego, scene.actors, triggers, seed=max(k, 0), backdrop=backdrop,
                                  road=scene.road)
            if k >= 0:
                times[name].append((time.perf_counter() - t0) * 1e3)
                cpu[name].append((time.thread_time() - c0) * 1e3)
        if "baseline" in frames:
            largest_difference = max(largest_difference, int(np.abs(
                frames["this"][0].astype(np.int16) - frames["baseline"][0].astype(np.int16)).max()))
    this = _spread(times["this"], cpu["this"])
    out = {
        "benchmark": "render", "size": [width, height], "actors": len(scene.actors),
        "trigger": None if not trigger else {"name": trigger, "severity": severity},
        "repeats": repeats, **this, "frames_per_s": round(1000.0 / this["median_ms"], 1),
        "goal": {"median_ms_max": GOAL_MS},
    }
    if baseline is not None:
        before = _spread(times["baseline"], cpu["baseline"])
        out["baseline"] = {"tree": str(baseline), **before,
                           "speedup": round(before["median_ms"] / this["median_ms"], 2),
                           "max_pixel_difference": largest_difference}
    return out

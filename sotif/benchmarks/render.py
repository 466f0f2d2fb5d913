"""``sotif bench render``: time of :func:`sotif.synth.render.render_frame` for a closed loop.

The scene is fixed (one sampled road scene and its backdrop, as a scenario passes them every
frame); only the per-frame seed changes. The closed loop wants ≥ 30 Hz for rendering plus
perception, so rendering alone should stay well under 33 ms.
"""

from __future__ import annotations

import numpy as np

from sotif.timing import median_call_ms

LOOP_HZ = 30.0


def run(width: int = 320, height: int = 192, repeats: int = 50, trigger: str | None = None,
        severity: float = 0.5) -> dict:
    from sotif.synth.camera import Camera
    from sotif.synth.render import Backdrop, render_frame
    from sotif.synth.scenes import profile, sample_scene
    from sotif.synth.triggers import Trigger

    camera = Camera().scaled(width, height)
    scene = sample_scene(np.random.default_rng(3), profile("test"))
    backdrop = Backdrop.random(np.random.default_rng(4), scene.road, -20.0, 250.0)
    triggers = [Trigger(trigger, severity)] if trigger else []
    counter = iter(range(10**9))

    def frame():
        return render_frame(camera, scene.ego, scene.actors, triggers, seed=next(counter),
                            backdrop=backdrop, road=scene.road)

    ms = median_call_ms(frame, repeats)
    return {
        "benchmark": "render", "size": [width, height], "actors": len(scene.actors),
        "trigger": None if not trigger else {"name": trigger, "severity": severity},
        "repeats": repeats, "median_ms": round(ms, 3), "frames_per_s": round(1000.0 / ms, 1),
        "goal": {"frames_per_s_min": LOOP_HZ},
    }

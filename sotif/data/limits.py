"""Resource limits on what an input may make sotif allocate, checked before allocating.

A few hundred bytes can claim a 20000 × 20000 image or a 40000² model input; decoding or feeding
them would take gigabytes. Every limit here is documented (README "Limits") and raised with the
flag of the same name (``--max-image-pixels``, ``--max-input-pixels``, ``--max-steps``,
``--max-horizon``, ``--max-pickle-bytes``), or the ``limits`` section
of a config file. The active limits are process-wide: the CLI applies the resolved ones once,
before a command reads any input.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

from sotif.errors import InputError


@dataclass(frozen=True)
class ResourceLimits:
    max_image_pixels: int = 50_000_000   # a decoded image or video frame (8K UHD is 33 MP)
    max_input_pixels: int = 16_777_216   # H × W of a model's input tensor (4096²)
    max_steps: int = 20_000              # a scenario's duration / dt (10 min at 30 Hz)
    max_horizon: int = 200               # the MPC's prediction horizon N_p, steps
    max_pickle_bytes: int = 64 * 2 ** 20  # a checkpoint's data.pkl, decompressed (YOLOv5/v8: < 1 MB)

    def __post_init__(self) -> None:
        for name in ("max_image_pixels", "max_input_pixels", "max_steps", "max_horizon", "max_pickle_bytes"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise InputError(f"{name} must be a positive integer, got {value!r}")


    def check_run(self, steps: int, horizon: int) -> None:
        """A scenario of ``steps`` steps planned over ``horizon`` steps, before anything is built for it."""
        if steps > self.max_steps:
            raise InputError(f"scenario.duration / scenario.dt = {steps:,} steps exceeds the limit of "
                             f"{self.max_steps:,} (raise it with --max-steps)")
        if horizon > self.max_horizon:
            raise InputError(f"mpc.horizon = {horizon} steps exceeds the limit of {self.max_horizon} "
                             "(raise it with --max-horizon)")


# Threads a command may start per CPU core: more only contend for the cores.
THREADS_PER_CORE = 4

_active = ResourceLimits()


def active_limits() -> ResourceLimits:
    return _active


def apply_limits(limits: ResourceLimits) -> None:
    global _active
    _active = limits


def max_threads() -> int:
    return (os.cpu_count() or 1) * THREADS_PER_CORE


def check_threads(threads: int, key: str = "threads") -> None:
    """``threads`` in [1, cores × THREADS_PER_CORE]."""
    if isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
        raise InputError(f"{key} must be >= 1, got {threads!r}")
    if threads > max_threads():
        raise InputError(f"{key} must be <= {max_threads()} ({os.cpu_count()} cores × {THREADS_PER_CORE}), "
                         f"got {threads}")


def check_image_size(width: int, height: int, source: str) -> None:
    """An image or frame of ``width`` × ``height`` pixels, before it is decoded."""
    limit = _active.max_image_pixels
    if width < 1 or height < 1:
        raise InputError(f"image size {width}x{height} is empty", source=source)
    if width * height > limit:
        raise InputError(f"image of {width}x{height} = {width * height:,} pixels exceeds the limit of "
                         f"{limit:,} (raise it with --max-image-pixels)", source=source)


def check_pickle_size(size: int, source: str) -> None:
    """A checkpoint's pickle of ``size`` bytes (its archive's declared size, which bounds what is
    decompressed), before it is read: a few MB of zip can inflate to gigabytes."""
    limit = _active.max_pickle_bytes
    if size > limit:
        raise InputError(f"checkpoint pickle of {size:,} bytes exceeds the limit of {limit:,} "
                         "(raise it with --max-pickle-bytes)", source=source)


def check_input_size(height: int, width: int, source: str) -> None:
    """A model input of ``height`` × ``width``, before a tensor of that size is made."""
    limit = _active.max_input_pixels
    if width * height > limit:
        raise InputError(f"model input of {height}x{width} = {width * height:,} pixels exceeds the limit of "
                         f"{limit:,} (raise it with --max-input-pixels)", source=source)

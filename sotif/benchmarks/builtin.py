"""``sotif bench builtin``: size and single-thread latency of each built-in member, and the
whole ensemble (preprocessing, five members, NMS, BSAS-excl, entropy) on a rendered frame.

The issue's bar: each member ≤ 3 MB and ≤ 5 ms at its input size on one CPU core.
"""

from __future__ import annotations

from pathlib import Path

from sotif.perception.backends.onnx import member_latency
from sotif.timing import median_call_ms

MEMBER_MS_MAX = 5.0
MEMBER_BYTES_MAX = 3_000_000


def run(manifest: str | Path | None = None, repeats: int = 100) -> dict:
    from sotif.data.manifest import load_manifest
    from sotif.perception.ensemble import Ensemble, builtin_manifest_path
    from sotif.synth.camera import Camera
    from sotif.synth.dataset import frame_rng, sample_frame
    from sotif.synth.scenes import profile

    m = load_manifest(manifest or builtin_manifest_path())
    members = [member_latency(p, repeats) for p in m.member_paths()]
    frame = sample_frame(Camera(), profile("test"), frame_rng(0, 0))
    ensemble = Ensemble.from_manifest(m)
    try:
        ensemble_ms = median_call_ms(lambda: ensemble(frame.image), max(10, repeats // 4))
    finally:
        ensemble.close()
    return {
        "benchmark": "builtin", "manifest": str(m.path), "threads_per_member": 1, "repeats": repeats,
        "members": members,
        "max_member_ms": max(r["median_ms"] for r in members),
        "max_member_bytes": max(r["size_bytes"] for r in members),
        "ensemble_frame": list(frame.image.shape[1::-1]),
        "ensemble_median_ms": round(ensemble_ms, 3),
        "goal": {"member_ms_max": MEMBER_MS_MAX, "member_bytes_max": MEMBER_BYTES_MAX},
    }

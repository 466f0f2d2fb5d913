"""The accelerator path measured in one command, for a machine with an NVIDIA GPU:

    python scripts/device_check.py [--onnx yolov5n.onnx] [--out device_check.json]

For every device ONNX Runtime offers here (``cpu``, then ``cuda`` and ``tensorrt`` where their
providers load), through ``sotif bench``: each built-in member's latency, the 5-member ensemble's
latency run as separate ONNX Runtime sessions (concurrent and one after another) vs one fused
graph, with the provider each session actually got, and the online loop's steps per second
(``sotif bench loop``, logging off and on). With ``--onnx`` (one exported model, e.g. YOLOv5n at
640 px) also that model replicated 5 times: separate sessions vs fused vs batched (one session,
batch 5). Everything goes to stdout (and ``--out``) as one JSON object; a step that fails is
recorded with its error and the rest goes on.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

DEVICES = {"cpu": "CPUExecutionProvider", "cuda": "CUDAExecutionProvider", "tensorrt": "TensorrtExecutionProvider"}
STEP_TIMEOUT_S = 900


def _bench(args: list[str]) -> dict:
    """One ``sotif bench`` command in a fresh process (a provider that crashes takes only it down)."""
    try:
        done = subprocess.run([sys.executable, "-m", "sotif", "bench", *args], capture_output=True, text=True,
                              timeout=STEP_TIMEOUT_S, check=False)
    except subprocess.TimeoutExpired:
        return {"error": f"timed out after {STEP_TIMEOUT_S} s", "command": args}
    if done.returncode != 0:
        return {"error": (done.stderr.strip().splitlines() or [f"exit {done.returncode}"])[-1], "command": args}
    return json.loads(done.stdout)


def _gpu() -> str | None:
    smi = shutil.which("nvidia-smi")
    if smi is None:
        return None
    done = subprocess.run([smi, "--query-gpu=name,driver_version,memory.total", "--format=csv,noheader"],
                          capture_output=True, text=True, check=False)
    return done.stdout.strip() or None


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--onnx", help="one exported model to replicate 5 times (separate vs fused vs batched)")
    parser.add_argument("--repeats", type=int, default=50)
    parser.add_argument("--runs", type=int, default=3, help="loop runs per device (each with and without logging)")
    parser.add_argument("--out", help="also write the JSON here")
    a = parser.parse_args(argv)

    import onnxruntime as ort

    available = ort.get_available_providers()
    report: dict = {"gpu": _gpu(), "onnxruntime": ort.__version__, "providers_available": available, "devices": {}}
    with tempfile.TemporaryDirectory(prefix="sotif-device-") as tmp:
        for device, provider in DEVICES.items():
            if provider not in available:
                report["devices"][device] = {"unavailable": f"{provider} is not in this ONNX Runtime"}
                continue
            common = ["--device", device]
            entry = {"ensemble": _bench(["ensemble", "--ensemble", "builtin", "--repeats", str(a.repeats), *common]),
                     "loop": _bench(["loop", "--runs", str(a.runs), "--log", str(Path(tmp) / f"{device}.mcap"),
                                     *common])}
            if a.onnx:
                entry["replicated"] = _bench(["ensemble", "--onnx", a.onnx, "--members", "5", "--repeats",
                                              str(a.repeats), *common])
            report["devices"][device] = entry
    text = json.dumps(report, indent=2)
    print(text)
    if a.out:
        Path(a.out).write_text(text + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

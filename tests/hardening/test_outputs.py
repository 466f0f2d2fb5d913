"""Outputs under failure: a full disk, a read-only folder, a second command on the same --out, a
batch in which some frames fail, file names no codec can show; and peak memory on tiny inputs
that claim huge sizes (measured with resource.getrusage inside the command's own process)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from hardening_helpers import image, model, refuses, snapshot
from test_battery import _deep_json, _huge_header_jpeg

from sotif.cli import EXIT_PARTIAL, main
from sotif.outputs import command_scope, prepare_out_dir

REPO = Path(__file__).resolve().parents[2]
needs_root = pytest.mark.skipif(os.geteuid() != 0, reason="mounting a small tmpfs needs root")


def _sotif(*argv, **kwargs) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    return subprocess.run([sys.executable, "-m", "sotif", *map(str, argv)], capture_output=True, text=True,
                          env=env, timeout=300, **kwargs)


@pytest.fixture
def tmpfs(tmp_path):
    """A 512 KiB tmpfs at ``tmp_path/disk``, unmounted afterwards."""
    mount = tmp_path / "disk"
    mount.mkdir()
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=512k", "tmpfs", str(mount)], capture_output=True)
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {done.stderr.decode().strip()}")
    yield mount
    subprocess.run(["umount", "-l", str(mount)], check=False)


@needs_root
def test_full_disk_is_one_line_and_keeps_the_previous_output(corpus, tmpfs, capsys):
    out = Path(shutil.copytree(corpus["detect_out"], tmpfs / "out"))
    with open(tmpfs / "filler", "wb", buffering=0) as filler:   # the disk as good as full
        try:
            while True:
                filler.write(b"\0" * 4096)
        except OSError:
            pass
    line = refuses(capsys, ["detect", "--models", corpus["model"], "--source", corpus["images"], "--out", out,
                            "--quiet"], "No space left on device", out=out)
    assert str(tmpfs) in line
    assert not list(out.glob("*.partial*")), "a failed write left its partial file"


@needs_root
def test_read_only_folder_is_one_line_and_keeps_the_previous_output(corpus, tmpfs, capsys):
    out = Path(shutil.copytree(corpus["detect_out"], tmpfs / "out"))
    subprocess.run(["mount", "-o", "remount,ro", str(tmpfs)], check=True)
    refuses(capsys, ["detect", "--models", corpus["model"], "--source", corpus["images"], "--out", out, "--quiet"],
            str(out), out=out)


def test_a_second_command_on_the_same_out_refuses(corpus, previous):
    out = previous("detect_out")
    before = snapshot(out)
    with command_scope():
        prepare_out_dir(out)   # this process writes into it now
        done = _sotif("detect", "--models", corpus["model"], "--source", corpus["images"], "--out", out, "--quiet")
    lines = done.stderr.strip().splitlines()
    assert done.returncode == 2 and len(lines) == 1 and "another sotif command" in lines[0] and str(out) in lines[0]
    assert snapshot(out) == before
    # the lock goes with the command: the same folder is free again
    assert _sotif("detect", "--models", corpus["model"], "--source", corpus["images"], "--out", out,
                  "--quiet").returncode == 0


def test_some_frames_failing_is_exit_3_with_every_frame_listed(corpus, tmp_path, capsys):
    source = Path(shutil.copytree(corpus["images"], tmp_path / "imgs"))
    (source / "broken.jpg").write_bytes(b"\xff\xd8 not a jpeg")
    _huge_header_jpeg(source / "huge.jpg", 20000, 20000)
    rc = main([str(a) for a in ("detect", "--models", corpus["model"], "--source", source, "--out", tmp_path / "o",
                                "--quiet")])
    assert rc == EXIT_PARTIAL
    lines = [json.loads(line) for line in (tmp_path / "o" / "detections.jsonl").read_text().splitlines()]
    assert len(lines) == 4 and sorted(Path(r["source"]).name for r in lines if "error" in r) == ["broken.jpg",
                                                                                                  "huge.jpg"]
    err = capsys.readouterr().err
    assert "broken.jpg" in err and "huge.jpg" in err and "--max-image-pixels" in err


def test_names_with_spaces_unicode_bytes_and_symlinks_render(corpus, tmp_path):
    """In a subprocess: a native crash (exit 139) must fail this test, not end the suite."""
    source = tmp_path / "src"
    image(source / "with space.png")
    image(source / "ünïcødé.jpg", seed=1)
    image(Path(os.fsdecode(bytes(source) + b"/latin1-\xe9.png")), seed=2)
    elsewhere = image(tmp_path / "elsewhere" / "outside.png", seed=3)
    (source / "link.png").symlink_to(elsewhere)
    done = _sotif("detect", "--models", corpus["model"], "--source", source, "--out", tmp_path / "o", "--quiet")
    assert done.returncode == 0, done.stderr
    records = [json.loads(line) for line in (tmp_path / "o" / "detections.jsonl").read_text().splitlines()]
    assert len(records) == 4 and not any("error" in r for r in records)
    annotated = sorted(os.fsencode(p.name) for p in (tmp_path / "o" / "annotated").iterdir())
    assert annotated == sorted([b"latin1-\xe9.jpg", b"link.jpg", "ünïcødé.jpg".encode(), b"with space.jpg"])


# ------------------------------------------------------------------------------ peak memory
# Peak RSS of a refused command, in its own process: the interpreter with numpy, OpenCV and ONNX
# Runtime imported takes about 180 MB; decoding what the tiny inputs claim would take 1.2-4.8 GB.
# Linux carries a process's peak over fork and exec into its child's getrusage, so the command runs
# as the child of a small launcher and its RUSAGE_CHILDREN peak is read there, not this test's.
PEAK_BOUND_MB = 600
_MEASURE = """
import resource, subprocess, sys
done = subprocess.run([sys.executable, "-m", "sotif", *sys.argv[1:]], capture_output=True, text=True)
sys.stderr.write(done.stderr)
print(done.returncode, resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss // 1024)
"""


def _peak(*argv) -> tuple[int, int, str]:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    done = subprocess.run([sys.executable, "-c", _MEASURE, *map(str, argv)], capture_output=True, text=True,
                          env=env, timeout=300)
    rc, peak_mb = (int(v) for v in done.stdout.split()[-2:])
    return rc, peak_mb, done.stderr


def _inflating_checkpoint(path, size: int = 512 * 2 ** 20):
    """A ~0.5 MB .pt whose data.pkl inflates to ``size`` bytes (a zip bomb in a checkpoint's shape)."""
    import zipfile

    path.parent.mkdir(parents=True, exist_ok=True)
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as archive, \
            archive.open("archive/data.pkl", "w", force_zip64=True) as member:
        block = b"\0" * 2 ** 20
        for _ in range(size // len(block)):
            member.write(block)
    return path


TINY_BUT_HUGE = {
    "checkpoint pickle inflating to 512 MB": lambda c, t: ["ensemble", "export", _inflating_checkpoint(t / "bomb.pt"),
                                                           "-o", t / "o.onnx"],
    "jpeg header of 20000x20000": lambda c, t: ["detect", "--models", c["model"], "--source",
                                                _huge_header_jpeg(t / "huge.jpg", 20000, 20000), "--out", t / "o"],
    "jpeg header of 30000x30000 in a folder": lambda c, t: [
        "detect", "--models", c["model"], "--source", _huge_header_jpeg(t / "f" / "huge.jpg", 30000, 30000).parent,
        "--out", t / "o"],
    "onnx input of 40000x40000": lambda c, t: ["detect", "--models", model(t / "big.onnx", imgsz=(40000, 40000)),
                                               "--source", c["images"], "--out", t / "o"],
    "config nested 100000 deep": lambda c, t: ["detect", "--models", c["model"], "--source", c["images"],
                                               "--config", _deep_json(t / "c.json"), "--out", t / "o"],
    "run of 1e9 s": lambda c, t: ["run", "--duration", "1e9", "--out", t / "o", "--quiet"],
}


@pytest.mark.parametrize("case", TINY_BUT_HUGE)
def test_tiny_inputs_claiming_huge_sizes_stay_small(case, corpus, tmp_path):
    rc, peak_mb, err = _peak(*TINY_BUT_HUGE[case](corpus, tmp_path))
    assert rc == 2 and len(err.strip().splitlines()) == 1, err
    assert peak_mb < PEAK_BOUND_MB, f"{case}: peak {peak_mb} MB"


def test_sigkill_leaves_the_previous_output_and_a_readable_partial(corpus, previous, tmp_path):
    import signal
    import time

    out = previous("detect_out")
    before = snapshot(out)
    source = tmp_path / "many"
    for k in range(400):
        image(source / f"{k:04d}.png", seed=k)
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    process = subprocess.Popen([sys.executable, "-m", "sotif", "detect", "--models", str(corpus["model"]),
                                "--source", str(source), "--out", str(out), "--quiet"], env=env,
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    partial = out / "detections.partial.jsonl"
    deadline = time.monotonic() + 120
    while process.poll() is None and time.monotonic() < deadline:
        if partial.is_file() and partial.read_bytes().count(b"\n") >= 5:
            break
        time.sleep(0.005)
    assert process.poll() is None, "the run ended before it could be killed"
    process.send_signal(signal.SIGKILL)
    process.wait()
    after = snapshot(out)
    assert after["detections.jsonl"] == before["detections.jsonl"]
    complete = partial.read_bytes().split(b"\n")[:-1]   # the line being written at the kill may be cut
    assert len(complete) >= 5 and all(json.loads(line)["source"] for line in complete)


def test_the_limit_flags_move_the_limits(corpus, tmp_path, capsys):
    lone = corpus["images"] / "a.png"   # 96 x 64 = 6144 pixels
    argv = ["detect", "--models", corpus["model"], "--source", lone, "--out", tmp_path / "o", "--quiet"]
    refuses(capsys, [*argv, "--max-image-pixels", "6143"], "--max-image-pixels")
    assert main([str(a) for a in (*argv, "--max-image-pixels", "6144")]) == 0
    refuses(capsys, [*argv, "--max-input-pixels", "4095"], "--max-input-pixels")   # the model's 64 x 64

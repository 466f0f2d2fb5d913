import shutil
import signal
import subprocess
import sys
import time

import cv2
import pytest

from sotif.runtime.log import load_runs, partial_path, read_log


def sotif(*args, **kwargs):
    return subprocess.run([sys.executable, "-m", "sotif", *args], capture_output=True, text=True, timeout=300, **kwargs)


def test_sigkill_mid_run_loses_at_most_the_last_step(person_model, tmp_path):
    out = tmp_path / "killed"
    proc = subprocess.Popen([sys.executable, "-m", "sotif", "run", "--models", str(person_model), str(person_model),
                             "--out", str(out), "--quiet", "--duration", "20"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    log = partial_path(out / "run.mcap")   # a run's log keeps its partial name until the run ends
    deadline = time.time() + 120
    try:
        while time.time() < deadline:
            if log.exists() and sum(1 for topic, _, _ in read_log(log) if topic.endswith("/timings")) >= 12:
                break
            time.sleep(0.2)
        else:
            pytest.fail("the run never got going")
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    messages = list(read_log(log))
    step_times = sorted({round(t, 6) for topic, t, _ in messages if not topic.endswith("/run")})
    complete = [round(t, 6) for topic, t, _ in messages if topic.endswith("/timings")]
    assert len(complete) >= 12 and len(step_times) - len(complete) <= 1
    assert complete == step_times[:len(complete)]           # every step but the last is whole
    runs = load_runs(log)                                   # and the report still reads it
    assert len(runs["puadm"]) >= len(complete)


def test_run_writes_log_report_video_and_summary(person_model, tmp_path):
    out = tmp_path / "run"
    result = sotif("run", "--models", str(person_model), "--out", str(out), "--quiet", "--duration", "0.4",
                   "--inject", "corrupt_frame@3")
    assert result.returncode == 0, result.stderr
    for name in ("run.mcap", "report.html", "annotated.mp4", "summary.json", "fig9_closed_loop.png"):
        assert (out / name).is_file(), name
    replay = sotif("replay", str(out / "run.mcap"), "--out", str(tmp_path / "replayed"))
    assert replay.returncode == 0, replay.stderr
    assert (tmp_path / "replayed" / "report.html").read_text().count("<img") >= 3


@pytest.mark.parametrize("args,culprit", [
    (["run", "--scenario", "highway-merge", "--out", "{tmp}/o"], "highway-merge"),
    (["run", "--source", "{tmp}/broken.mp4", "--out", "{tmp}/o"], "broken.mp4"),
    (["replay", "{tmp}/no/such/dir/run.mcap", "--out", "{tmp}/o"], "no/such/dir"),
    (["run", "--out", "{tmp}/o", "--inject", "teleport@3"], "teleport"),
    (["run", "--out", "{tmp}/o", "--trigger", "hail:0.4"], "hail"),
])
def test_bad_input_exits_2(person_model, tmp_path, args, culprit):
    (tmp_path / "broken.mp4").write_bytes(b"\x00" * 64)
    argv = [a.replace("{tmp}", str(tmp_path)) for a in args] + ["--models", str(person_model)] * (args[0] == "run")
    result = sotif(*argv)
    assert result.returncode == 2, result.stderr
    assert len(result.stderr.strip().splitlines()) == 1 and culprit in result.stderr


def chromium() -> str | None:
    return shutil.which("chromium") or shutil.which("chromium-browser")


def test_report_renders_in_headless_chromium(person_model, tmp_path):
    browser = chromium()
    if browser is None:
        pytest.skip("needs Chromium (apt-get install chromium); .ci/run installs it")
    out = tmp_path / "run"
    done = sotif("run", "--models", str(person_model), "--out", str(out), "--quiet", "--duration", "0.3")
    assert done.returncode == 0
    flags = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
             "--disable-background-networking", "--disable-component-update", "--disable-sync",
             f"--user-data-dir={tmp_path / 'profile'}"]
    page = (out / "report.html").as_uri()
    dom = subprocess.run([browser, *flags, "--dump-dom", page], capture_output=True, text=True, timeout=120)
    assert "Risk and supervisor state" in dom.stdout and "State transitions" in dom.stdout
    shot = tmp_path / "page.png"
    subprocess.run([browser, *flags, f"--screenshot={shot}", "--window-size=1200,4000", page],
                   capture_output=True, timeout=120)
    pixels = cv2.imread(str(shot))
    assert pixels is not None and pixels.shape[:2] == (4000, 1200)
    # The embedded figures were decoded and drawn: a text-only page would be almost all white. The
    # window is tall enough to reach past the verdict and summary tables into the figures.
    assert (pixels.min(axis=2) < 200).mean() > 0.05

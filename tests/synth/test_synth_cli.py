import subprocess
import sys
from pathlib import Path

import pytest

from sotif.cli import main

REPO = Path(__file__).resolve().parents[2]


def _run(args, capsys):
    rc = main(args)
    return rc, capsys.readouterr()


def test_generate_writes_a_dataset(tmp_path, capsys):
    out = tmp_path / "ds"
    rc, cap = _run(["synth", "generate", "--out", str(out), "--n", "3", "--seed", "2", "--size", "320x192",
                    "--triggers", "rain:0.4", "snow", "--quiet"], capsys)
    assert rc == 0, cap.err
    assert (out / "generation.json").is_file()
    assert sorted(p.parent.name for p in (out / "images" / "Environment").glob("*/Synthetic")) in (
        ["Rain"], ["Snow"], ["Rain", "Snow"])


@pytest.mark.parametrize("args, message", [
    (["--triggers", "fog"], "unknown trigger 'fog'"),
    (["--triggers", "rain:-0.3"], "severity must lie in [0, 1]"),
    (["--triggers", "rain", "rain:0.2"], "each trigger may be given once"),
    (["--n", "0"], "number of frames must be at least 1"),
    (["--size", "640by384"], "image size must look like 640x384"),
    (["--profile", "sunny"], "unknown scene profile"),
])
def test_generate_bad_input_exits_2(tmp_path, capsys, args, message):
    base = ["synth", "generate", "--out", str(tmp_path / "ds"), "--n", "2", "--quiet"]
    rc, cap = _run(base + args, capsys)
    assert rc == 2
    assert message in cap.err and cap.err.count("\n") == 1
    assert not (tmp_path / "ds" / "images").exists()


def test_generate_into_a_file_or_a_full_folder_exits_2(tmp_path, capsys):
    file = tmp_path / "taken"
    file.write_text("x")
    rc, cap = _run(["synth", "generate", "--out", str(file), "--n", "1", "--quiet"], capsys)
    assert rc == 2 and "exists and is not a folder" in cap.err
    rc, cap = _run(["synth", "generate", "--out", str(tmp_path), "--n", "1", "--quiet"], capsys)
    assert rc == 2 and "not empty" in cap.err


def test_train_builtin_into_a_file_exits_2(tmp_path, capsys):
    file = tmp_path / "taken"
    file.write_text("x")
    rc, cap = _run(["synth", "train-builtin", "--out", str(file), "--work", str(tmp_path / "w"),
                    "--frames", "2", "--epochs", "1"], capsys)
    assert rc == 2 and "exists and is not a folder" in cap.err


@pytest.mark.parametrize("args, message", [
    (["--frames", "0"], "at least 1"),
    (["--seeds", "1", "1"], "seeds must differ"),
    (["--test-seed", "1000"], "different from the training data"),
])
def test_train_builtin_bad_input_exits_2(tmp_path, capsys, args, message):
    rc, cap = _run(["synth", "train-builtin", "--out", str(tmp_path / "o"), "--work", str(tmp_path / "w")] + args,
                   capsys)
    assert rc == 2 and message in cap.err


def test_generate_error_is_one_line_from_the_real_command(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "sotif", "synth", "generate", "--out", str(tmp_path / "x"),
                           "--n", "1", "--triggers", "hail"], capture_output=True, text=True, cwd=REPO,
                          env={"PYTHONPATH": str(REPO), "PATH": "/usr/bin:/bin"})
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == ["sotif: error: unknown trigger 'hail'; choose from rain, snow, "
                                                "particulate, illumination, motion_blur, sensor_noise"]


def test_render_benchmark_prints_json(capsys):
    rc, cap = _run(["bench", "render", "--repeats", "2", "--trigger", "rain:0.3"], capsys)
    assert rc == 0
    import json
    data = json.loads(cap.out)
    assert data["size"] == [320, 192] and data["median_ms"] > 0 and data["trigger"]["name"] == "rain"


def test_render_benchmark_bad_trigger_exits_2(capsys):
    rc, cap = _run(["bench", "render", "--trigger", "hail"], capsys)
    assert rc == 2 and "unknown trigger" in cap.err

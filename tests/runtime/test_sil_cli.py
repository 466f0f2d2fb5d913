"""The SIL rig from the command line: `sotif plant`, `sotif run --plant can`, `sotif bench can`, the
config tree's plant section, and bad input (one line, exit 2)."""

import json
import shutil
import signal
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

from sotif.cli import main
from sotif.config import Layer, read_config_file, resolve
from sotif.runtime.log import load_runs
from sotif.runtime.plant import PlantSetup
from sotif.sil import DEFAULT_DBC

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture
def channel():
    # A Unix socket's path holds at most 107 bytes: not under pytest's long tmp_path.
    folder = tempfile.mkdtemp(prefix="sil-cli-")
    yield folder
    shutil.rmtree(folder, ignore_errors=True)


def sotif_plant(*args) -> subprocess.Popen:
    """`sotif plant ...` in its own process, once it serves."""
    plant = subprocess.Popen([sys.executable, "-m", "sotif", "plant", *args], cwd=REPO, stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True)
    assert "on CAN bus sotif-loopback:" in plant.stderr.readline()
    return plant


def test_run_over_a_plant_started_with_sotif_plant(person_model, tmp_path, channel):
    plant = sotif_plant("--channel", channel, "--periods", "16")
    try:
        out = tmp_path / "run"
        assert main(["run", "--plant", "can", "--channel", channel, "--models", str(person_model), "--duration",
                     "0.5", "--out", str(out), "--quiet"]) == 0
        stdout, _ = plant.communicate(timeout=60)       # it stops after its 16 periods
    finally:
        if plant.poll() is None:
            plant.kill()
    assert plant.returncode == 0
    stats = json.loads(stdout)
    assert stats["commands"] == 16 and stats["lost_commands"] == stats["bad_checksum"] == stats["stale_periods"] == 0
    written = json.loads((out / "config.json").read_text())
    assert written["plant"] == {"kind": "can", "bus": None, "channel": channel, "dbc": None, "clock": "lockstep"}
    run = load_runs(out / "run.mcap")["puadm"]
    assert len(run.steps) == 16 and {f.period for f in run.can_frames} == set(range(16))
    # What the run got back last is the plant's final state, quantised.
    pose = next(f.signals for f in run.can_frames if f.name == "SOTIF_VehiclePose" and f.period == 15)
    assert stats["final_state"][4] == pytest.approx(pose["PositionX"], abs=0.005)


def test_sotif_plant_stops_on_sigint_with_its_counts(channel):
    plant = sotif_plant("--channel", channel, "--clock", "realtime")
    plant.send_signal(signal.SIGINT)
    stdout, _ = plant.communicate(timeout=30)
    assert plant.returncode == 0
    stats = json.loads(stdout)
    assert stats["periods"] == stats["commands"] == 0 and stats["published"] >= 1    # never engaged: waited


def test_a_run_on_the_plants_real_time_clock(person_model, tmp_path):
    out = tmp_path / "run"
    assert main(["run", "--plant", "can", "--clock", "realtime", "--models", str(person_model), "--duration", "0.3",
                 "--out", str(out), "--quiet"]) == 0
    assert json.loads((out / "config.json").read_text())["plant"]["clock"] == "realtime"
    assert len(load_runs(out / "run.mcap")["puadm"].steps) == 10


def test_bench_can_prints_the_round_trip(capsys):
    assert main(["bench", "can", "--periods", "30", "--unpaced"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["benchmark"] == "can" and result["periods"] == 30 and result["plant_clock"] == "lock-step"
    assert 0 < result["round_trip_ms_median"] <= result["round_trip_ms_p99"]
    assert 0.0 <= result["within_period_share"] <= 1.0


def test_the_plant_section_follows_the_trees_precedence(tmp_path):
    path = tmp_path / "run.toml"
    path.write_text('[plant]\nkind = "can"\nclock = "realtime"\n')
    from_file = resolve([Layer(str(path), read_config_file(path))], use_manifest=False)
    assert from_file.config.plant == PlantSetup(kind="can", clock="realtime")
    option = resolve([Layer(str(path), read_config_file(path)), Layer("--clock", {"plant": {"clock": "lockstep"}})],
                     use_manifest=False)
    assert option.config.plant.clock == "lockstep" and option.origin("plant.clock") == "--clock"
    assert resolve([], use_manifest=False).config.plant == PlantSetup()     # the in-process plant


def _dbc_without_the_command(tmp_path) -> str:
    path = tmp_path / "vehicle.dbc"
    path.write_text(DEFAULT_DBC.read_text().replace("SOTIF_Actuation", "SOTIF_Other"))
    return str(path)


@pytest.mark.parametrize("argv,culprit", [
    (["run", "--plant", "can", "--bus", "nosuchbus", "--channel", "x"], "unknown CAN bus type 'nosuchbus'"),
    (["run", "--plant", "can", "--bus", "socketcan", "--channel", "vcan-absent9"],
     "no CAN network interface 'vcan-absent9'"),
    (["run", "--plant", "can", "--channel", "/nonexistent-dir-for-sil/bus"],
     "cannot open CAN bus sotif-loopback:/nonexistent-dir-for-sil/bus"),
    (["run", "--plant", "can", "--dbc", "{dbc}"], "vehicle.dbc: defines no message SOTIF_Actuation"),
    (["run", "--plant", "can", "--dbc", "{tmp}/absent.dbc"], "absent.dbc: no such DBC file"),
    (["run", "--inject", "can_drop@5"], "can_drop@5 acts on the CAN interface: it needs --plant can"),
    (["run", "--bus", "sotif-loopback"], "bus is for the plant over CAN: add --plant can"),
    (["run", "--plant", "can", "--channel", "sil0", "--inject", "plant_kill@3"], "leave out --bus and --channel"),
    (["demo", "--plant", "can", "--channel", "sil0"], "a plant on a named bus serves one run"),
    (["plant", "--bus", "nosuchbus", "--channel", "x"], "unknown CAN bus type 'nosuchbus'"),
    (["plant", "--channel", "/nonexistent-dir-for-sil/bus"], "cannot open CAN bus"),
    (["plant", "--dbc", "{dbc}"], "defines no message SOTIF_Actuation"),
    (["plant", "--periods", "0"], "--periods must be >= 1"),
    (["bench", "can", "--bus", "nosuchbus", "--channel", "x"], "unknown CAN bus type 'nosuchbus'"),
])
def test_bad_bus_channel_dbc_or_fault_exits_2_on_one_line(person_model, tmp_path, capsys, argv, culprit):
    argv = [a.replace("{dbc}", _dbc_without_the_command(tmp_path)).replace("{tmp}", str(tmp_path)) for a in argv]
    if argv[0] in ("run", "demo"):
        argv += ["--models", str(person_model), "--out", str(tmp_path / "out"), "--quiet"]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and culprit in err, err
    assert not (tmp_path / "out").exists()              # refused before anything ran

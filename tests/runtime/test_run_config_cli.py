"""`sotif run --config`: the file reaches every stage, and a run reproduces itself from its outputs."""

import json
from pathlib import Path

from sotif.cli import main
from sotif.data.manifest import EnsembleManifest, MemberEntry
from sotif.quantify.types import PESOTIF_CLASSES
from sotif.runtime.log import read_log

RELAXED = "\n".join(f"{name} = 1e4" for name in
                    ("render_ms", "perception_ms", "tracking_ms", "planning_ms", "member_deadline_ms"))
CONFIG = f"""
[postprocess]
thresholds = [2.5, 3.0]    # the person model's E* is ~1.9: low, where Table II says high

[loop.budgets]             # no shared machine overruns these, so the two runs match step for step
{RELAXED}

[loop.tracker]
min_hits = 2

[mpc]
horizon = 20

[scenario]
duration = 0.3

[world]
seed = 2
triggers = [{{ name = "rain", severity = 0.3 }}]

[faults]
inject = ["corrupt_frame@3"]
"""


def untimed(summary: dict) -> dict:
    return {name: {k: v for k, v in run.items() if "_ms" not in k} for name, run in summary["runs"].items()}


def test_run_reproduces_itself_from_its_config_json(person_model, tmp_path, capsys):
    path = tmp_path / "run.toml"
    path.write_text(CONFIG)
    first, second = tmp_path / "first", tmp_path / "second"
    assert main(["run", "--config", str(path), "--models", str(person_model), str(person_model), "--seed", "3",
                 "--out", str(first), "--quiet"]) == 0
    written = json.loads((first / "config.json").read_text())
    assert written["ensemble"]["models"] == [str(person_model)] * 2 and written["world"]["seed"] == 3
    messages = list(read_log(first / "run.mcap"))
    (info,) = [m for topic, _, m in messages if topic == "/puadm/run"]
    assert info["config"] == written
    # The file's values reached the stages: the tracks' levels, the MPC horizon, the fault.
    levels = {tr["level"] for topic, _, m in messages if topic == "/puadm/tracks" for tr in m["tracks"]}
    assert levels == {0}
    assert {len(m["trajectory"]) for topic, _, m in messages if topic == "/puadm/plan"} == {21}
    assert any("frame lost" in m["message"] for topic, _, m in messages if topic == "/puadm/events")

    assert main(["run", "--config", str(first / "config.json"), "--out", str(second), "--quiet"]) == 0
    assert json.loads((second / "config.json").read_text()) == written
    a, b = (json.loads((d / "summary.json").read_text()) for d in (first, second))
    assert untimed(a) == untimed(b) and a["runs"]["puadm"]["steps"] == 10
    # A replayed folder carries the logged configuration too.
    assert main(["replay", str(first / "run.mcap"), "--out", str(tmp_path / "replayed")]) == 0
    assert json.loads((tmp_path / "replayed" / "config.json").read_text()) == written
    capsys.readouterr()


def test_demo_reads_the_manifest_once_and_logs_the_config_with_both_runs(person_model, tmp_path, monkeypatch,
                                                                          capsys):
    manifest = EnsembleManifest(classes=list(PESOTIF_CLASSES), members=[MemberEntry(str(person_model))] * 2,
                                postprocess={"thresholds": (2.5, 3.0)}).save(tmp_path / "ensemble.json")
    reads = []
    read_text = Path.read_text

    def counting(self, *args, **kwargs):
        if self.resolve() == manifest.resolve():
            reads.append(self)
        return read_text(self, *args, **kwargs)
    monkeypatch.setattr(Path, "read_text", counting)
    path = tmp_path / "demo.toml"
    path.write_text(f"[loop.budgets]\n{RELAXED}\n")
    out = tmp_path / "demo"
    assert main(["demo", "--ensemble", str(manifest), "--allow-outside-paths", "--config", str(path),
                 "--duration", "0.2", "--out", str(out), "--quiet"]) == 0
    assert len(reads) == 1
    written = json.loads((out / "config.json").read_text())
    assert written["planning"]["planner"] == "both" and written["postprocess"]["thresholds"] == [2.5, 3.0]
    infos = {topic: m for topic, _, m in read_log(out / "run.mcap") if topic.endswith("/run")}
    assert set(infos) == {"/puadm/run", "/baseline/run", "/puadm-oncoming/run"}
    assert all(info["config"] == written for info in infos.values())
    capsys.readouterr()

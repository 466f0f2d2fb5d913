"""The configuration tree: generic loading and writing back, one precedence rule, one error type."""

import json
import math
import re
import tomllib
from pathlib import Path

import numpy as np
import pytest
from onnx_models import constant_head_model, ultralytics_head

from sotif.cli import build_parser, main, resolve_config
from sotif.config import (
    DEFAULT_ORIGIN,
    Layer,
    RunConfig,
    ScenarioConfig,
    WorldConfig,
    from_mapping,
    open_ensemble,
    read_config_file,
    resolve,
    to_dict,
)
from sotif.data.manifest import EnsembleManifest, MemberEntry
from sotif.errors import InputError
from sotif.perception.ensemble import PostprocessConfig, builtin_manifest_path
from sotif.planning.mpc import MPCConfig
from sotif.runtime.loop import Budgets, LoopConfig
from sotif.runtime.risk import RiskConfig
from sotif.scenario.sanitation import SanitationScenario
from sotif.synth.triggers import Trigger

README = Path(__file__).resolve().parents[1] / "README.md"
BUILTIN_AFFINITY = 0.5   # what the built-in ensemble's manifest recommends (Table II: 0.95)


@pytest.fixture
def model(tmp_path):
    """Three classes, so C·ln 2 = 2.08."""
    head = ultralytics_head(np.array([[32.0, 32.0, 20.0, 10.0]]), np.array([[0.1, 0.9, 0.3]]))
    return constant_head_model(tmp_path / "m.onnx", head,
                               metadata={"names": "{0: 'car', 1: 'person', 2: 'traffic_cone'}"})


@pytest.fixture
def manifest(tmp_path, model):
    data = EnsembleManifest(classes=["car", "person", "traffic_cone"], members=[MemberEntry("m.onnx")] * 2,
                            postprocess={"affinity_threshold": 0.6, "thresholds": (0.9, 1.4)})
    return data.save(tmp_path / "ensemble.json")


def args(*argv):
    return build_parser().parse_args(list(argv))


def test_defaults_are_the_stages_own_and_round_trip():
    config = RunConfig()
    assert config.postprocess == PostprocessConfig() and config.loop == LoopConfig()
    assert config.scenario == ScenarioConfig("sanitation-worker", SanitationScenario())
    data = to_dict(config)
    assert json.loads(json.dumps(data)) == data          # JSON-ready
    assert from_mapping(RunConfig, data) == config


def test_a_non_default_tree_round_trips_through_json():
    config = RunConfig(
        postprocess=PostprocessConfig(thresholds=(0.7, 1.1), representative="seed"),
        loop=LoopConfig(risk=RiskConfig(elevated=0.4), budgets=Budgets(planning_ms=1e4)),
        mpc=MPCConfig(horizon=25, q_lateral=3.0),
        scenario=ScenarioConfig(params=SanitationScenario(x0=22.0)),
        world=WorldConfig(seed=4, triggers=(Trigger("rain", 0.3), Trigger("snow", 1.0))))
    again = from_mapping(RunConfig, json.loads(json.dumps(to_dict(config))))
    assert again == config and again.world.triggers[1] == Trigger("snow", 1.0)


def test_the_tracker_follows_the_one_thresholds_value():
    config = RunConfig(postprocess=PostprocessConfig(thresholds=(0.5, 1.0)))
    assert config.loop.tracker.thresholds == (0.5, 1.0)
    assert "thresholds" not in to_dict(config)["loop"]["tracker"]
    with pytest.raises(InputError, match=r"loop\.tracker\.thresholds: follows postprocess\.thresholds"):
        from_mapping(RunConfig, {"loop": {"tracker": {"thresholds": [0.5, 1.0]}}}, "run.toml")


def test_precedence_defaults_manifest_file_options(tmp_path):
    file = tmp_path / "run.json"
    file.write_text(json.dumps({"postprocess": {"affinity_threshold": 0.7, "penalty": 0.2}}))
    # Table II < the built-in manifest
    r = resolve_config(args("detect", "--source", "x", "--out", "o"))
    assert r.config.postprocess.affinity_threshold == BUILTIN_AFFINITY
    assert r.origin("postprocess.affinity_threshold") == str(builtin_manifest_path())
    assert r.config.postprocess.penalty == 0.1 and r.origin("postprocess.penalty") == DEFAULT_ORIGIN
    # A bare section in a file sets nothing.
    bare = tmp_path / "bare.toml"
    bare.write_text("[postprocess]\n")
    r = resolve_config(args("detect", "--config", str(bare), "--source", "x", "--out", "o"))
    assert r.config.postprocess.affinity_threshold == BUILTIN_AFFINITY
    # < the config file
    r = resolve_config(args("detect", "--config", str(file), "--source", "x", "--out", "o"))
    assert (r.config.postprocess.affinity_threshold, r.config.postprocess.penalty) == (0.7, 0.2)
    assert r.origin("postprocess.affinity_threshold") == str(file)
    # < the command line
    r = resolve_config(args("detect", "--config", str(file), "--affinity", "0.8", "--source", "x", "--out", "o"))
    assert (r.config.postprocess.affinity_threshold, r.config.postprocess.penalty) == (0.8, 0.2)
    assert r.origin("postprocess.affinity_threshold") == "--affinity"


def test_named_models_skip_the_manifest_and_options_replace_the_files_source(tmp_path, model, manifest):
    file = tmp_path / "run.toml"
    file.write_text(f'[ensemble]\nmanifest = "{manifest}"\n')
    r = resolve_config(args("detect", "--config", str(file), "--source", "x", "--out", "o"))
    assert r.manifest.path == manifest and r.config.postprocess.thresholds == (0.9, 1.4)
    r = resolve_config(args("detect", "--config", str(file), "--models", str(model), "--source", "x", "--out", "o"))
    assert r.manifest is None and r.config.ensemble.manifest is None
    assert r.config.ensemble.models == (str(model),) and r.config.postprocess == PostprocessConfig()


def test_thresholds_file_is_an_option_and_wins_over_thresholds(tmp_path):
    file = tmp_path / "run.toml"
    file.write_text("[postprocess]\nthresholds = [0.5, 0.9]\n")
    calibrated = tmp_path / "thresholds.json"
    calibrated.write_text(json.dumps({"thresholds": [0.8, 1.3], "curve": {}}))
    base = ["detect", "--config", str(file), "--source", "x", "--out", "o"]
    assert resolve_config(args(*base)).config.postprocess.thresholds == (0.5, 0.9)
    r = resolve_config(args(*base, "--thresholds", "1.0", "1.5", "--thresholds-file", str(calibrated)))
    assert r.config.postprocess.thresholds == (0.8, 1.3) and r.origin("postprocess.thresholds") == str(calibrated)
    assert r.config.loop.tracker.thresholds == (0.8, 1.3)


def test_per_command_defaults_sit_below_the_file(tmp_path):
    file = tmp_path / "sim.toml"
    file.write_text('[planning]\nplanner = "puadm"\n')
    sim = ["simulate", "sanitation-worker", "--case", "4", "--out", "o"]
    assert resolve_config(args(*sim), defaults={"planning.planner": "both"}).config.planning.planner == "both"
    r = resolve_config(args(*sim, "--config", str(file)), defaults={"planning.planner": "both"})
    assert r.config.planning.planner == "puadm"


def test_toml_and_json_give_the_same_tree(tmp_path):
    data = {"loop": {"risk": {"elevated": 0.5, "too_high": 0.8}, "field": {"class_sizes": {"person": [18.0, 1.8]}}},
            "world": {"triggers": [{"name": "rain", "severity": 0.6}]}, "faults": {"inject": ["corrupt_frame@3"]}}
    (tmp_path / "a.json").write_text(json.dumps(data))
    (tmp_path / "a.toml").write_text(
        "[loop.risk]\nelevated = 0.5\ntoo_high = 0.8\n[loop.field.class_sizes]\nperson = [18.0, 1.8]\n"
        '[world]\ntriggers = [{ name = "rain", severity = 0.6 }]\n[faults]\ninject = ["corrupt_frame@3"]\n')
    trees = [resolve([Layer(str(p), read_config_file(p))], use_manifest=False).config
             for p in (tmp_path / "a.json", tmp_path / "a.toml")]
    assert trees[0] == trees[1]
    config = trees[0]
    # A table inside a section merges key by key: the other classes keep Table II's sizes.
    assert config.loop.field.class_sizes["person"] == (18.0, 1.8)
    assert config.loop.field.class_sizes["traffic_cone"] == (8.0, 0.5)
    assert config.faults.parsed()[0].kind == "corrupt_frame"


def test_a_scenario_only_json_is_the_scenario_section(tmp_path):
    legacy = tmp_path / "scenario.json"
    legacy.write_text(json.dumps({"ego_speed": 12.0, "duration": 1.0}))
    assert read_config_file(legacy) == {"scenario": {"ego_speed": 12.0, "duration": 1.0}}


def test_the_readme_example_is_a_valid_config():
    (block,) = re.findall(r"```toml\n(.*?)```", README.read_text(encoding="utf-8"), re.S)
    config = resolve([Layer("README.md", tomllib.loads(block))], use_manifest=False).config
    assert config.postprocess.thresholds == (1.1, 1.7) == config.loop.tracker.thresholds
    assert config.loop.budgets.planning_ms == 50.0 and config.world.triggers == (Trigger("rain", 0.6),)


@pytest.mark.parametrize("text,message", [
    ("[loop.trackr]\nmin_hits = 2\n", r"run\.toml: loop\.trackr: unknown key"),
    ("[mpc]\nhorizon = 30.5\n", r"run\.toml: mpc\.horizon: expected an integer"),
    ("[postprocess]\nthresholds = [1.2]\n", r"run\.toml: postprocess\.thresholds: expected 2 values"),
    ("[postprocess]\npenalty = nan\n", r"run\.toml: postprocess\.penalty: must be a finite number"),
    ("[loop.ranging]\nmax_range_m = inf\n", r"run\.toml: loop\.ranging\.max_range_m: must be a finite"),
    ("[postprocess]\nrepresentative = \"median\"\n", r"run\.toml: postprocess\.representative: expected one of"),
    ("[loop.budgets]\nplanning_ms = -1.0\n", r"run\.toml: loop\.budgets: budget planning_ms must be > 0"),
    ("[loop.risk]\ndegraded_speed_factor = 1.5\n", r"run\.toml: loop\.risk: degraded_speed_factor"),
    ("[loop.risk]\nextent_sigmas = 0.0\n", r"run\.toml: loop\.risk: extent_sigmas"),
    ("[loop.ranging]\npixel_sigma = 0.0\n", r"run\.toml: loop\.ranging: pixel_sigma must be > 0"),
    ("[loop]\njpeg_quality = 0\n", r"run\.toml: loop: jpeg_quality must lie in \[1, 100\]"),
    ("[loop.manoeuvre]\nvru_lateral_speed = -0.5\n", r"run\.toml: loop\.manoeuvre: .*vru_lateral_speed must be >= 0"),
    ("[loop.field]\nshape = 0.5\n", r"run\.toml: loop\.field: field shape factor b_c must be >= 1"),
    ("[mpc]\nq_lateral = -1.0\n", r"run\.toml: mpc: MPC weight q_lateral must be >= 0"),
    ("[loop.tracker]\nclass_alpha = 2.0\n", r"run\.toml: loop\.tracker: class_alpha must lie in \[0, 1\]"),
    ("[postprocess]\nthresholds = [-0.1, 1.0]\n", r"run\.toml: postprocess\.thresholds: .* \[0, C·ln 2"),
    ("[postprocess]\nthresholds = [1.6, 1.2]\n", r"run\.toml: postprocess: thresholds need θ_lm ≤ θ_mh"),
    ("[evaluation]\niou_threshold = 0.0\n", r"run\.toml: evaluation: IoU threshold must lie in \(0, 1\]"),
    ("[faults]\ninject = [\"teleport@3\"]\n", r"run\.toml: faults: bad fault 'teleport@3'"),
    ('[world]\ntriggers = [{ name = "hail", severity = 0.5 }]\n', r"run\.toml: world\.triggers\[0\]: unknown trigger"),
    ("[scenario]\nname = \"highway\"\n", r"run\.toml: scenario\.name: unknown scenario 'highway'"),
    ("[scenario]\nspeed_of_light = 3e8\n", r"run\.toml: scenario\.speed_of_light: unknown key"),
    ("[planning]\ntime_budget_ms = 0.0\n", r"run\.toml: planning: time_budget_ms must be > 0"),
    ("[ensemble]\nthreads = 0\n", r"run\.toml: ensemble: threads must be >= 1"),
    ("loop = 3\n", r"run\.toml: loop: expected a table"),
    ("[mpc\n", r"run\.toml: not valid TOML"),
    ('[plant]\nkind = "hil"\n', r"run\.toml: plant\.kind: expected one of 'model', 'can'"),
    ('[plant]\nkind = "can"\nbus = "nosuchbus"\nchannel = "x"\n', r"run\.toml: plant: unknown CAN bus type"),
    ('[plant]\nchannel = "vcan0"\n', r"run\.toml: plant: channel is for the plant over CAN: add --plant can"),
    ('[plant]\nkind = "can"\nclock = "fast"\n', r"run\.toml: plant\.clock: expected one of"),
])
def test_bad_values_name_the_file_and_the_key(tmp_path, text, message):
    path = tmp_path / "run.toml"
    path.write_text(text)
    with pytest.raises(InputError, match=message):
        resolve([Layer(str(path), read_config_file(path))], use_manifest=False)


def test_an_option_and_a_file_in_one_section_are_both_named(tmp_path):
    path = tmp_path / "run.toml"
    path.write_text("[postprocess]\nthresholds = [1.6, 1.2]\n")
    with pytest.raises(InputError, match=rf"{re.escape(str(path))}, --conf: postprocess: thresholds need"):
        resolve_config(args("detect", "--config", str(path), "--conf", "0.3", "--source", "x", "--out", "o"))


def test_nan_from_the_command_line_and_a_missing_file_exit_2(tmp_path, capsys):
    missing = tmp_path / "none.toml"
    for argv, culprit in [(["--conf", "nan"], "--conf: postprocess.conf_threshold: must be a finite number"),
                          (["--config", str(missing)], f"{missing}: config file not found"),
                          (["--config", str(tmp_path / "x.yaml")], "expected a .json or .toml config file")]:
        assert main(["detect", "--source", "x", "--out", str(tmp_path / "o"), *argv]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and culprit in err


def test_thresholds_above_the_largest_e_star_of_the_ensemble_are_refused(tmp_path, model, capsys):
    import cv2
    image = tmp_path / "a.png"
    cv2.imwrite(str(image), np.zeros((64, 64, 3), np.uint8))
    base = ["detect", "--models", str(model), str(model), "--source", str(image), "--out", str(tmp_path / "o"),
            "--quiet"]
    top = 3 * math.log(2) * (1 + 0.1 * (2 - 1))   # eqs 3-4: C = 3 classes, T = 2 members, f_p = 0.1
    assert main(base + ["--thresholds", "1.0", str(top + 0.01)]) == 2
    err = capsys.readouterr().err
    assert "--thresholds: postprocess.thresholds" in err and "C = 3 classes, T = 2 members" in err
    # Above C·ln 2 a partially detected object still reaches it (eq 4's penalty); not off.
    assert main(base + ["--thresholds", "1.0", str(top - 0.01)]) == 0


def test_an_evaluation_reports_in_the_given_taxonomy(model):
    resolved = resolve_config(args("detect", "--models", str(model), "--source", "x", "--out", "o"))
    ensemble = open_ensemble(resolved, taxonomy=("person", "car"))
    assert ensemble.class_names == ("person", "car")
    classes = resolve_config(args("detect", "--models", str(model), "--classes", "car", "--source", "x", "--out", "o"))
    assert open_ensemble(classes, taxonomy=("person", "car")).class_names == ("car",)   # told otherwise


def _count_manifest_reads(monkeypatch, manifest):
    reads = []
    original = Path.read_text

    def counting(self, *a, **kw):
        if self.resolve() == manifest.resolve():
            reads.append(self)
        return original(self, *a, **kw)
    monkeypatch.setattr(Path, "read_text", counting)
    return reads


def test_detect_reads_the_manifest_once(tmp_path, manifest, monkeypatch):
    import cv2
    image = tmp_path / "a.png"
    cv2.imwrite(str(image), np.zeros((64, 64, 3), np.uint8))
    reads = _count_manifest_reads(monkeypatch, manifest)
    out = tmp_path / "out"
    assert main(["detect", "--ensemble", str(manifest), "--source", str(image), "--out", str(out), "--quiet"]) == 0
    assert len(reads) == 1
    written = json.loads((out / "config.json").read_text())
    assert written["ensemble"]["manifest"] == str(manifest) and written["postprocess"]["thresholds"] == [0.9, 1.4]
    # The written tree is the whole config: reading it back gives the same one.
    again = resolve_config(args("detect", "--config", str(out / "config.json"), "--source", "x", "--out", "o"))
    assert to_dict(again.config) == written


def test_run_refuses_both_planners_from_a_file(tmp_path, capsys):
    path = tmp_path / "sim.toml"
    path.write_text('[planning]\nplanner = "both"\n')
    assert main(["run", "--config", str(path), "--out", str(tmp_path / "o")]) == 2
    assert f"{path}: planning.planner: run takes one of 'baseline', 'puadm'" in capsys.readouterr().err


def test_simulate_reproduces_itself_from_its_config_json(tmp_path):
    first, second = tmp_path / "first", tmp_path / "second"
    path = tmp_path / "sim.toml"
    path.write_text("[scenario]\nduration = 0.6\nx0 = 20.0\n[mpc]\nq_lateral = 2.0\n")
    assert main(["simulate", "sanitation-worker", "--case", "2", "--planner", "puadm", "--config", str(path),
                 "--ego-speed", "12", "--out", str(first)]) == 0
    written = json.loads((first / "config.json").read_text())
    assert written["scenario"] | {"x0": 20.0, "ego_speed": 12.0, "duration": 0.6} == written["scenario"]
    assert written["mpc"]["q_lateral"] == 2.0 and written["planning"]["planner"] == "puadm"
    assert main(["simulate", "sanitation-worker", "--case", "2", "--config", str(first / "config.json"),
                 "--out", str(second)]) == 0
    assert json.loads((second / "config.json").read_text()) == written
    a, b = (json.loads((d / "summary.json").read_text()) for d in (first, second))
    assert "baseline" not in b
    untimed = [{k: v for k, v in s["puadm"].items() if "_ms_" not in k} for s in (a, b)]
    assert untimed[0] == untimed[1] and untimed[0]["steps"] == 19

"""The online loop under every designed fault: it completes, responds as documented, and logs it."""

import pytest

from sotif.perception.ensemble import Ensemble
from sotif.runtime.faults import Fault
from sotif.runtime.log import RunLog, load_runs, read_log
from sotif.runtime.loop import Budgets, LoopConfig
from sotif.runtime.risk import MINIMAL_RISK, RiskConfig
from sotif.runtime.session import RunOptions, run_loop
from sotif.scenario.sanitation import SanitationScenario

SHORT = SanitationScenario(duration=0.5)   # 16 steps
# Budgets no shared CI machine can overrun, so only the injected faults are faults; a test that
# checks one budget tightens just that one.
RELAXED = dict(render_ms=1e4, perception_ms=1e4, tracking_ms=1e4, planning_ms=1e4, member_deadline_ms=1e4)


def run(model, tmp_path, faults=(), risk=RiskConfig(), budgets=Budgets(**RELAXED), members=3):
    ensemble = Ensemble.from_paths([model] * members)
    path = tmp_path / "run.mcap"
    with RunLog(path) as log:
        summary = run_loop(ensemble, RunOptions(scenario=SHORT, faults=tuple(Fault.parse(f) for f in faults),
                                                loop=LoopConfig(risk=risk, budgets=budgets), progress=False),
                           log, "/puadm")
    events = [m for topic, _, m in read_log(path) if topic == "/puadm/events"]
    return summary, events


def faults_at(summary, step):
    return [f.message for f in summary.steps[step].faults]


def test_a_clean_run_has_no_faults_and_logs_every_step(person_model, tmp_path):
    summary, events = run(person_model, tmp_path)
    assert len(summary.steps) == 16 and not any(s.faults for s in summary.steps)
    topics = [t for t, _, _ in read_log(tmp_path / "run.mcap")]
    for topic in ("/camera/image", "/perception/objects", "/tracks", "/risk", "/state", "/plan", "/vehicle",
                  "/timings", "/truth"):
        assert topics.count(f"/puadm{topic}") == 16, topic
    assert all(s.objects is not None and s.objects.detected.tolist() == [3] for s in summary.steps)


@pytest.mark.parametrize("fault,kind", [("member_raise@3-5:1", "raised"), ("member_nan@3-5:0", "invalid_output")])
def test_a_failing_member_counts_as_not_detecting(person_model, tmp_path, fault, kind):
    summary, events = run(person_model, tmp_path, [fault])
    for step in (3, 4, 5):
        objects = summary.steps[step].objects
        assert objects.detected.tolist() == [2]
        assert objects.penalized_entropy[0] == pytest.approx(objects.entropy[0] * 1.1)   # eq 4, T - d = 1
        assert any(kind in f for f in faults_at(summary, step))
    assert summary.steps[6].objects.detected.tolist() == [3]
    assert sum(kind in e["message"] for e in events) == 3


def test_a_member_missing_its_deadline(person_model, tmp_path):
    summary, events = run(person_model, tmp_path, ["member_slow@4:2"],
                          budgets=Budgets(**{**RELAXED, "member_deadline_ms": 100}))
    assert any("member 2 deadline" in f for f in faults_at(summary, 4))
    assert summary.steps[4].objects.detected.tolist() == [2]
    assert any("deadline" in e["message"] for e in events)


def test_corrupt_frames_hold_the_tracks_with_growing_uncertainty(person_model, tmp_path):
    summary, events = run(person_model, tmp_path, ["corrupt_frame@6-8"])
    worker = [s.ranged[0].track for s in summary.steps[5:10]]
    assert [s.objects is None for s in summary.steps[5:10]] == [False, True, True, True, False]
    entropies = [summary.steps[k].ranged[0].track.entropy for k in range(5, 9)]
    assert entropies == sorted(entropies) and entropies[-1] > entropies[0]
    assert len({w.id for w in worker}) == 1                     # the same track throughout
    lost = [m["lost"] for topic, _, m in read_log(tmp_path / "run.mcap") if topic == "/puadm/perception/objects"]
    assert lost[6:9] == [True, True, True]
    assert sum("frame lost" in e["message"] for e in events) == 3


def test_an_mpc_failure_brakes_in_lane_and_raises_planning_risk(person_model, tmp_path):
    summary, events = run(person_model, tmp_path, ["mpc_failure@5-6"])
    assert [summary.steps[k].plan.status for k in (4, 5, 6, 7)] == ["ok", "fallback", "fallback", "ok"]
    assert "time budget" in summary.steps[5].plan.fallback_reason
    assert summary.steps[5].plan.F_xT < 0                        # braking
    assert summary.steps[6].risk.planning == 1.0                 # E_pl of the failed step feeds the next
    assert any("planner fallback" in e["message"] for e in events)


def test_a_stage_over_its_budget_is_recorded(person_model, tmp_path):
    summary, events = run(person_model, tmp_path, ["stage_overrun@4:tracking"],
                          budgets=Budgets(**{**RELAXED, "tracking_ms": 10}))
    assert any("stage tracking over budget" in f for f in faults_at(summary, 4))
    timings = [m for topic, _, m in read_log(tmp_path / "run.mcap") if topic == "/puadm/timings"]
    assert timings[4]["over_budget"] and not timings[3]["over_budget"]


def test_repeated_faults_trigger_the_minimal_risk_manoeuvre(person_model, tmp_path):
    risk = RiskConfig(fault_window_steps=10, faults_for_minimal_risk=5)
    summary, events = run(person_model, tmp_path, ["member_raise@2-15:0"], risk=risk)
    states = [s.state_name for s in summary.steps]
    assert states[-1] == MINIMAL_RISK and states.index(MINIMAL_RISK) == 6   # the 5th faulty step
    assert summary.steps[-1].target_speed == 0.0
    transitions = [e for e in events if e["kind"] == "transition"]
    assert transitions[-1]["to"] == MINIMAL_RISK and "faulty steps" in transitions[-1]["reason"]


def test_bad_fault_specs():
    from sotif.errors import InputError

    for text in ("nonsense@1", "member_raise@5-2", "member_raise@1:x", "stage_overrun@1:kitchen", "mpc_failure@1:3"):
        with pytest.raises(InputError):
            Fault.parse(text)


@pytest.mark.parametrize("thresholds,level", [((1.2, 1.6), 2), ((2.5, 3.0), 0), ((1.2, 2.5), 1)])
def test_one_thresholds_value_drives_every_level(person_model, tmp_path, thresholds, level):
    """The person model's E* is ~1.9: Table II calls it high; calibrated thresholds must change what
    the planner sizes its fields from (the track's level), not only the logged object level."""
    from sotif.perception.ensemble import PostprocessConfig

    ensemble = Ensemble.from_paths([person_model] * 3, config=PostprocessConfig(thresholds=thresholds))
    path = tmp_path / "run.mcap"
    with RunLog(path) as log:
        summary = run_loop(ensemble, RunOptions(scenario=SHORT, loop=LoopConfig(budgets=Budgets(**RELAXED)),
                                                progress=False),
                           log, "/puadm")
    planned = [o for s in summary.steps for o in s.planning_objects]
    assert planned, "the person must become a planning object"
    assert {o.level for o in planned} == {level}
    assert {int(lv) for s in summary.steps for lv in s.objects.level} == {level}
    assert {x.track.level for s in summary.steps for x in s.ranged} == {level}
    logged = [tr["level"] for topic, _, m in read_log(path) if topic == "/puadm/tracks" for tr in m["tracks"]]
    assert logged and set(logged) == {level}


@pytest.mark.parametrize("thresholds,level", [((0.1, 0.12), 2), ((0.5, 0.7), 0), ((0.1, 0.5), 1)])
def test_the_selected_score_drives_the_tracks_and_the_planner(person_model, tmp_path, thresholds, level):
    """With --score confidence the person (1 − max p = 0.15, E* ~1.9: high under Table II) is
    tracked, leveled and planned on the confidence score and its thresholds, not on E*."""
    from sotif.perception.ensemble import PostprocessConfig

    ensemble = Ensemble.from_paths([person_model] * 3,
                                   config=PostprocessConfig(score="confidence", thresholds=thresholds))
    path = tmp_path / "run.mcap"
    with RunLog(path) as log:
        summary = run_loop(ensemble, RunOptions(scenario=SHORT, loop=LoopConfig(budgets=Budgets(**RELAXED)),
                                                progress=False),
                           log, "/puadm")
    objects = summary.steps[5].objects
    assert objects.risk == pytest.approx([0.15]) and objects.penalized_entropy[0] > 1.6
    tracked = [x.track for s in summary.steps for x in s.ranged]
    assert tracked and all(tr.score == "confidence" for tr in tracked)
    assert [tr.entropy for tr in tracked] == pytest.approx([0.15] * len(tracked))   # the filtered score
    assert {tr.level for tr in tracked} == {level}
    planned = [o for s in summary.steps for o in s.planning_objects]
    assert planned and {o.level for o in planned} == {level}
    # E_pe: the score over its maximum, 1 for confidence
    assert {round(s.risk.perception, 6) for s in summary.steps if s.ranged} == {0.15}
    logged = [tr for topic, _, m in read_log(path) if topic == "/puadm/tracks" for tr in m["tracks"]]
    assert logged and {(tr["score"], tr["level"]) for tr in logged} == {("confidence", level)}
    from sotif.runtime.report import tracked_score

    assert tracked_score(load_runs(path)) == ("confidence risk score", "confidence")   # the report's label


def test_a_log_from_before_other_scores_reads_as_sotif_entropy(person_model, tmp_path):
    from sotif.scenario.record import TrackState, from_json

    run(person_model, tmp_path)
    logged = [tr for topic, _, m in read_log(tmp_path / "run.mcap") if topic == "/puadm/tracks" for tr in m["tracks"]]
    assert logged and {tr.pop("score") for tr in logged} == {"sotif"}
    assert {from_json(TrackState, tr).score for tr in logged} == {"sotif"}   # as written before tracks named it

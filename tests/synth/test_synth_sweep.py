"""`sotif synth sweep`: the worker's posture sweep before any ensemble, every score, the selected one warning."""

import json

import pytest

from sotif.cli import main


def sweep(capsys, *args):
    rc = main(["synth", "sweep", "--frames", "2", "--postures", "facing", "sitting", *args])
    out, err = capsys.readouterr()
    return rc, (json.loads(out) if rc == 0 else err)


def test_every_score_is_averaged_and_the_selected_one_warns(capsys):
    rc, e_star = sweep(capsys)
    assert rc == 0 and e_star["ensemble"] == "builtin" and e_star["score"] == "sotif" and e_star["classes"] == 11
    rc, confidence = sweep(capsys, "--score", "confidence", "--thresholds", "0", "0")
    assert rc == 0 and confidence["thresholds"] == [0.0, 0.0]
    for plain, warned_all in zip(e_star["postures"], confidence["postures"]):
        assert plain["posture"] == warned_all["posture"] and plain["frames"] == 2
        assert set(plain["mean_scores"]) == {"sotif", "epistemic", "confidence"}      # no learned model given
        assert plain["mean_scores"] == warned_all["mean_scores"]                      # the same objects
        assert plain["mean_scores"]["sotif"] == plain["mean_penalized_entropy"]
        assert warned_all["score"] == "confidence" and warned_all["warned"] == warned_all["detected"] > 0
        assert plain["cone_share"] + plain["person_share"] <= plain["detected"]


def test_a_taxonomy_without_a_cone_never_labels_one_and_one_without_a_person_is_refused(capsys):
    rc, report = sweep(capsys, "--classes", "person,car")
    assert rc == 0 and report["classes"] == 2
    assert all(row["cone_share"] == 0.0 for row in report["postures"])
    rc, err = sweep(capsys, "--classes", "car,bus")
    assert rc == 2 and "needs an ensemble with a person class" in err


@pytest.mark.parametrize("args,message", [(["--postures", "lying"], "unknown posture 'lying'"),
                                          (["--distance", "-3"], "distance > 0 m"),
                                          (["--frames", "0"], "at least one frame per posture")])
def test_bad_sweeps_are_refused(capsys, args, message):
    rc = main(["synth", "sweep", *args])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and message in err[0]

"""Risk scores in the evaluation: the comparison that warning everything cannot win (worked by hand
on the frame of test_protocol.py), scoring by a selected score, and the per-category taxonomy."""

from dataclasses import replace

import numpy as np
import pytest
from eval_builders import ensemble_objects, write_detections, write_yolo_frame
from test_protocol import _results

from sotif.data.datasets import GroundTruthFrame, read_dataset
from sotif.errors import InputError
from sotif.evaluation.members import evaluate_ensemble
from sotif.evaluation.pesotif import category_groups, measure_scores, score_dataset
from sotif.evaluation.protocol import MatchRule
from sotif.evaluation.risk import PAPER_FAR, operating_point, score_auroc, score_report, score_table_markdown
from sotif.perception.ensemble import PostprocessConfig
from sotif.quantify.merge import merge_members
from sotif.quantify.types import MemberDetections

# The frame of test_protocol.py by E*: accurate o0 0.5 (E), o1 2.0 (H), o5 1.4 (E); inaccurate o2 1.3,
# o3 0.1, o4 1.7 (all E); misses g3 (H), g4 (E).


def approx(value):
    return pytest.approx(value, abs=1e-6)


def _score(hand_dataset, **kw):
    dataset, detections = hand_dataset
    return score_dataset(dataset, detections=detections, **kw)


def _report(values=None):
    r = _results()
    return score_report(r, values if values is not None else {"sotif": r.score}, selected="sotif")


def test_auroc_with_misses_ignored_and_counted():
    r = _results()
    # Ignored: I {1.3, 0.1, 1.7} above A {0.5, 2.0, 1.4} in 1 + 0 + 2 of 9 pairs.
    assert score_auroc(r.select(r.scored)) == (approx(3 / 9), None)
    # Counted: the two misses are inaccurate and rank below every object: 3 of 15 pairs.
    assert score_auroc(r) == (approx(3 / 15), None)


def test_operating_point_at_the_papers_far():
    r = _results().select(_results().scored)
    # FAR at 0 / 0.3 / 0.9 / 1.35: 2/6, 2/5, 1/4, 1/3; at 1.55 U = {o4 I, o1 A H}: FAR 0, ACR 1/3.
    point = operating_point(r, PAPER_FAR)
    assert point["threshold"] == approx(1.55)
    assert (point["ACR"], point["FAR"], point["warn_rate"]) == (approx(1 / 3), 0.0, approx(2 / 6))
    assert point["CQS"] == approx((2 + 1 + 1) / 6)  # A∩C {o0, o5}, I∩U {o4}, A∩U∩H {o1}
    assert point["UQS"] is None and "no false alerts" in point["null_reasons"]["UQS"]
    # A ceiling only warn-none meets: ACR 0, FAR undefined.
    none = operating_point(replace(r, score=np.where(r.accurate, 1.0, 0.0)), 0.0)
    assert none["ACR"] == 0.0 and none["FAR"] is None and none["warn_rate"] == 0.0


def test_score_report_rows_and_the_warn_all_reference():
    report = _report({"sotif": _results().score, "learned": "no fitted model"})
    ignored, counted = report["misses_ignored"], report["misses_counted"]
    assert ignored["sotif"]["AUROC"] == approx(3 / 9) and counted["sotif"]["AUROC"] == approx(3 / 15)
    assert counted["sotif"]["ACR"] == approx(1 / 5) and counted["sotif"]["CQS"] == approx(4 / 8)
    # Warn-all: every object warned, no miss. Ignored: ACR 1, FAR 2/6, UQS 1 / (2/3).
    assert (ignored["warn_all"]["ACR"], ignored["warn_all"]["FAR"]) == (1.0, approx(2 / 6))
    assert ignored["warn_all"]["UQS"] == approx(1.5) and ignored["warn_all"]["warn_rate"] == 1.0
    assert ignored["warn_all"]["AUROC"] == 0.5
    # Counted: ACR 3/5, UQS 0.6 / (2/3); the misses lose every pair: (3·3·½) / 15.
    assert counted["warn_all"]["ACR"] == approx(0.6) and counted["warn_all"]["UQS"] == approx(0.9)
    assert counted["warn_all"]["AUROC"] == approx(0.3)
    assert counted["learned"]["AUROC"] is None and counted["learned"]["null_reasons"] == {"score": "no fitted model"}
    assert counted["epistemic"]["null_reasons"] == {"score": "not computed"}
    table = score_table_markdown(report)
    assert "| sotif | misses counted | 0.200 | 1.550 | 0.200 | 0.000 |" in table
    assert "| learned | misses ignored | — |" in table and "score: no fitted model" in table


def test_metrics_compare_every_score(hand_dataset):
    m = _score(hand_dataset, thresholds=(1.2, 1.6)).metrics
    risk = m["risk_scores"]
    assert risk["selected"] == "sotif" and risk["far_ceiling"] == PAPER_FAR
    for policy in ("misses_counted", "misses_ignored"):
        assert list(risk[policy]) == ["sotif", "epistemic", "confidence", "learned", "warn_all"]
    # The hand-built objects were saved without member entropies and without a learned model.
    assert "needs the members' entropies" in risk["misses_counted"]["epistemic"]["null_reasons"]["score"]
    assert "needs a fitted model" in risk["misses_ignored"]["learned"]["null_reasons"]["score"]
    # The selected score's AUROC with misses ignored is the metrics' AUROC (the results carrying a score).
    assert risk["misses_ignored"]["sotif"]["AUROC"] == m["AUROC"] == approx(4 / 16)
    assert risk["misses_ignored"]["confidence"]["AUROC"] is not None


def test_the_score_table_of_saved_detections(hand_dataset):
    ev, report, table = measure_scores(hand_dataset[0], detections=hand_dataset[1], folds=2)
    # Apart from the learned row, which the table fits itself, it is the metrics' own comparison.
    for policy in ("misses_counted", "misses_ignored"):
        for name in ("sotif", "epistemic", "confidence", "warn_all"):
            assert report[policy][name] == ev.metrics["risk_scores"][policy][name]
    # The learned score cannot be fitted on objects saved without member entropies: said, not faked.
    assert "cannot be fitted" in report["misses_ignored"]["learned"]["null_reasons"]["score"]
    assert table.startswith("## Risk scores") and "| sotif | misses ignored | 0.250 |" in table


def test_scoring_by_another_score(hand_dataset):
    # Confidence 1 − p of the objects: frame 1 0.1 0.2 0.3 0.4 0.5 0.6, frame 2 0.1 (key person), 0.7 (ghost).
    # Warned from 0.45: o4 (ghost, I E), o5 (truck, A E), the ghost of frame 2 (I E).
    m = _score(hand_dataset, thresholds=(0.45, 0.55), score="confidence").metrics
    assert m["score_name"] == "confidence" and m["score"].startswith("the confidence risk score")
    assert m["ACR"] == approx(2 / 6) and m["FAR"] == approx(1 / 3)
    assert m["risk_scores"]["selected"] == "confidence"
    with pytest.raises(InputError, match="outside the confidence score's range"):
        _score(hand_dataset, thresholds=(1.2, 1.6), score="confidence")
    with pytest.raises(InputError, match="carry no 'epistemic' score"):
        _score(hand_dataset, thresholds=(0.1, 0.3), score="epistemic")


def _frame(category: str) -> GroundTruthFrame:
    return GroundTruthFrame(f"{category}/1.jpg", 10, 10, np.zeros((0, 4)), [], [], f"{category}/1.jpg", category)


def test_categories_of_folders_of_uneven_depth():
    groups = category_groups([_frame("A/B/C"), _frame("A/D"), _frame("A/B/E"), _frame("X")])
    assert groups == {("trigger", "A/B"): [0, 2], ("trigger", "A/D"): [1], ("trigger", "X"): [3],
                      ("origin", "C"): [0], ("origin", "E"): [2],
                      ("scenario", "A/B/C"): [0], ("scenario", "A/B/E"): [2], ("scenario", "A/D"): [1],
                      ("scenario", "X"): [3]}
    # Even depth is as before: all but the last folder is the trigger, the last the origin.
    assert set(category_groups([_frame("Env/Rain/Natural"), _frame("Env/Snow/Handcraft")])) == {
        ("trigger", "Env/Rain"), ("trigger", "Env/Snow"), ("origin", "Natural"), ("origin", "Handcraft"),
        ("scenario", "Env/Rain/Natural"), ("scenario", "Env/Snow/Handcraft")}


def test_uneven_folders_in_the_metrics(tmp_path):
    root = tmp_path / "uneven"
    write_yolo_frame(root, "A/B/C/1", ["0 0.5 0.5 0.2 0.2 0"])
    write_yolo_frame(root, "A/D/2", ["0 0.5 0.5 0.2 0.2 1"])
    hit = ensemble_objects([([40, 20, 60, 30], 0, 0.9, 0.5)])
    detections = write_detections(tmp_path / "d.jsonl", [(str(root / "images/A/B/C/1.png"), 100, 50, hit),
                                                         (str(root / "images/A/D/2.png"), 100, 50, hit)])
    rows = {(r["group"], r["category"]): r["frames"]
            for r in score_dataset(root, detections=detections, thresholds=(1.2, 1.6)).metrics["per_category"]}
    assert rows == {("trigger", "A/B"): 1, ("trigger", "A/D"): 1, ("origin", "C"): 1,
                    ("scenario", "A/B/C"): 1, ("scenario", "A/D"): 1}


class _OneBoxEnsemble:
    """A stand-in ensemble that sees one car per frame, with post-processing settings of its own."""

    config = PostprocessConfig(conf_threshold=0.3, iou_threshold=0.55, affinity_threshold=0.8)
    member_names = ["member 0"]
    class_names = ("car",)

    def member_detections(self, image):
        return [MemberDetections(np.array([[40.0, 20.0, 60.0, 30.0]]), np.array([[0.9]]), 0)]

    def merge(self, members):
        return merge_members(members, class_names=self.class_names)


def test_ensemble_evaluate_reports_the_settings_it_ran_with(tmp_path):
    write_yolo_frame(tmp_path / "ds", "A/B/1", ["0 0.5 0.5 0.2 0.2 0"])
    (tmp_path / "ds" / "classes.txt").write_text("car\n")
    report = evaluate_ensemble(_OneBoxEnsemble(), read_dataset(tmp_path / "ds"), rule=MatchRule())
    assert report["conf"] == 0.3 and report["iou"] == 0.55
    assert report["postprocess"]["affinity_threshold"] == 0.8 and report["postprocess"]["score"] == "sotif"
    assert report["postprocess"]["thresholds"] == [1.2, 1.6] and report["postprocess"]["learned"] is None
    assert report["ensemble"]["mAP50"] == pytest.approx(1.0)


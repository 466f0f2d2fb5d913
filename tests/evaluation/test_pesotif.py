"""The whole scoring path on the hand-built dataset (counts worked out by hand in the comments)."""

import json

import numpy as np
import pytest
from eval_builders import ensemble_objects, write_detections

from sotif.cli import EXIT_PARTIAL, main
from sotif.data.datasets import read_dataset
from sotif.data.records import read_detections
from sotif.errors import InputError
from sotif.evaluation.pesotif import class_mapping, pair_detections, score_dataset
from sotif.evaluation.protocol import MatchRule


# Rain/Natural/1 (see test_protocol.py) + Snow/Handcraft/1 (A∩U∩H, I∩C∩E), warned from E* 1.2:
def approx(value):
    return pytest.approx(value, abs=1e-6)  # metrics.json rounds ratios to 6 decimals


HAND_CELLS = {"A_U_E": 1, "A_U_H": 2, "A_C_E": 1, "A_C_H": 0, "I_U_E": 2, "I_U_H": 0, "I_C_E": 3, "I_C_H": 1}


def _score(dataset, detections, **kw):
    return score_dataset(dataset, detections=detections, thresholds=(1.2, 1.6), **kw)


def test_hand_dataset_overall(hand_dataset):
    ev = _score(*hand_dataset)
    m = ev.metrics
    assert {k: m["counts"][k] for k in HAND_CELLS} == HAND_CELLS
    c = m["counts"]
    assert (c["I"], c["A"], c["U"], c["E"], c["H"]) == (6, 4, 5, 7, 3)
    assert (c["correct"], c["misclassified"], c["ghost"], c["miss"]) == (4, 1, 3, 2)
    assert (c["frames_scored"], c["ground_truth_objects"], c["key_objects"], c["objects"]) == (2, 7, 3, 8)
    assert m["ACR"] == approx(2 / 6)
    assert m["FAR"] == approx(1 / 5)
    assert m["CQS"] == approx((1 + 2 + 2) / 10)
    assert m["UQS"] == approx((2 / 6) / (1 / 4))
    # I scores 1.3 0.1 1.7 0.3 vs A scores 0.5 2.0 1.4 1.5: 1 + 0 + 3 + 0 of 16 pairs.
    assert m["AUROC"] == approx(4 / 16)
    assert 0.0 < m["mAP50"] <= 1.0 and 0.0 < m["mAP50_95"] <= m["mAP50"]
    assert m["null_reasons"] == {}
    assert m["thresholds"]["warn_threshold"] == 1.2 and m["rule"]["iou_threshold"] == 0.5
    # Warned = high only (E* >= 1.6): U = {o1 A H, o4 I E}.
    other = m["other_warned_level"]
    assert other["warned_levels"] == ["high"]
    assert other["ACR"] == approx(1 / 6) and other["FAR"] == 0.0 and other["UQS"] is None


def test_hand_dataset_per_category(hand_dataset):
    rows = {(r["group"], r["category"]): r for r in _score(*hand_dataset).metrics["per_category"]}
    assert set(rows) == {("trigger", "Env/Rain"), ("trigger", "Env/Snow"), ("origin", "Natural"),
                         ("origin", "Handcraft"), ("scenario", "Env/Rain/Natural"),
                         ("scenario", "Env/Snow/Handcraft")}
    rain = rows[("trigger", "Env/Rain")]
    assert rain == rows[("origin", "Natural")] | {"group": "trigger", "category": "Env/Rain"}
    assert (rain["ACR"], rain["FAR"], rain["CQS"]) == (approx(0.4), 0.25, 0.5)
    assert rain["UQS"] == approx(1.2)
    snow = rows[("trigger", "Env/Snow")]
    # Snow: A∩U∩H = 1, I∩C∩E = 1.
    assert (snow["ACR"], snow["FAR"], snow["CQS"]) == (0.0, 0.0, 0.5)
    assert snow["UQS"] is None and "unbounded" in snow["null_reasons"]["UQS"]


def test_misses_ignored_and_stricter_iou(hand_dataset):
    m = _score(*hand_dataset, rule=MatchRule(misses="ignore")).metrics
    assert m["counts"]["miss"] == 0 and m["ACR"] == approx(2 / 4)
    # At IoU 0.99 nothing changes (all hits are exact) ...
    assert _score(*hand_dataset, rule=MatchRule(iou_threshold=0.99)).metrics["counts"]["correct"] == 4


def test_pairing_needs_every_frame(hand_dataset, tmp_path):
    dataset, _ = hand_dataset
    gt = read_dataset(dataset)
    only_one = write_detections(tmp_path / "one.jsonl", [("x/Env/Snow/Handcraft/1.png", 200, 100,
                                                          ensemble_objects([]))])
    with pytest.raises(InputError, match="no detections for .*Rain/Natural/1.png"):
        pair_detections(gt, read_detections(only_one), detections=str(only_one))
    found, problems = pair_detections(gt, read_detections(only_one), detections=str(only_one), lenient=True)
    assert found[0] is None and len(found[1]) == 0 and "skipped" in problems[0].message
    nothing = write_detections(tmp_path / "none.jsonl", [("other.png", 5, 5, ensemble_objects([]))])
    with pytest.raises(InputError, match="no detections line names an image"):
        pair_detections(gt, read_detections(nothing), detections=str(nothing), lenient=True)


def test_class_mapping_by_name():
    coco = ["person", "bicycle", "car", "motorcycle", "dog"]
    mapping = class_mapping(coco, ("car", "bike", "motor", "person"), len(coco))
    assert mapping.tolist() == [3, 1, 0, 2, -1]
    assert class_mapping((), ("a", "b"), 3).tolist() == [0, 1, -1]


def test_objects_outside_the_dataset_classes_are_counted_not_scored(hand_dataset, tmp_path):
    dataset, _ = hand_dataset
    names = ("car", "dog")
    frames = [(f"{dataset}/images/{n}.png", 200, 100,
               ensemble_objects([([10, 10, 30, 30], 1, 0.9, 0.2)], class_names=names))
              for n in ("Env/Rain/Natural/1", "Env/Snow/Handcraft/1")]
    dets = write_detections(tmp_path / "dogs.jsonl", frames)
    m = _score(dataset, dets).metrics
    assert m["counts"]["objects_outside_dataset_classes"] == {"dog": 2}
    assert m["counts"]["objects_scored"] == 0 and m["counts"]["miss"] == 7
    assert m["mAP50"] == 0.0 and m["AUROC"] is None and m["FAR"] is None


def test_cli_writes_report_and_metrics(hand_dataset, tmp_path, capsys):
    dataset, detections = hand_dataset
    out = tmp_path / "out"
    assert main(["evaluate", "pesotif", "--dataset", str(dataset), "--detections", str(detections),
                 "--out", str(out), "--quiet"]) == 0
    assert "ACR=0.3333 FAR=0.2000 CQS=0.5000" in capsys.readouterr().out
    metrics = json.loads((out / "metrics.json").read_text())
    assert {k: metrics["counts"][k] for k in HAND_CELLS} == HAND_CELLS
    assert metrics["inputs"]["detections"] == str(detections)
    for name in ("report.md", "report.html", "acr_far_curve.png", "entropy_histogram.png", "worst_frames.png"):
        assert (out / name).stat().st_size > 0
    md = (out / "report.md").read_text()
    assert "| ACR | 0.3333 |" in md and "| I ∩ C ∩ E | 3 |" in md and "worst_frames.png" in md
    assert "<td>0.3333</td>" in (out / "report.html").read_text()
    # A high-only warning with thresholds from the command line.
    assert main(["evaluate", "pesotif", "--dataset", str(dataset), "--detections", str(detections),
                 "--out", str(out), "--quiet", "--warn", "high", "--thresholds", "0.4", "1.45"]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    # E* >= 1.45: o1 2.0 (A H), o4 1.7 (I E), frame 2 person 1.5 (A H).
    assert metrics["counts"]["U"] == 3 and metrics["FAR"] == 0.0
    assert metrics["thresholds"] == {"theta_lm": 0.4, "theta_mh": 1.45, "warn_threshold": 1.45,
                                     "source": "--thresholds"}


def test_worst_frames_order(hand_dataset):
    from sotif.evaluation.report import render_result_frame, worst_frames

    ev = _score(*hand_dataset)
    # Rain: unwarned inaccurate 3 (o3, two misses) + false alert 1 (o5); Snow: 1 (the ghost) + 0.
    assert worst_frames(ev, 5) == [0, 1]
    picture = render_result_frame(ev, 0)
    assert picture.shape == (100, 200, 3) and picture.std() > 0


@pytest.mark.parametrize("line", ["0 0.5 0.5 0.1", "0 0.5 0.5 0.1 0.1 0 7", "11 0.5 0.5 0.1 0.1 0",
                                  "0 0.5 1.2 0.1 0.1 0"])
def test_cli_bad_label_exit_2_or_lenient(hand_dataset, tmp_path, capsys, line):
    dataset, detections = hand_dataset
    label = dataset / "labels" / "Env" / "Snow" / "Handcraft" / "1.txt"
    label.write_text(line + "\n")
    out = tmp_path / "out"
    args = ["evaluate", "pesotif", "--dataset", str(dataset), "--detections", str(detections), "--out", str(out),
            "--quiet"]
    assert main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"sotif: error: {label}:1: ")
    assert main(args + ["--lenient"]) == EXIT_PARTIAL   # some frames skipped: exit 3 (README: Exit status)
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["counts"]["frames_skipped"] == 1 and metrics["counts"]["frames_scored"] == 1
    assert [(p["source"], p["line"]) for p in metrics["problems"]][0] == (str(label), 1)
    assert str(label) in (out / "report.md").read_text()


def test_cli_unreadable_image_and_coco_without_annotations(hand_dataset, tmp_path, capsys):
    dataset, detections = hand_dataset
    image = dataset / "images" / "Env" / "Snow" / "Handcraft" / "1.png"
    image.write_bytes(b"\x89PNG broken")
    args = ["evaluate", "pesotif", "--dataset", str(dataset), "--detections", str(detections),
            "--out", str(tmp_path / "o"), "--quiet"]
    assert main(args) == 2 and f"{image}: unreadable image" in capsys.readouterr().err
    assert main(args + ["--lenient"]) == EXIT_PARTIAL   # some frames skipped: exit 3 (README: Exit status)
    coco = tmp_path / "gt.json"
    coco.write_text(json.dumps({"images": [], "categories": []}))
    assert main(["evaluate", "pesotif", "--dataset", str(coco), "--detections", str(detections),
                 "--out", str(tmp_path / "o"), "--lenient"]) == 2
    assert f"{coco}: COCO json has no 'annotations' list" in capsys.readouterr().err


def test_cli_rejects_detections_with_models(hand_dataset, tmp_path, capsys):
    dataset, detections = hand_dataset
    assert main(["evaluate", "pesotif", "--dataset", str(dataset), "--detections", str(detections),
                 "--models", "m.onnx", "--out", str(tmp_path / "o")]) == 2
    assert "cannot be combined" in capsys.readouterr().err


def test_map_matches_coco_map_of_the_kept_objects(hand_dataset):
    from sotif.evaluation.coco import coco_map

    ev = _score(*hand_dataset)
    direct = coco_map(ev.frames, [p.select(k) for p, k in zip(ev.predictions, ev.keep)],
                      ev.ground_truth.class_names)
    assert (ev.metrics["mAP50"], ev.metrics["mAP50_95"]) == (direct["mAP50"], direct["mAP50_95"])
    assert np.isfinite(direct["mAP50"])


def test_detector_without_any_dataset_class_is_bad_input(hand_dataset, tmp_path):
    dataset, _ = hand_dataset
    frames = [(f"{dataset}/images/{n}.png", 200, 100,
               ensemble_objects([([10, 10, 30, 30], 0, 0.9, 0.2)], class_names=("cat", "dog")))
              for n in ("Env/Rain/Natural/1", "Env/Snow/Handcraft/1")]
    with pytest.raises(InputError, match=r"none of the detector's classes \(cat, dog\)"):
        _score(dataset, write_detections(tmp_path / "pets.jsonl", frames))

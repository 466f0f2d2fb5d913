"""`sotif bench postprocess`: its baseline (weighted boxes fusion) is an optional dependency."""

import json
import sys

from sotif.cli import main


def test_postprocess_bench_runs(capsys):
    assert main(["bench", "postprocess", "--members", "2", "--boxes", "6", "--repeats", "2"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["benchmark"] == "postprocess" and result["objects"] >= 1


def test_without_ensemble_boxes_it_names_the_extra_and_exits_2(monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "ensemble_boxes", None)  # what an import sees when it is not installed
    assert main(["bench", "postprocess", "--repeats", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "ensemble-boxes" in err[0] and "pip install 'sotif[bench]'" in err[0]


def test_the_input_has_false_candidates_and_nms_keeps_what_torchvision_keeps(capsys):
    import pytest

    from sotif.benchmarks.postprocess import CONF, synthetic_members
    from sotif.quantify.nms import box_iou

    pytest.importorskip("torchvision")
    for m in synthetic_members(2, 40, 3):
        true, false = m.boxes[:28], m.boxes[28:]          # 30 % scattered
        assert (box_iou(false, true).max(axis=1) < 0.45).mean() > 0.5
        assert (m.scores[28:] >= CONF).any()
    assert main(["bench", "postprocess", "--members", "2", "--boxes", "40", "--repeats", "2"]) == 0
    nms = json.loads(capsys.readouterr().out)["nms"]
    assert nms["kept"] == nms["torchvision"]["kept"] > 0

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

import json

from sotif.benchmarks.evaluate import write_synthetic_set
from sotif.cli import main
from sotif.data.datasets import read_dataset
from sotif.data.records import read_detections


def test_synthetic_set_is_a_valid_pesotif_folder(tmp_path):
    detections = write_synthetic_set(tmp_path / "s", 8)
    gt = read_dataset(tmp_path / "s")
    assert len(gt.frames) == 8 and gt.problems == []
    assert {f.category for f in gt.frames} >= {"Environment/Rain/Natural", "Environment/Rain/Handcraft"}
    assert len(list(read_detections(detections))) == 8


def test_bench_evaluate_cli(capsys):
    assert main(["bench", "evaluate", "--frames", "12", "--repeats", "1"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["frames"] == 12 and out["results"] >= out["ground_truth_objects"]
    assert out["total_median_s"] >= out["score_median_s"] > 0

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("onnx")

from sotif.cli import main  # noqa: E402
from sotif.data.manifest import load_manifest  # noqa: E402
from sotif.perception.backends.onnx import OnnxDetector  # noqa: E402
from sotif.perception.ensemble import Ensemble  # noqa: E402
from sotif.quantify.types import PESOTIF_CLASSES  # noqa: E402
from sotif.training.builtin_recipe import Recipe, assign_cells, cell_grid, export_onnx  # noqa: E402


def test_train_builtin_tiny_budget_end_to_end(tmp_path, capsys):
    out, work = tmp_path / "builtin", tmp_path / "work"
    args = ["synth", "train-builtin", "--out", str(out), "--work", str(work), "--seeds", "0", "1",
            "--frames", "8", "--epochs", "1", "--batch", "4", "--test-frames", "4", "--sweep-frames", "1"]
    assert main(args) == 0, capsys.readouterr().err
    manifest = load_manifest(out / "ensemble.json")
    assert [m.seed for m in manifest.members] == [0, 1]
    assert manifest.classes == list(PESOTIF_CLASSES) and manifest.layout == "ultralytics"
    assert manifest.recipe["evaluation"]["test_split"]["frames"] == 4
    assert len(manifest.recipe["evaluation"]["posture_sweep"]) == 6
    det = OnnxDetector(manifest.member_paths()[0])
    assert det.layout == "ultralytics" and det.class_names == PESOTIF_CLASSES
    assert (det.spec.height, det.spec.width, det.spec.resize) == (192, 320, "resize")
    card = (out / "README.md").read_text()
    assert "## Sanitation-worker posture sweep" in card and "| squatting |" in card
    assert manifest.recipe["evaluation"]["loose_affinity"]["postprocess"]["affinity_threshold"] == 0.5
    assert manifest.postprocess == {"affinity_threshold": 0.5}
    ensemble = Ensemble.from_manifest(out / "ensemble.json")
    objects = ensemble(np.zeros((384, 640, 3), np.uint8))
    ensemble.close()
    assert objects.members == 2

    # A rerun with the same recipe reuses the cached training set and members.
    capsys.readouterr()
    assert main(args + ["--test-frames", "0"]) == 0
    log = capsys.readouterr().out
    assert "training set from cache" in log and "seed 0: reusing" in log and "seed 1: reusing" in log


def test_exported_graph_matches_the_torch_model(tmp_path):
    from sotif.training.tiny_detector import TinyDetector, UltralyticsHead

    torch.manual_seed(0)
    recipe = Recipe(widths=(4, 8, 8, 8, 8), neck=8)
    model = TinyDetector(11, recipe.widths, recipe.neck).eval()
    path = export_onnx(model, tmp_path / "m.onnx", recipe, seed=3)
    x = torch.rand(1, 3, recipe.height, recipe.width)
    with torch.no_grad():
        expected = UltralyticsHead(model, recipe.height, recipe.width)(x).numpy()
    det = OnnxDetector(path)
    got = det.session.run(None, {det.input_name: x.numpy()})[0]
    assert got.shape == (1, 15, (recipe.height // 8) * (recipe.width // 8))
    np.testing.assert_allclose(got, expected, rtol=1e-4, atol=1e-3)
    meta = det.session.get_modelmeta().custom_metadata_map
    assert meta["names"].startswith("{0: 'car', 1: 'bus'") and json.loads(meta["imgsz"]) == [192, 320]


def test_centre_sampling_gives_every_object_a_cell_and_the_smaller_one_wins():
    """The person in front of the car's centre owns the shared cells; the car still gets one."""
    centres = cell_grid(64, 64)
    boxes = np.array([[0.0, 0.0, 64.0, 64.0], [20.0, 20.0, 44.0, 44.0], [50.0, 2.0, 52.0, 4.0]])
    cls, box = assign_cells(boxes, np.array([0, 6, 10]), centres, radius=1.5)
    assert set(cls.tolist()) == {-1, 0, 6, 10}
    # The person (24 px) owns the centre cells it shares with the car.
    centre_cells = np.flatnonzero((np.abs(centres - 32) <= 12).all(axis=1))
    assert (cls[centre_cells] == 6).all()
    assert (cls == 0).sum() == 1
    # The 2 px cone has no cell centre inside it, yet owns the cell it lies in.
    assert (cls == 10).sum() == 1
    np.testing.assert_array_equal(box[cls == 10][0], boxes[2])

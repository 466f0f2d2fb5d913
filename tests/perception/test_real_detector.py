"""FastestDet (a real COCO detector) on real PeSOTIF keyframes, through the ONNX backend."""

from pathlib import Path

import numpy as np

from sotif.data.sources import read_image
from sotif.perception.classmap import resolve_target_classes
from sotif.perception.ensemble import Ensemble, PostprocessConfig
from sotif.quantify.nms import box_iou

CHOSEN = ["Environment/Snow/Natural/8.jpg", "Environment/Rain/Natural/6.jpg",
          "Environment/Snow/Natural/6.jpg", "Environment/Particulate/Handcraft/5.jpg"]
CAR, PERSON = 0, 6


def large_labelled(label_path: Path, width: int, height: int):
    out = []
    for line in label_path.read_text().splitlines():
        c, cx, cy, w, h = line.split()[:5]
        c, cx, cy, w, h = int(c), float(cx) * width, float(cy) * height, float(w) * width, float(h) * height
        if c in (CAR, PERSON) and w * h >= 0.01 * width * height:
            out.append((c, [cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2]))
    return out


def test_fastestdet_finds_labelled_cars_and_persons(shared_dir):
    root = shared_dir / "data" / "pesotif-samples"
    ensemble = Ensemble.from_paths([shared_dir / "models" / "fastestdet.onnx"],
                                   class_names=resolve_target_classes("pesotif"),
                                   config=PostprocessConfig(conf_threshold=0.3))
    assert ensemble.members[0].class_names[2] == "car"   # names came from coco.names beside the model
    for rel in CHOSEN:
        image = read_image(root / "images" / rel)
        objects = ensemble(image)
        truth = large_labelled((root / "labels" / rel).with_suffix(".txt"), image.shape[1], image.shape[0])
        assert truth, rel
        hits = sum(
            1 for c, box in truth
            if (objects.labels == c).any() and box_iou(np.array([box]), objects.boxes[objects.labels == c]).max() >= 0.5
        )
        assert hits > len(truth) / 2, f"{rel}: {hits}/{len(truth)} labelled large cars/persons found"

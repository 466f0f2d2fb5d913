import numpy as np
import pytest
from onnx_models import constant_head_model, ultralytics_head

from sotif.quantify.types import PESOTIF_CLASSES

NAMES = "{" + ", ".join(f"{i}: '{n}'" for i, n in enumerate(PESOTIF_CLASSES)) + "}"


@pytest.fixture(scope="session")
def person_model(tmp_path_factory):
    """A 320x192 "detector" that always sees one person-like box ~45 m ahead, a little right of centre
    (far enough that the scene alone never raises the risk)."""
    probs = np.full((1, 11), 0.02)
    probs[0, 6] = 0.85
    probs[0, 10] = 0.3
    head = ultralytics_head(np.array([[168.0, 90.5, 6.0, 13.0]]), probs)
    return constant_head_model(tmp_path_factory.mktemp("models") / "person.onnx", head, imgsz=(192, 320),
                               metadata={"names": NAMES, "preprocess": "resize"})

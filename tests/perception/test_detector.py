"""The Detector protocol (anything with a name, class names, an input spec and candidates is a member)
and the ensemble's lifetime: a context manager that closes its pool and the sessions it opened."""

import numpy as np
import pytest
from onnx_models import constant_head_model, ultralytics_head

from sotif.perception.backends.onnx import OnnxDetector
from sotif.perception.detector import Detector, InputSpec
from sotif.perception.ensemble import Ensemble
from sotif.quantify.types import MemberDetections

IMAGE = np.zeros((64, 64, 3), np.uint8)


class FixedDetector(Detector):
    """No model at all: one fixed box, in input pixels of a 32 px square input."""

    def __init__(self, name: str, probs):
        self.name = name
        self.class_names = ("car", "person")
        self.spec = InputSpec(32, 32, "resize", "rgb")
        self.probs = np.array([probs])

    def candidates(self, tensor, transform, member=0, name=None, min_score=0.0):
        assert tensor.shape == (1, 3, 32, 32)
        boxes = transform.to_original(np.array([[8.0, 8.0, 24.0, 16.0]]))
        return MemberDetections(boxes, self.probs, member, name or self.name)


@pytest.fixture
def model(tmp_path):
    head = ultralytics_head(np.array([[32.0, 32.0, 20.0, 10.0]]), np.array([[0.1, 0.9]]))
    return constant_head_model(tmp_path / "u.onnx", head, metadata={"names": "{0: 'car', 1: 'person'}"})


def test_any_detector_is_a_member():
    one, two = FixedDetector("a", [0.2, 0.7]), FixedDetector("b", [0.1, 0.8])
    assert isinstance(one, Detector)
    np.testing.assert_allclose(one(IMAGE).boxes, [[16, 16, 48, 32]])      # __call__ comes with the protocol
    with Ensemble([one, two]) as ensemble:
        objects = ensemble(IMAGE)
    assert objects.detected.tolist() == [2] and objects.class_names == ("car", "person")
    np.testing.assert_allclose(objects.probs, [[0.15, 0.75]])
    assert ensemble.member_names == ["a", "b"]


def test_a_member_that_is_not_a_detector_is_refused():
    class NoCandidates:
        name, class_names, spec = "x", ("car",), InputSpec(32, 32, "resize", "rgb")

    with pytest.raises(TypeError, match="not a Detector"):
        Ensemble([FixedDetector("a", [0.2, 0.7]), NoCandidates()])


def test_leaving_the_ensemble_closes_what_it_opened_once(model):
    with Ensemble.from_paths([model, model]) as ensemble:
        detector = ensemble.members[0]
        assert ensemble.members[1] is detector and ensemble(IMAGE).detected.tolist() == [2]
    assert detector.session is None
    ensemble.close()                                          # idempotent
    with pytest.raises(RuntimeError):
        ensemble(IMAGE)                                       # the pool is shut down
    with pytest.raises(RuntimeError, match="closed"):
        detector(IMAGE)


def test_members_passed_in_stay_open(model):
    detector = OnnxDetector(model)
    with Ensemble([detector]) as ensemble:
        ensemble(IMAGE)
    assert detector.session is not None and len(detector(IMAGE)) == 1


def test_a_view_with_other_members_shares_the_pool_and_closes_nothing(model):
    with Ensemble.from_paths([model, model]) as ensemble:
        view = ensemble.with_members([ensemble.members[0], FixedDetector("fixed", [0.1, 0.9])])
        assert view.member_names == ensemble.member_names and view.members[0] is ensemble.members[0]
        assert ensemble.members[1] is ensemble.members[0]                  # the ensemble is unchanged
        view.close()
        assert view(IMAGE).detected.tolist() == [1, 1] and ensemble(IMAGE).detected.tolist() == [2]
        with pytest.raises(ValueError, match="other classes"):
            ensemble.with_members([ensemble.members[0], _ThreeClasses()])
        with pytest.raises(ValueError, match="1 members in place of 2"):
            ensemble.with_members([ensemble.members[0]])


class _ThreeClasses(FixedDetector):
    def __init__(self):
        super().__init__("three", [0.1, 0.2, 0.3])
        self.class_names = ("car", "person", "cone")

"""How many members run at once, and what a stuck member may not take from the frames after it."""
import threading
import time

import numpy as np
import pytest
from onnx_models import constant_head_model, ultralytics_head

from sotif.perception.detector import Detector, TwoPhaseDetector, preprocess
from sotif.perception.ensemble import Ensemble

FRAME = np.zeros((64, 64, 3), np.uint8)


@pytest.fixture
def model(tmp_path):
    return constant_head_model(tmp_path / "m.onnx", ultralytics_head(np.array([[32.0, 32.0, 20.0, 10.0]]),
                                                                     np.array([[0.1, 0.9]])))


class Watched(Detector):
    """A member that notes how many members are inside ``candidates`` at once, optionally
    waiting for ``release`` first (a stuck member)."""

    def __init__(self, inner, meter, release: threading.Event | None = None):
        self.spec, self.class_names, self.name = inner.spec, inner.class_names, inner.name
        self.inner, self.meter, self.release, self.calls = inner, meter, release, 0

    def candidates(self, *args):
        self.calls += 1
        with self.meter["lock"]:
            self.meter["now"] += 1
            self.meter["most"] = max(self.meter["most"], self.meter["now"])
        try:
            if self.release is not None:
                self.release.wait(10)
            time.sleep(0.02)   # long enough for the others to start, were they allowed to
            return self.inner.candidates(*args)
        finally:
            with self.meter["lock"]:
                self.meter["now"] -= 1


def _meter():
    return {"lock": threading.Lock(), "now": 0, "most": 0}


@pytest.mark.parametrize("concurrency", [1, 2, 3])
def test_at_most_the_concurrency_runs_at_once(model, concurrency):
    with Ensemble.from_paths([model] * 5, concurrency=concurrency) as ensemble:
        meter = _meter()
        view = ensemble.with_members([Watched(m, meter) for m in ensemble.members])
        dets = view.member_candidates(FRAME)
    assert [len(d) for d in dets] == [1] * 5
    assert meter["most"] == concurrency


def test_with_pool_sets_how_many_run_at_once(model):
    with Ensemble.from_paths([model] * 4, concurrency=4) as ensemble, ensemble.with_pool(1) as one:
        meter = _meter()
        one.with_members([Watched(m, meter) for m in one.members]).member_candidates(FRAME)
    assert meter["most"] == 1


def test_a_stuck_member_gives_its_slot_back_at_the_deadline(model):
    """One slot, and member 0 stuck in the first frame: the frame gives up on it at its deadline,
    and the next frame's members all run, though the stuck one still holds its thread."""
    release = threading.Event()
    with Ensemble.from_paths([model] * 3, concurrency=1) as ensemble:
        meter = _meter()
        stuck = ensemble.with_members([Watched(ensemble.members[0], meter, release),
                                       *[Watched(m, meter) for m in ensemble.members[1:]]])
        try:
            dets, faults = stuck.tolerant_member_candidates(FRAME, deadline_s=0.3)
            # Members 1 and 2 waited for the slot behind the stuck one: past the deadline too.
            assert [f.kind for f in faults] == ["deadline"] * 3
            fine = ensemble.with_members([Watched(m, _meter()) for m in ensemble.members])
            start = time.perf_counter()
            dets, faults = fine.tolerant_member_candidates(FRAME, deadline_s=5.0)
            assert faults == [] and [len(d) for d in dets] == [1, 1, 1]
            assert time.perf_counter() - start < 5.0
            # Members given up on before they started never run once the stuck one ends.
            release.set()
            time.sleep(0.2)
            assert [m.calls for m in stuck.members] == [1, 0, 0]
        finally:
            release.set()


def test_by_default_every_member_runs_at_once(model):
    with Ensemble.from_paths([model] * 4) as ensemble:
        meter = _meter()
        ensemble.with_members([Watched(m, meter) for m in ensemble.members]).member_candidates(FRAME)
    assert meter["most"] == 4


def test_the_fingerprint_does_not_depend_on_the_concurrency(model):
    with Ensemble.from_paths([model] * 3, concurrency=1) as one, Ensemble.from_paths([model] * 3,
                                                                                   concurrency=3) as three:
        assert one.fingerprint() == three.fingerprint()


class Phases(TwoPhaseDetector):
    """A two-phase member that notes the thread each phase runs on."""

    def __init__(self, inner, threads: dict):
        self.spec, self.class_names, self.name = inner.spec, inner.class_names, inner.name
        self.inner, self.threads = inner, threads

    def candidates(self, *args):
        raise AssertionError("a two-phase member is run in its two phases")

    def infer(self, tensor):
        self.threads.setdefault("infer", set()).add(threading.get_ident())
        return self.inner.infer(tensor)

    def decode(self, *args):
        self.threads.setdefault("decode", set()).add(threading.get_ident())
        return self.inner.decode(*args)


def test_a_two_phase_member_infers_on_the_pool_and_is_decoded_by_the_collecting_thread(model):
    with Ensemble.from_paths([model] * 3) as ensemble:
        threads: dict = {}
        view = ensemble.with_members([Phases(m, threads) for m in ensemble.members])
        dets, faults = view.tolerant_member_candidates(FRAME, deadline_s=5.0)
        whole = [m.candidates(*preprocess(FRAME, m.spec), t, n, 0.25)
                 for t, (m, n) in enumerate(zip(ensemble.members, ensemble.member_names))]
    assert not faults and threads["decode"] == {threading.get_ident()}
    assert threading.get_ident() not in threads["infer"]
    for got, expected in zip(dets, whole):
        np.testing.assert_array_equal(got.boxes, expected.boxes)
        np.testing.assert_array_equal(got.probs, expected.probs)
        assert (got.member, got.name) == (expected.member, expected.name)

import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from hypothesis.extra.numpy import arrays

import sotif


def binary_entropy(p):
    return -(p * math.log(p) + (1 - p) * math.log(1 - p))


def test_entropy_of_known_vectors():
    # Worked by hand: [0.9, 0.1, 0.5] -> 2·H(0.9) + ln 2 = 2·0.325083 + 0.693147.
    assert sotif.sotif_entropy(np.array([0.9, 0.1, 0.5])) == pytest.approx(1.343314, abs=1e-6)
    assert sotif.sotif_entropy(np.array([0.8])) == pytest.approx(0.500402, abs=1e-6)
    assert sotif.sotif_entropy(np.array([0.9, 0.1, 0.5])) == pytest.approx(
        2 * binary_entropy(0.9) + math.log(2))


def test_entropy_extremes():
    assert sotif.sotif_entropy(np.zeros(11)) == pytest.approx(0.0, abs=1e-9)
    assert sotif.sotif_entropy(np.eye(11)[3]) == pytest.approx(0.0, abs=1e-9)
    assert sotif.sotif_entropy(np.full(11, 0.5)) == pytest.approx(11 * math.log(2))


def test_entropy_works_on_batches():
    probs = np.random.default_rng(0).random((4, 3, 11))
    out = sotif.sotif_entropy(probs)
    assert out.shape == (4, 3)
    assert out[2, 1] == pytest.approx(sotif.sotif_entropy(probs[2, 1]))


@settings(max_examples=200, deadline=None)
@given(arrays(np.float64, st.integers(1, 20), elements=st.floats(0.0, 1.0)))
def test_entropy_bounds(p):
    e = sotif.sotif_entropy(p)
    assert 0.0 <= e <= p.size * math.log(2) + 1e-9


def test_penalty_by_hand():
    # E* = 1.0 · (1 + 0.1 · (5 - 3)) = 1.2
    assert sotif.penalized_entropy(1.0, 3, 5) == pytest.approx(1.2)
    assert sotif.penalized_entropy(1.0, 5, 5) == pytest.approx(1.0)
    assert sotif.penalized_entropy(2.0, 1, 5, penalty=0.25) == pytest.approx(4.0)
    np.testing.assert_allclose(sotif.penalized_entropy(np.array([1.0, 2.0]), np.array([5, 4]), 5), [1.0, 2.2])
    with pytest.raises(ValueError):
        sotif.penalized_entropy(1.0, 6, 5)


def test_level_boundaries_exactly_at_thresholds():
    assert sotif.uncertainty_level(1.2) == 1
    assert sotif.uncertainty_level(1.6) == 2
    assert sotif.uncertainty_level(np.nextafter(1.2, 0)) == 0
    assert sotif.uncertainty_level(np.nextafter(1.6, 0)) == 1
    assert sotif.uncertainty_level(0.0) == 0
    np.testing.assert_array_equal(sotif.uncertainty_level(np.array([0.5, 1.2, 1.59, 1.6, 7.0])), [0, 1, 1, 2, 2])
    assert sotif.uncertainty_level(1.0, thresholds=(0.5, 0.9)) == 2
    with pytest.raises(ValueError):
        sotif.uncertainty_level(1.0, thresholds=(1.6, 1.2))

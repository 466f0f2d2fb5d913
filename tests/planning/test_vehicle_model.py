import numpy as np
import pytest

from sotif.errors import InputError
from sotif.planning.vehicle import IR, IU, IY, EgoState, VehicleModel, VehicleParams, VehiclePlant

CRUISE = np.array([15.0, 0, 0, 0, 0, 0])


def _manoeuvre(k: int) -> np.ndarray:
    """An evasive-size input: ±500 N and a ±0.03 rad steering sine over one second."""
    return np.array([500 * np.sin(3 * k * 0.033), 0.03 * np.sin(2 * np.pi * k * 0.033)])


def test_discrete_model_and_eq19_stay_close_to_the_plant_over_one_second():
    model, plant = VehicleModel(), VehiclePlant()
    a, b, c_d, c = model.linearize(CRUISE, [0.0, 0.0])
    x_plant, x_disc, x_lin = CRUISE.copy(), CRUISE.copy(), CRUISE.copy()
    moved = 0.0
    for k in range(31):
        u = _manoeuvre(k)
        x_plant = plant.step(x_plant, u)
        x_disc = np.asarray(model.discrete(x_disc, u)).ravel()
        x_lin = a @ x_lin + b @ u + c
        moved = max(moved, abs(x_plant[IY]))
        # Heun per Δt against RK4 sub-steps: sub-millimetre, sub-mm/s.
        assert abs(x_disc[IY] - x_plant[IY]) < 1e-3
        assert np.abs(x_disc[:3] - x_plant[:3]).max() < 5e-3
        # Eq 19 frozen at straight driving: within a centimetre while the car moves ~0.25 m sideways.
        assert abs(x_lin[IY] - x_plant[IY]) < 1e-2
        assert np.abs(c_d @ x_lin - c_d @ x_plant).max() < 1e-2
    assert moved > 0.2  # the manoeuvre really moved the vehicle


def test_linearisation_matches_finite_differences():
    model = VehicleModel()
    x = np.array([14.0, 0.2, 0.05, 0.03, 10.0, 0.5])
    u = np.array([300.0, 0.02])
    a, b, _, c = model.linearize(x, u)
    f = lambda xx, uu: np.asarray(model.discrete(xx, uu)).ravel()  # noqa: E731
    h = 1e-6
    for j in range(6):
        e = np.zeros(6)
        e[j] = h
        np.testing.assert_allclose((f(x + e, u) - f(x - e, u)) / (2 * h), a[:, j], atol=1e-6)
    np.testing.assert_allclose(a @ x + b @ u + c, f(x, u), atol=1e-9)


def test_lateral_force_convention_gives_the_stable_understeer_response():
    # Eq 15 as printed diverges with positive cornering stiffness; the standard convention must
    # settle at the textbook steady-state yaw rate u·δ / (L + K u²).
    p = VehicleParams()
    plant = VehiclePlant(p)
    x = CRUISE.copy()
    for _ in range(200):
        x = plant.step(x, [0.0, 0.02])
    wheelbase = p.lf + p.lr
    understeer = p.mass / wheelbase * (p.lr / p.c_front - p.lf / p.c_rear)
    assert x[IR] == pytest.approx(15.0 * 0.02 / (wheelbase + understeer * 15.0 ** 2), rel=1e-3)


def test_braking_to_a_stop_never_rolls_backwards():
    plant = VehiclePlant()
    x = np.array([2.0, 0, 0, 0, 0, 0])
    for _ in range(100):
        x = plant.step(x, [-8000.0, 0.0])
        assert x[IU] >= 0.0 and np.isfinite(x).all()
    assert x[IU] == 0.0


def test_bad_parameters_and_states_are_input_errors():
    with pytest.raises(InputError):
        VehicleParams(mass=-1.0)
    with pytest.raises(InputError):
        VehicleModel(dt=0.0)
    with pytest.raises(InputError):
        EgoState.from_array([1.0, 2.0])
    assert EgoState.from_array(CRUISE).as_array().tolist() == CRUISE.tolist()

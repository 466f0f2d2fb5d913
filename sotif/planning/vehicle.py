"""The 3-DOF vehicle model (eqs 14-18), its discretisation and linearisation (eq 19), and the plant.

One symbolic CasADi expression of the continuous dynamics serves everything: the plant integrates
it with RK4 sub-steps, the MPC predicts with one Heun (2nd-order Runge-Kutta) step per Δt and
differentiates that map. Heun rather than RK4 for the controller halves the cost of the MPC's
derivatives; over 1 s of an evasive manoeuvre it stays within a millimetre of the plant.

State ``x = [u, v, r, φ, X, Y]`` (longitudinal and lateral velocity in the body frame, yaw rate,
heading, global position; Y to the left), input ``[F_xT, δ_f]`` (total longitudinal tyre force,
front steering angle), output ``y = [Y, u]``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import casadi as ca
import numpy as np

from sotif.errors import InputError

STATE_NAMES = ("u", "v", "r", "phi", "X", "Y")
INPUT_NAMES = ("F_xT", "delta_f")
NX, NU = len(STATE_NAMES), len(INPUT_NAMES)
IU, IV, IR, IPHI, IX, IY = range(NX)
# Output y = C_d x picks [Y, u] (eq 19).
OUTPUT_INDEX = (IY, IU)


@dataclass(frozen=True)
class VehicleParams:
    """Table II's vehicle, plus the body size used for clearance and collision checks."""

    mass: float = 1860.0              # m, kg
    yaw_inertia: float = 3438.5       # I_z, kg m^2
    lf: float = 1.18                  # CG to front axle, m
    lr: float = 1.77                  # CG to rear axle, m
    c_front: float = 90000.0          # C_αf, N/rad
    c_rear: float = 90000.0           # C_αr, N/rad
    length: float = 4.7               # body length, centred on the CG, m
    width: float = 1.85               # body width, m
    # The slip angles divide by u; below this speed the tyre model uses it instead, so that the
    # lateral dynamics stay finite (and integrable) while the vehicle brakes to a stop.
    min_tyre_speed: float = 2.0       # m/s

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if not (math.isfinite(value) and value > 0):
                raise InputError(f"vehicle parameter {f.name} must be a positive number, got {value!r}")

    def corner_ys(self, state) -> list[float]:
        """Y of the body's four corners at ``state`` (rear right, rear left, front right, front left)."""
        c, s = math.cos(state[IPHI]), math.sin(state[IPHI])
        return [state[IY] + a * s + b * c for a in (-self.length / 2, self.length / 2)
                for b in (-self.width / 2, self.width / 2)]


def continuous_dynamics(x, u, params: VehicleParams):
    """Eqs 14-18 with the standard lateral-force convention (see docs/fidelity.md, Planning).

    m(u̇ - v r) = F_xT (14); m(v̇ + u r) = F_yf + F_yr with F_yf = C_αf(δ_f - (v + l_f r)/u) and
    F_yr = C_αr(-(v - l_r r)/u) (15); I_z ṙ = l_f F_yf - l_r F_yr (16); φ̇ = r;
    Ẋ = u cos φ - v sin φ (17); Ẏ = u sin φ + v cos φ (18). Works on CasADi symbols.
    """
    lon, lat, yaw, phi = x[IU], x[IV], x[IR], x[IPHI]
    force, steer = u[0], u[1]
    p = params
    tyre_speed = ca.fmax(lon, p.min_tyre_speed)
    f_front = p.c_front * (steer - (lat + p.lf * yaw) / tyre_speed)
    f_rear = p.c_rear * (-(lat - p.lr * yaw) / tyre_speed)
    return ca.vertcat(
        lat * yaw + force / p.mass,
        -lon * yaw + (f_front + f_rear) / p.mass,
        (p.lf * f_front - p.lr * f_rear) / p.yaw_inertia,
        yaw,
        lon * ca.cos(phi) - lat * ca.sin(phi),
        lon * ca.sin(phi) + lat * ca.cos(phi),
    )


def heun_step(x, u, h: float, params: VehicleParams):
    """One Heun (explicit trapezoidal) step of length ``h``, input held: the controller's map."""
    k1 = continuous_dynamics(x, u, params)
    k2 = continuous_dynamics(x + h * k1, u, params)
    return x + h / 2 * (k1 + k2)


def rk4_step(x, u, h: float, params: VehicleParams):
    """One classical Runge-Kutta step of length ``h``, input held: the plant's integrator."""
    k1 = continuous_dynamics(x, u, params)
    k2 = continuous_dynamics(x + h / 2 * k1, u, params)
    k3 = continuous_dynamics(x + h / 2 * k2, u, params)
    k4 = continuous_dynamics(x + h * k3, u, params)
    return x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)


class VehicleModel:
    """The controller's model: eqs 14-18 discretised with one Heun step of Δt, and eq 19.

    ``discrete`` is the CasADi function ``x(k+1) = f_d(x(k), u(k))``; the MPC composes it over the
    horizon. ``linearize`` gives eq 19's ``A_d, B_d, C_d`` (and the affine remainder) at any point,
    as the Jacobians of that same map, so the Gauss-Newton solver's per-stage linearisation and
    this function can never disagree.
    """

    def __init__(self, params: VehicleParams | None = None, dt: float = 0.033):
        if not (math.isfinite(dt) and dt > 0):
            raise InputError(f"time step must be positive, got {dt!r}")
        self.params = params or VehicleParams()
        self.dt = float(dt)
        x = ca.SX.sym("x", NX)
        u = ca.SX.sym("u", NU)
        xn = heun_step(x, u, self.dt, self.params)
        self.discrete = ca.Function("f_d", [x, u], [xn])
        self._jacobians = ca.Function("f_d_jac", [x, u], [xn, ca.jacobian(xn, x), ca.jacobian(xn, u)])
        self.C_d = np.zeros((len(OUTPUT_INDEX), NX))
        for row, col in enumerate(OUTPUT_INDEX):
            self.C_d[row, col] = 1.0

    def linearize(self, x_op, u_op) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Eq 19 at ``(x_op, u_op)``: ``x(k+1) ≈ A_d x(k) + B_d u(k) + c``, ``y = C_d x``.

        Returns ``(A_d, B_d, C_d, c)``; ``c`` makes the model exact at the operating point.
        """
        x_op = np.asarray(x_op, dtype=float)
        u_op = np.asarray(u_op, dtype=float)
        xn, a, b = (np.asarray(m) for m in self._jacobians(x_op, u_op))
        c = xn.ravel() - a @ x_op - b @ u_op
        return a, b, self.C_d.copy(), c


class VehiclePlant:
    """The simulated vehicle: eqs 14-18 integrated with RK4 sub-steps of at most ``max_substep``.

    Kept apart from the controller's model so that the MPC is tested against a finer integration
    than it predicts with. The vehicle cannot roll backwards: braking at standstill holds it.
    """

    def __init__(self, params: VehicleParams | None = None, dt: float = 0.033, max_substep: float = 0.01):
        if not (math.isfinite(dt) and dt > 0):
            raise InputError(f"time step must be positive, got {dt!r}")
        self.params = params or VehicleParams()
        self.dt = float(dt)
        self.substeps = max(1, math.ceil(self.dt / max_substep - 1e-9))
        x = ca.SX.sym("x", NX)
        u = ca.SX.sym("u", NU)
        xn = x
        for _ in range(self.substeps):
            xn = rk4_step(xn, u, self.dt / self.substeps, self.params)
        self._step = ca.Function("plant", [x, u], [xn])

    def step(self, state, command) -> np.ndarray:
        """The state one Δt later under ``command = [F_xT, δ_f]`` held over the step."""
        state = np.asarray(state, dtype=float)
        nxt = np.asarray(self._step(state, np.asarray(command, dtype=float))).ravel()
        if nxt[IU] < 0.0:
            nxt[IU] = 0.0
        return nxt


@dataclass(frozen=True)
class EgoState:
    """The ego vehicle's state in named form (``as_array`` gives the model's ordering)."""

    u: float
    v: float = 0.0
    r: float = 0.0
    phi: float = 0.0
    X: float = 0.0
    Y: float = 0.0

    def as_array(self) -> np.ndarray:
        return np.array([self.u, self.v, self.r, self.phi, self.X, self.Y], dtype=float)

    @classmethod
    def from_array(cls, x) -> EgoState:
        x = np.asarray(x, dtype=float).ravel()
        if x.shape != (NX,):
            raise InputError(f"ego state must have {NX} entries {STATE_NAMES}, got shape {x.shape}")
        return cls(*(float(v) for v in x))

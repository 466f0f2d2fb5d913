"""Eq 20 as a least-squares optimal control problem, and the two solvers behind one interface.

Every cost term of eq 20 is written as a residual whose square is that term: lateral-position and
speed tracking (‖Δy‖²_Q), the potential field (√PF, whose square is eq 13 exactly), input and
input-rate costs (‖u‖²_R, ‖Δu‖²_S), and an optional heading term. The problem is condensed (single
shooting): the only unknowns are the N_c inputs, held after N_c, and the states follow from the
controller's model, one Heun step per Δt (:class:`sotif.planning.vehicle.VehicleModel`; the
simulated plant integrates with RK4). Bounds on u and Δu are linear in the unknowns.

Alongside eq 20, PUADM's plan is held by soft inequality constraints ``h(z) ≥ 0`` (see
:meth:`MPCProblem.constraint_slices`): per object and stage either the lateral clearance d_req
(body to body, while the ego overlaps the object along the road: pass it on the left) or a stop
point (the ego front, plus its braking distance, stays a gap behind the object), and per stage the
corridor (the ego body between the road's right edge and the left edge, or the ego lane's left
line when the adjacent lane is occupied). Each row is softened by its own slack ``s_j ≥ 0``,
``h_j + s_j ≥ 0``, at the cost ``w·s_j²``; the optimal slack is ``max(0, -h_j)``, so the slacks
are eliminated and each row enters the least-squares cost as the residual ``√w·min(h_j, 0)``: the
same problem, always feasible, and in the form both solvers already take (docs/fidelity.md,
Planning). A row switched off (the baseline, an object not overlapping at that stage) is the
constant 1.

- :class:`ReferenceSolver` hands the problem to IPOPT (exact Hessian) and solves it to convergence.
- :class:`RealtimeSolver` takes a Gauss-Newton step per call (real-time iteration; a few where the
  plan changes fast): the residual Jacobian, from CasADi's automatic differentiation through the
  rollout (compiled to machine code where a C compiler is found: :mod:`sotif.planning.codegen`),
  turns the problem into a convex QP in the input correction, solved by DAQP. Since every
  term is a squared residual the Gauss-Newton Hessian ``JᵀJ`` is positive definite and the QP is
  exact up to the linearisation.

Unknowns are scaled (kN, centiradians) so that both solvers see a well-conditioned problem.
"""

from __future__ import annotations

import functools
import hashlib
import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field, fields as dataclass_fields, replace
from pathlib import Path
from typing import Protocol

import casadi as ca
import numpy as np

from sotif.errors import InputError
from sotif.planning import codegen
from sotif.planning.field import (
    FieldConfig,
    Road,
    field_amplitude,
    field_size,
    object_field_root,
    predicted_position,
    road_field_roots,
)
from sotif.planning.objects import PlanningObject
from sotif.planning.vehicle import IPHI, IU, IX, IY, NU, NX, VehicleModel, VehicleParams

# Per-object parameter row: position, heading (eq 7), speed, field size, √amplitude, course (the
# direction of motion), then the constraint: lateral clearance from the object's centre to the ego
# body's side (its half width + d_req), whether to pass it (1) or stop before it (1), the stop point
# (the X the ego front must stay behind), and then one overlap weight per stage.
OBJECT_ROW = ("x", "y", "heading", "speed", "length", "width", "sqrt_amplitude", "course",
              "clearance", "passing", "stopping", "stop_x")
# After x0 and u_prev: these, then the reference speed at each stage, the corridor's left bound at
# each stage, then the object rows. The stop rows' braking distance u²/2a uses ``brake_decel``
# (m/s²): the service or the emergency brake.
_HEADER = ("y_ref", "right_edge", "left_edge", "corridor_right", "brake_decel")
_INPUT_SCALE = np.array([1000.0, 0.01])  # N, rad per unit of the scaled unknowns
_FREE = 1e3                               # a corridor bound that never binds, m
_HEADING_EPS = 0.005                      # rad: |sin φ| ≈ √(sin²φ + ε²) keeps the corner smooth


@dataclass(frozen=True)
class ObjectConstraint:
    """What PUADM holds about one object: pass it on the left at ``clearance`` m (from its centre
    to the ego body's side), weighting each stage's row by ``overlap`` (1 while the bodies overlap
    along the road, fading to 0 beyond), or stop with the ego front behind ``stop_x`` (``stop``)."""

    clearance: float
    overlap: tuple[float, ...] = ()
    stop: bool = False
    stop_x: float = 0.0


@dataclass(frozen=True)
class MPCConfig:
    """Horizons, eq 20's weights (Q, R, S, in SI units), and the actuator bounds."""

    horizon: int = 30                 # N_p
    control_horizon: int = 10         # N_c; inputs are held after it
    q_lateral: float = 1.0            # Q on Y - Y_ref, 1/m²
    q_speed: float = 1.0              # Q on u - u_ref, 1/(m/s)²
    q_heading: float = 20.0           # on φ, 1/rad² (0 = no heading term): damps the return
    r_force: float = 1e-8             # R on F_xT, 1/N²
    r_steer: float = 10.0             # R on δ_f, 1/rad²
    s_force: float = 1e-7             # S on ΔF_xT per step, 1/N²
    s_steer: float = 2000.0           # S on Δδ_f per step, 1/rad²
    force_min: float = -9000.0        # N
    force_max: float = 4000.0         # N
    steer_max: float = 0.3            # |δ_f|, rad
    force_rate: float = 600.0         # |ΔF_xT| per step, N
    # The emergency brake (PUADM only, for a stop the service brake above can no longer make):
    # 8 m/s² (μ ≥ 0.82, dry asphalt), built up at this rate (full force in 0.25 s). docs/fidelity.md.
    emergency_force_min: float = -14880.0   # N
    emergency_force_rate: float = 2000.0    # |ΔF_xT| per step while braking harder, N
    steer_rate: float = 0.012         # |Δδ_f| per step, rad
    max_objects: int = 8              # objects beyond this many (the farthest) are dropped
    clearance_weight: float = 1e5     # w on each soft constraint's squared slack, 1/m²
    corridor_priority: float = 100.0  # the corridor rows' weight is this times w
    clearance_smoothing: float = 0.02 # τ, the width over which the slack's max(·, 0) is smoothed, m
    stop_decel: float = 4.0           # the reference speed's deceleration to a stop point, m/s²
    stop_gap: float = 1.0             # ego front to the object's body at the stop point, m
    overlap_pad: float = 1.0          # beyond the overlap along the road, the rows fade out over this, m
    clearance_lead_s: float = 1.5     # the rows hold d_req from this far ahead (at the ego's speed) of the overlap, s
    occupancy_horizon_s: float = 5.0  # the adjacent lane is occupied if it is at any time this far ahead, s
    release_margin_m: float = 0.3     # an object PUADM stops for is passed again only with this room, m

    def __post_init__(self) -> None:
        if not (isinstance(self.horizon, int) and self.horizon >= 1):
            raise InputError(f"prediction horizon N_p must be a positive integer, got {self.horizon!r}")
        if not (isinstance(self.control_horizon, int) and 1 <= self.control_horizon <= self.horizon):
            raise InputError(f"control horizon N_c must be an integer in [1, N_p], got {self.control_horizon!r}")
        for name in ("q_lateral", "q_speed", "q_heading", "r_force", "r_steer", "s_force", "s_steer"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise InputError(f"MPC weight {name} must be >= 0, got {value!r}")
        if not (self.force_min < 0 < self.force_max):
            raise InputError("force bounds must satisfy force_min < 0 < force_max")
        if not (math.isfinite(self.emergency_force_min) and self.emergency_force_min <= self.force_min):
            raise InputError(f"emergency_force_min must be <= force_min ({self.force_min} N), "
                             f"got {self.emergency_force_min!r}")
        if not (math.isfinite(self.emergency_force_rate) and self.emergency_force_rate >= self.force_rate):
            raise InputError(f"emergency_force_rate must be >= force_rate ({self.force_rate} N), "
                             f"got {self.emergency_force_rate!r}")
        for name in ("steer_max", "force_rate", "steer_rate"):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) > 0):
                raise InputError(f"MPC bound {name} must be > 0")
        if not (isinstance(self.max_objects, int) and self.max_objects >= 0):
            raise InputError(f"max_objects must be a non-negative integer, got {self.max_objects!r}")
        # A zero weight or deceleration would switch the clearance and the stop off.
        for name in ("clearance_weight", "corridor_priority", "clearance_smoothing", "stop_decel", "overlap_pad"):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) > 0):
                raise InputError(f"MPC parameter {name} must be > 0, got {getattr(self, name)!r}")
        for name in ("stop_gap", "clearance_lead_s", "occupancy_horizon_s", "release_margin_m"):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) >= 0):
                raise InputError(f"MPC parameter {name} must be >= 0, got {getattr(self, name)!r}")


def softplus(x, width: float):
    """``width·ln(1 + e^(x/width))``: max(x, 0) smoothed over ``width`` (at most width·ln 2 above
    it, at x = 0), written so that it cannot overflow. Works on CasADi symbols."""
    scaled = x / width
    return width * (ca.fmax(scaled, 0) + ca.log1p(ca.exp(-ca.fabs(scaled))))


class _Evaluator:
    """A CasADi function evaluated into preallocated numpy buffers.

    Converting CasADi matrices to numpy costs more than evaluating this problem's derivatives, so
    arguments and (dense) results live in numpy arrays that CasADi reads and writes in place.
    Not re-entrant: one evaluation at a time.
    """

    def __init__(self, fn: ca.Function):
        self._fn = fn
        self._buffer, self._eval = fn.buffer()
        self._args = [np.zeros(fn.nnz_in(i)) for i in range(fn.n_in())]
        self._results = [np.zeros(fn.nnz_out(i)) for i in range(fn.n_out())]
        shapes = [fn.size_out(i) for i in range(fn.n_out())]
        for i, arg in enumerate(self._args):
            self._buffer.set_arg(i, memoryview(arg))
        for i, res in enumerate(self._results):
            self._buffer.set_res(i, memoryview(res))
        self._views = tuple(res.reshape(shape, order="F") for res, shape in zip(self._results, shapes))

    def __call__(self, *args) -> tuple[np.ndarray, ...]:
        return tuple(view.copy() for view in self.views(*args))

    def views(self, *args) -> tuple[np.ndarray, ...]:
        """As a call, but the results are the buffers themselves: valid until the next evaluation."""
        for buf, value in zip(self._args, args):
            buf[:] = np.ravel(value, order="F")
        self._eval()
        return self._views

    def stats(self) -> dict:
        """The last evaluation's statistics (a solver's return status)."""
        return self._buffer.stats()


@dataclass
class _Built:
    """The CasADi functions for one problem definition and object count. Built once per process
    and shared by every :class:`MPCProblem` with that definition: they keep nothing between calls."""

    residuals_jacobian: ca.Function     # (z, p) -> (r, (∂r/∂z)ᵀ)
    rollout: ca.Function                # (z, p) -> (states (NX, N_p+1), r)
    nlp: dict                           # the lifted NLP for nlpsol: unknowns [z, x_1..x_Np]
    compiled: codegen.Compiled          # the first two as machine code, once built
    nlp_solvers: dict = field(default_factory=dict)  # options key -> nlpsol Function


class _Functions:
    """One problem's evaluators of the shared functions: the interpreted ones until the compiled
    ones are ready (they give the same results bitwise). Evaluators are per problem because their
    buffers are not re-entrant; that is all a problem keeps of its own."""

    def __init__(self, built: _Built):
        self.built = built
        self.nlp = built.nlp
        self.nlp_solvers = built.nlp_solvers
        self._use(built.compiled.functions or {})

    def _use(self, compiled: dict[str, ca.Function]) -> None:
        self.residuals_jacobian = _Evaluator(compiled.get("mpc_rj", self.built.residuals_jacobian))
        self.rollout = _Evaluator(compiled.get("mpc_rollout", self.built.rollout))
        self.code = "compiled" if compiled else "interpreted"

    def refresh(self, wait: bool = False) -> str:
        """Switch to the compiled functions if they are ready (``wait``: build them first)."""
        if self.code == "interpreted":
            compiled = self.built.compiled.poll(wait)
            if compiled is not None:
                self._use(compiled)
        return self.code


# Problem definition (and compile setting) -> its functions, for every MPCProblem in the process.
_BUILT: dict[tuple, _Built] = {}


@functools.cache
def _code_digest() -> str:
    """A digest of the modules the CasADi expressions are built from, so that a compiled library
    built from other code is never found under the same fingerprint."""
    digest = hashlib.sha256()
    for module in (__name__, "sotif.planning.field", "sotif.planning.vehicle"):
        digest.update(Path(sys.modules[module].__file__).read_bytes())
    return digest.hexdigest()


def condensed_functions(params: VehicleParams, dt: float, config: MPCConfig, field_config: dict,
                        n_objects: int) -> list[ca.Function]:
    """The real-time solver's functions rebuilt from a problem's definition: the recipe by which
    the compile child (:mod:`sotif.planning.codegen`) generates their C."""
    problem = MPCProblem(VehicleModel(params, dt), config, FieldConfig(**field_config))
    return problem._condensed(n_objects)


class MPCProblem:
    """Eq 20 for one vehicle model, MPC configuration and field configuration.

    The unknowns ``z`` are the N_c scaled inputs ``[F_0/1000, δ_0/0.01, F_1/1000, ...]``. The
    parameter vector (:meth:`parameters`) carries the initial state, the previous input, the
    references, the road edges and one row per object. CasADi functions are built lazily, once
    per object count.
    """

    def __init__(self, model: VehicleModel, config: MPCConfig | None = None,
                 field_config: FieldConfig | None = None):
        self.model = model
        self.config = config or MPCConfig()
        self.field_config = field_config or FieldConfig()
        self.nz = NU * self.config.control_horizon
        self.scale = np.tile(_INPUT_SCALE, self.config.control_horizon)
        nc = self.config.control_horizon
        # Rows 0..nz-1 bound z; the next nz bound Δu: u_0 - u_prev, then u_j - u_{j-1}.
        diff = np.eye(self.nz) - np.eye(self.nz, k=-NU)
        self.constraint_matrix = np.vstack([np.eye(self.nz), diff])
        c = self.config
        self._z_lower = np.tile([c.force_min, -c.steer_max], nc) / self.scale
        self._z_upper = np.tile([c.force_max, c.steer_max], nc) / self.scale
        self._rate = np.tile([c.force_rate, c.steer_rate], nc) / self.scale
        self._cache: dict[int, _Functions] = {}

    # ----------------------------------------------------------------------------- parameters
    @property
    def row_size(self) -> int:
        return len(OBJECT_ROW) + self.config.horizon

    def nearest(self, objects: Sequence[PlanningObject], ego_x: float = 0.0,
                ego_y: float = 0.0) -> tuple[list[PlanningObject], int]:
        """The ``max_objects`` objects nearest the ego vehicle, nearest first, and how many were dropped."""
        ordered = sorted(objects, key=lambda o: math.hypot(o.x - ego_x, o.y - ego_y))
        return ordered[: self.config.max_objects], max(len(ordered) - self.config.max_objects, 0)

    def object_rows(self, objects: Sequence[PlanningObject], uncertainty_aware: bool,
                    ego_x: float = 0.0, ego_y: float = 0.0,
                    constraints: Sequence[ObjectConstraint | None] | None = None) -> tuple[np.ndarray, int]:
        """Eqs 8-11 for each of the :meth:`nearest` objects as parameter rows, with the constraint
        on it (``constraints``, aligned with the nearest objects; ``None``: none).

        Returns the rows and how many objects were dropped.
        """
        kept, dropped = self.nearest(objects, ego_x, ego_y)
        rows = np.zeros((len(kept), self.row_size))
        for i, obj in enumerate(kept):
            length, width = field_size(obj.class_name, obj.level, uncertainty_aware, self.field_config)
            rows[i, :8] = (obj.x, obj.y, obj.heading, obj.speed, length, width,
                           math.sqrt(field_amplitude(width, self.field_config)), obj.motion_heading)
            held = None if constraints is None else constraints[i]
            if held is not None:
                rows[i, 8:12] = (held.clearance, float(not held.stop), float(held.stop), held.stop_x)
                if not held.stop:
                    rows[i, 12:] = np.asarray(held.overlap, dtype=float)
        return rows, dropped

    def parameters(self, x0, u_prev, y_ref: float, u_ref, road: Road, rows: np.ndarray,
                   corridor: tuple | None = None, emergency: bool = False) -> np.ndarray:
        """The parameter vector. ``u_ref`` is the reference speed, one for the horizon or one per
        stage (m/s); ``corridor`` bounds the ego body's Y (right, left: one for the horizon or one
        per stage), m (``None``: free); ``emergency``: the stop rows brake at the emergency brake's
        deceleration."""
        right, left = (-_FREE, _FREE) if corridor is None else corridor
        speeds = np.broadcast_to(np.asarray(u_ref, float), (self.config.horizon,))
        lefts = np.broadcast_to(np.asarray(left, float), (self.config.horizon,))
        return np.concatenate([np.asarray(x0, float), np.asarray(u_prev, float),
                               [y_ref, road.right_edge, road.left_edge, right, self.brake_decel(emergency)],
                               speeds, lefts, rows.ravel()])

    def brake_decel(self, emergency: bool = False) -> float:
        """The most the vehicle brakes, m/s²: the service brake's, or the emergency brake's."""
        force = self.config.emergency_force_min if emergency else self.config.force_min
        return -force / self.model.params.mass

    def bounds(self, u_prev, emergency: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Bounds on ``z`` and on ``D z`` (the rate rows of :attr:`constraint_matrix`). With
        ``emergency`` the force may fall to the emergency brake's, at its faster rate; without, a
        force below the service brake's (left by an emergency stop) may be held and eased off."""
        c = self.config
        prev = np.zeros(self.nz)
        prev[:NU] = np.asarray(u_prev, float) / _INPUT_SCALE
        lower, below = self._z_lower.copy(), self._rate.copy()
        floor = c.emergency_force_min if emergency else min(c.force_min, float(u_prev[0]))
        lower[0::NU] = floor / _INPUT_SCALE[0]
        if emergency:
            below[0::NU] = c.emergency_force_rate / _INPUT_SCALE[0]
        return lower, self._z_upper, prev - below, prev + self._rate

    def inputs(self, z: np.ndarray) -> np.ndarray:
        """Scaled unknowns as SI inputs, one row per control step."""
        return (np.asarray(z) * self.scale).reshape(self.config.control_horizon, NU)

    def scaled(self, inputs: np.ndarray) -> np.ndarray:
        return np.asarray(inputs, float).ravel() / self.scale

    def residual_slices(self, n_objects: int) -> dict[str, slice]:
        """Where each cost term of eq 20 sits in the residual vector."""
        c = self.config
        sizes = [("tracking", 2 * c.horizon), ("field", n_objects * c.horizon), ("road", 2 * c.horizon),
                 ("heading", c.horizon if c.q_heading > 0 else 0), ("input", self.nz), ("rate", self.nz),
                 ("clearance", (n_objects + 2) * c.horizon)]
        out, start = {}, 0
        for name, size in sizes:
            out[name] = slice(start, start + size)
            start += size
        return out

    def constraint_slices(self, n_objects: int) -> dict[str, slice]:
        """Where each soft constraint sits in ``h``: per object its N_p stages, then the corridor
        (left and right bound per stage)."""
        n_p = self.config.horizon
        out = {f"object{i}": slice(i * n_p, (i + 1) * n_p) for i in range(n_objects)}
        out["corridor"] = slice(n_objects * n_p, (n_objects + 2) * n_p)
        return out

    # ------------------------------------------------------------------------------- symbolic
    def functions(self, n_objects: int) -> _Functions:
        """This problem's evaluators for ``n_objects`` objects (built on first use; see :meth:`prepare`)."""
        if n_objects not in self._cache:
            # max_objects only caps how many counts a planner uses: the functions are per count, so
            # the online loop (4) and the scripted runs (8) share them, and their compiled libraries.
            config = replace(self.config, max_objects=MPCConfig.max_objects)
            definition = repr((self.model.params, self.model.dt, config, self.field_config, n_objects))
            key = (definition, codegen.setting())
            if key not in _BUILT:
                _BUILT[key] = self._build(n_objects, definition)
            self._cache[n_objects] = _Functions(_BUILT[key])
        return self._cache[n_objects]

    def prepare(self, n_objects: int, wait: bool = False) -> str:
        """Build the functions for ``n_objects`` objects and switch to their compiled form if it is
        ready (:mod:`sotif.planning.codegen`; ``wait``: compile it first). Returns which form
        serves: ``"compiled"`` or ``"interpreted"``. Cheap once built: a planner calls it each step."""
        return self.functions(n_objects).refresh(wait)

    def codes(self) -> dict[int, str]:
        """Which form serves each object count built so far: ``"compiled"`` or ``"interpreted"``."""
        return {n: funcs.code for n, funcs in sorted(self._cache.items())}

    def _probe(self, n_objects: int) -> list[np.ndarray]:
        """Arguments ``(z, p)`` at which compiled and interpreted functions must agree: a plausible
        scene (the ego at 12 m/s, yawing a little; objects ahead on both sides, one passed with
        its clearance rows on, the next stopped for), every term finite and most of them active."""
        c = self.config
        rows = np.zeros((n_objects, self.row_size))
        for i in range(n_objects):
            passing = i % 2 == 0
            rows[i, :12] = (12.0 + 7.0 * i, -1.0 + 0.8 * i, 0.05, 0.5, 15.0, 1.5, 1.6, 0.3,
                            1.7, float(passing), float(not passing), 20.0 + 7.0 * i)
            rows[i, 12:] = np.linspace(0.0, 1.0, c.horizon) if passing else 0.0
        x0 = np.array([12.0, 0.1, 0.02, 0.01, 0.0, 0.2])
        p = self.parameters(x0, (300.0, 0.005), 0.0, np.linspace(12.0, 10.0, c.horizon), Road(), rows,
                            (-1.6, np.linspace(5.0, 1.8, c.horizon)))
        z = self.scaled(np.tile([-400.0, 0.01], (c.control_horizon, 1)))
        return [z, p]

    def _build(self, n_objects: int, definition: str) -> _Built:
        residuals_jacobian, rollout = self._condensed(n_objects)
        fc = self.field_config
        fields = {f.name: getattr(fc, f.name) for f in dataclass_fields(fc)} | {"class_sizes": dict(fc.class_sizes)}
        recipe = (__name__, "condensed_functions", (self.model.params, self.model.dt, self.config, fields, n_objects))
        compiled = codegen.Compiled([residuals_jacobian, rollout], f"{definition}\0{_code_digest()}",
                                    self._probe(n_objects), recipe)
        return _Built(residuals_jacobian, rollout, self._lifted(n_objects), compiled)

    def _unknowns(self, n_objects: int) -> tuple:
        """The scaled inputs z, the parameters p, the inputs per control step and per stage."""
        c = self.config
        z = ca.SX.sym("z", self.nz)
        p = ca.SX.sym("p", NX + NU + len(_HEADER) + 2 * c.horizon + n_objects * self.row_size)
        u = ca.reshape(z * ca.DM(self.scale), NU, c.control_horizon)
        return z, p, u, [u[:, min(k, c.control_horizon - 1)] for k in range(c.horizon)]

    def _condensed(self, n_objects: int) -> list[ca.Function]:
        """The real-time solver's functions: the states are the rollout from x0."""
        z, p, u, stage_inputs = self._unknowns(n_objects)
        states = [p[:NX]]
        for k in range(self.config.horizon):
            states.append(self.model.discrete(states[-1], stage_inputs[k]))
        r = self._residuals(states, u, p, n_objects)
        return [ca.Function("mpc_rj", [z, p], [r, ca.densify(ca.jacobian(r, z)).T]),
                ca.Function("mpc_rollout", [z, p], [ca.densify(ca.horzcat(*states)), r])]

    def _lifted(self, n_objects: int) -> dict:
        """The reference solver's NLP, lifted (multiple shooting): the states are unknowns tied by
        equality constraints. Same optimum, but a block-sparse Hessian that IPOPT evaluates and
        factorises far faster."""
        c = self.config
        z, p, u, stage_inputs = self._unknowns(n_objects)
        lifted = ca.SX.sym("x", NX, c.horizon)
        lifted_states = [p[:NX]] + [lifted[:, k] for k in range(c.horizon)]
        defects = [lifted_states[k + 1] - self.model.discrete(lifted_states[k], stage_inputs[k])
                   for k in range(c.horizon)]
        rate_rows = ca.DM(self.constraint_matrix[self.nz:]) @ z
        return {"x": ca.vertcat(z, ca.vec(lifted)), "p": p,
                "f": ca.sumsqr(self._residuals(lifted_states, u, p, n_objects)),
                "g": ca.vertcat(rate_rows, *defects)}

    def _rows(self, p, n_objects: int) -> list:
        start = NX + NU + len(_HEADER) + 2 * self.config.horizon
        return [p[start + i * self.row_size: start + (i + 1) * self.row_size] for i in range(n_objects)]

    def _constraints(self, states: list, p, n_objects: int):
        """The soft constraints ``h ≥ 0`` (layout: :meth:`constraint_slices`), in metres.

        Clearance: the lateral gap, in the road frame, from the object's predicted centre to the
        ego body's right side (CG less half the width), less the row's clearance. While the ego
        yaws away from the object (left before it, back after it) this is less than the gap the
        summaries measure in the ego's frame, and the plan cannot widen it by yawing or braking. Stop (at the
        last stage): the gap from the ego front plus its braking distance ``u²/2a`` (``a`` the
        service or the emergency brake's) to the stop point. Corridor: the body's outermost
        corners within the bounds (the left one per stage).
        """
        c = self.config
        vehicle = self.model.params
        half_l, half_w = vehicle.length / 2, vehicle.width / 2
        corridor_right, brake_decel = p[NX + NU + 3], p[NX + NU + 4]
        lefts = NX + NU + len(_HEADER) + c.horizon
        corridor_left = p[lefts: lefts + c.horizon]
        rows = self._rows(p, n_objects)
        per_object: list[list] = [[] for _ in rows]
        left, right = [], []
        for k, x in enumerate(states[1:], start=1):
            t = k * self.model.dt
            for i, row in enumerate(rows):
                ox, oy = predicted_position(row[0], row[1], row[7], row[3], t, m=ca)
                lateral = x[IY] - half_w - oy - row[8]
                gate = row[9] * row[11 + k]
                if k < c.horizon:
                    per_object[i].append(gate * lateral + (1 - gate))
                    continue
                # At the horizon's end: room to stop (braking at the most the vehicle can) before
                # the stop point, which holds the earlier stages too while the ego drives forward.
                stop = row[11] - x[IX] - half_l - x[IU] ** 2 / (2 * brake_decel)
                per_object[i].append(gate * lateral + row[10] * stop + (1 - gate - row[10]))
            cos_phi, sin_phi = ca.cos(x[IPHI]), ca.sin(x[IPHI])
            extent = half_w * cos_phi + half_l * ca.sqrt(sin_phi ** 2 + _HEADING_EPS ** 2)
            left.append(corridor_left[k - 1] - x[IY] - extent)
            right.append(x[IY] - extent - corridor_right)
        corridor = [v for pair in zip(left, right) for v in pair]
        return ca.vertcat(*(v for rows_i in per_object for v in rows_i), *corridor)

    def _residuals(self, states: list, u, p, n_objects: int):
        """Eq 20's cost as one residual vector (layout: :meth:`residual_slices`)."""
        c, fc = self.config, self.field_config
        u_prev = p[NX:NX + NU]
        y_ref, right_edge, left_edge = (p[NX + NU + i] for i in range(3))
        u_ref = p[NX + NU + len(_HEADER): NX + NU + len(_HEADER) + c.horizon]
        rows = self._rows(p, n_objects)
        tracking, fields, road, heading = [], [], [], []
        for k, x in enumerate(states[1:], start=1):
            t = k * self.model.dt
            tracking += [math.sqrt(c.q_lateral) * (x[IY] - y_ref), math.sqrt(c.q_speed) * (x[IU] - u_ref[k - 1])]
            for row in rows:
                ox, oy = predicted_position(row[0], row[1], row[7], row[3], t, m=ca)
                fields.append(object_field_root(x[IX] - ox, x[IY] - oy, row[2], row[4], row[5], fc.shape,
                                                row[6], m=ca))
            road += list(road_field_roots(x[IY], right_edge, left_edge, fc, m=ca))
            if c.q_heading > 0:
                heading.append(math.sqrt(c.q_heading) * x[IPHI])
        weights_r = ca.DM(np.tile([math.sqrt(c.r_force), math.sqrt(c.r_steer)], c.control_horizon))
        weights_s = ca.DM(np.tile([math.sqrt(c.s_force), math.sqrt(c.s_steer)], c.control_horizon))
        u_flat = ca.vec(u)
        du = u_flat - ca.vertcat(u_prev, u_flat[:-NU])
        slack = softplus(-self._constraints(states, p, n_objects), c.clearance_smoothing)
        # The corridor outranks d_req: where the two conflict (an object to pass while the lane
        # beside it fills) the plan gives up clearance, never the occupied lane.
        weights = np.full(slack.shape[0], math.sqrt(c.clearance_weight))
        weights[self.constraint_slices(n_objects)["corridor"]] *= math.sqrt(c.corridor_priority)
        soft = -ca.DM(weights) * slack
        return ca.vertcat(*tracking, *fields, *road, *heading, weights_r * u_flat, weights_s * du, soft)


# ------------------------------------------------------------------------------------ solvers
@dataclass
class SolverOutput:
    """One solve: scaled unknowns, whether they are usable, and why not."""

    z: np.ndarray
    ok: bool
    message: str
    iterations: int


class MPCSolver(Protocol):
    name: str

    def prepare(self, n_objects: int) -> None:
        """Build whatever solving with ``n_objects`` objects needs (slow once, then cached)."""

    def solve(self, n_objects: int, p: np.ndarray, z_guess: np.ndarray, u_prev,
              emergency: bool = False) -> SolverOutput:
        """Eq 20 at ``p`` from ``z_guess``, within :meth:`MPCProblem.bounds` ``(u_prev, emergency)``."""

    def reset(self) -> None:
        """Forget warm-start information (after a fallback or a jump in the scene)."""


class RealtimeSolver:
    """Gauss-Newton steps of eq 20, each a dense QP in the input correction solved by DAQP (a dual
    active-set solver, through CasADi): one per call (real-time iteration), and up to
    ``max_steps`` while a step moves an input by more than ``relinearise_above`` (scaled units:
    1 kN, 0.01 rad). A large step means the shifted guess was far from this step's optimum (a
    manoeuvre starting or ending, an object or a constraint coming in or going), where one
    linearisation lags the converged solution by more than the 5 cm the two solvers may differ.

    An active-set solver because the clearance rows make the Gauss-Newton Hessian ill-conditioned
    (their weight against the input costs): an ADMM solver (OSQP) then needs thousands of
    iterations, an active-set one the same few pivots as without them.
    """

    name = "realtime"

    def __init__(self, problem: MPCProblem, relinearise_above: float = 0.1, max_steps: int = 4):
        self.problem = problem
        self.relinearise_above = relinearise_above
        self.max_steps = max_steps
        nz = problem.nz
        self._rate = problem.constraint_matrix[nz:]
        qp = ca.conic("mpc_qp", "daqp", {"h": ca.Sparsity.dense(nz, nz), "a": ca.Sparsity.dense(nz, nz)},
                      {"error_on_fail": False})
        self._qp = _Evaluator(qp)

    def reset(self) -> None:
        """Nothing to forget: each QP starts from the guess it is given."""

    def prepare(self, n_objects: int) -> None:
        self.problem.prepare(n_objects)

    def solve(self, n_objects: int, p: np.ndarray, z_guess: np.ndarray, u_prev,
              emergency: bool = False) -> SolverOutput:
        bounds = self.problem.bounds(u_prev, emergency)
        out = self._gauss_newton_step(n_objects, p, z_guess, bounds)
        steps = 1
        while out.ok and steps < self.max_steps and np.max(np.abs(out.z - z_guess)) > self.relinearise_above:
            z_guess = out.z
            out = self._gauss_newton_step(n_objects, p, z_guess, bounds)
            steps += 1
        return SolverOutput(out.z, out.ok, out.message, steps)

    def _gauss_newton_step(self, n_objects: int, p: np.ndarray, z_guess: np.ndarray, bounds) -> SolverOutput:
        problem = self.problem
        # Views of the evaluators' buffers: nothing here keeps them past the step, so no copies.
        # The Jacobian comes transposed, so that jac is row-major as numpy's products want it.
        r, jac_t = problem.functions(n_objects).residuals_jacobian.views(z_guess, p)
        r, jac = r.ravel(), jac_t.T
        # A finite sum means finite terms; only where it is not (or overflows) look at each.
        if not math.isfinite(r.sum() + jac.sum()) and not (np.isfinite(r).all() and np.isfinite(jac).all()):
            return SolverOutput(z_guess, False, "non-finite residuals or derivatives", 0)
        lz, uz, lr, ur = bounds
        base = self._rate @ z_guess
        # Inputs: h, g, a, lba, uba, lbx, ubx (dense, column-major); the rest stay zero.
        (step, *_) = self._qp.views(2.0 * jac.T @ jac, 2.0 * jac.T @ r, self._rate, lr - base, ur - base,
                                    lz - z_guess, uz - z_guess)
        stats = self._qp.stats()
        if not stats.get("success", False):
            return SolverOutput(z_guess, False, f"QP {stats.get('return_status', 'failed')}", 1)
        return SolverOutput(z_guess + step.ravel(), True, "ok", 1)


class ReferenceSolver:
    """Eq 20 solved to convergence by IPOPT (exact Hessian) in its lifted form, warm-started from
    the last solution (primal and dual); the initial states are the rollout of the guess."""

    name = "reference"

    def __init__(self, problem: MPCProblem, tol: float = 1e-8, max_iter: int = 200):
        self.problem = problem
        self._options = {"print_time": False, "ipopt.print_level": 0, "ipopt.sb": "yes",
                         "ipopt.tol": tol, "ipopt.max_iter": max_iter,
                         "ipopt.warm_start_init_point": "yes", "ipopt.mu_init": 1e-6}
        self._key = tuple(sorted(self._options.items()))
        self._lam_x: np.ndarray | None = None
        self._lam_g: np.ndarray | None = None

    def reset(self) -> None:
        self._lam_x = self._lam_g = None

    def _solver(self, n_objects: int) -> ca.Function:
        funcs = self.problem.functions(n_objects)
        if self._key not in funcs.nlp_solvers:
            funcs.nlp_solvers[self._key] = ca.nlpsol("mpc_ipopt", "ipopt", funcs.nlp, self._options)
        return funcs.nlp_solvers[self._key]

    def prepare(self, n_objects: int) -> None:
        self.problem.prepare(n_objects)   # the compiled rollout, for the initial states
        self._solver(n_objects)

    def solve(self, n_objects: int, p: np.ndarray, z_guess: np.ndarray, u_prev,
              emergency: bool = False) -> SolverOutput:
        solver = self._solver(n_objects)
        problem = self.problem
        lz, uz, lr, ur = problem.bounds(u_prev, emergency)
        states, _ = problem.functions(n_objects).rollout(z_guess, p)
        n_defects = NX * problem.config.horizon
        free = np.full(n_defects, np.inf)
        zeros = np.zeros(n_defects)
        args = dict(x0=np.concatenate([z_guess, states[:, 1:].ravel(order="F")]), p=p,
                    lbx=np.concatenate([lz, -free]), ubx=np.concatenate([uz, free]),
                    lbg=np.concatenate([lr, zeros]), ubg=np.concatenate([ur, zeros]))
        if self._lam_x is not None:
            args.update(lam_x0=self._lam_x, lam_g0=self._lam_g)
        sol = solver(**args)
        stats = solver.stats()
        z = np.asarray(sol["x"]).ravel()[:problem.nz]
        if not stats.get("success", False) or not np.isfinite(z).all():
            self.reset()
            return SolverOutput(z_guess, False, f"NLP {stats.get('return_status', 'failed')}",
                                int(stats.get("iter_count", 0)))
        self._lam_x = np.asarray(sol["lam_x"]).ravel()
        self._lam_g = np.asarray(sol["lam_g"]).ravel()
        return SolverOutput(z, True, "ok", int(stats.get("iter_count", 0)))


SOLVERS = {"realtime": RealtimeSolver, "reference": ReferenceSolver}


def make_solver(name: str, problem: MPCProblem) -> MPCSolver:
    if name not in SOLVERS:
        raise InputError(f"unknown MPC solver {name!r} (expected one of {', '.join(SOLVERS)})")
    return SOLVERS[name](problem)

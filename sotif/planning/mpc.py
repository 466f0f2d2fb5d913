"""Eq 20 as a least-squares optimal control problem, and the two solvers behind one interface.

Every cost term of eq 20 is written as a residual whose square is that term: lateral-position and
speed tracking (‖Δy‖²_Q), the potential field (√PF, whose square is eq 13 exactly), input and
input-rate costs (‖u‖²_R, ‖Δu‖²_S), and an optional heading term. The problem is condensed (single
shooting): the only unknowns are the N_c inputs, held after N_c, and the states follow from the
controller's model, one Heun step per Δt (:class:`sotif.planning.vehicle.VehicleModel`; the
simulated plant integrates with RK4). Bounds on u and Δu are linear in the unknowns.

- :class:`ReferenceSolver` hands the problem to IPOPT (exact Hessian) and solves it to convergence.
- :class:`RealtimeSolver` takes one Gauss-Newton step per call (real-time iteration): the residual
  Jacobian, from CasADi's automatic differentiation through the rollout, turns the problem into a
  convex QP in the input correction, solved by OSQP. Since every term is a squared residual the
  Gauss-Newton Hessian ``JᵀJ`` is positive definite and the QP is exact up to the linearisation.

Unknowns are scaled (kN, centiradians) so that both solvers see a well-conditioned problem.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Protocol

import casadi as ca
import numpy as np
import osqp
from scipy import sparse

from sotif.errors import InputError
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
from sotif.planning.vehicle import IPHI, IU, IX, IY, NU, NX, VehicleModel

# Per-object parameter row: position, heading, speed, field size, √amplitude.
OBJECT_ROW = ("x", "y", "heading", "speed", "length", "width", "sqrt_amplitude")
_INPUT_SCALE = np.array([1000.0, 0.01])  # N, rad per unit of the scaled unknowns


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
    steer_rate: float = 0.012         # |Δδ_f| per step, rad
    max_objects: int = 8              # objects beyond this many (the farthest) are dropped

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
        for name in ("steer_max", "force_rate", "steer_rate"):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) > 0):
                raise InputError(f"MPC bound {name} must be > 0")
        if not (isinstance(self.max_objects, int) and self.max_objects >= 0):
            raise InputError(f"max_objects must be a non-negative integer, got {self.max_objects!r}")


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
        self._shapes = [fn.size_out(i) for i in range(fn.n_out())]
        for i, arg in enumerate(self._args):
            self._buffer.set_arg(i, memoryview(arg))
        for i, res in enumerate(self._results):
            self._buffer.set_res(i, memoryview(res))

    def __call__(self, *args) -> tuple[np.ndarray, ...]:
        for buf, value in zip(self._args, args):
            buf[:] = value
        self._eval()
        return tuple(res.reshape(shape, order="F").copy() for res, shape in zip(self._results, self._shapes))


@dataclass
class _Functions:
    """The CasADi functions for one object count (shared by every planner on the problem)."""

    residuals_jacobian: _Evaluator      # (z, p) -> (r, ∂r/∂z)
    rollout: _Evaluator                 # (z, p) -> (states (NX, N_p+1), r)
    nlp: dict                           # the lifted NLP for nlpsol: unknowns [z, x_1..x_Np]
    nlp_solvers: dict = field(default_factory=dict)  # options key -> nlpsol Function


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
    def object_rows(self, objects: Sequence[PlanningObject], uncertainty_aware: bool,
                    ego_x: float = 0.0, ego_y: float = 0.0) -> tuple[np.ndarray, int]:
        """Eqs 8-11 for each object as parameter rows; keeps the ``max_objects`` nearest.

        Returns the rows and how many objects were dropped.
        """
        ordered = sorted(objects, key=lambda o: math.hypot(o.x - ego_x, o.y - ego_y))
        kept = ordered[: self.config.max_objects]
        rows = np.zeros((len(kept), len(OBJECT_ROW)))
        for i, obj in enumerate(kept):
            length, width = field_size(obj.class_name, obj.level, uncertainty_aware, self.field_config)
            rows[i] = (obj.x, obj.y, obj.heading, obj.speed, length, width,
                       math.sqrt(field_amplitude(width, self.field_config)))
        return rows, len(ordered) - len(kept)

    def parameters(self, x0, u_prev, y_ref: float, u_ref: float, road: Road, rows: np.ndarray) -> np.ndarray:
        return np.concatenate([np.asarray(x0, float), np.asarray(u_prev, float),
                               [y_ref, u_ref, road.right_edge, road.left_edge], rows.ravel()])

    def bounds(self, u_prev) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Bounds on ``z`` and on ``D z`` (the rate rows of :attr:`constraint_matrix`)."""
        prev = np.zeros(self.nz)
        prev[:NU] = np.asarray(u_prev, float) / _INPUT_SCALE
        return self._z_lower, self._z_upper, prev - self._rate, prev + self._rate

    def inputs(self, z: np.ndarray) -> np.ndarray:
        """Scaled unknowns as SI inputs, one row per control step."""
        return (np.asarray(z) * self.scale).reshape(self.config.control_horizon, NU)

    def scaled(self, inputs: np.ndarray) -> np.ndarray:
        return np.asarray(inputs, float).ravel() / self.scale

    def residual_slices(self, n_objects: int) -> dict[str, slice]:
        """Where each cost term of eq 20 sits in the residual vector."""
        c = self.config
        sizes = [("tracking", 2 * c.horizon), ("field", n_objects * c.horizon), ("road", 2 * c.horizon),
                 ("heading", c.horizon if c.q_heading > 0 else 0), ("input", self.nz), ("rate", self.nz)]
        out, start = {}, 0
        for name, size in sizes:
            out[name] = slice(start, start + size)
            start += size
        return out

    # ------------------------------------------------------------------------------- symbolic
    def functions(self, n_objects: int) -> _Functions:
        if n_objects not in self._cache:
            self._cache[n_objects] = self._build(n_objects)
        return self._cache[n_objects]

    def _build(self, n_objects: int) -> _Functions:
        c = self.config
        z = ca.SX.sym("z", self.nz)
        p = ca.SX.sym("p", NX + NU + 4 + n_objects * len(OBJECT_ROW))
        u = ca.reshape(z * ca.DM(self.scale), NU, c.control_horizon)
        stage_inputs = [u[:, min(k, c.control_horizon - 1)] for k in range(c.horizon)]

        # Condensed: the states are the RK rollout from x0 (the real-time solver's problem).
        states = [p[:NX]]
        for k in range(c.horizon):
            states.append(self.model.discrete(states[-1], stage_inputs[k]))
        r = self._residuals(states, u, p, n_objects)

        # Lifted (multiple shooting): the states are unknowns tied by equality constraints. Same
        # optimum, but a block-sparse Hessian that IPOPT evaluates and factorises far faster.
        lifted = ca.SX.sym("x", NX, c.horizon)
        lifted_states = [p[:NX]] + [lifted[:, k] for k in range(c.horizon)]
        defects = [lifted_states[k + 1] - self.model.discrete(lifted_states[k], stage_inputs[k])
                   for k in range(c.horizon)]
        rate_rows = ca.DM(self.constraint_matrix[self.nz:]) @ z
        nlp = {"x": ca.vertcat(z, ca.vec(lifted)), "p": p,
               "f": ca.sumsqr(self._residuals(lifted_states, u, p, n_objects)),
               "g": ca.vertcat(rate_rows, *defects)}
        return _Functions(
            residuals_jacobian=_Evaluator(ca.Function("mpc_rj", [z, p], [r, ca.densify(ca.jacobian(r, z))])),
            rollout=_Evaluator(ca.Function("mpc_rollout", [z, p], [ca.densify(ca.horzcat(*states)), r])),
            nlp=nlp,
        )

    def _residuals(self, states: list, u, p, n_objects: int):
        """Eq 20's cost as one residual vector (layout: :meth:`residual_slices`)."""
        c, fc = self.config, self.field_config
        u_prev = p[NX:NX + NU]
        y_ref, u_ref, right_edge, left_edge = (p[NX + NU + i] for i in range(4))
        rows = [p[NX + NU + 4 + i * len(OBJECT_ROW): NX + NU + 4 + (i + 1) * len(OBJECT_ROW)]
                for i in range(n_objects)]
        tracking, fields, road, heading = [], [], [], []
        for k, x in enumerate(states[1:], start=1):
            t = k * self.model.dt
            tracking += [math.sqrt(c.q_lateral) * (x[IY] - y_ref), math.sqrt(c.q_speed) * (x[IU] - u_ref)]
            for row in rows:
                ox, oy = predicted_position(row[0], row[1], row[2], row[3], t, m=ca)
                fields.append(object_field_root(x[IX] - ox, x[IY] - oy, row[2], row[4], row[5], fc.shape,
                                                row[6], m=ca))
            road += list(road_field_roots(x[IY], right_edge, left_edge, fc, m=ca))
            if c.q_heading > 0:
                heading.append(math.sqrt(c.q_heading) * x[IPHI])
        weights_r = ca.DM(np.tile([math.sqrt(c.r_force), math.sqrt(c.r_steer)], c.control_horizon))
        weights_s = ca.DM(np.tile([math.sqrt(c.s_force), math.sqrt(c.s_steer)], c.control_horizon))
        u_flat = ca.vec(u)
        du = u_flat - ca.vertcat(u_prev, u_flat[:-NU])
        return ca.vertcat(*tracking, *fields, *road, *heading, weights_r * u_flat, weights_s * du)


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

    def solve(self, n_objects: int, p: np.ndarray, z_guess: np.ndarray, u_prev) -> SolverOutput: ...

    def reset(self) -> None:
        """Forget warm-start information (after a fallback or a jump in the scene)."""


class RealtimeSolver:
    """One Gauss-Newton step of eq 20 per call, as a QP in the input correction, with OSQP."""

    name = "realtime"

    def __init__(self, problem: MPCProblem, eps: float = 1e-6, max_iter: int = 4000):
        self.problem = problem
        nz = problem.nz
        upper = sparse.triu(np.ones((nz, nz)), format="csc")
        # Px must list the upper triangle in CSC order; these indices read it off a dense matrix.
        coo = upper.tocoo()
        order = np.lexsort((coo.row, coo.col))
        self._p_rows, self._p_cols = coo.row[order], coo.col[order]
        self._a = sparse.csc_matrix(problem.constraint_matrix)
        self._settings = dict(eps_abs=eps, eps_rel=eps, max_iter=max_iter, polishing=False, verbose=False,
                              warm_starting=True)
        self._qp: osqp.OSQP | None = None
        self._upper_pattern = upper

    def reset(self) -> None:
        self._qp = None

    def prepare(self, n_objects: int) -> None:
        self.problem.functions(n_objects)

    def solve(self, n_objects: int, p: np.ndarray, z_guess: np.ndarray, u_prev) -> SolverOutput:
        problem = self.problem
        r, jac = problem.functions(n_objects).residuals_jacobian(z_guess, p)
        r = r.ravel()
        if not (np.isfinite(r).all() and np.isfinite(jac).all()):
            return SolverOutput(z_guess, False, "non-finite residuals or derivatives", 0)
        hessian = 2.0 * jac.T @ jac
        gradient = 2.0 * jac.T @ r
        lz, uz, lr, ur = problem.bounds(u_prev)
        a = problem.constraint_matrix
        base = a @ z_guess
        lower = np.concatenate([lz, lr]) - base
        upper = np.concatenate([uz, ur]) - base
        px = hessian[self._p_rows, self._p_cols]
        if self._qp is None:
            self._qp = osqp.OSQP()
            self._qp.setup(sparse.csc_matrix((px, self._upper_pattern.indices, self._upper_pattern.indptr),
                                             shape=self._upper_pattern.shape),
                           gradient, self._a, lower, upper, **self._settings)
        else:
            self._qp.update(Px=px, q=gradient, l=lower, u=upper)
        res = self._qp.solve(raise_error=False)
        if res.info.status_val != osqp.SolverStatus.OSQP_SOLVED:
            self._qp = None  # a failed solve leaves a warm start worth nothing
            return SolverOutput(z_guess, False, f"QP {res.info.status}", int(res.info.iter))
        return SolverOutput(z_guess + np.asarray(res.x), True, "ok", int(res.info.iter))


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
        self._solver(n_objects)

    def solve(self, n_objects: int, p: np.ndarray, z_guess: np.ndarray, u_prev) -> SolverOutput:
        solver = self._solver(n_objects)
        problem = self.problem
        lz, uz, lr, ur = problem.bounds(u_prev)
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

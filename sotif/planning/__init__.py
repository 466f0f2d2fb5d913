"""Planning: 3-DOF vehicle model, uncertainty-aware potential fields, MPC (PUADM) and the baseline.

The closed-loop runtime needs four things, kept apart: :class:`PlanningObject` (the input value
type), :class:`Planner` with ``step(ego_state, objects, target_speed=None) -> PlanResult`` (never
raises; falls back to braking in lane), :class:`VehiclePlant` (the simulated vehicle), and a
perception source (see :mod:`sotif.scenario.closed_loop`).
"""

from sotif.planning.field import FieldConfig, Road, field_size, potential_field
from sotif.planning.mpc import MPCConfig, MPCProblem
from sotif.planning.objects import PlanningObject
from sotif.planning.planner import PLANNERS, FallbackConfig, Planner, PlanResult, make_planner
from sotif.planning.vehicle import EgoState, VehicleModel, VehicleParams, VehiclePlant

__all__ = [
    "EgoState", "FallbackConfig", "FieldConfig", "MPCConfig", "MPCProblem", "PLANNERS", "PlanResult",
    "Planner", "PlanningObject", "Road", "VehicleModel", "VehicleParams", "VehiclePlant", "field_size",
    "make_planner", "potential_field",
]

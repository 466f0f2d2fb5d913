import math

import numpy as np
import pytest

from sotif.errors import InputError
from sotif.planning.field import (
    CLASS_SIZES,
    FieldConfig,
    Road,
    field_amplitude,
    field_size,
    object_field_root,
    potential_field,
)
from sotif.planning.mpc import MPCConfig
from sotif.planning.objects import PlanningObject, parse_level
from sotif.quantify.types import PESOTIF_CLASSES


def test_eqs_8_to_11_sizes_from_table_ii():
    assert field_size("person", 0) == (15.0, 1.5)
    assert field_size("person", 1) == (15.0, 1.5)
    assert field_size("person", 2) == (23.0, 2.5)        # + U_x = 8 m, U_y = 1 m
    assert field_size("traffic_cone", 0) == (8.0, 0.5)
    assert field_size("traffic_cone", 1) == (15.0, 1.5)  # medium: the pedestrian standard
    assert field_size("traffic_cone", 2) == (23.0, 2.5)
    # MPC-YOLO sizes from the class alone.
    for level in (0, 1, 2):
        assert field_size("traffic_cone", level, uncertainty_aware=False) == (8.0, 0.5)


def test_baseline_class_ordering():
    # Pedestrian > motorbike, vehicle > traffic cone, traffic sign (Section V.B).
    person, motor, car = CLASS_SIZES["person"], CLASS_SIZES["motor"], CLASS_SIZES["car"]
    cone, sign = CLASS_SIZES["traffic_cone"], CLASS_SIZES["traffic_sign"]
    for axis in (0, 1):
        assert person[axis] > motor[axis] > cone[axis]
        assert person[axis] > car[axis] > sign[axis]
    assert set(CLASS_SIZES) == set(PESOTIF_CLASSES)


def _repulsion(cls, level, dx, dy):
    """|∂PF/∂y| of one object, by central difference of the numpy field."""
    obj = [PlanningObject(cls, 0.0, 0.0, 0.0, 0.0, level)]
    road = Road(lane_width=1000.0)  # road edges far away: the object field alone
    h = 1e-5
    return np.abs(potential_field(dx, dy + h, obj, road) - potential_field(dx, dy - h, obj, road)) / (2 * h)


def _static_clearance(cls, level, dx, fixed_amplitude=None):
    """Lateral offset s ≥ 0 minimising the MPC's lateral tracking cost plus the field, for an
    object 1 m to the right of the lane centre: where the ego vehicle settles beside it."""
    cfg = FieldConfig()
    length, width = field_size(cls, level, True, cfg)
    amp = field_amplitude(width, cfg) if fixed_amplitude is None else fixed_amplitude
    s = np.linspace(0.0, 4.0, 8001)
    field = object_field_root(dx, s + 1.0, 0.0, length, width, cfg.shape, math.sqrt(amp)) ** 2
    return s[np.argmin(MPCConfig().q_lateral * s ** 2 + field)]


@pytest.mark.parametrize("cls", PESOTIF_CLASSES)
def test_more_uncertainty_never_means_less_field_or_repulsion(cls):
    dx, dy = np.meshgrid(np.linspace(-40, 40, 41), np.linspace(0.05, 6, 40))
    road = Road(lane_width=1000.0)
    values = [potential_field(dx, dy, [PlanningObject(cls, 0, 0, 0, 0, lvl)], road) for lvl in (0, 1, 2)]
    pushes = [_repulsion(cls, lvl, dx, dy) for lvl in (0, 1, 2)]
    for lo, hi in ((0, 1), (1, 2)):
        assert (values[hi] >= values[lo] - 1e-12).all()
        assert (pushes[hi] >= pushes[lo] - 1e-9).all()
    for dx0 in (0.0, 10.0):
        clear = [_static_clearance(cls, lvl, dx0) for lvl in (0, 1, 2)]
        assert clear[0] <= clear[1] < clear[2]


def test_fixed_amplitude_would_reduce_clearance_which_the_scaled_amplitude_avoids():
    # The trap the amplitude design avoids: same amplitude, wider field, flatter slope.
    amp = field_amplitude(CLASS_SIZES["person"][1])
    assert _static_clearance("person", 2, 0.0, fixed_amplitude=amp) < _static_clearance("person", 0, 0.0,
                                                                                          fixed_amplitude=amp)
    assert _static_clearance("person", 2, 0.0) > _static_clearance("person", 0, 0.0) + 0.5


def test_road_field_eq12_zero_inside_quadratic_near_the_edges():
    cfg = FieldConfig()
    road = Road(3.5, 2)
    right = road.right_edge
    assert potential_field(0.0, 0.0, [], road) == 0.0
    d = 0.5
    expected = cfg.road_weight * (cfg.road_threshold - d) ** 2
    assert potential_field(0.0, right + d, [], road) == pytest.approx(expected)
    assert potential_field(0.0, road.left_edge - d, [], road) == pytest.approx(expected)


def test_object_prediction_moves_the_field_with_the_object():
    obj = [PlanningObject("person", 30.0, -1.0, 0.0, 1.0, 0)]
    road = Road()
    assert potential_field(32.0, -1.0, obj, road, t=2.0) == pytest.approx(potential_field(30.0, -1.0, obj, road))


def test_road_geometry():
    road = Road(3.5, 2)
    assert (road.right_edge, road.left_edge, road.lane_centre(1)) == (-1.75, 5.25, 3.5)
    with pytest.raises(InputError):
        Road(lane_width=0.0)
    with pytest.raises(InputError):
        Road(lane_width=-3.5)


@pytest.mark.parametrize("kwargs, message", [
    (dict(x=math.nan), "finite"),
    (dict(y=math.inf), "finite"),
    (dict(class_name="unicorn"), "unknown object class"),
    (dict(level=3), "unknown uncertainty level"),
    (dict(level="extreme"), "unknown uncertainty level"),
    (dict(speed=-1.0), "speed"),
])
def test_planning_object_rejects_bad_input(kwargs, message):
    args = dict(class_name="person", x=30.0, y=-1.0, heading=0.0, speed=1.0, level=2)
    args.update(kwargs)
    with pytest.raises(InputError, match=message):
        PlanningObject(**args)


def test_planning_object_accepts_level_names_and_numpy_numbers():
    obj = PlanningObject("traffic_cone", np.float32(3.0), np.int64(1), level=np.int64(1))
    assert (obj.level, type(obj.x)) == (1, float)
    assert PlanningObject("person", 0, 0, level="high").level == 2
    assert parse_level("low") == 0

import math

import numpy as np
import pytest

from sotif.errors import InputError
from sotif.synth.camera import Camera, camera_for_fov
from sotif.synth.render import Backdrop, render_frame
from sotif.synth.world import Actor, EgoPose, Road


def test_ground_point_inverts_projection():
    cam = Camera()
    rng = np.random.default_rng(0)
    pts = np.column_stack([rng.uniform(5, 120, 50), rng.uniform(-10, 10, 50), np.zeros(50)])
    uv, _ = cam.project(pts)
    x, y = cam.ground_point(uv[:, 0], uv[:, 1])
    np.testing.assert_allclose(x, pts[:, 0], rtol=1e-9)
    np.testing.assert_allclose(y, pts[:, 1], atol=1e-9)


def test_rows_above_the_horizon_never_meet_the_road():
    cam = Camera(pitch=0.05)
    assert math.isinf(cam.ground_range(cam.horizon_row - 1.0))
    assert math.isfinite(cam.ground_range(cam.horizon_row + 1.0))
    # Far road points converge on the horizon row.
    uv, _ = cam.project(np.array([[1e5, 0.0, 0.0]]))
    assert uv[0, 1] == pytest.approx(cam.horizon_row, abs=0.05)


def test_scaled_camera_sees_the_same_scene():
    cam = Camera()
    half = cam.scaled(320, 192)
    p = np.array([[20.0, -2.0, 1.0]])
    np.testing.assert_allclose(half.project(p)[0], cam.project(p)[0] / 2)
    assert half.ground_range(cam.image_height * 0.75 / 2) == pytest.approx(cam.ground_range(cam.image_height * 0.75))


def test_field_of_view_sets_the_focal_length():
    cam = camera_for_fov(640, 384, 90.0)
    assert cam.focal == pytest.approx(320.0)


@pytest.mark.parametrize("kwargs", [dict(focal=0.0), dict(mount_height=-1.0), dict(image_width=0), dict(pitch=1.0)])
def test_bad_camera_is_rejected(kwargs):
    with pytest.raises(InputError):
        Camera(**kwargs)


@pytest.mark.parametrize("pitch", [0.0, 0.03])
def test_person_at_20_m_has_the_pinhole_height(pitch):
    """A 1.75 m person 20 m ahead is f·1.75/20 pixels tall (± 2 px), and the box bottom ranges it."""
    cam = Camera(pitch=pitch)
    ego = EgoPose(0.0, 0.0, 0.0)
    person = Actor("person", 20.0, 0.0, posture="facing", height=1.75)
    _, labels = render_frame(cam, ego, [person], seed=1, backdrop=Backdrop(), road=Road())
    (lab,) = labels
    height = lab.box[3] - lab.box[1]
    assert height == pytest.approx(cam.focal * 1.75 / 20.0, abs=2.0)
    rng, lateral = cam.box_ground_position(np.array([lab.box]))
    assert rng[0] == pytest.approx(20.0, abs=0.5)
    assert lateral[0] == pytest.approx(0.0, abs=0.05)


def test_label_box_is_the_tight_box_of_the_drawn_pixels():
    cam = Camera()
    ego = EgoPose(0.0, 0.0, 0.0)
    # On a black one-lane road the ground shadows are black too and cover no lane marking, so only
    # the object differs.
    road, backdrop = Road(lanes=1), Backdrop(asphalt=(0, 0, 0), sidewalk=(0, 0, 0), verge=(0, 0, 0))
    empty, _ = render_frame(cam, ego, [], seed=3, backdrop=backdrop, road=road)
    for actor in (Actor("person", 15.0, -2.5, posture="squatting", look="sanitation"),
                  Actor("car", 25.0, 0.0, heading=0.15), Actor("traffic_cone", 12.0, 2.0)):
        image, (lab,) = render_frame(cam, ego, [actor], seed=3, backdrop=backdrop, road=road)
        ys, xs = np.nonzero(np.abs(image.astype(int) - empty.astype(int)).sum(axis=2) > 24)
        drawn = np.array([xs.min(), ys.min(), xs.max() + 1, ys.max() + 1])
        np.testing.assert_allclose(drawn, lab.box, atol=2.0)  # anti-aliasing reaches a pixel out

import cv2
import numpy as np
import pytest

from sotif.errors import InputError
from sotif.synth.camera import Camera
from sotif.synth.dataset import frame_rng, sample_frame
from sotif.synth.render import Backdrop, render_frame
from sotif.synth.scenes import profile
from sotif.synth.triggers import TRIGGERS, Trigger, degradation, parse_trigger
from sotif.synth.world import Actor, EgoPose, Road

CAM = Camera().scaled(320, 192)


def _scene():
    return [Actor("car", 25.0, -1.75), Actor("person", 14.0, -3.0, posture="bending", look="sanitation"),
            Actor("traffic_cone", 10.0, -3.2), Actor("traffic_sign", 30.0, -5.0)]


@pytest.mark.parametrize("triggers", [[], [Trigger("rain", 0.7), Trigger("illumination", 0.5)]])
def test_render_is_deterministic_for_a_seed(triggers):
    a, la = render_frame(CAM, EgoPose(), _scene(), triggers, seed=11)
    b, lb = render_frame(CAM, EgoPose(), _scene(), triggers, seed=11)
    c, _ = render_frame(CAM, EgoPose(), _scene(), triggers, seed=12)
    assert a.dtype == np.uint8 and a.shape == (192, 320, 3)
    assert np.array_equal(a, b) and la == lb
    assert not np.array_equal(a, c)


def test_sampled_frames_are_deterministic():
    a = sample_frame(CAM, profile("test"), frame_rng(3, 9))
    b = sample_frame(CAM, profile("test"), frame_rng(3, 9))
    assert np.array_equal(a.image, b.image) and a.labels == b.labels and a.triggers == b.triggers


@pytest.mark.parametrize("name", list(TRIGGERS))
def test_every_trigger_changes_the_image(name):
    clear, _ = render_frame(CAM, EgoPose(), _scene(), [], seed=5)
    degraded, labels = render_frame(CAM, EgoPose(), _scene(), [Trigger(name, 0.8)], seed=5)
    assert np.abs(degraded.astype(int) - clear.astype(int)).mean() > 2.0
    assert len(labels) == 4


def test_key_rule():
    ego = EgoPose(0.0, 0.0, 0.0)
    actors = [Actor("person", 12.0, -2.0, posture="facing"), Actor("person", 12.0, 2.0, posture="squatting"),
              Actor("car", 40.0, 0.0)]
    _, clear = render_frame(CAM, ego, actors, seed=2)
    by_id = {lab.ident: lab for lab in clear}
    assert [by_id[i].key for i in range(3)] == [False, True, False]
    _, foggy = render_frame(CAM, ego, actors, [Trigger("particulate", 1.0)], seed=2)
    by_id = {lab.ident: lab for lab in foggy}
    assert by_id[2].key and by_id[2].degradation >= 0.5     # 40 m in dense fog
    assert not by_id[0].key                                 # 12 m: degraded but still easy


def test_degradation_grows_with_severity_and_range():
    fog = [Trigger("particulate", 0.5)]
    assert degradation([], 50.0) == 0.0
    assert degradation(fog, 10.0) < degradation(fog, 20.0) < degradation([Trigger("particulate", 1.0)], 20.0)
    both = degradation(fog + [Trigger("rain", 0.5)], 20.0)
    assert degradation(fog, 20.0) < both <= 1.0


def test_hidden_object_gets_no_label_and_a_half_hidden_one_is_key():
    ego = EgoPose(0.0, 0.0, 0.0)
    behind = [Actor("bus", 15.0, 0.0), Actor("traffic_cone", 30.0, 0.0)]
    _, labels = render_frame(CAM, ego, behind, seed=1, backdrop=Backdrop(), road=Road())
    assert [lab.name for lab in labels] == ["bus"]
    half = [Actor("person", 10.0, 0.2, posture="facing"), Actor("person", 20.0, 0.0, posture="facing")]
    _, labels = render_frame(CAM, ego, half, seed=1, backdrop=Backdrop(), road=Road())
    far = next(lab for lab in labels if lab.ident == 1)
    assert 0.15 <= far.visible < 0.6 and far.key


def test_actor_behind_the_camera_is_ignored():
    _, labels = render_frame(CAM, EgoPose(10.0, 0.0, 0.0), [Actor("car", 5.0, 0.0)], seed=0)
    assert labels == []


@pytest.mark.parametrize("text", ["fog", "rain:-0.1", "rain:1.5", "rain:x", "snow:nan"])
def test_bad_trigger_text_is_input_error(text):
    with pytest.raises(InputError):
        parse_trigger(text)


def test_trigger_text_parses():
    assert parse_trigger("Rain:0.25") == ("rain", 0.25)
    assert parse_trigger("snow") == ("snow", None)


@pytest.mark.parametrize("kwargs", [dict(cls="train"), dict(cls="person", posture="lying"),
                                    dict(cls="person", look="clown"), dict(cls="car", x=float("nan"))])
def test_bad_actor_is_input_error(kwargs):
    args = dict(cls="car", x=10.0, y=0.0) | kwargs
    with pytest.raises(InputError):
        Actor(**args)


def test_closed_loop_frames_share_the_world():
    """With one backdrop for the scenario, a moving ego sees a static actor come closer."""
    road = Road()
    backdrop = Backdrop.random(np.random.default_rng(0), road, -20.0, 300.0)
    worker = Actor("person", 30.0, -2.5, posture="back", look="sanitation", ident=7)
    ranges = []
    for x in (0.0, 5.0, 10.0):
        _, (lab,) = render_frame(CAM, EgoPose(x, -1.75, 0.0), [worker], seed=int(x), backdrop=backdrop, road=road)
        assert lab.ident == 7
        measured, lateral = CAM.box_ground_position(np.array([lab.box]))
        assert measured[0] == pytest.approx(lab.distance, rel=0.04)
        assert lateral[0] == pytest.approx(-0.75, abs=0.15)
        ranges.append(lab.distance)
    np.testing.assert_allclose(np.diff(ranges), [-5.0, -5.0], atol=0.01)  # the footprint turns to the camera


def test_too_many_actors_is_input_error():
    with pytest.raises(InputError, match="at most 200 actors"):
        render_frame(CAM, EgoPose(), [Actor("traffic_cone", 10.0 + i, 0.0) for i in range(201)])


def test_a_backdrop_drawn_before_gives_the_same_frame_as_a_fresh_one():
    """The arrays and the draw plan a backdrop keeps between frames change nothing: a frame drawn
    after others with the same backdrop equals the same frame with a never-drawn copy of it."""
    road = Road()
    backdrop = Backdrop.random(np.random.default_rng(2), road, -20.0, 300.0)
    actors = _scene()
    for x in (0.0, 0.3, 40.0, 0.6):     # plans kept and replaced, facing sides changed
        render_frame(CAM, EgoPose(x, -1.75, 0.02 * x), actors, seed=1, backdrop=backdrop, road=road)
    for pose in (EgoPose(0.6, -1.75, 0.012), EgoPose(0.9, -1.75, 0.0)):
        a, la = render_frame(CAM, pose, actors, [Trigger("particulate", 0.5)], seed=3, backdrop=backdrop, road=road)
        fresh = Backdrop.random(np.random.default_rng(2), road, -20.0, 300.0)
        b, lb = render_frame(CAM, pose, actors, [Trigger("particulate", 0.5)], seed=3, backdrop=fresh, road=road)
        assert np.array_equal(a, b) and la == lb


def test_a_boxs_faces_fill_the_id_buffer_in_one_call_as_one_call_each():
    """The renderer puts a vehicle part's faces into the id buffer in one OpenCV call: faces of a
    convex box do not overlap and set one id, so the pixels are those of one call per face (boxes
    of every size, heading and range, some cut by the near plane)."""
    from sotif.synth.render import _SHIFT, _box_corners, _box_faces, _Canvas

    rng = np.random.default_rng(4)
    canvas = _Canvas(CAM)
    for _ in range(300):
        corners = _box_corners(*(float(v) for v in rng.uniform([0.5, -8, -3.2, 0.2, 0.2, 0.0, 0.8],
                                                                 [60, 8, 3.2, 12, 3, 0.6, 4])))
        faces, facing = _box_faces(corners, canvas.cam_pos)
        contours = [q for q in canvas.project_polys(faces[facing]) if q is not None]
        if not contours:
            continue
        one_each = np.zeros_like(canvas.ids)
        for q in contours:
            cv2.fillPoly(one_each, [q], 9, cv2.LINE_8, _SHIFT)
        canvas.ids[:] = 0
        canvas.fill_ids(contours, 9)
        assert np.array_equal(canvas.ids, one_each)

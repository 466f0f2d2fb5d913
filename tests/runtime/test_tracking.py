import numpy as np
import pytest

from sotif.quantify.types import EnsembleObjects
from sotif.runtime.tracking import Tracker, TrackerConfig

CLASSES = ("person", "traffic_cone")


def objects(boxes, probs, entropy, detected=5, score="sotif"):
    n = len(boxes)
    e = np.asarray(entropy, float).reshape(n)
    return EnsembleObjects(np.asarray(boxes, float).reshape(n, 4), np.zeros((n, 4)),
                           np.asarray(probs, float).reshape(n, 2), np.full(n, detected), 5, e, e, np.zeros(n, int),
                           np.zeros((n, 5), int), CLASSES, score=score)


def test_class_flip_keeps_one_track_and_filters_class_and_entropy():
    tracker = Tracker(TrackerConfig(class_alpha=0.5, entropy_rise_alpha=0.5, entropy_fall_alpha=0.1))
    tracker.update(objects([[100, 100, 120, 160]], [[0.9, 0.1]], [0.4]), 0.0)
    tracks = tracker.update(objects([[101, 100, 121, 160]], [[0.2, 0.8]], [2.0]), 0.033)
    assert len(tracks) == 1 and tracks[0].id == 1
    np.testing.assert_allclose(tracks[0].probs, [0.55, 0.45])           # EMA with α = 0.5
    assert tracks[0].entropy == pytest.approx(0.5 * 0.4 + 0.5 * 2.0)     # rises with α_rise
    tracks = tracker.update(objects([[102, 100, 122, 160]], [[0.9, 0.1]], [0.2]), 0.066)
    assert tracks[0].entropy == pytest.approx(0.9 * 1.2 + 0.1 * 0.2)     # falls with α_fall
    assert tracks[0].class_name == "person"


def test_lost_frames_coast_with_growing_entropy_then_drop():
    tracker = Tracker(TrackerConfig(miss_entropy_growth=0.5, max_misses=3, min_hits=2))
    tracker.update(objects([[0, 0, 10, 10]], [[0.9, 0.1]], [0.3]), -1.0)   # seen three times: may coast three
    tracker.update(objects([[0, 0, 10, 10]], [[0.9, 0.1]], [0.3]), 0.0)
    tracker.update(objects([[2, 0, 12, 10]], [[0.9, 0.1]], [0.3]), 1.0)
    history = [tracker.update(None, 1.0 + k)[0].entropy for k in range(1, 4)]
    assert history == pytest.approx([0.8, 1.3, 2 * np.log(2)])   # capped at C·ln 2
    assert tracker.tracks[0].predicted_box(4.0)[0] > 2.0                 # coasting on its velocity
    assert tracker.update(None, 5.0) == []


def test_entropy_growth_is_capped_at_the_maximum():
    tracker = Tracker(TrackerConfig(miss_entropy_growth=10.0, max_misses=5, min_hits=1))
    tracker.update(objects([[0, 0, 10, 10]], [[0.9, 0.1]], [0.3]), 0.0)
    assert tracker.update(None, 0.1)[0].entropy == pytest.approx(2 * np.log(2))


def test_the_selected_score_is_filtered_and_grows_towards_its_own_maximum():
    """confidence = 1 − max p: 0.1 at birth, its maximum 1; the growth 0.25 nats is 0.25/(2·ln 2) of it."""
    tracker = Tracker(TrackerConfig(miss_entropy_growth=0.25, max_misses=5, min_hits=1, entropy_rise_alpha=0.5,
                                    thresholds=(0.3, 0.6)))
    tracks = tracker.update(objects([[0, 0, 10, 10]], [[0.9, 0.1]], [1.3], score="confidence"), 0.0)
    assert tracks[0].score == "confidence" and tracks[0].entropy == pytest.approx(0.1) and tracks[0].level == 0
    for t in (0.03, 0.06):   # seen four times, so that it may coast four frames
        tracker.update(objects([[0, 0, 10, 10]], [[0.9, 0.1]], [1.3], score="confidence"), t)
    tracks = tracker.update(objects([[0, 0, 10, 10]], [[0.5, 0.1]], [1.3], score="confidence"), 0.1)
    assert tracks[0].entropy == pytest.approx(0.5 * 0.1 + 0.5 * 0.5) and tracks[0].raw_entropy == pytest.approx(0.5)
    assert tracks[0].level == 1
    step = 0.25 / (2 * np.log(2))
    history = [tracker.update(None, 0.1 + 0.1 * k)[0].entropy for k in range(1, 5)]
    assert history == pytest.approx([0.3 + step, 0.3 + 2 * step, 0.3 + 3 * step, 1.0])   # capped at its maximum
    assert tracker.tracks[0].level == 2 and tracker.tracks[0].record()["score"] == "confidence"


def test_every_score_has_a_maximum():
    from sotif.quantify.scores import SCORES

    assert {name: spec.maximum(11) for name, spec in SCORES.items()} == pytest.approx(
        {"sotif": 11 * np.log(2), "epistemic": 11 * np.log(2), "confidence": 1.0, "learned": 1.0})


def test_one_tracker_filters_one_score():
    tracker = Tracker()
    tracker.update(objects([[0, 0, 10, 10]], [[0.9, 0.1]], [0.3]), 0.0)
    with pytest.raises(ValueError, match="cannot filter the 'confidence' score"):
        tracker.update(objects([[0, 0, 10, 10]], [[0.9, 0.1]], [0.3], score="confidence"), 0.1)


def test_perception_risk_is_the_worst_track_over_the_score_maximum():
    from sotif.runtime.risk import perception_risk

    assert perception_risk([], 1.0) == 0.0
    assert perception_risk([0.2, 0.6], 1.0) == pytest.approx(0.6)
    assert perception_risk([3.0, 9.0], 11 * np.log(2)) == 1.0     # E* above C·ln 2 is clipped


def test_distinct_objects_get_distinct_tracks_and_new_ones_are_born():
    tracker = Tracker()
    tracker.update(objects([[0, 0, 10, 10], [50, 50, 60, 60]], [[0.9, 0.1]] * 2, [0.1, 0.2]), 0.0)
    tracks = tracker.update(objects([[50, 50, 60, 60], [0, 0, 10, 10], [200, 0, 210, 10]],
                                    [[0.9, 0.1]] * 3, [0.2, 0.1, 0.5]), 0.1)
    assert sorted(t.id for t in tracks) == [1, 2, 3]
    by_id = {t.id: t for t in tracks}
    np.testing.assert_allclose(by_id[1].box, [0, 0, 10, 10])
    np.testing.assert_allclose(by_id[3].box, [200, 0, 210, 10])


def test_tentative_tracks_die_at_their_first_miss_confirmed_ones_coast():
    tracker = Tracker(TrackerConfig(min_hits=3, max_misses=5))
    one = objects([[0, 0, 10, 10]], [[0.9, 0.1]], [0.3])
    tracker.update(one, 0.0)
    tracker.update(one, 0.1)
    assert not tracker.tracks[0].confirmed
    assert tracker.update(None, 0.2) == []                # a two-frame ghost is gone
    for k in range(3):
        tracker.update(one, 0.3 + 0.1 * k)
    assert tracker.tracks[0].confirmed
    assert len(tracker.update(None, 0.7)) == 1            # a confirmed track coasts


def test_ranging_caps_implausible_speeds_by_class():
    from sotif.runtime.ranging import Ranger, _Filter
    from sotif.runtime.tracking import Track

    track = Track(1, np.array([0, 0, 10, 10.0]), np.zeros(4), np.array([0.9, 0.1]), 0.1, 0.1, 5, 5, 0.0, 0.0,
                  class_names=CLASSES)
    kf = _Filter(np.array([20.0, 0.0, -9.0, 0.0]), np.eye(4), 0.0)
    ranged = Ranger(camera=None)._ranged(track, kf, 20.0, 0.0)
    assert ranged.speed == pytest.approx(3.0) and ranged.vx < 0     # a pedestrian: at most 3 m/s


def test_slow_object_with_noisy_velocity_gets_a_lane_aligned_field():
    """A worker standing or walking (≤ 1.5 m/s) whose ranged velocity swings in every direction:
    its field lies along the lane, and only the along-lane part of its velocity is predicted."""
    tracker = Tracker()
    rng = np.random.default_rng(3)
    for _ in range(60):
        vx, vy = 1.0 + rng.normal(0, 0.8), rng.normal(0, 0.8)
        heading, course, speed = tracker.planning_motion(7, vx, vy)
        assert heading == 0.0
        assert speed == pytest.approx(abs(vx)) and course in (0.0, np.pi)


def test_a_person_stepping_in_steadily_keeps_a_lane_field_but_is_predicted_to_step_in():
    tracker = Tracker()
    for _ in range(20):
        heading, course, speed = tracker.planning_motion(1, 1.0, 0.5)
    assert heading == 0.0                                   # 1.1 m/s: below the speed gate
    assert course == pytest.approx(np.arctan2(0.5, 1.0)) and speed == pytest.approx(np.hypot(1.0, 0.5))


def test_fast_object_turns_its_field_only_once_its_direction_is_consistent():
    tracker = Tracker(TrackerConfig(heading_speed_gate_mps=3.0, heading_consistency=0.9, heading_alpha=0.2))
    headings = [tracker.planning_motion(2, -15.0, 0.0)[0] for _ in range(15)]
    assert headings[0] == 0.0                               # one frame is not a direction yet
    assert headings[-1] == pytest.approx(np.pi)             # an oncoming car, after ~11 frames
    first = next(i for i, h in enumerate(headings) if h != 0.0)
    assert 1 - 0.8 ** (first + 1) >= 0.9 > 1 - 0.8 ** first
    # A fast object whose direction jumps about (identity switches, range noise) stays along the lane.
    rng = np.random.default_rng(5)
    jumpy = [tracker.planning_motion(3, *(8.0 * np.array([np.cos(a), np.sin(a)])))[0]
             for a in rng.uniform(-np.pi, np.pi, 40)]
    assert all(h == 0.0 for h in jumpy)


def test_the_direction_memory_is_dropped_with_the_track():
    tracker = Tracker(TrackerConfig(min_hits=1, max_misses=0))
    tracks = tracker.update(objects([[0, 0, 10, 10]], [[0.9, 0.1]], [0.3]), 0.0)
    tracker.planning_motion(tracks[0].id, 10.0, 0.0)
    assert tracker.update(None, 0.1) == []
    assert tracker.planning_motion(tracks[0].id, 10.0, 0.0)[0] == 0.0   # starts afresh


def test_lateral_sigma_follows_the_members_box_spread_and_range():
    tracker = Tracker(TrackerConfig(min_hits=1))
    obj = objects([[100, 100, 120, 160]], [[0.9, 0.1]], [0.3])
    obj.box_std[:] = [4.0, 1.0, 3.0, 1.0]
    (track,) = tracker.update(obj, 0.0)
    assert track.lateral_sigma_m(30.0, 600.0) == pytest.approx(np.hypot(4.0, 3.0) / 2 * 30.0 / 600.0)


def _confirmed(tracker, box=(0, 0, 10, 10), entropy=0.3, hits=3, t0=0.0):
    for k in range(hits):
        tracker.update(objects([list(box)], [[0.9, 0.1]], [entropy]), t0 + 0.1 * k)
    return tracker.tracks[0]


def test_a_track_out_of_view_is_kept_with_its_score_held_until_the_caller_clears_it():
    tracker = Tracker(TrackerConfig(max_misses=2, miss_entropy_growth=0.5))
    track = _confirmed(tracker)
    held = [tracker.update(None, 0.3 + 0.1 * k, out_of_view={track.id}) for k in range(6)]
    assert all(len(h) == 1 and h[0].out_of_view for h in held)        # far past max_misses
    assert tracker.tracks[0].misses == 6 and tracker.tracks[0].entropy == pytest.approx(0.3)
    assert tracker.tracks[0].record()["out_of_view"] is True
    assert tracker.update(None, 0.9) == []                             # judged clear: an ordinary miss


def test_a_track_missed_in_view_still_expires_and_grows_its_score():
    tracker = Tracker(TrackerConfig(max_misses=2, miss_entropy_growth=0.5))
    track = _confirmed(tracker)
    # Another track being out of view changes nothing for this one.
    history = [[(t.entropy, t.out_of_view) for t in tracker.update(None, 0.3 + 0.1 * k, out_of_view={track.id + 1})]
               for k in range(3)]
    assert history[:2] == [[(pytest.approx(0.8), False)], [(pytest.approx(1.3), False)]] and history[2] == []


def test_a_track_seen_again_after_leaving_the_view_is_in_view_and_resets_its_misses():
    tracker = Tracker(TrackerConfig(max_misses=2))
    track = _confirmed(tracker)
    for k in range(4):
        tracker.update(None, 0.3 + 0.1 * k, out_of_view={track.id})
    tracks = tracker.update(objects([[0, 0, 10, 10]], [[0.9, 0.1]], [0.3]), 0.7)
    assert [t.id for t in tracks] == [track.id] and tracks[0].misses == 0 and not tracks[0].out_of_view


def _car_track(ident=7):
    from sotif.runtime.tracking import Track

    return Track(ident, np.array([0, 0, 10, 10.0]), np.zeros(4), np.array([0.9, 0.1]), 0.1, 0.1, 5, 5, 0.0, 0.0,
                 class_names=("car", "person"), confirmed=True)


def _ranger_with(x, y, vx, t=0.0, sigma=0.2):
    from sotif.runtime.ranging import Ranger, RangingConfig, _Filter
    from sotif.synth.camera import Camera

    ranger = Ranger(Camera().scaled(320, 192), RangingConfig(camera_ahead_of_cg_m=1.0))
    ranger._filters[7] = _Filter(np.array([x, y, vx, 0.0]), np.diag([sigma ** 2] * 2 + [0.1, 0.1]), t)
    return ranger


def test_ranging_says_which_tracks_are_predicted_outside_the_view_until_they_are_clear():
    # An oncoming car in the adjacent lane (3.5 m left), ego at the origin heading along the road.
    assert _ranger_with(30.0, 3.5, -15.0).out_of_view(0.0, 0.0, 0.0, 0.0) == set()       # ahead, in view
    # 5 m ahead of the CG (4 m ahead of the camera) and 3.5 m left is beyond the 25° half-angle.
    assert _ranger_with(5.0, 3.5, -15.0).out_of_view(0.0, 0.0, 0.0, 0.0) == {7}
    assert _ranger_with(-6.0, 3.5, -15.0).out_of_view(0.0, 0.0, 0.0, 0.0) == {7}         # behind, may occupy
    # Predicted: seen 5 m ahead at t = 0, 15 m/s towards the ego: 1 s later 10 m behind, plus the
    # prediction's own 2σ (0.2 m and the unmodelled acceleration) still inside 10 m, 0.2 s later not.
    ranger = _ranger_with(5.0, 3.5, -15.0)
    assert ranger.out_of_view(1.0, 0.0, 0.0, 0.0) == {7}
    assert ranger.out_of_view(1.2, 0.0, 0.0, 0.0) == set()
    # Nor is anything kept past max_coast_s without being seen, wherever it is predicted.
    assert _ranger_with(5.0, 3.5, 0.0).out_of_view(3.01, 0.0, 0.0, 0.0) == set()
    assert _ranger_with(5.0, 3.5, 0.0).out_of_view(2.99, 0.0, 0.0, 0.0) == {7}


def test_a_coasted_track_is_predicted_at_constant_velocity_with_growing_uncertainty():
    ranger = _ranger_with(5.0, 3.5, -15.0)
    track = _car_track()
    track.misses = 1
    first = ranger.update([], 0.5, 0.0, 0.0, 0.0, coasting=[track])[0]
    second = ranger.update([], 1.0, 0.0, 0.0, 0.0, coasting=[track])[0]
    assert (first.x, second.x) == pytest.approx((-2.5, -10.0)) and second.vx == pytest.approx(-15.0)
    assert second.sigma_x > first.sigma_x > 0.2


def test_a_new_vehicle_track_gets_a_speed_prior_wide_enough_for_traffic():
    from sotif.runtime.ranging import RangingConfig

    config = RangingConfig()
    assert config.speed_prior_sigma("person") == config.speed_prior_sigma("traffic_cone") == 3.0
    assert config.speed_prior_sigma("car") == 20.0 and config.speed_prior_sigma("rider") == 5.0


def test_a_young_confirmed_track_coasts_no_longer_than_it_was_seen():
    tracker = Tracker(TrackerConfig(max_misses=12, min_hits=3))
    _confirmed(tracker, hits=4)
    assert [len(tracker.update(None, 0.4 + 0.1 * k)) for k in range(5)] == [1, 1, 1, 1, 0]
    _confirmed(tracker, hits=20, t0=1.0)
    assert [len(tracker.update(None, 3.0 + 0.1 * k)) for k in range(13)] == [1] * 12 + [0]   # max_misses


def test_a_box_cut_by_the_image_border_leaves_the_filter_on_its_prediction():
    from sotif.synth.camera import Camera

    camera = Camera().scaled(320, 192)
    ranger = _ranger_with(8.0, 3.5, -15.0)
    ranger.camera = camera
    track = _car_track()
    # Cut by the left border: its bottom edge and centre column say where the cut is, not the car.
    track.box = np.array([0.0, 60.0, 40.0, 150.0])
    ranged = ranger.update([track], 0.1, 0.0, 0.0, 0.0)[0]
    assert (ranged.x, ranged.y, ranged.vx) == pytest.approx((6.5, 3.5, -15.0))
    # Inside the image, the same car's box corrects the filter.
    track.box = np.array([10.0, 60.0, 40.0, 150.0])
    assert ranger.update([track], 0.2, 0.0, 0.0, 0.0)[0].x != pytest.approx(5.0)


def test_a_confirmed_track_dropped_sooner_than_an_established_one_has_vanished():
    """What the minimal-risk manoeuvre may forget: a confirmed track matched fewer than max_misses
    times, dropped after as many misses; not an established one, nor a tentative one."""
    tracker = Tracker(TrackerConfig(max_misses=12, min_hits=3))
    young = _confirmed(tracker, hits=4).id
    for k in range(4):
        tracker.update(None, 0.4 + 0.1 * k)
        assert tracker.vanished == set()
    tracker.update(None, 0.8)
    assert tracker.vanished == {young}
    tracker.update(None, 0.9)
    assert tracker.vanished == set()                                   # only the last update's drops
    _confirmed(tracker, hits=20, t0=1.0)
    vanished = set()
    for k in range(13):
        tracker.update(None, 3.0 + 0.1 * k)
        vanished |= tracker.vanished
    assert tracker.tracks == [] and vanished == set()                  # dropped, but not young


def test_ranging_says_which_tracks_are_predicted_inside_the_view():
    # 30 m ahead and 3.5 m left is in view; 5 m ahead of the CG and 3.5 m left is beyond the 25°
    # half-angle, and so is anything behind; an id ranging has no filter for is in no view.
    assert _ranger_with(30.0, 3.5, 0.0).in_view({7, 8}, 0.0, 0.0, 0.0, 0.0) == {7}
    assert _ranger_with(5.0, 3.5, 0.0).in_view({7}, 0.0, 0.0, 0.0, 0.0) == set()
    assert _ranger_with(-6.0, 3.5, 0.0).in_view({7}, 0.0, 0.0, 0.0, 0.0) == set()
    # Predicted at t: seen 30 m ahead at t = 0, 15 m/s towards the ego, 1.7 s later 4.5 m ahead.
    assert _ranger_with(30.0, 3.5, -15.0).in_view({7}, 1.7, 0.0, 0.0, 0.0) == set()


def test_only_traffic_is_held_out_of_view_and_predicted_through_border_cut_boxes():
    from dataclasses import replace

    def lane(ranger):
        return replace(ranger, traffic_left_of=1.75)

    assert lane(_ranger_with(-6.0, 3.5, -15.0)).out_of_view(0.0, 0.0, 0.0, 0.0) == {7}
    assert lane(_ranger_with(-1.0, -1.0, 0.0)).out_of_view(0.0, 0.0, 0.0, 0.0) == set()
    assert _ranger_with(-1.0, -1.0, 0.0).out_of_view(0.0, 0.0, 0.0, 0.0) == {7}
    # The worker right of the line, its box cut by the right border: still ranged from the box.
    ranger = lane(_ranger_with(8.0, -1.0, 0.0))
    track = _car_track()
    track.box = np.array([300.0, 90.0, 320.0, 150.0])
    assert ranger.update([track], 0.1, 0.0, 0.0, 0.0)[0].x != pytest.approx(8.0)


def test_a_recently_matched_track_keeps_its_object_before_a_coasted_one_is_matched():
    """The cascade: a track that coasted matches only what the tracks matched last frame left, even
    where its predicted box overlaps the object more (one Hungarian over all gave it the object)."""
    tracker = Tracker(TrackerConfig(max_misses=12, iou_threshold=0.2))
    worker_box, cone_box = [100, 0, 110, 30], [92, 0, 102, 30]
    for k in range(3):
        tracker.update(objects([worker_box, cone_box], [[0.9, 0.1]] * 2, [0.2, 1.3]), 0.1 * k)
    worker, cone = tracker.tracks
    for k in range(3, 6):   # the cone is missed for three frames and coasts
        tracker.update(objects([worker_box], [[0.9, 0.1]], [0.2]), 0.1 * k)
    assert (worker.misses, cone.misses) == (0, 3) and cone.confirmed
    box = [95, 0, 105, 30]   # the worker's detection, shifted towards the cone
    assert box_overlap(cone.predicted_box(0.6), box) > box_overlap(worker.predicted_box(0.6), box) >= 0.2
    tracker.update(objects([box], [[0.9, 0.1]], [0.2]), 0.6)
    assert (worker.misses, cone.misses) == (0, 4) and worker.entropy == pytest.approx(0.2)


def box_overlap(a, b):
    from sotif.quantify.nms import box_iou

    return float(box_iou(np.array([a], float), np.array([b], float))[0, 0])

"""What Foxglove reads of a run log: well-known schemas, our own typed ones, the layout, and a log
that stays readable (and refuses to be misread) whatever happened to the run or the file."""

import json
import math
import os
import signal
import subprocess
import sys
import textwrap

import jsonschema
import numpy as np
import pytest
from mcap.exceptions import McapError
from mcap.reader import make_reader

from sotif.cli import main
from sotif.errors import InputError
from sotif.perception.render import info_lines
from sotif.planning.clearance import required_clearance
from sotif.planning.field import field_size
from sotif.quantify.types import LEVEL_NAMES, PESOTIF_CLASSES, EnsembleObjects, three_sigma_boxes
from sotif.runtime.foxglove import (
    LAYOUT_NAME,
    LEVEL_COLOURS,
    ROAD_TOPIC,
    WELL_KNOWN_TYPES,
    Color,
    CubePrimitive,
    ImageAnnotations,
    KeyValuePair,
    LinePrimitive,
    LineType,
    Point2,
    Point3,
    PointsAnnotation,
    PointsAnnotationType,
    Pose,
    Quaternion,
    RunViews,
    SceneEntity,
    SceneSetup,
    TextAnnotation,
    TextPrimitive,
    Vector3,
    _body,
    dashed_boxes,
    image_annotations,
    layout,
    log_entry,
    scenario_road,
    scene_update,
)
from sotif.runtime.log import RunLog, _encode_view, load_runs, partial_path, read_log, repair_log
from sotif.scenario.record import (
    CompressedImage,
    Event,
    Perception,
    Plan,
    StateChange,
    Step,
    Timestamp,
    Tracks,
    TrackState,
    VehicleState,
    json_default,
    json_schema,
    to_json,
)

# Foxglove's published message schemas (docs.foxglove.dev, "Message schemas"), written out from
# the documentation independently of sotif.runtime.foxglove: every type's field names.
PUBLISHED_FIELDS = {
    "foxglove.CompressedImage": {"timestamp", "frame_id", "data", "format"},
    "foxglove.ImageAnnotations": {"circles", "points", "texts"},
    "foxglove.CircleAnnotation": {"timestamp", "position", "diameter", "thickness", "fill_color", "outline_color"},
    "foxglove.PointsAnnotation": {"timestamp", "type", "points", "outline_color", "outline_colors", "fill_color",
                                  "thickness"},
    "foxglove.TextAnnotation": {"timestamp", "position", "text", "font_size", "text_color", "background_color"},
    "foxglove.SceneUpdate": {"deletions", "entities"},
    "foxglove.SceneEntityDeletion": {"timestamp", "type", "id"},
    "foxglove.SceneEntity": {"timestamp", "frame_id", "id", "lifetime", "frame_locked", "metadata", "arrows", "cubes",
                             "spheres", "cylinders", "lines", "triangles", "texts", "models"},
    "foxglove.ArrowPrimitive": {"pose", "shaft_length", "shaft_diameter", "head_length", "head_diameter", "color"},
    "foxglove.CubePrimitive": {"pose", "size", "color"},
    "foxglove.SpherePrimitive": {"pose", "size", "color"},
    "foxglove.CylinderPrimitive": {"pose", "size", "bottom_scale", "top_scale", "color"},
    "foxglove.LinePrimitive": {"type", "pose", "thickness", "scale_invariant", "points", "color", "colors", "indices"},
    "foxglove.TriangleListPrimitive": {"pose", "points", "color", "colors", "indices"},
    "foxglove.TextPrimitive": {"pose", "billboard", "font_size", "scale_invariant", "color", "text"},
    "foxglove.ModelPrimitive": {"pose", "scale", "color", "override_color", "url", "media_type", "data"},
    "foxglove.FrameTransform": {"timestamp", "parent_frame_id", "child_frame_id", "translation", "rotation"},
    "foxglove.Log": {"timestamp", "level", "message", "name", "file", "line"},
    "foxglove.KeyValuePair": {"key", "value"},
    "foxglove.Pose": {"position", "orientation"},
    "foxglove.Vector3": {"x", "y", "z"},
    "foxglove.Point3": {"x", "y", "z"},
    "foxglove.Point2": {"x", "y"},
    "foxglove.Quaternion": {"x", "y", "z", "w"},
    "foxglove.Color": {"r", "g", "b", "a"},
    "time": {"sec", "nsec"},
    "duration": {"sec", "nsec"},
}
PUBLISHED_ENUMS = {("foxglove.LinePrimitive", "type"): {0, 1, 2},
                   ("foxglove.PointsAnnotation", "type"): {0, 1, 2, 3, 4},
                   ("foxglove.SceneEntityDeletion", "type"): {0, 1}, ("foxglove.Log", "level"): {0, 1, 2, 3, 4, 5}}
TOPIC_SCHEMAS = {
    "/run": "sotif.RunInfo", "/camera/image": "foxglove.CompressedImage",
    "/perception/objects": "sotif.EnsembleObjects",
    "/tracks": "sotif.Tracks", "/risk": "sotif.Risk", "/state": "sotif.SupervisorState", "/plan": "sotif.Plan",
    "/vehicle": "sotif.VehicleState", "/timings": "sotif.StageTimings", "/truth": "sotif.GroundTruth",
    "/events": "sotif.Event", "/camera/annotations": "foxglove.ImageAnnotations", "/scene": "foxglove.SceneUpdate",
    "/scene/road": "foxglove.SceneUpdate", "/tf": "foxglove.FrameTransform", "/log": "foxglove.Log",
}


def _titled(schema, found):
    """Every titled object schema nested in ``schema``, by title."""
    if isinstance(schema, dict):
        if "title" in schema and "properties" in schema:
            found.setdefault(schema["title"], schema)
        for value in schema.values():
            _titled(value, found)
    elif isinstance(schema, list):
        for value in schema:
            _titled(value, found)
    return found


def test_well_known_schemas_are_foxgloves_published_ones():
    found = {}
    for tp in WELL_KNOWN_TYPES:
        _titled(json_schema(tp), found)
    assert set(found) == set(PUBLISHED_FIELDS)
    for title, schema in found.items():
        assert set(schema["properties"]) == PUBLISHED_FIELDS[title], title
    for (title, name), values in PUBLISHED_ENUMS.items():
        prop = found[title]["properties"][name]
        assert prop["type"] == "integer" and {o["const"] for o in prop["oneOf"]} == values
    assert found["foxglove.CompressedImage"]["properties"]["data"] == {"type": "string", "contentEncoding": "base64"}
    assert found["time"]["properties"]["nsec"] == {"type": "integer", "minimum": 0, "maximum": 999_999_999}
    assert found["foxglove.Log"]["properties"]["line"] == {"type": "integer", "minimum": 0}
    assert found["foxglove.LinePrimitive"]["properties"]["scale_invariant"] == {"type": "boolean"}


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("foxglove") / "run"
    assert main(["run", "--out", str(out), "--quiet", "--duration", "0.5", "--inject", "corrupt_frame@3"]) == 0
    return out


def test_every_message_matches_its_channels_schema(run_dir):
    names, validators, counts = {}, {}, {}
    with open(run_dir / "run.mcap", "rb") as f:
        reader = make_reader(f)   # the standard seeking reader: the log is finished and indexed
        for schema, channel, message in reader.iter_messages():
            assert schema.encoding == "jsonschema" and channel.message_encoding == "json"
            names[channel.topic] = schema.name
            if schema.id not in validators:
                document = json.loads(schema.data)
                jsonschema.Draft202012Validator.check_schema(document)
                assert document["title"] == schema.name
                validators[schema.id] = jsonschema.Draft202012Validator(document)
            validators[schema.id].validate(json.loads(message.data))
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
    assert names == {f"/puadm{topic}": name for topic, name in TOPIC_SCHEMAS.items()}
    steps = counts["/puadm/plan"]
    assert steps >= 10 and all(counts[f"/puadm{t}"] == steps for t in ("/scene", "/tf", "/state", "/vehicle"))
    assert counts["/puadm/camera/annotations"] == counts["/puadm/camera/image"]
    assert counts["/puadm/log"] == counts["/puadm/events"] >= 1    # the corrupted frame, at least
    assert counts["/puadm/scene/road"] == 1     # a 0.5 s run stays on its first stretch of road


def test_replay_rebuilds_the_runs_own_outputs(run_dir, tmp_path):
    assert main(["replay", str(run_dir / "run.mcap"), "--out", str(tmp_path)]) == 0
    for name in ("report.html", "annotated.mp4", "summary.json", "config.json"):
        assert (tmp_path / name).read_bytes() == (run_dir / name).read_bytes(), name


def test_the_layout_beside_the_log_shows_its_topics(run_dir):
    written = json.loads((run_dir / LAYOUT_NAME).read_text())
    assert written == layout(["puadm"])
    panels = written["configById"]
    topics = {topic for topic, _, _ in read_log(run_dir / "run.mcap")}
    image = panels["Image!sotif-camera"]["imageMode"]
    assert image["imageTopic"] in topics and set(image["annotations"]) <= topics
    top = panels["3D!sotif-top-view"]
    assert top["cameraState"]["perspective"] is False and set(top["topics"]) <= topics
    frames = {m["child_frame_id"] for topic, _, m in read_log(run_dir / "run.mcap") if topic == "/puadm/tf"}
    assert frames == {top["followTf"]}
    plotted = [p["value"] for name in ("Plot!sotif-risk", "Plot!sotif-entropy") for p in panels[name]["paths"]]
    assert {p.split(".")[0] for p in plotted} <= topics
    assert {p.rsplit(".", 1)[1] for p in plotted} == {"overall", "inherent", "external", "entropy", "raw_entropy"}
    assert panels["RosOut!sotif-log"]["topicToRender"] in topics
    both = layout(["puadm", "baseline"])["configById"]
    assert {"/baseline/scene", "/baseline/scene/road"} <= set(both["3D!sotif-top-view"]["topics"])
    assert both["Plot!sotif-risk"]["paths"][-1]["value"] == "/baseline/risk.overall"


# ------------------------------------------------------------------------------- the views
def _objects():
    records = []
    for box, level, std in (([10.0, 20.0, 40.0, 90.0], 0, 1.0), ([100.0, 5.0, 150.0, 60.0], 2, 4.0)):
        records.append({"box": box, "box_std": [std] * 4, "probs": [0.9, 0.1], "label": 0, "class": "person",
                        "confidence": 0.8, "detected": 5 - level, "members": 5, "entropy": 0.3 + level,
                        "penalized_entropy": 0.3 + level, "level": level, "member_index": [0, 1, 2, 3, 4]})
    return Perception(records, ["person", "car"], 5, False)


def test_image_annotations_draw_fig10():
    perception = _objects()
    annotations = image_annotations(perception, 1.25)
    boxes = [p for p in annotations["points"] if p["type"] == PointsAnnotationType.LINE_LOOP]
    dashes = [p for p in annotations["points"] if p["type"] == PointsAnnotationType.LINE_LIST]
    colours = [(b["outline_color"]["r"], b["outline_color"]["g"], b["outline_color"]["b"]) for b in boxes]
    assert colours == [(1.0, 1.0, 1.0), (1.0, 0.0, 0.0)]     # white low, red high; the most uncertain last
    assert [(b["points"][0]["x"], b["points"][2]["y"]) for b in boxes] == [(10.0, 90.0), (100.0, 60.0)]
    assert len(dashes) == 4 and all(len(d["points"]) % 2 == 0 and len(d["points"]) >= 8 for d in dashes)
    outer = dashes[2]["points"]   # the high-level object's outer 3σ box: 3·4 px outside its box
    assert min(p["x"] for p in outer) == 88.0 and max(p["y"] for p in outer) == 72.0
    objects = EnsembleObjects.from_records(perception.objects, 5, perception.class_names, num_classes=2)
    assert [t["text"] for t in annotations["texts"]] == [line for lines in info_lines(objects) for line in lines]
    assert annotations["texts"][0]["timestamp"] == {"sec": 1, "nsec": 250_000_000}


def test_dashes_are_dash_long_with_equal_gaps_along_every_edge():
    """Fig. 10's dashed 3σ boxes: 6 px dashes from each corner, 6 px apart, the last one cut at
    the next corner; a box whose edge has no length gets no dashes on it."""
    wide, flat = (np.array([(p["x"], p["y"]) for p in box]).tolist()
                  for box in dashed_boxes(np.array([[0.0, 0.0, 30.0, 12.0], [5.0, 5.0, 20.0, 5.0]])))
    top = [p for p in zip(wide[0::2], wide[1::2]) if p[0][1] == p[1][1] == 0.0]
    assert top == [([0.0, 0.0], [6.0, 0.0]), ([12.0, 0.0], [18.0, 0.0]), ([24.0, 0.0], [30.0, 0.0])]
    right = [p for p in zip(wide[0::2], wide[1::2]) if p[0][0] == p[1][0] == 30.0]
    assert right == [([30.0, 0.0], [30.0, 6.0])]                    # 12 px: one dash, then the gap
    assert len(wide) == 2 * (3 + 1 + 3 + 1)
    assert len(flat) == 2 * (2 * 2) and all(y == 5.0 for _, y in flat)   # the two 15 px edges only


def _track(level, sigma_y=0.0):
    return TrackState(7, [0.0, 0.0, 1.0, 1.0], "person", 0.7, 1.4, 1.5, level, 4, 5, 10, 0, True, 0.0,
                      30.0, -1.0, 0.0, 0.0, 30.0, -1.0, sigma_x=0.4, sigma_y=sigma_y)


def _step(*tracks, t=0.5, events=()):
    plan = Plan("ok", None, 10.0, 0.01, 1.0, 0.9, 1.2, 3.5, {}, 0.0, [[0.0, 0.0], [0.5, 0.01], [1.0, 0.03]])
    return Step(t=t, plan=plan, vehicle=VehicleState(t, 15.0, 0.0, 0.0, 0.1, 7.5, 0.2), tracks=Tracks(list(tracks)),
                events=list(events))


def test_the_scene_shows_road_ego_tracks_their_fields_and_d_req():
    step = _step(_track(2, sigma_y=0.3))
    puadm, baseline = SceneSetup("puadm"), SceneSetup("baseline", uncertainty_aware=False)
    update = scene_update(puadm, step)
    entities = {e["id"]: e for e in update["entities"]}
    assert set(entities) == {"ego", "plan", "track/7"} and update["deletions"][0]["type"] == 1
    assert entities["ego"]["frame_id"] == "puadm/ego" and entities["ego"]["frame_locked"]
    assert all(e["frame_id"] == "map" for k, e in entities.items() if k != "ego")
    assert [(p["x"], p["y"]) for p in entities["plan"]["lines"][0]["points"]] == [(0.0, 0.0), (0.5, 0.01), (1.0, 0.03)]
    track = entities["track/7"]
    spread, footprint, band = track["lines"]
    assert max(p["y"] for p in spread["points"]) == pytest.approx(-1.0 + 2 * 0.3)        # ±2σ_y
    d_req = required_clearance("person", 2, 0.3)
    assert {kv["key"]: kv["value"] for kv in track["metadata"]}["d_req_m"] == f"{d_req:.3f}"
    assert max(p["y"] for p in band["points"]) == pytest.approx(-1.0 + 0.3 + d_req + 1.85 / 2, abs=1e-3)
    lam_x, lam_y = field_size("person", 2, True)
    assert max(p["x"] for p in footprint["points"]) == pytest.approx(30.0 + lam_x, abs=1e-3)
    baseline_entities = {e["id"]: e for e in scene_update(baseline, step)["entities"]}
    baseline_footprint = baseline_entities["track/7"]["lines"][1]
    assert max(p["y"] for p in baseline_footprint["points"]) < max(p["y"] for p in footprint["points"])  # eqs 8-11
    assert track["cubes"][0]["color"]["r"] == 1.0 and track["cubes"][0]["color"]["g"] == 0.0   # red: high level


def test_the_road_is_drawn_once_per_stretch_around_the_ego_vehicle():
    """The road, its edges and the dashed line between the lanes, on its own topic: drawn at the
    first step and again only when the ego vehicle reaches the next stretch, always reaching at
    least 30 m behind and 120 m ahead of it."""
    views = RunViews(SceneSetup("puadm"))
    drawn = []
    for k, x in enumerate([0.0, 7.5, 150.0, 299.0, 301.0, 305.0, 620.0]):
        step = _step(t=0.1 * k)
        step.vehicle.X = x
        roads = [m for topic, m in views.messages(step) if topic == ROAD_TOPIC]
        drawn += [(x, road) for road in roads]
    assert [x for x, _ in drawn] == [0.0, 301.0, 620.0]
    for x, road in drawn:
        (entity,) = road["entities"]
        assert entity["id"] == "road" and entity["frame_id"] == "map" and entity["lifetime"] == {"sec": 0, "nsec": 0}
        lines = entity["lines"]
        assert {round(line["points"][0]["y"], 3) for line in lines} == {-1.75, 5.25, 1.75}
        ends = [p["x"] for line in lines for p in line["points"]]
        assert min(ends) <= x - 30.0 and max(ends) >= x + 120.0
        dashes = lines[-1]["points"]
        assert lines[-1]["type"] == LineType.LINE_LIST and {p["x"] % 9.0 for p in dashes} == {0.0, 3.0}


def test_transitions_and_faults_become_log_entries():
    setup = SceneSetup("puadm")
    to_degraded = log_entry(setup, Event.of_transition(StateChange(1.0, "nominal", "degraded", "risk 0.6")), 1.0)
    back = log_entry(setup, Event.of_transition(StateChange(2.0, "degraded", "nominal", "risk low")), 2.0)
    fault = log_entry(setup, Event.of_fault("frame_lost", "perception", "frame 3 lost"), 0.1)
    assert (to_degraded.level, back.level, fault.level) == (3, 2, 4)
    assert to_degraded.message == "nominal -> degraded: risk 0.6" and to_degraded.name == "puadm/supervisor"
    assert fault.message == "frame 3 lost" and fault.name == "puadm/perception"
    assert LineType.LINE_LOOP == 1 and to_json(fault)["level"] == 4


# --------------------------------------------------------------- crash safety and corruption
_KILLED_RUN = textwrap.dedent("""
    import os, signal, sys
    sys.path.insert(0, {tests!r})
    from test_foxglove import _step
    from sotif.runtime.log import RunLog
    from sotif.scenario.record import RunInfo
    log = RunLog({path!r}, title="killed")
    log.write_info("/puadm", RunInfo("puadm", "realtime", 0.033, None, None))
    for k in range(30):
        log.write_step("/puadm", _step(t=k * 0.033))
    log.write("/puadm/risk", 9.0, {{"inherent": 0.1}})   # the step being written when the kill comes
    os.kill(os.getpid(), signal.SIGKILL)
""")


def test_a_killed_run_leaves_the_last_log_alone_and_its_own_repairable(tmp_path):
    path = tmp_path / "run.mcap"
    path.write_bytes(b"the previous run's complete log")
    script = _KILLED_RUN.format(tests=os.path.dirname(__file__), path=str(path))
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, timeout=120)
    assert result.returncode == -signal.SIGKILL, result.stderr
    assert path.read_bytes() == b"the previous run's complete log"
    partial = partial_path(path)
    assert partial.name == "run.partial.mcap"
    with open(partial, "rb") as f, pytest.raises(McapError):   # no footer: the seeking reader gives up
        list(make_reader(f).iter_messages())
    assert len(load_runs(partial)["puadm"]) == 30
    out = tmp_path / "replayed"
    assert main(["replay", str(partial), "--out", str(out), "--repair"]) == 0
    with open(out / "run.mcap", "rb") as f:
        reader = make_reader(f)
        assert reader.get_summary().statistics.message_count == len(list(read_log(partial)))
        repaired = [(c.topic, m.log_time, json.loads(m.data)) for _, c, m in reader.iter_messages()]
    assert repaired == [(topic, round(t * 1e9), m) for topic, t, m in read_log(partial)]
    assert json.loads((out / "summary.json").read_text())["runs"]["puadm"]["steps"] == 30
    assert json.loads((out / LAYOUT_NAME).read_text()) == layout(["puadm"])
    assert "<title>killed</title>" in (out / "report.html").read_text()
    with pytest.raises(InputError, match="cannot replace the log"):
        repair_log(partial, path)


def test_a_failing_run_keeps_the_previous_log(tmp_path):
    path = tmp_path / "run.mcap"
    path.write_bytes(b"good")
    with pytest.raises(RuntimeError), RunLog(path) as log:
        log.write_step("/puadm", _step())
        raise RuntimeError("the loop failed")
    assert path.read_bytes() == b"good"
    with open(partial_path(path), "rb") as f:                 # finished under its partial name
        assert make_reader(f).get_summary().statistics.channel_message_counts


def _finished_log(tmp_path, raw=None):
    """A complete one-step log; ``raw`` = (topic, bytes) written as the last message of the step."""
    from sotif.runtime.log import _Sink
    from sotif.scenario.record import RunInfo

    path = tmp_path / "run.mcap"
    sink = _Sink(path, None, None)   # the writer process's side, here in-process: it can write raw bytes
    info = RunInfo("puadm", "realtime", 0.033, None, None)
    sink.write_info("/puadm", info, scenario_road("puadm", info))
    step = _step()
    for name in ("plan", "vehicle"):
        sink.write(f"/puadm/{name}", step.t, to_json(getattr(step, name)))
    if raw is not None:
        sink._writer.add_message(sink._channel(raw[0]), log_time=int(step.t * 1e9), publish_time=0, data=raw[1])
    sink.finish(complete=True)
    return path


def _replay_fails(path, tmp_path, capsys, match):
    assert main(["replay", str(path), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and str(path) in err and "Traceback" not in err
    assert match in err, err


@pytest.mark.parametrize("topic,data,match", [
    ("/puadm/risk", b"{not json", "/puadm/risk at t=0.500 s: the message is not JSON"),
    ("/puadm/risk", b"[" * 100_000, "not JSON"),
    ("/puadm/vehicle", json.dumps({"t": 0.5, "u": 1.0}).encode(), "malformed sotif.VehicleState"),
    ("/puadm/risk", json.dumps({"inherent": "high", "external": 0, "overall": 0, "terms": {}}).encode(),
     "malformed sotif.Risk"),
    ("/puadm/camera/image", json.dumps({"timestamp": {"sec": 0, "nsec": 0}, "frame_id": "camera", "format": "jpeg",
                                        "data": "not base64 at all!"}).encode(), "image data is not base64"),
    ("/puadm/plan", b"[1, 2]", "malformed sotif.Plan"),
])
def test_bad_messages_are_one_line_errors(tmp_path, capsys, topic, data, match):
    _replay_fails(_finished_log(tmp_path, (topic, data)), tmp_path, capsys, match)


@pytest.mark.parametrize("where", [0.1, 0.3, 0.5, 0.7, 0.9])   # the data section, the summary, the footer
def test_flipped_bytes_in_a_finished_log_are_caught(tmp_path, capsys, where):
    path = _finished_log(tmp_path)
    data = bytearray(path.read_bytes())
    offset = int(len(data) * where)
    data[offset:offset + 2] = bytes(b ^ 0xFF for b in data[offset:offset + 2])
    path.write_bytes(bytes(data))
    _replay_fails(path, tmp_path, capsys, "corrupted log")


def test_a_killed_logs_cut_tail_is_dropped_not_an_error(tmp_path):
    path = _finished_log(tmp_path)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[:-40])     # no footer left: a run killed while finishing
    assert [topic for topic, _, _ in read_log(cut)][:3] == ["/puadm/run", "/puadm/plan", "/puadm/vehicle"]
    cut.write_bytes(path.read_bytes()[:5])       # killed before its header was whole
    assert list(read_log(cut)) == []
    with pytest.raises(InputError, match="no complete loop step"):
        load_runs(cut)


def test_messages_are_written_as_to_json_writes_them():
    """The log serialises messages with json's C encoder and a per-type hook (json_default): the
    bytes are those of to_json + json.dumps for every dataclass message (numpy values, enums, a None
    left out where it defaults to None, one written where it does not); the views built as their
    JSON (annotations, scene, road) hold plain values only, which an encoder writes alone (the log
    writes the views with orjson: test_views_of_real_steps_are_those_made_the_plain_way)."""
    from sotif.outputs import jsonable
    from sotif.scenario.record import STEP_MESSAGES, json_default

    step = _step(_track(1, sigma_y=0.2), _track(2), events=[
        Event.of_transition(StateChange(0.5, "nominal", "degraded", "risk")),
        Event.of_fault("frame_lost", "render", "frame lost")])
    step.image, step.perception = CompressedImage.from_jpeg(b"\xff\xd8jpeg", 0.5), _objects()
    step.plan.cost_terms = {"tracking": np.float64(3.25), "effort": np.float32(0.5)}
    messages = [m for name, (_, many) in STEP_MESSAGES.items()
                for m in (getattr(step, name) if many else [getattr(step, name)]) if m is not None]
    messages += [m for _, m in RunViews(SceneSetup("puadm")).messages(step)]
    assert {type(m).__name__ for m in messages} >= {"Plan", "Tracks", "Event", "Perception", "CompressedImage",
                                                     "dict", "FrameTransform", "Log"}   # the views' JSON: dicts
    def no_hook(value):
        raise AssertionError(f"a view built as its JSON holds a {type(value).__name__}")

    for m in messages:
        if isinstance(m, dict):   # a high-volume view, built as its JSON: plain values only, no hook runs
            json.dumps(m, default=no_hook)
            continue
        assert json.dumps(m, separators=(",", ":"), default=json_default) == \
            json.dumps(to_json(m), separators=(",", ":"), default=jsonable)
    assert "from" not in json.loads(json.dumps(step.events[1], default=json_default))   # None by default: left out
    assert json.loads(json.dumps(step.plan, default=json_default))["fallback_reason"] is None   # no default: kept


# --------------------------------------------- the views' values, against the plain way to make them
def _plain_dashes(box, dash=6.0):
    """Fig. 10's dashed box edge by edge, dash by dash (what dashed_boxes does in one array pass)."""
    x1, y1, x2, y2 = np.round(np.asarray(box, dtype=np.float64), 1)
    corners = [(x1, y1), (x2, y1), (x2, y2), (x1, y2)]
    points = []
    for (ax, ay), (bx, by) in zip(corners, corners[1:] + corners[:1]):
        ex, ey = bx - ax, by - ay
        length = np.hypot(ex, ey)
        for k in range(int(np.ceil(length / (2 * dash)))):
            for s in (2 * dash * k, min(2 * dash * k + dash, length)):
                points.append(Point2(float(np.round(ax + ex * (s / length), 1)),
                                     float(np.round(ay + ey * (s / length), 1))))
    return points


def _plain_annotations(perception, t):
    objects = EnsembleObjects.from_records(perception.objects, perception.members, perception.class_names,
                                           num_classes=len(perception.class_names))
    inner, outer = three_sigma_boxes(objects.boxes, objects.box_std)
    points, texts = [], []
    for i in np.argsort(objects.penalized_entropy, kind="stable"):
        colour = LEVEL_COLOURS[int(objects.level[i])]
        x1, y1, x2, y2 = (float(v) for v in np.round(objects.boxes[i], 1))
        points.append(PointsAnnotation(Timestamp.of(t), PointsAnnotationType.LINE_LOOP,
                                       [Point2(x1, y1), Point2(x2, y1), Point2(x2, y2), Point2(x1, y2)], colour, 2.0))
        points += [PointsAnnotation(Timestamp.of(t), PointsAnnotationType.LINE_LIST, _plain_dashes(box), colour, 1.0)
                   for box in (outer[i], inner[i])]
        lines = [f"{objects.class_name(int(objects.labels[i]))} {objects.confidence[i]:.2f}",
                 f"detected: {int(objects.detected[i])}/{objects.members}",
                 f"entropy: {objects.penalized_entropy[i]:.2f}", f"uncertain: {LEVEL_NAMES[int(objects.level[i])]}"]
        top = y1 - 12.0 * len(lines)
        top = top if top >= 0 else y2 + 2
        texts += [TextAnnotation(Timestamp.of(t), Point2(x1, top + 12.0 * (k + 1)), text, 10.0, colour,
                                 Color(0.0, 0.0, 0.0, 0.7)) for k, text in enumerate(lines)]
    return ImageAnnotations([], points, texts)


def _plain_track(setup, track, t):
    colour = LEVEL_COLOURS[track.level]
    length, width, height = _body(track.class_name)
    planned_as = track.class_name if track.class_name in PESOTIF_CLASSES else "person"
    d_req = required_clearance(planned_as, track.level, track.sigma_y)
    lam_x, lam_y = field_size(planned_as, track.level, setup.uncertainty_aware)
    ego = setup.vehicle
    circle = [(np.cos(a), np.sin(a)) for a in np.arange(16) * 2 * np.pi / 16]
    rectangle = [(-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)]

    def outline(unit, half_x, half_y):
        return [Point3(float(np.round(ux * half_x + track.x, 3)), float(np.round(uy * half_y + track.y, 3)))
                for ux, uy in unit]

    lines = [LinePrimitive(LineType.LINE_LOOP, Pose(), 0.06, False,
                           outline(circle, max(2 * track.sigma_x, 0.05), max(2 * track.sigma_y, 0.05)), colour),
             LinePrimitive(LineType.LINE_LOOP, Pose(), 0.05, False, outline(circle, lam_x, lam_y),
                           Color(colour.r, colour.g, colour.b, 0.5)),
             LinePrimitive(LineType.LINE_LOOP, Pose(), 0.08, False,
                           outline(rectangle, (length + ego.length) / 2, width / 2 + d_req + ego.width / 2),
                           Color(1.0, 0.5, 0.05, 0.9))]
    heading = math.atan2(track.vy, track.vx) if (track.vx or track.vy) else 0.0
    x, y = round(track.x, 3), round(track.y, 3)
    level = LEVEL_NAMES[track.level]
    label = f"#{track.id} {track.class_name} {track.score} {track.entropy:.2f} {level}\nd_req {d_req:.2f} m"
    return SceneEntity(Timestamp.of(t), "map", f"track/{track.id}", lines=lines,
                       metadata=[KeyValuePair("class", track.class_name), KeyValuePair("level", level),
                                 KeyValuePair("d_req_m", f"{d_req:.3f}")],
                       cubes=[CubePrimitive(Pose(Vector3(x, y, height / 2), Quaternion.yaw(heading)),
                                            Vector3(length, width, height), colour)],
                       texts=[TextPrimitive(Pose(Vector3(x, y, height + 0.6)), True, 14.0, True, colour, label)])


def _json(message):
    """A message's JSON values as a log reader gets them back, written the plain way (stdlib json)."""
    return json.loads(json.dumps(message, default=json_default))


def test_views_of_real_steps_are_those_made_the_plain_way(run_dir):
    """The views are built in array passes as their JSON and encoded with orjson; every value must be
    what the plain way gives (dataclass by dataclass, point by point, stdlib json): Fig. 10's boxes,
    dashes and info lines, every track's outlines, body and label, the plan, on a real run's steps
    and on tracks of both bodies at every level, moving and standing."""
    steps = load_runs(run_dir / "run.mcap")["puadm"].steps
    tracks = [TrackState(k, [0.0, 0.0, 1.0, 1.0], cls, 0.7, 1.4 + 0.001 * k, 1.5, level, 4, 5, 10, 0, True, 0.0,
                         30.0 + 7.31 * k, -1.0 + 0.123 * k, 0.7 * (k % 2), -0.2 * (k % 3), 30.0, -1.0,
                         sigma_x=0.4 + 0.01 * k, sigma_y=0.0013 * k)
              for k, (cls, level) in enumerate((c, lv) for c in ("person", "car") for lv in (0, 1, 2))]
    steps.append(_step(*tracks, t=0.75))
    assert sum(len(s.tracks.tracks) for s in steps) >= 20 and sum(len(s.perception.objects) for s in steps
                                                                  if s.perception) >= 20
    setup = SceneSetup("puadm")
    for step in steps:
        views = dict(RunViews(setup).messages(step))
        written = {topic: json.loads(_encode_view(view)) for topic, view in views.items()}
        assert written == {topic: _json(view) for topic, view in views.items()}   # orjson: the values json writes
        if step.image is not None:
            assert written[ImageAnnotations.TOPIC] == _json(_plain_annotations(step.perception, step.t))
        entities = {e["id"]: e for e in written["/scene"]["entities"]}
        for track in step.tracks.tracks:
            assert entities[f"track/{track.id}"] == _json(_plain_track(setup, track, step.t))
        path = [Point3(float(np.round(x, 3)), float(np.round(y, 3))) for x, y in step.plan.trajectory]
        assert entities["plan"]["lines"] == [_json(LinePrimitive(LineType.LINE_STRIP, Pose(), 0.12, False, path,
                                                                 Color(0.2, 0.9, 0.3)))]


def test_a_view_holding_a_nan_is_written_by_json_as_before():
    """orjson would write a NaN as null: a view holding one (a plan of a non-finite ego state) is
    encoded by json, as it always was."""
    view = scene_update(SceneSetup("puadm"), _step())
    view["entities"][1]["lines"][0]["points"][0]["x"] = float("nan")
    assert _encode_view(view) == json.dumps(view, separators=(",", ":"), default=json_default).encode()
    assert b"NaN" in _encode_view(view)

import pytest

from sotif.errors import InputError
from sotif.runtime.log import RunLog, read_log


def test_round_trip_and_truncated_tail(tmp_path):
    path = tmp_path / "run.mcap"
    step_ends = []   # file size once each step is flushed: the steps a cut after it must keep
    with RunLog(path) as log:
        for i in range(50):
            log.write("/vehicle", i * 0.033, {"t": i * 0.033, "X": float(i)})
            log.write("/state", i * 0.033, {"state": "nominal"})
            log.end_step()
            step_ends.append(log.partial.stat().st_size)   # written under its partial name until closed
    messages = list(read_log(path))
    assert len(messages) == 100 and messages[-2][2]["X"] == 49.0
    data = path.read_bytes()
    for cut in (len(data) - 3, len(data) // 2):
        (tmp_path / "cut.mcap").write_bytes(data[:cut])
        partial = list(read_log(tmp_path / "cut.mcap"))
        xs = [m["X"] for topic, _, m in partial if topic == "/vehicle"]
        assert xs == [float(i) for i in range(len(xs))]      # a clean prefix, nothing garbled
        whole = sum(end <= cut for end in step_ends)
        assert whole >= 20 and len(xs) >= whole              # ... holding every step on disk before the cut


def test_bad_paths(tmp_path):
    with pytest.raises(InputError, match="log folder does not exist"):
        RunLog(tmp_path / "missing" / "run.mcap")
    (tmp_path / "x.mcap").write_text("not an mcap file at all")
    with pytest.raises(InputError, match="not an MCAP file"):
        list(read_log(tmp_path / "x.mcap"))


# ------------------------------------------------------------------------ typed run record
def _step(t, **extra):
    from sotif.scenario.record import Plan, Step, VehicleState

    plan = Plan("ok", None, 10.0, 0.01, 1.0, 0.9, 1.2, 3.5, {"tracking": 3.5}, 0.0, [[0.0, 0.0], [0.5, 0.0]])
    return Step(t=t, plan=plan, vehicle=VehicleState(t, 15.0, 0.0, 0.0, 0.0, 15.0 * t, 0.0), **extra)


def test_schemas_follow_the_message_types():
    from sotif.runtime.log import SCHEMAS
    from sotif.scenario.record import MESSAGE_TYPES, Event, Tracks, json_schema

    assert set(SCHEMAS) == {tp.TOPIC for tp in MESSAGE_TYPES} and "/perception/members" not in SCHEMAS
    track = json_schema(Tracks)["properties"]["tracks"]["items"]
    assert track["properties"]["class"] == {"type": "string"} and "class" in track["required"]
    event = json_schema(Event)
    assert event["required"] == ["kind", "message"] and event["properties"]["from"]["type"] == ["string", "null"]
    assert SCHEMAS["/camera/image"]["properties"]["data"]["contentEncoding"] == "base64"


def test_messages_round_trip_and_bad_ones_name_the_topic():
    from sotif.scenario.record import ActorState, Event, StateChange, Truth, from_json, to_json

    event = Event.of_transition(StateChange(1.5, "nominal", "degraded", "risk"))
    assert to_json(event) == {"kind": "transition", "message": "risk", "t": 1.5, "from": "nominal",
                              "to": "degraded", "reason": "risk"}   # unset optional fields are left out
    assert from_json(Event, to_json(event)) == event
    truth = Truth([ActorState(1, "person", 30.0, -1.0, key=True, posture="back", box=[1.0, 2.0, 3.0, 4.0])])
    assert from_json(Truth, to_json(truth)) == truth
    with pytest.raises(InputError, match="/x/truth.*malformed sotif.GroundTruth"):
        from_json(Truth, {"actors": [{"ident": "one", "cls": "person", "x": 0, "y": 0}]}, source="/x/truth")
    with pytest.raises(InputError, match="'message'"):
        from_json(Event, {"kind": "fault"})


def test_steps_written_under_a_prefix_come_back_as_the_same_run(tmp_path):
    from mcap.reader import make_reader

    from sotif.runtime.log import load_runs
    from sotif.scenario.record import Event, Risk, RunInfo, Timings, to_json

    info = RunInfo("puadm", "realtime", 0.033, "sanitation-worker", {"duration": 0.1})
    steps = [_step(k * 0.033, timings=Timings({"render": 1.0}, []),
                   events=[Event.of_fault("over_budget", "tracking", "slow")] * (k == 1)) for k in range(3)]
    path = tmp_path / "run.mcap"
    with RunLog(path) as log:
        log.write_info("/puadm", info)
        for step in steps:
            log.write_step("/puadm", step)
        log.write("/puadm/risk", 0.099, to_json(Risk(0.1, 0.0, 0.1, {})))   # a step cut short by a kill
    runs = load_runs(path)
    assert list(runs) == ["puadm"] and runs["puadm"].info == info and runs["puadm"].steps == steps
    assert runs["puadm"].steps[1].faults[0].stage == "tracking"
    with open(path, "rb") as f:   # each channel carries its message type's schema, prefix or not
        reader = make_reader(f)
        titles = {c.topic: reader.get_summary().schemas[c.schema_id].name
                  for c in reader.get_summary().channels.values()}
    assert titles["/puadm/plan"] == "sotif.Plan" and titles["/puadm/run"] == "sotif.RunInfo"


def test_a_log_without_complete_steps_is_an_input_error(tmp_path):
    from sotif.runtime.log import load_runs
    from sotif.scenario.record import Risk, RunInfo, to_json

    path = tmp_path / "run.mcap"
    with RunLog(path) as log:
        log.write_info("/puadm", RunInfo("puadm", "realtime", 0.033, None, None))
        log.write("/puadm/risk", 0.0, to_json(Risk(0.1, 0.0, 0.1, {})))
    with pytest.raises(InputError, match="no complete loop step"):
        load_runs(path)
    with RunLog(path) as log:
        log.write("/puadm/vehicle", 0.0, {"t": 0.0, "X": 0.0})
    with pytest.raises(InputError, match="/puadm/vehicle: malformed sotif.VehicleState message"):
        load_runs(path)


# ------------------------------------------------------------------ the log's writer process
def _step_built_elsewhere(k, parent_pid, image):
    """Step k, built by write_step_later's make_step: in the writer process, not the caller's."""
    import os

    assert os.getpid() != parent_pid and image is None
    return _step(t=k * 0.1)


def _jpeg(image):
    import cv2

    return cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 95])[1].tobytes()


def _made_step(image, t):
    """write_step_later's make_step: the step at ``t``, with the camera frame it was handed as JPEG."""
    from sotif.scenario.record import CompressedImage

    return _step(t) if image is None else _step(t, image=CompressedImage.from_jpeg(_jpeg(image), t))


def _disk_full(image):
    raise OSError(28, "No space left on device")


def test_camera_frames_reach_the_writer_whole_whatever_their_size(tmp_path):
    """Frames travel through memory shared with the writer, one at a time: each step's frame is the
    one handed over with it, also when a frame is larger than any before (the shared file grows)."""
    import functools

    import numpy as np

    rng = np.random.default_rng(3)
    sizes = [(48, 64), (96, 128), (32, 40), (200, 300), (96, 128)]
    images = [rng.integers(0, 256, (*size, 3), dtype=np.uint8) for size in sizes]
    with RunLog(tmp_path / "run.mcap") as log:
        for k, image in enumerate(images):
            log.write_step_later("", functools.partial(_made_step, t=k * 0.1), image=image)
            image[:] = 0   # the caller may reuse its buffer once the step is handed over
    from sotif.scenario.record import CompressedImage, from_json

    written = [from_json(CompressedImage, m).jpeg for topic, _, m in read_log(tmp_path / "run.mcap")
               if topic == "/camera/image"]
    rng = np.random.default_rng(3)
    assert written == [_jpeg(rng.integers(0, 256, (*size, 3), dtype=np.uint8)) for size in sizes]


def test_a_step_handed_to_the_writer_is_on_disk_when_the_next_is_handed_over(tmp_path):
    """write_step_later builds and writes in the log's writer process, but never more than one step
    behind: once step k+1 is handed over, step k reads back from the partial log (what a kill leaves)."""
    import functools
    import os

    from sotif.scenario.record import CanFrame

    with RunLog(tmp_path / "run.mcap") as log:
        for k in range(5):
            frames = [CanFrame(k, "tx", 1.0e9, 0x100, False, 2, "00ff")] if k == 2 else []
            log.write_step_later("/puadm", functools.partial(_step_built_elsewhere, k, os.getpid()), frames)
            times = sorted({round(t, 3) for _, t, _ in read_log(log.partial)})
            # Every step before this one is whole on disk; this one may be too already.
            assert times[:k] == [round(j * 0.1, 3) for j in range(k)] and len(times) <= k + 1
        log.write("/puadm/note", 9.0, {"after": "the steps"})           # waits for the last step first
    messages = list(read_log(tmp_path / "run.mcap"))
    assert messages[-1][0] == "/puadm/note"
    frames = [m for topic, t, m in messages if topic == "/puadm/can/frames"]
    assert len(frames) == 1 and frames[0]["data"] == "00ff"
    assert [t for topic, t, _ in messages if topic == "/puadm/vehicle"] == pytest.approx([k * 0.1 for k in range(5)])


def test_what_the_writer_raises_is_raised_in_the_loop(tmp_path):
    import functools

    log = RunLog(tmp_path / "run.mcap")
    log.write_step_later("", functools.partial(_made_step, t=0.0))
    log.write_step_later("", _disk_full)
    with pytest.raises(OSError, match="No space left") as raised:
        log.write_step_later("", functools.partial(_made_step, t=0.2))
    assert raised.value.filename == str(log.partial)   # the writer names the file it could not write
    with pytest.raises(TypeError, match="not JSON serialisable"):   # raised in the writer, seen here
        log.write("/note", 0.1, {"x": object()})
    log.close()
    assert [t for topic, t, _ in read_log(tmp_path / "run.mcap") if topic == "/vehicle"] == [0.0]


def test_steps_handed_over_after_one_that_failed_are_written(tmp_path):
    """The writer counts a step that failed as handed over: the steps after it are acknowledged
    as written, not waited for for ever."""
    import functools
    import threading

    log = RunLog(tmp_path / "run.mcap")
    log.write_step_later("", _disk_full)
    with pytest.raises(OSError, match="No space left"):
        log.write_step_later("", functools.partial(_made_step, t=0.1))   # raised here: not handed over

    def more_steps():
        for k in (2, 3):
            log.write_step_later("", functools.partial(_made_step, t=k / 10))
        log.wait()

    worker = threading.Thread(target=more_steps, daemon=True)
    worker.start()
    worker.join(timeout=60)
    assert not worker.is_alive(), "the steps after a failed one were never acknowledged"
    log.close()
    assert [t for topic, t, _ in read_log(tmp_path / "run.mcap") if topic == "/vehicle"] == [0.2, 0.3]


def test_a_dead_writer_is_an_error_not_a_hang(tmp_path):
    import os
    import signal

    from sotif.runtime.log import RunLogError

    path = tmp_path / "run.mcap"
    path.write_bytes(b"the previous run's complete log")
    log = RunLog(path)
    log.write_step("", _step(t=0.0))
    os.kill(log._process.pid, signal.SIGKILL)
    with pytest.raises(RunLogError, match="writer process ended") as ended:
        log.write_step("", _step(t=0.1))
    assert isinstance(ended.value, OSError) and ended.value.filename == str(log.partial)   # the CLI: one line, exit 2
    with pytest.raises(RunLogError):
        log.close()
    assert path.read_bytes() == b"the previous run's complete log"
    assert [t for topic, t, _ in read_log(log.partial) if topic == "/vehicle"] == [0.0]


def _written_times(path):
    return sorted({round(t, 3) for topic, t, _ in read_log(path) if topic == "/vehicle"})


def test_the_writer_waits_while_the_loop_keeps_it_off_the_cores(tmp_path):
    """A step handed over inside keep_off (the loop's ensemble running) is written only once it ends."""
    import functools
    import time

    with RunLog(tmp_path / "run.mcap") as log:
        log.write_step_later("", functools.partial(_made_step, t=0.0))
        log.wait()
        with log.keep_off():
            log.write_step_later("", functools.partial(_made_step, t=0.1))
            time.sleep(1.0)   # ample for one step: it is written in milliseconds when let go
            assert _written_times(log.partial) == [0.0]
        log.wait()
        assert _written_times(log.partial) == [0.0, 0.1]


_KILLED_INSIDE_KEEP_OFF = """
import functools, os, signal, sys
sys.path.insert(0, {tests!r})
from test_log import _made_step, _step
from sotif.runtime.log import RunLog
log = RunLog({path!r})
log.write_step("", _step(t=0.0))
print(log._process.pid, flush=True)
with log.keep_off():
    log.write_step_later("", functools.partial(_made_step, t=0.1))
    os.kill(os.getpid(), signal.SIGKILL)
"""


def test_a_writer_kept_off_by_a_process_that_is_killed_ends_keeping_the_steps_written(tmp_path):
    """SIGKILL inside keep_off leaves the gate shut: the writer must notice its caller is gone
    rather than wait for ever, and leave the log as a kill does (every step written before)."""
    import subprocess
    import sys
    import time
    from pathlib import Path

    path = tmp_path / "run.mcap"
    script = _KILLED_INSIDE_KEEP_OFF.format(tests=str(Path(__file__).parent), path=str(path))
    out = tmp_path / "out.txt"
    with open(out, "w") as sink:   # not a pipe: the writer inherits it, and a pipe would wait for the writer
        done = subprocess.run([sys.executable, "-c", script], stdout=sink, stderr=subprocess.STDOUT, timeout=120)
    assert done.returncode == -9, out.read_text()
    writer = int(out.read_text().split()[0])
    def running(pid):   # a zombie has ended: its parent (the dead caller's forkserver) cannot reap it
        try:
            return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
        except FileNotFoundError:
            return False

    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        if not running(writer):
            break
        time.sleep(0.05)
    else:
        pytest.fail(f"the writer process {writer} outlived its caller by 30 s")
    assert not path.exists() and _written_times(tmp_path / "run.partial.mcap") == [0.0]


def test_a_run_whose_log_cannot_be_written_exits_2(tmp_path, capsys):
    """The writer process's OSError comes back to the loop's process naming the log it could not
    write (a full disk: /dev/full fails every write with ENOSPC)."""
    from sotif.cli import main

    (tmp_path / "o").mkdir()
    (tmp_path / "o" / "run.partial.mcap").symlink_to("/dev/full")
    assert main(["run", "--out", str(tmp_path / "o"), "--quiet", "--duration", "0.2"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "No space left on device" in err and "run.partial.mcap" in err
    assert not (tmp_path / "o" / "run.mcap").exists()


def test_what_the_loop_hands_the_writer_unpickles_to_equal_values():
    """The writer's pipe pickles arrays its own way (faster on the loop's thread): values, dtype,
    shape and writability come back as numpy's own pickling gives them, object arrays included."""
    import pickle

    import numpy as np

    from sotif.runtime.log import _pickled

    arrays = [np.arange(12.0).reshape(3, 4), np.arange(12.0).reshape(3, 4).T, np.float32(2.5) * np.ones((2, 0)),
              np.array(7, dtype=np.int64), np.array([True, False]), np.array(["a", {"b": 1}], dtype=object),
              np.arange(6, dtype=">i4")[::2]]
    back = pickle.loads(_pickled(("request", arrays, {"nested": arrays[0]})))
    for got, want in zip(back[1], arrays):
        assert got.dtype == want.dtype and got.shape == want.shape and got.flags.writeable
        assert got.tolist() == want.tolist()
    assert np.array_equal(back[2]["nested"], arrays[0])


_SCRIPT_WITHOUT_MAIN_GUARD = """
import sys
sys.path.insert(0, {tests!r})
from test_log import _step
from sotif.runtime.log import RunLog
log = RunLog({path!r})
log.write_step("", _step(t=0.0))
"""


def test_a_script_without_a_main_guard_logs_and_may_exit_with_the_log_open(tmp_path):
    """The writer process is started without importing the caller's main module (a script's top
    level would run again there), and an interpreter exiting with its log open ends its writer
    rather than waiting for it: the log stays as a kill leaves it."""
    import subprocess
    import sys
    from pathlib import Path

    path = tmp_path / "run.mcap"
    script = tmp_path / "script.py"
    script.write_text(_SCRIPT_WITHOUT_MAIN_GUARD.format(tests=str(Path(__file__).parent), path=str(path)))
    done = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    assert not path.exists() and _written_times(tmp_path / "run.partial.mcap") == [0.0]


def test_a_plan_without_a_cost_is_strict_json():
    """The minimal-risk manoeuvre plans no optimiser's cost (NaN): its /plan message says null,
    since a NaN is no JSON a strict reader (a browser's JSON.parse) accepts."""
    import json
    import math

    import numpy as np

    from sotif.planning.planner import PlanResult
    from sotif.runtime.log import _encode
    from sotif.scenario.record import Plan, from_json

    def plan(cost):
        return PlanResult(F_xT=-1000.0, delta_f=0.0, status="minimal_risk", fallback_reason=None,
                          predicted_states=np.zeros((3, 6)), predicted_inputs=np.zeros((2, 2)), solve_ms=0.0,
                          step_ms=0.0, solver="minimal-risk manoeuvre", iterations=0, cost=cost)

    def refuse(constant):
        raise ValueError(constant)

    for cost, written in ((math.nan, None), (12.5, 12.5)):
        message = json.loads(_encode(Plan.of(plan(cost))), parse_constant=refuse)
        assert message["cost"] == written and from_json(Plan, message).cost == written

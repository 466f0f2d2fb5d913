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
            step_ends.append(path.stat().st_size)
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

"""The shard journal beside detections.jsonl: what it keeps, what it refuses to load or mix."""

import os
import pickle

import numpy as np
import pytest

from sotif.data.sources import Frame
from sotif.errors import InputError
from sotif.perception.detect import DetectedFrame, DetectedShard, ShardJournal
from sotif.quantify.types import MemberDetections


def shard(value: float) -> DetectedShard:
    members = [MemberDetections(np.array([[1.0, 2.0, 3.0 + value, 4.0]]), np.array([[0.25, value]]), 0, "m")]
    return DetectedShard([DetectedFrame(Frame("a.jpg", 0, None, size=(4, 3)), members, None)],
                         [{"source": "a.jpg", "frame": 0}], "host:1", 0.5)


class Runs:
    """Pickles to a call of os.system: what a crafted shard file would ask the loader to do."""

    def __reduce__(self):
        return os.system, ("touch pwned",)


def test_a_shard_comes_back_bit_for_bit_and_a_crafted_file_calls_nothing(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    journal = ShardJournal(tmp_path / "detections.jsonl", {"ensemble": "e", "frames": "f"})
    journal.record(0, shard(0.1 + 0.2))
    (journal.folder / "shard-000001.pkl").write_bytes(pickle.dumps(Runs()))
    (journal.folder / "shard-000002.pkl").write_bytes(b"\x80\x05truncated")
    found = journal.finished(3)
    assert list(found) == [0] and not (tmp_path / "pwned").exists()
    back = found[0].detected[0].members[0]
    written = shard(0.1 + 0.2).detected[0].members[0]
    assert back.probs.tobytes() == written.probs.tobytes() and back.boxes.tobytes() == written.boxes.tobytes()
    assert found[0].lines == [{"source": "a.jpg", "frame": 0}]


def test_other_settings_are_refused_only_where_shards_would_be_mixed(tmp_path):
    output = tmp_path / "detections.jsonl"
    ShardJournal(output, {"ensemble": "e", "frames": "f"})
    again = ShardJournal(output, {"ensemble": "other", "frames": "f"})   # no shard yet: nothing to mix
    again.record(0, shard(0.5))
    with pytest.raises(InputError, match=r"holds 1 finished shard\(s\) of an interrupted run with other ensemble"):
        ShardJournal(output, {"ensemble": "e", "frames": "f"})
    assert list(ShardJournal(output, {"ensemble": "other", "frames": "f"}).finished(4)) == [0]
    again.remove()
    assert not again.folder.exists()

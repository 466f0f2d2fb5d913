"""The shard journal beside detections.jsonl: what it keeps (bit for bit, with no pickle), what it
refuses to load (and runs again) or to mix."""

import ast
import json
import os
import pickle
import zipfile
from pathlib import Path

import numpy as np
import pytest

import sotif.perception.detect as detect
from sotif.cli import main
from sotif.data.sources import Frame
from sotif.errors import InputError
from sotif.perception.detect import SHARD_FRAMES, DetectedFrame, DetectedShard, ShardJournal
from sotif.quantify.merge import merge_members
from sotif.quantify.types import MemberDetections
from sotif.synth.dataset import generate_dataset


def members(value: float) -> list[MemberDetections]:
    boxes = np.array([[10.0, 20.0, 50.0 + value, 80.0], [100.0, 100.0, 140.0, 170.0]])
    probs = np.array([[0.9, value / 3], [0.2, 0.7]])
    return [MemberDetections(boxes + t / 7, probs * (1 - t / 11), t, f"member {t}") for t in range(3)]


def shard(value: float, first: int = 0) -> DetectedShard:
    """A frame with the objects the merge makes of three members (score values and member
    entropies included), and a frame that failed."""
    found = members(value)
    objects = merge_members(found, class_names=("car", "person"))
    ok = DetectedFrame(Frame("a.jpg", first, None, size=(640, 360)), found, objects)
    failed = DetectedFrame(Frame("b.jpg", first + 1, None, "not a readable image"), None, None)
    return DetectedShard([ok, failed], [{"source": "a.jpg", "frame": first, "x": value},
                                        {"source": "b.jpg", "frame": first + 1, "error": "not a readable image"}],
                         "host:1", 0.1 + 0.2)


class Keys:
    """A frame shard as the journal checks it: its frames' images and indices."""

    def __init__(self, first: int = 0):
        self.keys = [("a.jpg", first), ("b.jpg", first + 1)]


def same_arrays(a, b) -> bool:
    return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()


def test_a_shard_comes_back_bit_for_bit_without_unpickling(tmp_path, monkeypatch):
    journal = ShardJournal(tmp_path / "detections.jsonl", {"ensemble": "e", "frames": "f"})
    written = shard(1 / 3)
    journal.record(0, written)

    def refuse(*args, **kwargs):
        raise AssertionError("the journal unpickled something")

    for name in ("load", "loads", "Unpickler"):
        monkeypatch.setattr(pickle, name, refuse)
    back = journal.finished([Keys()])[0]
    assert back.worker == "host:1" and back.seconds == 0.1 + 0.2 and back.lines == written.lines
    assert json.dumps(back.lines) == json.dumps(written.lines)
    ok, failed = back.detected
    assert failed.frame == written.detected[1].frame and failed.members is None and failed.objects is None
    assert ok.frame == written.detected[0].frame and ok.frame.size == (640, 360)
    for got, want in zip(ok.members, written.detected[0].members, strict=True):
        assert (got.member, got.name) == (want.member, want.name)
        assert same_arrays(got.boxes, want.boxes) and same_arrays(got.probs, want.probs)
    got, want = ok.objects, written.detected[0].objects
    assert len(want) == 2 and want.member_entropy is not None
    for name in ("boxes", "box_std", "probs", "detected", "entropy", "penalized_entropy", "level", "member_index",
                 "member_entropy"):
        assert same_arrays(getattr(got, name), getattr(want, name)), name
    assert (got.members, got.class_names, got.score) == (want.members, want.class_names, want.score)
    assert got.score_values.keys() == want.score_values.keys()
    assert all(same_arrays(got.score_values[k], np.asarray(v)) for k, v in want.score_values.items())
    assert got.records() == want.records()


def test_no_pickle_is_imported_on_the_journal_s_path():
    tree = ast.parse(Path(detect.__file__).read_text(encoding="utf-8"))
    imported = {alias.name for node in ast.walk(tree) if isinstance(node, ast.Import) for alias in node.names}
    imported |= {node.module for node in ast.walk(tree) if isinstance(node, ast.ImportFrom)}
    assert not {"pickle", "_pickle", "cloudpickle", "dill"} & imported


class Runs:
    """Pickles to a call of os.system: what a crafted shard file would ask a loader to do."""

    def __reduce__(self):
        return os.system, ("touch pwned",)


def npz(path: Path, **arrays) -> None:
    with open(path, "wb") as f:
        np.savez(f, **arrays)


def crafted(folder: Path, good: Path) -> dict[str, str]:
    """Shard files 1.. that must not load, each with the reason the warning must give."""
    def name(index: int) -> Path:
        return folder / f"shard-{index:06d}.npz"

    name(1).write_bytes(pickle.dumps(Runs()))
    with np.load(good) as z:
        arrays = {k: z[k] for k in z.files}
    npz(name(2), **{**arrays, "objects.level": np.array([Runs()], dtype=object)})
    name(3).write_bytes(good.read_bytes()[:200])
    npz(name(4), **{**arrays, "objects.member_index": arrays["objects.member_index"][:, :2]})
    npz(name(5), **{**arrays, "objects.level": arrays["objects.level"] + 5})
    with zipfile.ZipFile(good) as source, zipfile.ZipFile(name(6), "w", zipfile.ZIP_DEFLATED) as archive:
        for entry in source.namelist():
            archive.writestr(entry, source.read(entry))
    name(7).write_bytes(good.read_bytes())   # a good shard, of other frames than shard 7's
    npz(name(8), **{**arrays, "member.boxes": np.concatenate([arrays["member.boxes"], arrays["member.boxes"][:1]])})
    return {str(name(1)): "BadZipFile", str(name(2)): "allow_pickle=False", str(name(3)): "BadZipFile",
            str(name(4)): "objects.member_index", str(name(5)): "levels", str(name(6)): "compressed entries",
            str(name(7)): "its frames or lines are not those of this shard", str(name(8)): "rows of no frame"}


def test_a_damaged_or_crafted_shard_file_calls_nothing_and_is_run_again_with_a_warning(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    journal = ShardJournal(tmp_path / "detections.jsonl", {"ensemble": "e", "frames": "f"})
    journal.record(0, shard(0.5))
    reasons = crafted(journal.folder, journal.folder / "shard-000000.npz")
    found = journal.finished([Keys(0)] * 7 + [Keys(14), Keys(0)])   # shard 7 holds frames 0, 1
    assert list(found) == [0] and not (tmp_path / "pwned").exists()
    warnings = capsys.readouterr().err.splitlines()
    assert len(warnings) == len(reasons), warnings
    for line, (path, reason) in zip(warnings, reasons.items(), strict=True):
        assert line.startswith(f"sotif: warning: {path}: not a finished shard of this run (") and reason in line, line
        assert line.endswith("; running it again")


def test_other_settings_are_refused_only_where_shards_would_be_mixed(tmp_path):
    output = tmp_path / "detections.jsonl"
    ShardJournal(output, {"ensemble": "e", "frames": "f"})
    again = ShardJournal(output, {"ensemble": "other", "frames": "f"})   # no shard yet: nothing to mix
    again.record(0, shard(0.5))
    with pytest.raises(InputError, match=r"holds 1 finished shard\(s\) of an interrupted run with other ensemble"):
        ShardJournal(output, {"ensemble": "e", "frames": "f"})
    assert list(ShardJournal(output, {"ensemble": "other", "frames": "f"}).finished([Keys()] * 4)) == [0]
    again.remove()
    assert not again.folder.exists()


def test_a_journal_of_the_previous_format_is_started_afresh(tmp_path):
    output = tmp_path / "detections.jsonl"
    folder = output.with_name(output.name + ".shards")
    folder.mkdir()
    (folder / "settings.json").write_text(json.dumps({"format": "sotif-shards/1", "shard_frames": SHARD_FRAMES,
                                                      "ensemble": "e", "frames": "f"}))
    (folder / "shard-000000.pkl").write_bytes(pickle.dumps(Runs()))
    journal = ShardJournal(output, {"ensemble": "e", "frames": "f"})
    assert journal.finished([Keys()]) == {}
    assert json.loads((folder / "settings.json").read_text())["format"] == detect.JOURNAL_FORMAT


def test_a_resumed_evaluation_writes_the_uninterrupted_bytes(tmp_path, monkeypatch, capsys):
    """Every shard kept (the journal not removed), then some deleted and one damaged: the rerun
    takes the others from the journal, runs those again, and writes the same file and report."""
    dataset = tmp_path / "set"
    generate_dataset(dataset, 4 * SHARD_FRAMES, 0, size=(320, 192))

    def evaluate(out: Path) -> tuple[bytes, str]:
        capsys.readouterr()
        assert main(["ensemble", "evaluate", "--dataset", str(dataset), "--ensemble", "builtin", "--quiet",
                     "--save-detections", str(out)]) == 0
        report = capsys.readouterr().out
        return out.read_bytes(), report.replace(str(out), "OUT")

    reference = evaluate(tmp_path / "reference.jsonl")
    out = tmp_path / "detections.jsonl"
    with monkeypatch.context() as patch:
        patch.setattr(ShardJournal, "remove", lambda self: None)
        assert evaluate(out) == reference
    journal = tmp_path / "detections.jsonl.shards"
    shards = sorted(journal.glob("shard-*.npz"))
    assert len(shards) == 4
    out.unlink()
    shards[1].unlink()
    shards[3].write_bytes(shards[3].read_bytes()[:-100])
    capsys.readouterr()
    assert main(["ensemble", "evaluate", "--dataset", str(dataset), "--ensemble", "builtin", "--quiet",
                 "--save-detections", str(out)]) == 0
    captured = capsys.readouterr()
    assert out.read_bytes() == reference[0] and captured.out.replace(str(out), "OUT") == reference[1]
    assert f"sotif: warning: {shards[3]}: not a finished shard of this run" in captured.err
    ran_now = int(captured.err.split("detection (local): ")[1].split()[0])
    assert ran_now == 2 * SHARD_FRAMES   # shards 1 and 3 only
    assert not journal.exists()

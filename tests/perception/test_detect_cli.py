import json
import subprocess
import sys

import cv2
import numpy as np
import pytest
from onnx_models import constant_head_model, ultralytics_head

from sotif.cli import EXIT_PARTIAL, main


@pytest.fixture
def model(tmp_path):
    head = ultralytics_head(np.array([[32.0, 32.0, 20.0, 10.0], [10, 10, 8, 8]]),
                            np.array([[0.1, 0.9, 0.3], [0.6, 0.1, 0.55]]))
    return constant_head_model(tmp_path / "m.onnx", head,
                               metadata={"names": "{0: 'car', 1: 'person', 2: 'traffic_cone'}"})


@pytest.fixture
def images(tmp_path):
    folder = tmp_path / "imgs"
    (folder / "sub").mkdir(parents=True)
    rng = np.random.default_rng(0)
    for name in ("a.png", "sub/b.jpg"):
        cv2.imwrite(str(folder / name), rng.integers(0, 255, (64, 96, 3), dtype=np.uint8))
    (folder / "sub" / "broken.jpg").write_bytes(b"\xff\xd8 not really a jpeg")
    return folder


def test_detect_folder_skips_and_records_a_corrupt_frame(tmp_path, model, images, capsys):
    out = tmp_path / "out"
    rc = main(["detect", "--models", str(model), str(model), str(model), "--source", str(images),
               "--out", str(out), "--quiet"])
    assert rc == EXIT_PARTIAL   # one frame of the folder failed: exit 3 (README: Exit status)
    lines = [json.loads(line) for line in (out / "detections.jsonl").read_text().splitlines()]
    assert len(lines) == 3
    broken = [line for line in lines if "error" in line]
    assert len(broken) == 1 and broken[0]["source"].endswith("broken.jpg")
    good = [line for line in lines if "error" not in line]
    obj = good[0]["objects"][0]
    for key in ("box", "box_std", "inner_box", "outer_box", "probs", "label", "class", "confidence",
                "detected", "members", "entropy", "penalized_entropy", "level", "level_name", "member_index"):
        assert key in obj
    assert obj["detected"] == 3 and obj["members"] == 3 and obj["class"] in ("person", "car")
    assert (out / "annotated" / "a.jpg").is_file() and (out / "annotated" / "sub" / "b.jpg").is_file()
    assert "broken.jpg" in capsys.readouterr().err


def test_detect_video_writes_annotated_video(tmp_path, model):
    video = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10, (96, 64))
    for i in range(5):
        writer.write(np.full((64, 96, 3), 40 * i, np.uint8))
    writer.release()
    out = tmp_path / "vout"
    assert main(["detect", "--models", str(model), "--source", str(video), "--out", str(out), "--quiet"]) == 0
    lines = (out / "detections.jsonl").read_text().splitlines()
    assert [json.loads(line)["frame"] for line in lines] == [0, 1, 2, 3, 4]
    cap = cv2.VideoCapture(str(out / "annotated.mp4"))
    assert cap.isOpened() and int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 5


def run_cli(*args):
    return subprocess.run([sys.executable, "-m", "sotif", *args], capture_output=True, text=True, timeout=120)


@pytest.mark.parametrize("case", ["missing_image", "corrupt_image", "corrupt_video", "empty_model",
                                  "text_model", "odd_layout", "class_counts", "nan_model", "prob_above_one",
                                  "out_is_file"])
def test_bad_input_exits_2_with_one_line_naming_the_culprit(tmp_path, model, case):
    good_image = tmp_path / "ok.png"
    cv2.imwrite(str(good_image), np.zeros((64, 64, 3), np.uint8))
    models, source, out, culprit = [str(model)], str(good_image), str(tmp_path / "o"), None
    if case == "missing_image":
        source = culprit = str(tmp_path / "nope.png")
    elif case == "corrupt_image":
        (tmp_path / "bad.png").write_bytes(b"garbage")
        source = culprit = str(tmp_path / "bad.png")
    elif case == "corrupt_video":
        (tmp_path / "bad.mp4").write_bytes(b"\x00" * 100)
        source = culprit = str(tmp_path / "bad.mp4")
    elif case == "empty_model":
        (tmp_path / "e.onnx").write_bytes(b"")
        models = culprit = str(tmp_path / "e.onnx")
        models = [models]
    elif case == "text_model":
        (tmp_path / "t.onnx").write_text("hello")
        models = [str(tmp_path / "t.onnx")]
        culprit = models[0]
    elif case == "odd_layout":
        models = [str(constant_head_model(tmp_path / "odd.onnx", np.zeros((1, 3, 4), np.float32)))]
        culprit = models[0]
    elif case == "class_counts":
        other = constant_head_model(tmp_path / "c5.onnx", ultralytics_head(np.ones((1, 4)), np.full((1, 5), 0.5)))
        models = [str(model), str(other)]
        culprit = str(other)
    elif case == "nan_model":
        bad = constant_head_model(tmp_path / "nan.onnx",
                                  ultralytics_head(np.ones((1, 4)), np.array([[np.nan, 0.5, 0.5]])))
        models = [str(model), str(bad)]
        culprit = "member 1"
    elif case == "prob_above_one":
        bad = constant_head_model(tmp_path / "big.onnx", ultralytics_head(np.ones((1, 4)), np.array([[1.5, 0.5, 0.5]])))
        models = [str(bad)]
        culprit = "member 0"
    elif case == "out_is_file":
        (tmp_path / "file").write_text("x")
        out = culprit = str(tmp_path / "file")
    result = run_cli("detect", "--models", *models, "--source", source, "--out", out, "--quiet")
    assert result.returncode == 2, result.stderr
    err = result.stderr.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err
    assert culprit in err


class _Ensemble:
    """Two members that each see one box; a frame whose top-left pixel is 7 makes a member fail."""

    def member_detections(self, image):
        from sotif.errors import InputError
        from sotif.quantify.types import MemberDetections

        if image[0, 0, 0] == 7:
            raise InputError("member 1 returned NaN probabilities")
        return [MemberDetections(np.array([[2.0, 2.0, 20.0, 12.0]]), np.array([[0.8, 0.1]]), t) for t in range(2)]

    def merge(self, members):
        from sotif.quantify.merge import merge_members

        return merge_members(members, class_names=("car", "person"))


def test_frame_loop_records_failed_frames_and_keeps_the_labelled_size(tmp_path):
    from sotif.data.datasets import GroundTruth, GroundTruthFrame
    from sotif.data.records import JsonlWriter, read_detections
    from sotif.errors import InputError
    from sotif.perception.detect import DatasetFrames, detect_frames

    sources = []
    for k, first in enumerate((0, 7, 0)):
        image = np.zeros((30, 40, 3), np.uint8)
        image[0, 0] = first
        sources.append(str(tmp_path / f"{k}.png"))
        cv2.imwrite(sources[-1], image)
    sources.append(str(tmp_path / "missing.png"))
    # Labelled as 80 x 60: the records carry the labels' size, not the decoded image's.
    gt = GroundTruth([GroundTruthFrame(s, 80, 60, np.zeros((0, 4)), [], [], s) for s in sources], ("car",), tmp_path)
    with JsonlWriter(tmp_path / "d.jsonl") as writer:
        done = list(detect_frames(_Ensemble(), DatasetFrames(gt), writer=writer))
    assert [d.index for d in done] == [0, 1, 2, 3]
    assert [d.error is None for d in done] == [True, False, True, False]
    assert "NaN" in done[1].error and "image not found" in done[3].error
    assert done[0].objects.detected.tolist() == [2] and len(done[0].members) == 2 and done[1].objects is None
    lines = [json.loads(line) for line in (tmp_path / "d.jsonl").read_text().splitlines()]
    assert [("error" in line, line["frame"]) for line in lines] == [(False, 0), (True, 1), (False, 2), (True, 3)]
    assert (lines[0]["width"], lines[0]["height"]) == (80, 60) and "ensemble_ms" not in lines[0]
    assert [f.frame for f in read_detections(tmp_path / "d.jsonl")] == [0, 2]
    # A shard of the dataset keeps each frame's dataset index; timing goes into the line when asked.
    with JsonlWriter(tmp_path / "shard.jsonl") as writer:
        shard = list(detect_frames(_Ensemble(), DatasetFrames(gt, [2, 0]), writer=writer, record_timing=True))
    assert [d.index for d in shard] == [0, 2]
    assert json.loads((tmp_path / "shard.jsonl").read_text().splitlines()[0])["ensemble_ms"] >= 0
    # Where one frame is the whole job, the ensemble's error is the job's.
    with pytest.raises(InputError, match="NaN"):
        list(detect_frames(_Ensemble(), DatasetFrames(gt, [1]), skip_failures=False))


def test_local_detect_of_a_folder_reads_each_image_once_and_draws_what_a_stream_draws(tmp_path, model, monkeypatch):
    """The local backend runs a folder in shards (for its journal), and its frames keep their
    pixels for the drawing: one read an image, and the annotated images of a run frame by frame."""
    import sotif.perception.detect as detect
    from sotif.parallel import make_executor
    from sotif.perception.ensemble import Ensemble

    folder = tmp_path / "many"
    folder.mkdir()
    rng = np.random.default_rng(1)
    for i in range(detect.SHARD_FRAMES + 3):   # two shards
        cv2.imwrite(str(folder / f"{i:02d}.png"), rng.integers(0, 255, (64, 96, 3), dtype=np.uint8))
    reads: list[str] = []

    def counted(path):
        reads.append(str(path))
        return read_image(path)

    read_image = detect.read_image
    monkeypatch.setattr(detect, "read_image", counted)
    with Ensemble.from_paths([model, model]) as ensemble:
        detect.run_detect(ensemble, folder, tmp_path / "sharded", progress=False, executor=make_executor("local"))
        assert sorted(reads) == sorted(str(p) for p in folder.iterdir())
        detect.run_detect(ensemble, folder, tmp_path / "stream", progress=False)
    drawn = sorted((tmp_path / "sharded" / "annotated").iterdir())
    assert len(drawn) == detect.SHARD_FRAMES + 3
    for path in drawn:
        assert path.read_bytes() == (tmp_path / "stream" / "annotated" / path.name).read_bytes(), path.name

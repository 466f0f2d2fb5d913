"""The bad-input battery: every subcommand on crafted bad input (see conftest.refuses).

Each ``CASES_<command>`` list is one command's cases; a case builds its input under ``tmp`` from
the good ``corpus`` and returns (argv, what the message must name, the output folder to guard).
"""

from __future__ import annotations

import json
import sys
import zipfile
from pathlib import Path

import numpy as np
import onnx
import pytest
from hardening_helpers import CLASSES, HEAD, model, refuses
from onnx import TensorProto, helper


def _write(path: Path, data: bytes | str) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(data if isinstance(data, bytes) else data.encode())
    return path


def _huge_header_jpeg(path: Path, width: int, height: int) -> Path:
    """A few hundred bytes whose SOF0 header claims width × height pixels."""
    import cv2

    ok, small = cv2.imencode(".jpg", np.zeros((8, 8, 3), np.uint8))
    data = bytearray(small.tobytes())
    sof = data.index(b"\xff\xc0")
    data[sof + 5:sof + 9] = height.to_bytes(2, "big") + width.to_bytes(2, "big")
    return _write(path, bytes(data))


def _failing_model(path: Path) -> Path:
    """Loads fine, fails inside ONNX Runtime on every run: 3·64·64 values do not reshape to 5 rows."""
    inp = helper.make_tensor_value_info("images", TensorProto.FLOAT, [1, 3, 64, 64])
    out = helper.make_tensor_value_info("output0", TensorProto.FLOAT, None)
    shape = helper.make_tensor("shape", TensorProto.INT64, [2], [5, -1])
    graph = helper.make_graph([helper.make_node("Reshape", ["images", "shape"], ["output0"])], "fails", [inp], [out],
                              initializer=[shape])
    m = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)])
    m.ir_version = 8
    onnx.save(m, str(path))
    return path


def _manifest(tmp: Path, corpus, **changes) -> Path:
    data = json.loads(corpus["manifest"].read_text())
    members = changes.pop("members", None)
    data.update(changes)
    if members is not None:
        data["members"] = members
    folder = tmp / "ens"
    folder.mkdir(exist_ok=True)
    model(folder / "m.onnx")
    return _write(folder / "ensemble.json", json.dumps(data))


def _detections(tmp: Path, corpus, change) -> Path:
    lines = [json.loads(line) for line in corpus["detections"].read_text().splitlines()]
    change(lines[0]["objects"][0] if lines[0]["objects"] else lines[0])
    return _write(tmp / "bad.jsonl", "".join(json.dumps(line) + "\n" for line in lines))


def _deep_json(path: Path, depth: int = 100_000) -> Path:
    return _write(path, "[" * depth + "]" * depth)


def _config(tmp: Path, text: bytes | str, name: str = "c.json") -> Path:
    return _write(tmp / name, text)


# ------------------------------------------------------------------------------------ detect
def _detect(c, tmp, *extra, source=None):
    return ["detect", "--models", c["model"], "--source", source or c["images"], "--out", tmp / "detect_out",
            "--quiet", *extra]


CASES_DETECT = {
    "source missing": lambda c, t: (_detect(c, t, source=t / "nowhere"), "nowhere"),
    "model missing": lambda c, t: (["detect", "--models", t / "no.onnx", "--source", c["images"],
                                    "--out", t / "detect_out"], "no.onnx"),
    "model not onnx": lambda c, t: (["detect", "--models", _write(t / "x.onnx", b"\x00garbage"),
                                     "--source", c["images"], "--out", t / "detect_out"], "x.onnx"),
    "imgsz metadata not a number": lambda c, t: (
        ["detect", "--models", model(t / "d.onnx", metadata={"names": str(list(CLASSES)), "imgsz": "abc"},
                                     dynamic=True), "--source", c["images"], "--out", t / "detect_out"], "d.onnx"),
    "imgsz metadata zero": lambda c, t: (
        ["detect", "--models", model(t / "d.onnx", metadata={"imgsz": "0"}, dynamic=True),
         "--source", c["images"], "--out", t / "detect_out"], "d.onnx"),
    "imgsz metadata negative": lambda c, t: (
        ["detect", "--models", model(t / "d.onnx", metadata={"imgsz": "[-64, 64]"}, dynamic=True),
         "--source", c["images"], "--out", t / "detect_out"], "d.onnx"),
    "imgsz metadata 40000": lambda c, t: (
        ["detect", "--models", model(t / "d.onnx", metadata={"imgsz": "40000"}, dynamic=True),
         "--source", c["images"], "--out", t / "detect_out"], "d.onnx"),
    "input of 40000 px": lambda c, t: (
        ["detect", "--models", model(t / "big.onnx", imgsz=(40000, 40000)), "--source", c["images"],
         "--out", t / "detect_out"], "big.onnx"),
    "names metadata with mixed keys": lambda c, t: (
        ["detect", "--models", model(t / "n.onnx", metadata={"names": "{0: 'car', 'x': 'person', 2: 'cone'}"}),
         "--source", c["images"], "--out", t / "detect_out"], "n.onnx"),
    "names metadata not a literal": lambda c, t: (
        ["detect", "--models", model(t / "n.onnx", metadata={"names": "__import__('os')"}),
         "--source", c["images"], "--out", t / "detect_out"], "n.onnx"),
    "model fails inside ONNX Runtime": lambda c, t: (
        ["detect", "--models", _failing_model(t / "f.onnx"), "--source", c["images"], "--out", t / "detect_out"],
        "f.onnx"),
    "empty class map": lambda c, t: (_detect(c, t, "--class-map", _write(t / "map.json", "{}")), "map.json"),
    "class map not utf-8": lambda c, t: (_detect(c, t, "--class-map", _write(t / "map.json", b"\xff\xfe{")),
                                         "map.json"),
    "class map 100k deep": lambda c, t: (_detect(c, t, "--class-map", _deep_json(t / "map.json")), "map.json"),
    "threads 500": lambda c, t: (_detect(c, t, "--threads", "500"), "threads"),
    "threads 0": lambda c, t: (_detect(c, t, "--threads", "0"), "threads"),
    "conf nan": lambda c, t: (_detect(c, t, "--conf", "nan"), "conf"),
    "conf 2": lambda c, t: (_detect(c, t, "--conf", "2"), "conf"),
    "iou -1": lambda c, t: (_detect(c, t, "--iou", "-1"), "iou"),
    "affinity 7": lambda c, t: (_detect(c, t, "--affinity", "7"), "affinity"),
    "thresholds above C ln 2": lambda c, t: (_detect(c, t, "--thresholds", "5", "6"), "thresholds"),
    "negative threshold": lambda c, t: (_detect(c, t, "--thresholds", "-1", "1"), "thresholds"),
    "thresholds nan": lambda c, t: (_detect(c, t, "--thresholds", "nan", "1"), "thresholds"),
    "thresholds reversed": lambda c, t: (_detect(c, t, "--thresholds", "1.6", "1.2"), "thresholds"),
    "penalty nan": lambda c, t: (_detect(c, t, "--penalty", "nan"), "penalty"),
    "penalty inf": lambda c, t: (_detect(c, t, "--penalty", "inf"), "penalty"),
    "penalty -1": lambda c, t: (_detect(c, t, "--penalty", "-1"), "penalty"),
    "classes empty": lambda c, t: (_detect(c, t, "--classes", ""), "classes"),
    "classes of commas": lambda c, t: (_detect(c, t, "--classes", ",,"), "classes"),
    "device unknown": lambda c, t: (_detect(c, t, "--device", "tpu"), "tpu"),
    "config not utf-8": lambda c, t: (_detect(c, t, "--config", _config(t, b"{\"ensemble\": \xff}")), "c.json"),
    "config 100k deep": lambda c, t: (_detect(c, t, "--config", _deep_json(t / "c.json")), "c.json"),
    "config not a table": lambda c, t: (_detect(c, t, "--config", _config(t, "[1, 2]")), "c.json"),
    "config unknown key": lambda c, t: (_detect(c, t, "--config", _config(t, '{"postprocess": {"nms": 1}}')),
                                        "postprocess.nms"),
    "config toml broken": lambda c, t: (_detect(c, t, "--config", _config(t, "[x", "c.toml")), "c.toml"),
    "config max_det -1": lambda c, t: (_detect(c, t, "--config", _config(t, '{"postprocess": {"max_det": -1}}')),
                                       "max_det"),
    "lone truncated image": lambda c, t: (
        _detect(c, t, source=_write(t / "cut.jpg", (c["images"] / "b.jpg").read_bytes()[:40])), "cut.jpg"),
    "lone empty image": lambda c, t: (_detect(c, t, source=_write(t / "e.png", b"")), "e.png"),
    "lone huge-header jpeg": lambda c, t: (_detect(c, t, source=_huge_header_jpeg(t / "huge.jpg", 20000, 20000)),
                                           "huge.jpg"),
    "folder of corrupt images only": lambda c, t: (
        _detect(c, t, source=_write(t / "bad" / "x.jpg", b"\xff\xd8junk").parent), "bad"),
    "folder without images": lambda c, t: (_detect(c, t, source=_write(t / "txt" / "x.txt", "x").parent), "txt"),
    "unsupported source": lambda c, t: (_detect(c, t, source=_write(t / "s.xyz", "x")), "s.xyz"),
    "corrupt video": lambda c, t: (_detect(c, t, source=_write(t / "v.mp4", b"\x00\x00\x00\x18ftypmp42junk")),
                                   "v.mp4"),
    "out is a file": lambda c, t: (
        ["detect", "--models", c["model"], "--source", c["images"], "--out", _write(t / "f.txt", "x")], "f.txt"),
    "nan model on every frame": lambda c, t: (
        ["detect", "--models", model(t / "nan.onnx", head=np.full_like(HEAD, np.nan)), "--source", c["images"],
         "--out", t / "detect_out", "--quiet"], "imgs"),
    "manifest member outside its folder": lambda c, t: (
        ["detect", "--ensemble", _manifest(t, c, members=[{"onnx": "../../../../../../etc/passwd"}]),
         "--source", c["images"], "--out", t / "detect_out"], "ensemble.json"),
    "manifest member absolute outside": lambda c, t: (
        ["detect", "--ensemble", _manifest(t, c, members=[{"onnx": str(c["model"])}]),
         "--source", c["images"], "--out", t / "detect_out"], "ensemble.json"),
    "manifest onnx 5": lambda c, t: (
        ["detect", "--ensemble", _manifest(t, c, members=[{"onnx": 5}]), "--source", c["images"],
         "--out", t / "detect_out"], "ensemble.json"),
    "manifest conf_threshold text": lambda c, t: (
        ["detect", "--ensemble", _manifest(t, c, postprocess={"conf_threshold": "0.5"}), "--source", c["images"],
         "--out", t / "detect_out"], "ensemble.json"),
    "manifest max_det lots": lambda c, t: (
        ["detect", "--ensemble", _manifest(t, c, postprocess={"max_det": "lots"}), "--source", c["images"],
         "--out", t / "detect_out"], "ensemble.json"),
    "manifest max_det -1": lambda c, t: (
        ["detect", "--ensemble", _manifest(t, c, postprocess={"max_det": -1}), "--source", c["images"],
         "--out", t / "detect_out"], "ensemble.json"),
    "manifest classes not a list": lambda c, t: (
        ["detect", "--ensemble", _manifest(t, c, classes=5), "--source", c["images"], "--out", t / "detect_out"],
        "ensemble.json"),
    "manifest members not a list": lambda c, t: (
        ["detect", "--ensemble", _manifest(t, c, members={"onnx": "m.onnx"}), "--source", c["images"],
         "--out", t / "detect_out"], "ensemble.json"),
    "manifest 100k deep": lambda c, t: (
        ["detect", "--ensemble", _deep_json(t / "ensemble.json"), "--source", c["images"], "--out", t / "detect_out"],
        "ensemble.json"),
    "manifest not utf-8": lambda c, t: (
        ["detect", "--ensemble", _write(t / "ensemble.json", b"\xff{"), "--source", c["images"],
         "--out", t / "detect_out"], "ensemble.json"),
}


@pytest.mark.parametrize("case", CASES_DETECT)
def test_detect_refuses(case, corpus, previous, tmp_path, capsys):
    out = previous("detect_out")
    argv, naming = CASES_DETECT[case](corpus, tmp_path)
    refuses(capsys, argv, naming, out=out)


# ----------------------------------------------------------------------------- evaluate pesotif
def _evaluate(c, t, *extra, command="pesotif", dataset=None):
    return ["evaluate", command, "--dataset", dataset or c["dataset"], "--out", t / "eval_out", "--quiet", *extra]


def _coco(t: Path, images, annotations, categories=None) -> Path:
    data = {"images": images, "annotations": annotations,
            "categories": categories if categories is not None else [{"id": 1, "name": "car"}]}
    return _write(t / "coco.json", json.dumps(data))


_IMAGE = {"id": 1, "file_name": "a.png", "width": 96, "height": 64}
_ANNOTATION = {"id": 1, "image_id": 1, "category_id": 1, "bbox": [1, 1, 10, 10]}


def _saved(c, t, change):
    return _evaluate(c, t, "--detections", _detections(t, c, change))


def _set(key, value):
    return lambda record: record.__setitem__(key, value)


CASES_EVALUATE = {
    "dataset missing": lambda c, t: (_evaluate(c, t, "--models", c["model"], dataset=t / "none"), "none"),
    "detections missing": lambda c, t: (_evaluate(c, t, "--detections", t / "no.jsonl"), "no.jsonl"),
    "detections with models": lambda c, t: (_evaluate(c, t, "--detections", c["detections"], "--models", c["model"]),
                                            "--detections"),
    "saved entropy nan": lambda c, t: (_saved(c, t, _set("entropy", float("nan"))), "bad.jsonl"),
    "saved members five": lambda c, t: (_saved(c, t, _set("members", "five")), "bad.jsonl"),
    "saved level 7": lambda c, t: (_saved(c, t, _set("level", 7)), "bad.jsonl"),
    "saved box of 3": lambda c, t: (_saved(c, t, _set("box", [1, 2, 3])), "bad.jsonl"),
    "saved probs text": lambda c, t: (_saved(c, t, _set("probs", "high")), "bad.jsonl"),
    "saved line not json": lambda c, t: (_evaluate(c, t, "--detections", _write(t / "bad.jsonl", "{nope\n")),
                                         "bad.jsonl"),
    "saved line 100k deep": lambda c, t: (_evaluate(c, t, "--detections", _deep_json(t / "bad.jsonl")), "bad.jsonl"),
    "saved not utf-8": lambda c, t: (_evaluate(c, t, "--detections", _write(t / "bad.jsonl", b"\xff\xfe\n")),
                                     "bad.jsonl"),
    "coco image id a list": lambda c, t: (
        _evaluate(c, t, "--models", c["model"], dataset=_coco(t, [{**_IMAGE, "id": [1]}], [_ANNOTATION])),
        "coco.json"),
    "coco category id an object": lambda c, t: (
        _evaluate(c, t, "--models", c["model"],
                  dataset=_coco(t, [_IMAGE], [_ANNOTATION], [{"id": {"a": 1}, "name": "car"}])), "coco.json"),
    "coco annotation image_id a list": lambda c, t: (
        _evaluate(c, t, "--models", c["model"], dataset=_coco(t, [_IMAGE], [{**_ANNOTATION, "image_id": [1]}])),
        "coco.json"),
    "coco bbox text": lambda c, t: (
        _evaluate(c, t, "--models", c["model"], dataset=_coco(t, [_IMAGE], [{**_ANNOTATION, "bbox": "wide"}])),
        "coco.json"),
    "coco 100k deep": lambda c, t: (_evaluate(c, t, "--models", c["model"], dataset=_deep_json(t / "coco.json")),
                                    "coco.json"),
    "coco not utf-8": lambda c, t: (_evaluate(c, t, "--models", c["model"], dataset=_write(t / "coco.json", b"\xff")),
                                    "coco.json"),
    "label line short": lambda c, t: (
        _evaluate(c, t, "--models", c["model"], dataset=_label_dataset(c, t, "1 0.5 0.5\n")), "0.txt"),
    "label class out of range": lambda c, t: (
        _evaluate(c, t, "--models", c["model"], dataset=_label_dataset(c, t, "9 0.5 0.5 0.1 0.1 1\n")), "0.txt"),
    "label coordinate nan": lambda c, t: (
        _evaluate(c, t, "--models", c["model"], dataset=_label_dataset(c, t, "1 nan 0.5 0.1 0.1 1\n")), "0.txt"),
    "label not utf-8": lambda c, t: (
        _evaluate(c, t, "--models", c["model"], dataset=_label_dataset(c, t, b"\xff\xfe 1 2\n")), "0.txt"),
    "worst -1": lambda c, t: (_evaluate(c, t, "--detections", c["detections"], "--worst", "-1"), "--worst"),
    "match iou 2": lambda c, t: (_evaluate(c, t, "--detections", c["detections"], "--match-iou", "2"), "iou"),
    "thresholds above C ln 2": lambda c, t: (
        _evaluate(c, t, "--models", c["model"], "--thresholds", "5", "6"), "thresholds"),
    "nan model on every frame": lambda c, t: (
        _evaluate(c, t, "--models", model(t / "nan.onnx", head=np.full_like(HEAD, np.nan))), "ds"),
}


def _dataset_copy(c, t: Path) -> Path:
    import shutil

    return Path(shutil.copytree(c["dataset"], t / "ds"))


def _label_dataset(c, t: Path, text: bytes | str) -> Path:
    root = _dataset_copy(c, t)
    _write(root / "labels" / "Env" / "Rain" / "Natural" / "0.txt", text)
    return root


@pytest.mark.parametrize("case", CASES_EVALUATE)
def test_evaluate_pesotif_refuses(case, corpus, previous, tmp_path, capsys):
    out = previous("eval_out")
    argv, naming = CASES_EVALUATE[case](corpus, tmp_path)
    refuses(capsys, argv, naming, out=out)


CASES_CALIBRATE = {
    "far ceiling 2": lambda c, t: (_evaluate(c, t, "--detections", c["detections"], "--far-ceiling", "2",
                                             command="calibrate"), "far_ceiling"),
    "images without labels": lambda c, t: (
        _evaluate(c, t, "--models", c["model"], command="calibrate", dataset=_unlabelled(c, t)), "ds"),
    "saved level 7": lambda c, t: (_evaluate(c, t, "--detections", _detections(t, c, _set("level", 7)),
                                             command="calibrate"), "bad.jsonl"),
}


def _unlabelled(c, t: Path) -> Path:
    import shutil

    root = _dataset_copy(c, t)
    shutil.rmtree(root / "labels")
    return root


@pytest.mark.parametrize("case", CASES_CALIBRATE)
def test_evaluate_calibrate_refuses(case, corpus, previous, tmp_path, capsys):
    out = previous("eval_out")
    argv, naming = CASES_CALIBRATE[case](corpus, tmp_path)
    refuses(capsys, argv, naming, out=out)


# ----------------------------------------------------------------------------------- ensemble
def _payload_checkpoint(path: Path, protocol: int = 2) -> Path:
    """A .pt whose pickle would call builtins.exec before it built a models.yolo.Model."""
    import pickle

    class Exec:
        def __reduce__(self):
            return (exec, ("raise SystemExit('payload ran')",))

    class Model:
        pass
    Model.__module__, Model.__qualname__ = "models.yolo", "Model"
    import types

    module = types.ModuleType("models.yolo")
    module.Model = Model
    sys.modules.setdefault("models", types.ModuleType("models"))
    sys.modules["models.yolo"] = module
    try:
        data = pickle.dumps({"payload": Exec(), "model": Model()}, protocol=protocol)
    finally:
        del sys.modules["models.yolo"]
    with zipfile.ZipFile(path, "w") as archive:
        archive.writestr("archive/data.pkl", data)
    return path


def _yaml(t: Path, data: bytes | str) -> Path:
    return _write(t / "data.yaml", data)


CASES_ENSEMBLE = {
    "export payload lists builtins.exec": lambda c, t: (
        ["ensemble", "export", _payload_checkpoint(t / "evil.pt")], "builtins.exec"),
    "export payload lists builtins.exec, protocol 4": lambda c, t: (
        ["ensemble", "export", _payload_checkpoint(t / "evil.pt", protocol=4)], "builtins.exec"),
    "export truncated checkpoint": lambda c, t: (
        ["ensemble", "export", _write(t / "cut.pt", b"PK\x03\x04trunc")], "cut.pt"),
    "export imgsz 0": lambda c, t: (["ensemble", "export", _payload_checkpoint(t / "m.pt"), "--imgsz", "0"],
                                    "imgsz"),
    "export imgsz 40000": lambda c, t: (["ensemble", "export", _payload_checkpoint(t / "m.pt"), "--imgsz", "40000"],
                                        "imgsz"),
    "train members 0": lambda c, t: (["ensemble", "train", "--model", "m.yaml", "--data", _yaml(t, "path: x\n"),
                                      "--out", t / "o", "--members", "0"], "--members"),
    "train seed -1": lambda c, t: (["ensemble", "train", "--model", "m.yaml", "--data", _yaml(t, "path: x\n"),
                                    "--out", t / "o", "--seed", "-1"], "--seed"),
    "train epochs 0": lambda c, t: (["ensemble", "train", "--model", "m.yaml", "--data", _yaml(t, "path: x\n"),
                                     "--out", t / "o", "--epochs", "0"], "--epochs"),
    "evaluate dataset yaml not utf-8": lambda c, t: (
        ["ensemble", "evaluate", "--models", c["model"], "--dataset", _yaml(t, b"names: [\xff]\n")], "data.yaml"),
    "evaluate save-detections a folder": lambda c, t: (
        ["ensemble", "evaluate", "--models", c["model"], "--dataset", c["dataset"], "--quiet",
         "--save-detections", t], str(t)),
    "evaluate save-detections in a missing folder": lambda c, t: (
        ["ensemble", "evaluate", "--models", c["model"], "--dataset", c["dataset"], "--quiet",
         "--save-detections", t / "missing" / "d.jsonl"], "missing"),
    "evaluate saved level 7": lambda c, t: (
        ["ensemble", "evaluate", "--dataset", c["dataset"], "--detections", _detections(t, c, _set("level", 7))],
        "bad.jsonl"),
    "calibrate min-positives 0": lambda c, t: (
        ["ensemble", "calibrate", "--ensemble", c["manifest"], "--dataset", c["dataset"], "--min-positives", "0",
         "--out", t / "e.json"], "--min-positives"),
    "calibrate images without labels": lambda c, t: (
        ["ensemble", "calibrate", "--ensemble", c["manifest"], "--dataset", _unlabelled(c, t), "--quiet",
         "--out", t / "e.json"], "ds"),
}


@pytest.mark.parametrize("case", CASES_ENSEMBLE)
def test_ensemble_refuses(case, corpus, tmp_path, capsys):
    argv, naming = CASES_ENSEMBLE[case](corpus, tmp_path)
    refuses(capsys, argv, naming)


# ------------------------------------------------------------------- synth, simulate, run, bench
CASES_OTHER = {
    "synth generate seed -1": lambda c, t: (["synth", "generate", "--out", t / "g", "--n", "1", "--seed", "-1"],
                                            "--seed"),
    "synth generate n 0": lambda c, t: (["synth", "generate", "--out", t / "g", "--n", "0"], "frames"),
    "synth generate size 0x0": lambda c, t: (["synth", "generate", "--out", t / "g", "--n", "1", "--size", "0x0"],
                                             "size"),
    "synth generate size huge": lambda c, t: (
        ["synth", "generate", "--out", t / "g", "--n", "1", "--size", "100000x100000"], "size"),
    "synth train-builtin threads 500": lambda c, t: (
        ["synth", "train-builtin", "--out", t / "b", "--work", t / "w", "--threads", "500"], "threads"),
    "synth sweep frames 0": lambda c, t: (["synth", "sweep", "--frames", "0"], "frame"),
    "simulate duration 1e9": lambda c, t: (["simulate", "sanitation-worker", "--case", "1", "--out", t / "s",
                                            "--duration", "1e9"], "duration"),
    "simulate dt 0": lambda c, t: (["simulate", "sanitation-worker", "--case", "1", "--out", t / "s",
                                    "--dt", "0"], "dt"),
    "simulate dt 1e-9": lambda c, t: (["simulate", "sanitation-worker", "--case", "1", "--out", t / "s",
                                       "--dt", "1e-9"], "dt"),
    "simulate horizon huge": lambda c, t: (
        ["simulate", "sanitation-worker", "--case", "1", "--out", t / "s", "--config",
         _config(t, '{"mpc": {"horizon": 100000, "control_horizon": 10}}')], "horizon"),
    "simulate control horizon above horizon": lambda c, t: (
        ["simulate", "sanitation-worker", "--case", "1", "--out", t / "s", "--config",
         _config(t, '{"mpc": {"horizon": 10, "control_horizon": 30}}')], "control"),
    "run duration 1e9": lambda c, t: (["run", "--out", t / "r", "--duration", "1e9", "--quiet"], "duration"),
    "run seed -1": lambda c, t: (["run", "--out", t / "r", "--seed", "-1", "--quiet"], "seed"),
    "run threads 500": lambda c, t: (["run", "--out", t / "r", "--threads", "500", "--quiet"], "threads"),
    "run penalty inf": lambda c, t: (["run", "--out", t / "r", "--penalty", "inf", "--quiet"], "penalty"),
    "run source missing": lambda c, t: (["run", "--out", t / "r", "--source", t / "none", "--quiet"], "none"),
    "demo duration 1e9": lambda c, t: (["demo", "--out", t / "d", "--duration", "1e9", "--quiet"], "duration"),
    "bench postprocess members 0": lambda c, t: (["bench", "postprocess", "--members", "0"], "--members"),
    "bench postprocess boxes -1": lambda c, t: (["bench", "postprocess", "--boxes", "-1"], "--boxes"),
    "bench postprocess repeats 0": lambda c, t: (["bench", "postprocess", "--repeats", "0"], "--repeats"),
    "bench mpc horizon 0": lambda c, t: (["bench", "mpc", "--horizon", "0"], "horizon"),
    "bench mpc control horizon above horizon": lambda c, t: (
        ["bench", "mpc", "--horizon", "5", "--control-horizon", "10"], "control"),
    "bench render size 0x0": lambda c, t: (["bench", "render", "--size", "0x0"], "size"),
    "bench evaluate frames 0": lambda c, t: (["bench", "evaluate", "--frames", "0"], "--frames"),
    "bench ensemble members 0": lambda c, t: (["bench", "ensemble", "--onnx", c["model"], "--members", "0"],
                                              "--members"),
    "bench loop duration 1e9": lambda c, t: (["bench", "loop", "--duration", "1e9"], "duration"),
    "bench can periods 0": lambda c, t: (["bench", "can", "--periods", "0"], "--periods"),
}


@pytest.mark.parametrize("case", CASES_OTHER)
def test_other_commands_refuse(case, corpus, tmp_path, capsys):
    argv, naming = CASES_OTHER[case](corpus, tmp_path)
    refuses(capsys, argv, naming)


def test_train_builtin_without_torch_refuses_before_generating(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "torch", None)   # what `import torch` meets where it is not installed
    refuses(capsys, ["synth", "train-builtin", "--out", tmp_path / "b", "--work", tmp_path / "w"], "PyTorch")
    assert not (tmp_path / "w").exists()

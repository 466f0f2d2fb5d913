"""Property tests: whatever bytes or JSON a user's file holds, its reader returns a value or raises
InputError naming the file; no other exception escapes (each would be a traceback)."""

from __future__ import annotations

import functools
import json
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from sotif.config import read_config_file
from sotif.data.datasets import read_coco_dataset
from sotif.data.manifest import load_manifest
from sotif.data.records import read_detections
from sotif.data.sources import read_image
from sotif.errors import InputError
from sotif.perception.backends.onnx import _metadata_imgsz, _parse_names

SETTINGS = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
json_values = st.recursive(st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=8),
                           lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner,
                                                                                       max_size=4), max_leaves=20)


def _only_input_errors(read, path: Path) -> None:
    try:
        result = read(path)
        if hasattr(result, "__next__"):
            list(result)
    except InputError as exc:
        assert str(path) in str(exc)


@SETTINGS
@given(data=st.binary(max_size=300))
def test_any_bytes_as_an_image(tmp_path_factory, data):
    path = tmp_path_factory.mktemp("img") / "x.jpg"
    path.write_bytes(data)
    _only_input_errors(read_image, path)


@SETTINGS
@given(width=st.integers(1, 65535), height=st.integers(1, 65535))
def test_a_jpeg_header_of_any_size(tmp_path_factory, width, height):
    from test_battery import _huge_header_jpeg

    path = _huge_header_jpeg(tmp_path_factory.mktemp("img") / "x.jpg", width, height)
    try:
        image = read_image(path)
        assert image.size <= 3 * 50_000_000
    except InputError as exc:
        assert str(path) in str(exc)


@SETTINGS
@given(data=st.binary(max_size=200) | json_values.map(lambda v: json.dumps(v).encode()))
def test_any_config_file(tmp_path_factory, data):
    path = tmp_path_factory.mktemp("cfg") / "c.json"
    path.write_bytes(data)
    _only_input_errors(read_config_file, path)


@SETTINGS
@given(value=json_values, members=json_values)
def test_any_manifest(tmp_path_factory, value, members):
    folder = tmp_path_factory.mktemp("ens")
    (folder / "m.onnx").write_bytes(b"x")
    data = {"format": "sotif-ensemble/1", "classes": value, "members": members}
    path = folder / "ensemble.json"
    path.write_text(json.dumps(data))
    _only_input_errors(load_manifest, path)


_GOOD_OBJECT = {"box": [1.0, 2.0, 3.0, 4.0], "box_std": [0.0] * 4, "probs": [0.2, 0.8], "label": 1, "detected": 2,
                "entropy": 0.5, "penalized_entropy": 0.5, "level": 0, "member_index": [0, 1]}


@SETTINGS
@given(key=st.sampled_from(sorted(_GOOD_OBJECT) + ["members", "scores"]), value=json_values,
       members=json_values)
def test_any_saved_object(tmp_path_factory, key, value, members):
    line = {"source": "a.png", "frame": 0, "width": 10, "height": 10, "members": members,
            "class_names": ["a", "b"], "objects": [{**_GOOD_OBJECT, key: value}]}
    path = tmp_path_factory.mktemp("det") / "d.jsonl"
    path.write_text(json.dumps(line) + "\n")
    _only_input_errors(read_detections, path)


@SETTINGS
@given(images=json_values, annotations=json_values, categories=json_values)
def test_any_coco_json(tmp_path_factory, images, annotations, categories):
    path = tmp_path_factory.mktemp("coco") / "c.json"
    path.write_text(json.dumps({"images": images, "annotations": annotations, "categories": categories}))
    for lenient in (False, True):
        _only_input_errors(functools.partial(read_coco_dataset, lenient=lenient), path)


@SETTINGS
@given(text=st.text(max_size=40) | json_values.map(repr))
def test_any_onnx_metadata_text(text):
    for parse in (_metadata_imgsz, _parse_names):
        try:
            value = parse(text, "m.onnx")
        except InputError as exc:
            assert "m.onnx" in str(exc)
            continue
        if parse is _metadata_imgsz:
            assert all(isinstance(v, int) and v > 0 for v in value)
        else:
            assert all(isinstance(v, str) for v in value)


def test_nan_entropy_in_a_saved_object_names_the_line(tmp_path):
    line = {"source": "a.png", "frame": 0, "width": 10, "height": 10, "members": 2, "class_names": ["a", "b"],
            "objects": [{**_GOOD_OBJECT, "entropy": float(np.nan)}]}
    path = tmp_path / "d.jsonl"
    path.write_text(json.dumps(line) + "\n")
    with pytest.raises(InputError, match="entropy") as refused:
        list(read_detections(path))
    assert f"{path}:1:" in str(refused.value)

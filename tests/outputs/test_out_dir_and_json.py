"""The output folder every command writes into, and numpy values in its JSON."""

import json

import numpy as np
import pytest

from sotif.errors import InputError
from sotif.outputs import jsonable, prepare_out_dir


def test_prepare_out_dir_creates_parents_and_reuses_a_folder(tmp_path):
    out = prepare_out_dir(str(tmp_path / "a" / "b"))
    assert out == tmp_path / "a" / "b" and out.is_dir()
    (out / "old.txt").write_text("kept")
    assert prepare_out_dir(out) == out and (out / "old.txt").read_text() == "kept"


def test_a_file_is_no_output_folder(tmp_path):
    file = tmp_path / "f"
    file.write_text("")
    with pytest.raises(InputError, match="work path exists and is not a folder") as err:
        prepare_out_dir(file, what="work")
    assert err.value.source == str(file)


def test_require_empty_refuses_a_used_folder(tmp_path):
    assert prepare_out_dir(tmp_path / "new", require_empty=True).is_dir()
    (tmp_path / "new" / "x").write_text("")
    with pytest.raises(InputError, match="output folder is not empty"):
        prepare_out_dir(tmp_path / "new", require_empty=True)


def test_an_uncreatable_folder_is_an_input_error(tmp_path):
    (tmp_path / "f").write_text("")
    with pytest.raises(InputError, match="cannot create output folder"):
        prepare_out_dir(tmp_path / "f" / "sub")


def test_jsonable_writes_numpy_values_as_python_ones():
    text = json.dumps({"a": np.arange(3), "b": np.float32(0.5), "c": np.int64(7), "d": np.bool_(True)},
                      default=jsonable)
    assert json.loads(text) == {"a": [0, 1, 2], "b": 0.5, "c": 7, "d": True}
    with pytest.raises(TypeError, match="set is not JSON serialisable"):
        json.dumps({1, 2}, default=jsonable)

"""The output folder every command writes into, and numpy values in its JSON."""

import json

import numpy as np
import pytest

from sotif.errors import InputError
from sotif.outputs import jsonable, prepare_out_dir, rounded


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


def _builtin(values, digits):
    return [round(float(v), digits) for v in values]


@pytest.mark.parametrize("digits", [1, 2, 3, 4, 6])
def test_rounded_is_the_builtin_round_to_the_bit(digits):
    """np.round alone differs from round() on values next to a decimal half (it rounds v·10^d,
    whose product may cross the half); rounded() must not, on those above all."""
    rng = np.random.default_rng(digits)
    halves = (rng.integers(-10 ** 7, 10 ** 7, 20_000) + 0.5) / 10.0 ** digits
    values = np.concatenate([rng.uniform(-2000, 2000, 20_000), rng.uniform(-1, 1, 20_000), halves,
                             np.nextafter(halves, np.inf), np.nextafter(halves, -np.inf),
                             rng.integers(-4096, 4096, 2_000) / 64.0,     # exact binary halves
                             [0.0, -0.0, -1e-9, np.inf, -np.inf, 1e300, -1e300, 5e-324, 2.675, 1.0005, 0.0035]])
    assert np.round(values, digits).tolist() != _builtin(values, digits)   # the cases are there
    got, want = rounded(values, digits), _builtin(values, digits)
    assert got == want
    assert np.signbit(got).tolist() == np.signbit(want).tolist()
    assert all(type(v) is float for v in got)
    nan = rounded([np.nan], digits)[0]
    assert nan != nan


def test_rounded_keeps_the_shape_as_nested_lists():
    values = np.arange(12, dtype=np.float64).reshape(2, 3, 2) / 7
    assert rounded(values, 3) == [[[round(float(v), 3) for v in row] for row in block] for block in values]
    assert rounded(np.zeros((0, 4)), 3) == []

"""The restricted unpickler of calib files: data round-trips, code never runs, bad files are named."""

from __future__ import annotations

import collections
import os
import pickle
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from hypothesis.extra import numpy as hnp

from stitcher.errors import DataError
from stitcher.formats import safe_pickle

ARRAYS = hnp.arrays(
    dtype=st.sampled_from([np.float64, np.float32, np.int64, np.int32, np.uint8, np.bool_, np.complex128]),
    shape=hnp.array_shapes(min_dims=0, max_dims=3, max_side=5),
)
LEAVES = st.one_of(st.none(), st.booleans(), st.integers(), st.floats(allow_nan=False), st.text(max_size=8),
                   st.binary(max_size=8), ARRAYS, ARRAYS.map(lambda a: a.reshape(-1)[:1].sum()))  # numpy scalars
VALUES = st.recursive(LEAVES, lambda inner: st.one_of(
    st.lists(inner, max_size=3), st.tuples(inner, inner), st.dictionaries(st.text(max_size=6), inner, max_size=3)),
    max_leaves=10)


def assert_same(a, b) -> None:
    assert type(a) is type(b)
    if isinstance(a, np.ndarray) or isinstance(a, np.generic):
        assert a.dtype == b.dtype and np.shape(a) == np.shape(b)
        np.testing.assert_array_equal(a, b)
    elif isinstance(a, dict):
        assert list(a) == list(b)
        for key in a:
            assert_same(a[key], b[key])
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b)
        for x, y in zip(a, b):
            assert_same(x, y)
    else:
        assert a == b


@settings(max_examples=60, deadline=None)
@given(value=VALUES, protocol=st.integers(0, pickle.HIGHEST_PROTOCOL))
def test_data_round_trips(value, protocol: int) -> None:
    assert_same(safe_pickle.loads(pickle.dumps(value, protocol=protocol), "calib.pkl"), value)


def test_non_contiguous_and_fortran_arrays_round_trip() -> None:
    value = {"view": np.arange(12.0).reshape(3, 4)[:, ::2], "fortran": np.asfortranarray(np.eye(3))}
    for protocol in range(pickle.HIGHEST_PROTOCOL + 1):
        assert_same(safe_pickle.loads(pickle.dumps(value, protocol=protocol), "calib.pkl"), value)


class _Payload:
    """Unpickling this calls ``os.makedirs(target)``: the kind of side effect a malicious file carries."""

    def __init__(self, target: Path):
        self.target = target

    def __reduce__(self):
        return os.makedirs, (str(self.target),)


@pytest.mark.parametrize("make, forbidden", [
    (lambda target: {"lidar_to_ego": np.eye(4), "x": _Payload(target)}, f"{os.makedirs.__module__}.makedirs"),
    (lambda target: collections.OrderedDict(a=np.eye(3)), "collections.OrderedDict"),
    (lambda target: [np.array([1, 2], dtype=object), _Payload(target)], f"{os.makedirs.__module__}.makedirs"),
    (lambda target: {"f": print}, "builtins.print"),
])


def test_forbidden_globals_are_refused_before_running(tmp_path, make, forbidden: str) -> None:
    target = tmp_path / "created-by-the-pickle"
    path = tmp_path / "calib.pkl"
    path.write_bytes(pickle.dumps(make(target)))
    with pytest.raises(DataError) as error:
        safe_pickle.load(path)
    message = str(error.value)
    assert message.startswith(f"{path}: ") and forbidden in message and "\n" not in message
    assert not target.exists()


@pytest.mark.parametrize("content", [b"", b"not a pickle at all", pickle.dumps({"a": np.eye(4)})[:40]])
def test_corrupt_pickles_are_named(tmp_path, content: bytes) -> None:
    path = tmp_path / "calib.pkl"
    path.write_bytes(content)
    with pytest.raises(DataError, match="not a readable pickle") as error:
        safe_pickle.load(path)
    assert str(path) in str(error.value)


def test_missing_pickle_is_named(tmp_path) -> None:
    with pytest.raises(DataError, match="cannot read pickle") as error:
        safe_pickle.load(tmp_path / "nope.pkl")
    assert str(tmp_path / "nope.pkl") in str(error.value)

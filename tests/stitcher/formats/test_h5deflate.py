"""Reading deflated HDF5 chunks with zlib gives h5py's array, and other layouts are left to h5py."""

from __future__ import annotations

import zlib

import h5py
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from stitcher.formats import h5deflate
from stitcher.formats.h5deflate import deflate_layout, inflate
from stitcher.sources.release import LABEL_DATASET
from stitcher.synth.release import release_labels, write_release_labels


def _read_both(path):
    """(h5py's array, the layout, the zlib path's array or None) of the file's ``data`` dataset."""
    with h5py.File(path, "r") as file:
        dataset = file["data"]
        expected, layout = dataset[()], deflate_layout(dataset)
    return expected, layout, None if layout is None else inflate(path, layout)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(shape=st.lists(st.integers(1, 9), min_size=1, max_size=3), dtype=st.sampled_from(["<i4", ">i8", "u1", "<f4"]),
       data=st.data())
def test_any_deflate_only_dataset_reads_as_h5py_reads_it(tmp_path, shape, dtype, data):
    chunks = tuple(data.draw(st.integers(1, n)) for n in shape)  # a chunk that does not divide: an edge chunk
    level = data.draw(st.integers(0, 9))
    values = np.arange(np.prod(shape)).reshape(shape).astype(dtype)
    path = tmp_path / "d.h5"
    with h5py.File(path, "w") as file:
        file.create_dataset("data", data=values, chunks=chunks, compression="gzip", compression_opts=level)
    expected, layout, got = _read_both(path)
    assert layout is not None and got.dtype == expected.dtype and np.array_equal(got, expected)


@pytest.mark.parametrize("inflater", ["installed", "zlib"])
@pytest.mark.parametrize("classes, dtype", [(6, np.int64), (17, np.int32)])
def test_the_authors_label_files_read_as_h5py_reads_them(tmp_path, monkeypatch, classes, dtype, inflater):
    if inflater == "zlib":  # as where the zlib-ng package is missing
        monkeypatch.setattr(h5deflate, "_zlib", zlib)
    path = tmp_path / "labels.h5"
    write_release_labels(path, release_labels(np.random.default_rng(classes), classes, dtype))
    with h5py.File(path, "r") as file:
        expected, layout = file[LABEL_DATASET][()], deflate_layout(file[LABEL_DATASET])
    assert layout is not None and len(layout.chunks) > 1  # h5py's automatic chunks, as the authors' files have
    assert np.array_equal(inflate(path, layout), expected)


def test_the_faster_inflater_is_installed():
    """zlib-ng is a dependency: without it imports run at zlib's speed (bench/bench_import.py)."""
    assert h5deflate.INFLATER == "zlib-ng"


@pytest.mark.parametrize("options", [
    {},  # contiguous
    {"chunks": (2, 3)},  # chunked, no filter
    {"chunks": (2, 3), "compression": "gzip", "shuffle": True},
    {"chunks": (2, 3), "compression": "gzip", "fletcher32": True},
    {"chunks": (2, 3), "compression": "lzf"},
], ids=["contiguous", "chunked", "shuffle", "fletcher32", "lzf"])
def test_other_layouts_are_left_to_h5py(tmp_path, options):
    path = tmp_path / "d.h5"
    with h5py.File(path, "w") as file:
        file.create_dataset("data", data=np.arange(20).reshape(4, 5), **options)
    assert _read_both(path)[1] is None


def test_a_dataset_with_unwritten_chunks_is_left_to_h5py(tmp_path):
    path = tmp_path / "d.h5"
    with h5py.File(path, "w") as file:
        dataset = file.create_dataset("data", shape=(4, 4), dtype="i4", chunks=(2, 2), compression="gzip")
        dataset[:2, :2] = 1  # three chunks never written: they read as the fill value
    expected, layout, _ = _read_both(path)
    assert layout is None and expected.sum() == 4


def _damaged(tmp_path, damage) -> tuple:
    path = tmp_path / "d.h5"
    with h5py.File(path, "w") as file:
        file.create_dataset("data", data=np.arange(64).reshape(8, 8), chunks=(4, 4), compression="gzip")
    with h5py.File(path, "r") as file:
        layout = deflate_layout(file["data"])
    _, offset, size, _ = layout.chunks[1]
    data = bytearray(path.read_bytes())
    path.write_bytes(damage(data, offset, size))
    return path, layout


def test_a_corrupt_or_cut_chunk_is_a_value_error_naming_its_offset(tmp_path):
    def scramble(data, offset, size):
        data[offset:offset + size] = bytes(size)
        return bytes(data)

    path, layout = _damaged(tmp_path, scramble)
    with pytest.raises(ValueError, match=f"chunk at byte {layout.chunks[1][1]} is not deflate data"):
        inflate(path, layout)
    path, layout = _damaged(tmp_path, lambda data, offset, size: bytes(data[:offset + size // 2]))
    with pytest.raises(ValueError, match="is cut"):
        inflate(path, layout)

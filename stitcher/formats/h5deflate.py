"""A gzip-compressed HDF5 dataset read by inflating its stored chunks with zlib, outside h5py.

The authors' label files hold ~100 small gzip-9 chunks each (h5py's automatic chunking); reading them
through h5py is slower than inflating them here (bench/bench_import.py, label rows). For the common
layout (chunked, deflate the only filter, every chunk written) only the chunk index is read through
h5py; the file's bytes are then read at once and each chunk inflated by zlib-ng (3-4x faster than zlib
on these streams; plain ``zlib`` where the ``zlib-ng`` package is not installed: a deflate stream has one
decoding, so both give h5py's array, and both release the GIL). Any other layout (contiguous, shuffle or another filter,
unwritten chunks) is left to h5py: the caller reads it the normal way when :func:`deflate_layout`
returns None.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

try:
    from zlib_ng import zlib_ng as _zlib

    INFLATER = "zlib-ng"
except ImportError:  # e.g. a GPU machine set up without it: same arrays, slower
    import zlib as _zlib

    INFLATER = "zlib"

# Bit 0 of a chunk's filter mask set: HDF5 skipped the (optional) deflate filter and stored it raw.
_DEFLATE_SKIPPED = 1


@dataclass(frozen=True)
class DeflateLayout:
    """Where a dataset's deflated chunks lie in its file: (chunk start index, byte offset, size, mask)."""

    shape: tuple[int, ...]
    dtype: np.dtype
    chunk_shape: tuple[int, ...]
    chunks: tuple[tuple[tuple[int, ...], int, int, int], ...]


def deflate_layout(dataset: h5py.Dataset) -> DeflateLayout | None:
    """The chunk index of a chunked, deflate-only dataset with every chunk written; None otherwise."""
    plist = dataset.id.get_create_plist()
    if dataset.chunks is None or plist.get_nfilters() != 1 or plist.get_filter(0)[0] != h5py.h5z.FILTER_DEFLATE:
        return None
    iterate = getattr(dataset.id, "chunk_iter", None)  # HDF5 >= 1.14; an older one reads through h5py
    if iterate is None or dataset.dtype.kind not in "iuf" or dataset.dtype.subdtype is not None:
        return None
    chunks: list[tuple[tuple[int, ...], int, int, int]] = []
    iterate(lambda info: chunks.append((tuple(info.chunk_offset), info.byte_offset, info.size, info.filter_mask)))
    expected = math.prod(math.ceil(n / c) for n, c in zip(dataset.shape, dataset.chunks))
    if len(chunks) != expected:  # an unwritten chunk reads as the fill value: h5py knows it, the index does not
        return None
    return DeflateLayout(tuple(dataset.shape), dataset.dtype, tuple(dataset.chunks), tuple(chunks))


def inflate(path: str | Path, layout: DeflateLayout) -> np.ndarray:
    """The whole dataset of ``layout``, read from ``path``'s bytes.

    Raises:
        OSError: the file cannot be read.
        ValueError: a chunk is cut, not deflate data, or inflates to the wrong size.
    """
    with open(path, "rb") as handle:
        data = handle.read()
    out = np.empty(layout.shape, layout.dtype)
    chunk_bytes = math.prod(layout.chunk_shape) * layout.dtype.itemsize
    for (start, offset, size, mask), (target, part) in zip(layout.chunks, _placements(layout)):
        stored = data[offset:offset + size]
        if len(stored) != size:
            raise ValueError(f"chunk at byte {offset} is cut ({len(stored)} of {size} bytes in the file)")
        try:
            raw = stored if mask & _DEFLATE_SKIPPED else _zlib.decompress(stored)
        except _zlib.error as error:
            raise ValueError(f"chunk at byte {offset} is not deflate data ({error})") from None
        if len(raw) != chunk_bytes:
            raise ValueError(f"chunk at byte {offset} holds {len(raw)} bytes, expected {chunk_bytes}")
        out[target] = np.frombuffer(raw, layout.dtype).reshape(layout.chunk_shape)[part]
    return out


def _placements(layout: DeflateLayout) -> list[tuple[tuple[slice, ...], tuple[slice, ...]]]:
    """Per chunk: where it goes in the dataset, and which part of it (an edge chunk is stored whole)."""
    return [_placement(start, layout.chunk_shape, layout.shape) for start, *_ in layout.chunks]


@functools.lru_cache(maxsize=4096)
def _placement(start: tuple[int, ...], chunk: tuple[int, ...], shape: tuple[int, ...]
               ) -> tuple[tuple[slice, ...], tuple[slice, ...]]:
    target = tuple(slice(s, min(s + c, n)) for s, c, n in zip(start, chunk, shape))
    return target, tuple(slice(0, t.stop - t.start) for t in target)

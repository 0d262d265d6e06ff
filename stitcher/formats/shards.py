"""The onebev shard format, version 1 (docs/shards.md): HDF5 shards plus one JSON manifest.

A shard holds N frames: ``pano`` (N,) variable-length uint8 (the encoded panorama), ``bev`` (N, C, H, W)
uint8 in {0, 1} (one frame per chunk, gzip level 1), ``frame_id`` and ``scene`` (N,) UTF-8 strings,
``timestamp`` (N,) int64; root attributes ``dataset``, ``split``, ``classes`` (JSON list) and
``format_version``. Shards and the manifest are written under a temporary name and renamed into place
when complete, so a file with its final name is always whole; no timestamps are stored, so the same
frames give byte-identical shards.

A shard being written keeps disk space reserved ahead of its end (``posix_fallocate``, where the
platform has it), so that a full disk is met by the reservation, before HDF5 writes, and never by HDF5
itself: HDF5 cannot close a file after one of its writes failed (h5py 3.16 with HDF5 2.0 then crashes
the process at exit). The reservation is cut off after the file is closed, at the end its superblock
records. (Copy-on-write file systems may not honour a preallocation; there the guarantee is weaker.)
"""

from __future__ import annotations

import contextlib
import hashlib
import importlib.metadata
import json
import os
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from stitcher.errors import DataError
from stitcher.formats.atomic import commit, temporary_path, write_failure, write_text_atomic

MANIFEST_NAME = "manifest.json"
FORMAT = "onebev-shards"
FORMAT_VERSION = 1
# gzip 1 rather than lzf: on 0/1 masks ~40% smaller and faster to read (bench/bench_labels.py), and any
# HDF5 tool can read it (lzf is an h5py-only filter).
BEV_COMPRESSION = ("gzip", 1)

_STRING = h5py.string_dtype("utf-8")
_BYTES = h5py.vlen_dtype(np.uint8)
_DATASETS = ("pano", "bev", "frame_id", "scene", "timestamp")
_ROOT_ATTRS = ("dataset", "split", "classes", "format_version")
_MANIFEST_KEYS = {
    "format": str, "format_version": int, "dataset": str, "classes": list, "panorama": dict, "bev": dict,
    "splits": dict, "skipped": list, "source": dict, "tool": dict,
}
_PANORAMA_KEYS = ("height", "width", "codec", "quality", "geometry")
_BEV_KEYS = ("size", "resolution_m", "range_m")
_SPLIT_KEYS = ("frames", "scenes", "shards")
_SHARD_KEYS = ("file", "frames", "sha256")
# Room kept reserved beyond the space a frame needs, for HDF5's metadata and the flush of its chunk
# cache (1 MiB a dataset by default) when the file is closed.
RESERVE_BYTES = 4 << 20
_HDF5_SIGNATURE = b"\x89HDF\r\n\x1a\n"
# Byte offset of the end-of-file address in the superblock, by superblock version (HDF5 file format spec).
_END_ADDRESS_AT = {0: 40, 1: 44, 2: 28, 3: 28}
_FALLOCATE = getattr(os, "posix_fallocate", None)  # not on macOS: there shards are written unreserved


def shard_relpath(split: str, index: int) -> str:
    """Path of a shard relative to the output folder, e.g. ``train/shard-00003.h5``."""
    if not split or "/" in split or split.startswith("."):
        raise ValueError(f"split must be a plain folder name, got {split!r}")
    if index < 0:
        raise ValueError(f"shard index must be >= 0, got {index}")
    return f"{split}/shard-{index:05d}.h5"


def file_sha256(path: str | Path) -> str:
    """Hex sha256 of a file's bytes, read in 1 MiB blocks."""
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _storable_text(value: object) -> bool:
    """Whether an HDF5 UTF-8 string can hold ``value``: a non-empty str, valid UTF-8, no NUL."""
    if not isinstance(value, str) or not value or "\0" in value:
        return False
    try:
        value.encode("utf-8")
    except UnicodeEncodeError:  # lone surrogates
        return False
    return True


class ShardWriter:
    """Writes one shard frame by frame; the shard appears under its name only on :meth:`commit`.

    Use as a context manager: leaving the block without ``commit()`` (by an exception or not) removes the
    temporary file. Panoramas and labels go to disk as they are appended, so memory stays at one frame.
    """

    def __init__(self, path: str | Path, *, dataset: str, split: str, classes: Sequence[str],
                 bev_size: tuple[int, int] = (200, 200)):
        """
        Args:
            path: final file name of the shard (``OUT/<split>/shard-NNNNN.h5``); its folder is created.
            dataset: ``nuscenes-360`` or ``deepaccident-360``.
            split: split name stored in the shard.
            classes: class names, in label channel order.
            bev_size: (H, W) of a label in cells.
        """
        self.path = Path(path)
        self.classes = tuple(classes)
        self.bev_shape = (len(self.classes), int(bev_size[0]), int(bev_size[1]))
        self._names: list[str] = []
        self._scenes: list[str] = []
        self._timestamps: list[int] = []
        self._tmp = temporary_path(self.path)
        self._file: h5py.File | None = None
        self._fd: int | None = None
        self._reserved = 0
        with self._aborted_on_failure():
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._file = h5py.File(self._tmp, "w")
            self._fd = os.open(self._tmp, os.O_RDWR)
            self._reserve(0)
            attrs = {"dataset": dataset, "split": split, "classes": json.dumps(list(self.classes)),
                     "format_version": FORMAT_VERSION}
            for key in _ROOT_ATTRS:
                self._file.attrs[key] = attrs[key]
            self._pano = self._file.create_dataset("pano", shape=(0,), maxshape=(None,), dtype=_BYTES,
                                                   chunks=(64,), track_times=False)
            self._bev = self._file.create_dataset(
                "bev", shape=(0, *self.bev_shape), maxshape=(None, *self.bev_shape), dtype=np.uint8,
                chunks=(1, *self.bev_shape), compression=BEV_COMPRESSION[0], compression_opts=BEV_COMPRESSION[1],
                track_times=False)

    @contextlib.contextmanager
    def _aborted_on_failure(self) -> Iterator[None]:
        """Whatever fails inside leaves no temporary file behind; an OSError becomes the one-line write failure."""
        try:
            yield
        except OSError as error:
            self.abort()
            raise write_failure(self.path, error) from None
        except BaseException:
            self.abort()
            raise

    def _reserve(self, needed: int) -> None:
        """Make sure the disk holds ``needed`` bytes past the file's end, plus :data:`RESERVE_BYTES`.

        Raises OSError (ENOSPC) when it does not; HDF5 has then written nothing it cannot finish.
        """
        end = self._file.id.get_filesize() + needed + RESERVE_BYTES
        if end > self._reserved and _FALLOCATE is not None:
            _FALLOCATE(self._fd, self._reserved, end - self._reserved)
            self._reserved = end

    def __len__(self) -> int:
        return len(self._names)

    def __enter__(self) -> ShardWriter:
        return self

    def __exit__(self, *exc_info: object) -> None:
        if self._file is not None:
            self.abort()

    def append(self, *, pano: bytes, bev: np.ndarray, frame_id: str, scene: str, timestamp: int) -> None:
        """Add one frame. Raises ``ValueError`` on a wrong type, shape, dtype or a label value other than 0/1."""
        if self._file is None:
            raise ValueError(f"{self.path}: shard writer is already committed or aborted")
        if not isinstance(pano, (bytes, bytearray, memoryview)) or len(pano) == 0:
            raise ValueError(f"{self.path}: pano must be non-empty encoded image bytes")
        if not isinstance(bev, np.ndarray) or bev.dtype != np.uint8 or bev.shape != self.bev_shape:
            got = (getattr(bev, "shape", None), getattr(bev, "dtype", type(bev).__name__))
            raise ValueError(f"{self.path}: bev must be uint8 of shape {self.bev_shape}, got {got}")
        if bev.max(initial=0) > 1:
            raise ValueError(f"{self.path}: bev values must be 0 or 1, got max {int(bev.max())}")
        for name, value in (("frame_id", frame_id), ("scene", scene)):
            if not _storable_text(value):
                raise ValueError(f"{self.path}: {name} must be a non-empty UTF-8 string without NUL, got {value!r}")
        if isinstance(timestamp, (bool, np.bool_)) or not isinstance(timestamp, (int, np.integer)):
            raise ValueError(f"{self.path}: timestamp must be an integer, got {timestamp!r}")
        if not np.iinfo(np.int64).min <= int(timestamp) <= np.iinfo(np.int64).max:
            raise ValueError(f"{self.path}: timestamp {timestamp} does not fit int64")
        n = len(self._names)
        try:
            self._reserve(len(pano) + bev.nbytes)
            self._pano.resize((n + 1,))
            self._pano[n] = np.frombuffer(pano, dtype=np.uint8)
            self._bev.resize((n + 1, *self.bev_shape))
            self._bev[n] = bev
        except OSError as error:
            raise write_failure(self.path, error) from None
        self._names.append(frame_id)
        self._scenes.append(scene)
        self._timestamps.append(int(timestamp))

    def commit(self) -> str:
        """Finish the shard, rename it into place and return the sha256 hex of the final file.

        Raises WriteError naming the shard when the file system refuses a write (nothing is renamed).
        """
        if self._file is None:
            raise ValueError(f"{self.path}: shard writer is already committed or aborted")
        with self._aborted_on_failure():
            self._reserve(sum(len(name) + len(scene) + 64 for name, scene in zip(self._names, self._scenes)))
            self._file.create_dataset("frame_id", data=np.array(self._names, dtype=object), dtype=_STRING,
                                      track_times=False)
            self._file.create_dataset("scene", data=np.array(self._scenes, dtype=object), dtype=_STRING,
                                      track_times=False)
            self._file.create_dataset("timestamp", data=np.array(self._timestamps, dtype=np.int64),
                                      track_times=False)
            self._file.close()
            self._file = None
            _cut_to_hdf5_end(self._fd)
            os.close(self._fd)
            self._fd = None
            digest = commit(self._tmp, self.path, alongside=lambda: file_sha256(self._tmp))
        return digest

    def abort(self) -> None:
        """Drop the shard: close and remove the temporary file (safe to call twice)."""
        if self._file is not None:
            file, self._file = self._file, None
            try:
                file.close()
            except Exception:  # the file is being thrown away; an error closing it changes nothing
                pass
        if self._fd is not None:
            fd, self._fd = self._fd, None
            os.close(fd)
        with contextlib.suppress(OSError):  # never created, or the folder cannot be written
            self._tmp.unlink(missing_ok=True)


def _cut_to_hdf5_end(fd: int) -> None:
    """Truncate the closed HDF5 file open as ``fd`` to the end its superblock records (dropping the
    reservation), so the file is byte for byte what HDF5 alone writes."""
    head = os.pread(fd, 64, 0)
    version = head[8] if head[:8] == _HDF5_SIGNATURE else None
    if version not in _END_ADDRESS_AT:
        raise ValueError(f"not an HDF5 file with a superblock of version {sorted(_END_ADDRESS_AT)}")
    at = _END_ADDRESS_AT[version]
    end = int.from_bytes(head[at:at + 8], "little")
    if os.fstat(fd).st_size > end:
        os.ftruncate(fd, end)


class ShardReader:
    """Read access to one shard, opened on first use (so it can be made before a fork and used after).

    Every problem with the file (missing, truncated, not a onebev shard, unreadable frame) is a
    ``DataError`` naming the file, and the frame where there is one.
    """

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self._file: h5py.File | None = None
        self._datasets: dict[str, h5py.Dataset] = {}
        self._pid: int | None = None

    def __getstate__(self) -> dict[str, Any]:
        return {"path": self.path, "_file": None, "_datasets": {}, "_pid": None}

    def _opened(self) -> h5py.File:
        # A handle inherited through fork is not safe to share; each process opens its own.
        if self._file is None or self._pid != os.getpid():
            self._file = self._open()
            self._datasets = {name: self._file[name] for name in _DATASETS}
            self._pid = os.getpid()
        return self._file

    def _dataset(self, name: str) -> h5py.Dataset:
        self._opened()
        return self._datasets[name]

    def _open(self) -> h5py.File:
        if not self.path.is_file():
            raise DataError(f"{self.path}: shard file is missing")
        try:
            # A committed shard never changes, so no lock is needed; cluster file systems often refuse one.
            file = h5py.File(self.path, "r", locking=False)
        except OSError as exc:
            raise DataError(f"{self.path}: not a readable HDF5 file (truncated or corrupt?): {exc}") from exc
        try:
            _check_shard(file)
        except DataError as exc:
            file.close()
            raise DataError(f"{self.path}: not a onebev shard: {exc}") from None
        return file

    def close(self) -> None:
        """Close the file; the next access reopens it."""
        if self._file is not None and self._pid == os.getpid():
            self._file.close()
        self._file, self._datasets = None, {}

    def __enter__(self) -> ShardReader:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def __len__(self) -> int:
        return int(self._dataset("bev").shape[0])

    @property
    def dataset(self) -> str:
        return str(self._opened().attrs["dataset"])

    @property
    def split(self) -> str:
        return str(self._opened().attrs["split"])

    @property
    def classes(self) -> tuple[str, ...]:
        return tuple(json.loads(self._opened().attrs["classes"]))

    @property
    def bev_shape(self) -> tuple[int, int, int]:
        """(C, H, W) of every frame's label."""
        return tuple(int(n) for n in self._dataset("bev").shape[1:])

    def scenes(self) -> list[str]:
        """Every frame's scene, in frame order."""
        try:
            return list(self._dataset("scene").asstr()[:])
        except (OSError, ValueError, RuntimeError) as exc:
            raise DataError(f"{self.path}: cannot read scene: {exc}") from exc

    def _read(self, name: str, index: int) -> Any:
        n = len(self)
        if not -n <= index < n:
            raise IndexError(f"{self.path}: frame {index} out of range for {n} frames")
        try:
            return self._dataset(name)[index % n]
        except (OSError, ValueError, RuntimeError) as exc:
            raise DataError(f"{self.path}: frame {index}: cannot read {name}: {exc}") from exc

    def pano_bytes(self, index: int) -> bytes:
        """The encoded panorama (JPEG or PNG bytes) of frame ``index``."""
        return self._read("pano", index).tobytes()

    def bev(self, index: int) -> np.ndarray:
        """The (C, H, W) uint8 label of frame ``index``."""
        return self._read("bev", index)

    def frame_id(self, index: int) -> str:
        return self._read("frame_id", index).decode("utf-8")

    def scene(self, index: int) -> str:
        return self._read("scene", index).decode("utf-8")

    def timestamp(self, index: int) -> int:
        return int(self._read("timestamp", index))

    def iter_bev_chunks(self) -> Iterator[np.ndarray]:
        """Every frame's (C, H, W) label in order, one stored chunk at a time (memory: one frame)."""
        for index in range(len(self)):
            yield self.bev(index)


def _check_shard(file: h5py.File) -> None:
    """Raise ``DataError`` (message without the file name) unless ``file`` has the version-1 layout."""
    missing = [name for name in _DATASETS if name not in file] + [a for a in _ROOT_ATTRS if a not in file.attrs]
    if missing:
        raise DataError(f"missing {', '.join(missing)}")
    if file.attrs["format_version"] != FORMAT_VERSION:
        raise DataError(f"format_version {file.attrs['format_version']}, this onebev reads {FORMAT_VERSION}")
    bev = file["bev"]
    if bev.ndim != 4 or bev.dtype != np.uint8:
        raise DataError(f"bev is {bev.dtype} {bev.shape}, expected uint8 (N, C, H, W)")
    lengths = {name: file[name].shape for name in _DATASETS}
    if any(shape != (bev.shape[0],) for name, shape in lengths.items() if name != "bev"):
        raise DataError(f"datasets disagree on the frame count: {lengths}")
    try:
        classes = json.loads(file.attrs["classes"])
    except (TypeError, ValueError):
        classes = None
    if not isinstance(classes, list) or len(classes) != bev.shape[1]:
        raise DataError(f"classes attribute does not list the {bev.shape[1]} label channels")


def make_manifest(*, dataset: str, classes: Sequence[str], panorama: dict, bev: dict, splits: dict,
                  skipped: list, source: dict) -> dict:
    """A manifest dict (docs/shards.md) with ``format``, ``format_version`` and ``tool`` filled in."""
    try:
        version = importlib.metadata.version("onebev")
    except importlib.metadata.PackageNotFoundError:  # running from a source tree that was never installed
        version = "unknown"
    manifest = {
        "format": FORMAT, "format_version": FORMAT_VERSION, "dataset": dataset, "classes": list(classes),
        "panorama": dict(panorama), "bev": dict(bev), "splits": dict(splits), "skipped": list(skipped),
        "source": dict(source), "tool": {"name": "onebev", "version": version},
    }
    problem = _manifest_problem(manifest)
    if problem:
        raise ValueError(f"invalid manifest: {problem}")
    return manifest


def write_manifest(out_dir: str | Path, manifest: dict) -> Path:
    """Validate and write ``OUT/manifest.json`` atomically (sorted keys, indented); returns its path.

    Parts finishing at once may all write it: each writes the same content under its own temporary
    name and the last rename wins, so a reader always sees one whole manifest.
    """
    problem = _manifest_problem(manifest)
    if problem:
        raise ValueError(f"invalid manifest: {problem}")
    path = Path(out_dir) / MANIFEST_NAME
    write_text_atomic(path, json.dumps(manifest, indent=2, sort_keys=True, ensure_ascii=False) + "\n")
    return path


def read_manifest(out_dir: str | Path) -> dict:
    """Load and validate ``OUT/manifest.json``; ``DataError`` naming the file if it is missing or wrong."""
    path = Path(out_dir) / MANIFEST_NAME
    if not path.is_file():
        raise DataError(f"{path}: manifest is missing (not a onebev shard folder, or its build is unfinished)")
    try:
        manifest = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise DataError(f"{path}: not readable JSON: {exc}") from exc
    problem = _manifest_problem(manifest)
    if problem:
        raise DataError(f"{path}: {problem}")
    return manifest


def manifest_shards(manifest: dict, out_dir: str | Path, split: str) -> list[Path]:
    """The shard files of one split, in order; ``DataError`` for an unknown split or a missing file."""
    splits = manifest["splits"]
    where = Path(out_dir) / MANIFEST_NAME
    if split not in splits:
        raise DataError(f"{where}: no split {split!r} (has: {', '.join(sorted(splits)) or 'none'})")
    paths = [Path(out_dir) / shard["file"] for shard in splits[split]["shards"]]
    for path in paths:
        if not path.is_file():
            raise DataError(f"{path}: shard listed in {where} is missing")
    return paths


def _manifest_problem(manifest: dict) -> str | None:
    """What is wrong with a manifest's structure, or None."""
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        return f"not a {FORMAT} manifest"
    if manifest.get("format_version") != FORMAT_VERSION:
        return f"format_version {manifest.get('format_version')!r}, this onebev reads {FORMAT_VERSION}"
    for key, kind in _MANIFEST_KEYS.items():
        if key not in manifest:
            return f"missing key {key!r}"
        if not isinstance(manifest[key], kind) or isinstance(manifest[key], bool):
            return f"{key!r} must be a {kind.__name__}"
    if not all(isinstance(c, str) for c in manifest["classes"]) or not manifest["classes"]:
        return "'classes' must be a non-empty list of names"
    for section, keys in (("panorama", _PANORAMA_KEYS), ("bev", _BEV_KEYS)):
        absent = [k for k in keys if k not in manifest[section]]
        if absent:
            return f"{section!r} lacks {', '.join(absent)}"
    for name, split in manifest["splits"].items():
        if not isinstance(split, dict) or any(k not in split for k in _SPLIT_KEYS):
            return f"split {name!r} must have {', '.join(_SPLIT_KEYS)}"
        for shard in split["shards"]:
            if not isinstance(shard, dict) or any(k not in shard for k in _SHARD_KEYS):
                return f"a shard of split {name!r} lacks one of {', '.join(_SHARD_KEYS)}"
            file = Path(shard["file"])
            if file.is_absolute() or ".." in file.parts:
                return f"shard file {shard['file']!r} must be a path inside the output folder"
        if sum(shard["frames"] for shard in split["shards"]) != split["frames"]:
            return f"split {name!r}: its shards' frames do not add up to {split['frames']}"
    return None

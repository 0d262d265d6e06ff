"""Shard format version 1: round trip, determinism, atomic writes, corrupt input, manifest validation."""

from __future__ import annotations

import hashlib
import json
import multiprocessing
import pickle
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from stitcher.classes import NUSCENES_CLASSES
from stitcher.errors import DataError
from stitcher.formats.atomic import stale_temporaries
from stitcher.formats.shards import (FORMAT, FORMAT_VERSION, MANIFEST_NAME, ShardReader, ShardWriter, file_sha256,
                                     make_manifest, manifest_shards, read_manifest, shard_relpath, write_manifest)

DATASET = "nuscenes-360"


def random_frames(n: int, seed: int, bev_size=(200, 200), classes=len(NUSCENES_CLASSES)) -> list[dict]:
    """Frames with random pano bytes of varying length and random 0/1 labels."""
    rng = np.random.default_rng(seed)
    return [{"pano": rng.integers(0, 256, int(rng.integers(1, 5000)), dtype=np.uint8).tobytes(),
             "bev": (rng.random((classes, *bev_size)) < 0.3).astype(np.uint8),
             "frame_id": f"token-{seed}-{i}", "scene": f"scene-{i // 2:04d}",
             "timestamp": 1532402927647951 + 500_000 * i} for i in range(n)]


def write_shard(path: Path, frames: list[dict], **kwargs) -> str:
    options = {"dataset": DATASET, "split": "train", "classes": NUSCENES_CLASSES, **kwargs}
    with ShardWriter(path, **options) as writer:
        for frame in frames:
            writer.append(**frame)
        return writer.commit()


def test_shard_relpath():
    assert shard_relpath("mini_val", 7) == "mini_val/shard-00007.h5"
    with pytest.raises(ValueError):
        shard_relpath("../train", 0)


@settings(max_examples=20, deadline=None)
@given(n=st.integers(0, 6), seed=st.integers(0, 2**16),
       names=st.lists(st.text(st.characters(blacklist_categories=("Cs",), blacklist_characters="\0"),
                              min_size=1, max_size=12), min_size=6, max_size=6),
       height=st.integers(1, 9), width=st.integers(1, 9), classes=st.integers(1, 4))
def test_round_trip(tmp_path_factory, n, seed, names, height, width, classes):
    frames = random_frames(n, seed, (height, width), classes)
    for frame, name in zip(frames, names):
        frame["frame_id"] = name  # any unicode survives
    path = tmp_path_factory.mktemp("rt") / "train" / "shard-00000.h5"
    class_names = [f"class-{c}" for c in range(classes)]
    write_shard(path, frames, classes=class_names, bev_size=(height, width), split="val")
    reader = ShardReader(path)
    assert (len(reader), reader.dataset, reader.split, reader.classes) == (n, DATASET, "val", tuple(class_names))
    for i, frame in enumerate(frames):
        assert reader.pano_bytes(i) == frame["pano"]
        np.testing.assert_array_equal(reader.bev(i), frame["bev"])
        assert (reader.frame_id(i), reader.scene(i), reader.timestamp(i)) == (
            frame["frame_id"], frame["scene"], frame["timestamp"])
    chunks = list(reader.iter_bev_chunks())
    assert len(chunks) == n and all(np.array_equal(c, f["bev"]) for c, f in zip(chunks, frames))
    reader.close()


def test_layout_is_plain_h5py_readable_as_documented(tmp_path):
    path = tmp_path / "shard.h5"
    write_shard(path, random_frames(3, 0))
    with h5py.File(path, "r") as f:
        assert f["pano"].dtype == h5py.vlen_dtype(np.uint8) and f["pano"].shape == (3,)
        assert f["bev"].dtype == np.uint8 and f["bev"].shape == (3, 6, 200, 200)
        assert f["bev"].chunks == (1, 6, 200, 200) and f["bev"].compression == "gzip"
        assert h5py.check_string_dtype(f["frame_id"].dtype).encoding == "utf-8"
        assert h5py.check_string_dtype(f["scene"].dtype).encoding == "utf-8"
        assert f["timestamp"].dtype == np.int64
        assert json.loads(f.attrs["classes"]) == list(NUSCENES_CLASSES)
        assert f.attrs["format_version"] == FORMAT_VERSION and f.attrs["split"] == "train"


def test_same_frames_give_byte_identical_shards_and_sha256_matches(tmp_path):
    frames = random_frames(4, 1)
    first = write_shard(tmp_path / "a.h5", frames)
    time.sleep(1.1)  # HDF5 timestamps have one-second resolution: a stored time would differ now
    second = write_shard(tmp_path / "b.h5", frames)
    assert first == second == hashlib.sha256((tmp_path / "a.h5").read_bytes()).hexdigest()
    assert (tmp_path / "a.h5").read_bytes() == (tmp_path / "b.h5").read_bytes()
    assert file_sha256(tmp_path / "b.h5") == second


def test_exception_in_with_block_leaves_nothing(tmp_path):
    path = tmp_path / "train" / "shard-00000.h5"
    with pytest.raises(RuntimeError, match="boom"):
        with ShardWriter(path, dataset=DATASET, split="train", classes=NUSCENES_CLASSES) as writer:
            writer.append(**random_frames(1, 2)[0])
            raise RuntimeError("boom")
    assert list(path.parent.iterdir()) == []
    with ShardWriter(path, dataset=DATASET, split="train", classes=NUSCENES_CLASSES) as writer:
        writer.append(**random_frames(1, 2)[0])  # no commit: nothing appears either
    assert list(path.parent.iterdir()) == []


KILLED_WRITER = """
import os, signal, sys
import numpy as np
from stitcher.formats.shards import ShardWriter
writer = ShardWriter(sys.argv[1], dataset="nuscenes-360", split="train", classes=["a"], bev_size=(4, 4))
writer.append(pano=b"jpeg", bev=np.ones((1, 4, 4), np.uint8), frame_id="f", scene="s", timestamp=1)
os.kill(os.getpid(), signal.SIGKILL)
"""


def test_killed_writer_leaves_only_a_temporary_name(tmp_path):
    path = tmp_path / "train" / "shard-00000.h5"
    result = subprocess.run([sys.executable, "-c", KILLED_WRITER, str(path)], capture_output=True)
    assert result.returncode == -9, result.stderr
    left = list(path.parent.iterdir())
    assert len(left) == 1 and left == stale_temporaries(path) and not path.exists()
    with pytest.raises(DataError, match="missing"):
        len(ShardReader(path))


def test_append_rejects_bad_frames(tmp_path):
    good = random_frames(1, 3)[0]
    bad = [{"bev": good["bev"].astype(np.int64)}, {"bev": good["bev"][:5]}, {"bev": good["bev"] * 2},
           {"pano": b""}, {"pano": "not bytes"}, {"frame_id": ""}, {"frame_id": "a\0b"}, {"scene": "\udc80"},
           {"scene": 3}, {"timestamp": True}, {"timestamp": 1.5}]
    with ShardWriter(tmp_path / "s.h5", dataset=DATASET, split="train", classes=NUSCENES_CLASSES) as writer:
        for change in bad:
            with pytest.raises(ValueError):
                writer.append(**{**good, **change})
        assert len(writer) == 0
        writer.append(**good)
        writer.commit()
        with pytest.raises(ValueError, match="committed"):
            writer.append(**good)
    assert len(ShardReader(tmp_path / "s.h5")) == 1


def test_truncated_corrupt_and_foreign_files_raise_data_error_naming_them(tmp_path):
    path = tmp_path / "shard.h5"
    write_shard(path, random_frames(3, 4))
    with h5py.File(path, "r") as f:
        chunk = f["bev"].id.get_chunk_info(1)
    data = bytearray(path.read_bytes())
    data[chunk.byte_offset:chunk.byte_offset + chunk.size] = bytes(chunk.size)
    corrupt = tmp_path / "corrupt.h5"
    corrupt.write_bytes(bytes(data))
    reader = ShardReader(corrupt)
    reader.bev(0)
    with pytest.raises(DataError, match=rf"{corrupt}: frame 1"):
        reader.bev(1)

    truncated = tmp_path / "truncated.h5"
    truncated.write_bytes(path.read_bytes()[: len(data) // 2])
    with pytest.raises(DataError, match=str(truncated)):
        len(ShardReader(truncated))

    foreign = tmp_path / "foreign.h5"
    with h5py.File(foreign, "w") as f:
        f["labels"] = np.zeros((6, 200, 200), np.int64)
    with pytest.raises(DataError, match=rf"{foreign}: not a onebev shard: missing pano"):
        ShardReader(foreign).bev(0)

    text = tmp_path / "text.h5"
    text.write_text("hello")
    with pytest.raises(DataError, match=str(text)):
        len(ShardReader(text))


def _child_reads(reader: ShardReader) -> bytes:
    return reader.bev(1).tobytes() + reader.pano_bytes(0)


def test_reader_opens_lazily_pickles_and_works_after_fork(tmp_path):
    path = tmp_path / "shard.h5"
    ShardReader(path)  # nothing is opened yet, so a missing file is no error
    frames = random_frames(2, 5)
    write_shard(path, frames)
    reader = ShardReader(path)
    assert len(reader) == 2  # opened in the parent before the fork
    with multiprocessing.get_context("fork").Pool(1) as pool:
        assert pool.apply(_child_reads, (reader,)) == frames[1]["bev"].tobytes() + frames[0]["pano"]
    assert pickle.loads(pickle.dumps(reader)).frame_id(1) == frames[1]["frame_id"]
    assert reader.scene(-1) == frames[1]["scene"]
    with pytest.raises(IndexError):
        reader.bev(2)


def manifest_for(out: Path, frames_per_shard: list[int]) -> dict:
    shards = []
    for index, n in enumerate(frames_per_shard):
        rel = shard_relpath("train", index)
        shards.append({"file": rel, "frames": n, "sha256": write_shard(out / rel, random_frames(n, index))})
    return make_manifest(
        dataset=DATASET, classes=NUSCENES_CLASSES,
        panorama={"height": 600, "width": 9600, "codec": "jpeg", "quality": 95, "geometry": "paper"},
        bev={"size": [200, 200], "resolution_m": 0.5, "range_m": [-50.0, 50.0, -50.0, 50.0]},
        splits={"train": {"frames": sum(frames_per_shard), "scenes": 2, "shards": shards}},
        skipped=[{"frame_id": "bad", "reason": "missing CAM_FRONT image"}], source={"root": "/data", "version": "x"})


def test_manifest_round_trip_and_shards(tmp_path):
    manifest = manifest_for(tmp_path, [2, 3])
    assert manifest["format"] == FORMAT and manifest["tool"]["name"] == "onebev" and manifest["tool"]["version"]
    path = write_manifest(tmp_path, manifest)
    assert path == tmp_path / MANIFEST_NAME and sorted(p.name for p in tmp_path.iterdir()) == [MANIFEST_NAME,
                                                                                                "train"]
    text = path.read_text()
    assert text == json.dumps(json.loads(text), indent=2, sort_keys=True, ensure_ascii=False) + "\n"
    loaded = read_manifest(tmp_path)
    assert loaded == json.loads(json.dumps(manifest))
    shards = manifest_shards(loaded, tmp_path, "train")
    assert shards == [tmp_path / "train/shard-00000.h5", tmp_path / "train/shard-00001.h5"]
    for shard, entry in zip(shards, loaded["splits"]["train"]["shards"]):
        assert file_sha256(shard) == entry["sha256"] and len(ShardReader(shard)) == entry["frames"]
    with pytest.raises(DataError, match="no split 'val'"):
        manifest_shards(loaded, tmp_path, "val")
    shards[1].unlink()
    with pytest.raises(DataError, match=str(shards[1])):
        manifest_shards(loaded, tmp_path, "train")


@pytest.mark.parametrize("change, message", [
    (lambda m: m.pop("splits"), "missing key 'splits'"),
    (lambda m: m.update(format="webdataset"), "not a onebev-shards manifest"),
    (lambda m: m.update(format_version=2), "format_version 2"),
    (lambda m: m["splits"]["train"].update(frames=99), "do not add up"),
    (lambda m: m["panorama"].pop("codec"), "lacks codec"),
    (lambda m: m["splits"]["train"]["shards"][0].update(file="/etc/passwd"), "inside the output folder"),
])


def test_read_manifest_rejects_bad_manifests(tmp_path, change, message):
    manifest = manifest_for(tmp_path, [1])
    with pytest.raises(ValueError):
        broken = json.loads(json.dumps(manifest))
        change(broken)
        write_manifest(tmp_path, broken)
    change(manifest)
    (tmp_path / MANIFEST_NAME).write_text(json.dumps(manifest))
    with pytest.raises(DataError, match=rf"{tmp_path / MANIFEST_NAME}: .*{message}"):
        read_manifest(tmp_path)


def test_read_manifest_missing_or_not_json(tmp_path):
    with pytest.raises(DataError, match=rf"{tmp_path / MANIFEST_NAME}: manifest is missing"):
        read_manifest(tmp_path)
    (tmp_path / MANIFEST_NAME).write_text("{")
    with pytest.raises(DataError, match="not readable JSON"):
        read_manifest(tmp_path)

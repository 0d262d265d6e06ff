"""Build planning without pixels: shard cutting, --part selection, option validation; the worker's
reader / compute / writer threads on a source whose panoramas come encoded (nothing to stitch); and the
manifest's per-rig coverage of a source that stitches."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import given, strategies as st

from stitcher.build import BuildOptions, Part, plan_shards, prepare_build, run_build
from stitcher.errors import ConfigError
from stitcher.formats.inputs import read_bytes
from stitcher.formats.shards import ShardReader, read_manifest
from stitcher.sources.base import NUSCENES_BEV, DataSource, FrameRef
from stitcher.stitching.camera import Camera, Rig
from stitcher.stitching.geometry import CalibratedGeometry
from stitcher.stitching.lut import build_lookup_table
from stitcher.synth.far_scene import far_scene
from stitcher.synth.rigs import Mount, example_rig

K = np.array([[100.0, 0.0, 50.0], [0.0, 100.0, 25.0], [0.0, 0.0, 1.0]])
RIG = Rig(tuple(Camera(f"C{i}", 100, 50, K, np.eye(3), np.zeros(3), 70.0) for i in range(1, 7)))


def frames(split: str, count: int) -> list[FrameRef]:
    return [FrameRef(split, f"{split}-{i}", f"scene-{i // 3}", i, ("x",) * 6, RIG, None) for i in range(count)]


split_sizes = st.dictionaries(st.sampled_from(["train", "val", "mini_train"]), st.integers(0, 40), min_size=1)


@given(sizes=split_sizes, shard_size=st.integers(1, 12))
def test_shards_cover_every_frame_once_in_order(sizes: dict[str, int], shard_size: int) -> None:
    by_split = {split: frames(split, n) for split, n in sizes.items()}
    shards = plan_shards(by_split, shard_size, "base")
    assert [s.ordinal for s in shards] == list(range(len(shards)))
    for split, expected in by_split.items():
        mine = [s for s in shards if s.split == split]
        assert [s.index for s in mine] == list(range(len(mine)))
        assert [f for s in mine for f in s.frames] == expected
        assert all(len(s.frames) == shard_size for s in mine[:-1])
        assert all(0 < len(s.frames) <= shard_size for s in mine)
    assert len({s.fingerprint for s in shards}) == len(shards)


def test_fingerprint_follows_base_and_frames() -> None:
    by_split = {"train": frames("train", 5)}
    first = [s.fingerprint for s in plan_shards(by_split, 2, "a")]
    assert first == [s.fingerprint for s in plan_shards(by_split, 2, "a")]
    assert set(first).isdisjoint(s.fingerprint for s in plan_shards(by_split, 2, "b"))
    renamed = {"train": frames("train", 4) + frames("val", 1)}
    assert plan_shards(renamed, 2, "a")[-1].fingerprint != first[-1]


@given(count=st.integers(1, 16), ordinals=st.lists(st.integers(0, 10_000), max_size=50))
def test_parts_partition_the_plan(count: int, ordinals: list[int]) -> None:
    parts = [Part(i, count) for i in range(count)]
    for ordinal in ordinals:
        assert sum(p.selects(ordinal) for p in parts) == 1


@pytest.mark.parametrize("text", ["2/2", "-1/3", "a/b", "1", "1/0", "1/2/3"])
def test_bad_part_names_the_field(text: str) -> None:
    with pytest.raises(ConfigError, match=f"^part {text}: ") as error:
        Part.parse(text)
    assert (error.value.field, error.value.value) == ("part", text)


def test_part_parses() -> None:
    assert Part.parse("3/8") == Part(3, 8)


@pytest.mark.parametrize("field, value", [
    ("codec", "webp"), ("quality", 0), ("shard_size", 0), ("limit", 0), ("workers", 0),
])


def test_bad_options_name_the_field(field: str, value) -> None:
    with pytest.raises(ConfigError, match=f"^{field} {value}: ") as error:
        BuildOptions(**{field: value})
    assert (error.value.field, error.value.value) == (field, value)


def test_content_excludes_how_the_build_runs() -> None:
    base = BuildOptions()
    assert BuildOptions(workers=7, part=Part(1, 3), skip_bad=True).content() == base.content()
    assert BuildOptions(codec="png").content() != base.content()


class EncodedSource(DataSource):
    """Frames whose "panorama" is a file read as is (on the worker's reader thread); labels from ``label``."""

    dataset = "nuscenes-360"
    classes = ("a", "b")
    bev_grid = NUSCENES_BEV

    def __init__(self, paths: list[Path], label: Callable[[int], np.ndarray]):
        self.paths, self.label = paths, label

    def default_splits(self) -> tuple[str, ...]:
        return ("train",)

    def plan(self, splits: Sequence[str], limit: int | None = None) -> dict[str, list[FrameRef]]:
        return {"train": [FrameRef("train", f"frame-{i}", f"scene-{i // 4}", i, (str(path),), None, i)
                          for i, path in enumerate(self.paths)][:limit]}

    def panorama(self, frame: FrameRef) -> bytes:
        return read_bytes(frame.image_paths[0], "panorama")

    def labels(self, frame: FrameRef) -> np.ndarray:
        return self.label(frame.label_key)

    def describe(self) -> dict[str, str]:
        return {"source": "encoded files"}


def encoded_files(folder: Path, count: int) -> list[Path]:
    paths = [folder / f"pano-{i}.bin" for i in range(count)]
    for i, path in enumerate(paths):
        path.write_bytes(bytes([i + 1]) * (100 + i))
    return paths


def label_of(index: int) -> np.ndarray:
    return np.full((2, 200, 200), index % 2, dtype=np.uint8)


def test_threads_keep_frame_order_and_a_file_missing_ahead_is_skipped_as_its_own_frame(tmp_path) -> None:
    paths = encoded_files(tmp_path, 9)
    paths[4].unlink()
    options = BuildOptions(workers=1, shard_size=5, skip_bad=True, cache_dir=tmp_path / "cache")
    summary = run_build(prepare_build(EncodedSource(paths, label_of), tmp_path / "out", options=options))
    assert (summary.built_frames, summary.skipped_frames) == (8, 1)
    kept = [i for i in range(9) if i != 4]
    stored = []
    for shard in ("shard-00000.h5", "shard-00001.h5"):
        with ShardReader(tmp_path / "out" / "train" / shard) as reader:
            stored += [(reader.frame_id(n), reader.pano_bytes(n), int(reader.bev(n).max())) for n in range(len(reader))]
    assert stored == [(f"frame-{i}", bytes([i + 1]) * (100 + i), i % 2) for i in kept]


def test_a_frame_the_writer_thread_rejects_aborts_the_build_leaving_no_shard(tmp_path) -> None:
    def label(index: int) -> np.ndarray:
        return np.full((2, 200, 200), 2 if index == 3 else 0, dtype=np.uint8)

    options = BuildOptions(workers=1, shard_size=8, cache_dir=tmp_path / "cache")
    with pytest.raises(ValueError, match="bev values must be 0 or 1"):
        run_build(prepare_build(EncodedSource(encoded_files(tmp_path, 6), label), tmp_path / "out", options=options))
    assert not (tmp_path / "out" / "train").exists() or not any((tmp_path / "out" / "train").iterdir())


class StitchedSource(EncodedSource):
    """Frames stitched from camera images on disk, each frame with its own rig."""

    def __init__(self, frames: list[tuple[Rig, list[Path]]]):
        super().__init__([], label_of)
        self.frames = frames

    def plan(self, splits: Sequence[str], limit: int | None = None) -> dict[str, list[FrameRef]]:
        return {"train": [FrameRef("train", f"frame-{i}", "scene-0", i, tuple(map(str, paths)), rig, i)
                          for i, (rig, paths) in enumerate(self.frames)]}

    def panorama(self, frame: FrameRef) -> None:
        return None


def test_the_manifest_records_each_rigs_seen_fraction(tmp_path) -> None:
    geometry = CalibratedGeometry(math.inf)
    rigs = [example_rig([Mount(f"cam{n}", 60.0 * n, 80, 60, fov) for n in range(6)], "cam0") for fov in (50.0, 70.0)]
    frames = []
    for r, rig in enumerate(rigs):
        images, _ = far_scene(rig, (6, 96))
        paths = [tmp_path / f"rig{r}-{name}.png" for name in rig.names]
        for path, image in zip(paths, images):
            cv2.imwrite(str(path), image)
        frames.append((rig, paths))
    options = BuildOptions(workers=1, geometry=geometry, codec="png", cache_dir=tmp_path / "cache")
    run_build(prepare_build(StitchedSource(frames), tmp_path / "out", options=options))
    recorded = read_manifest(tmp_path / "out")["source"]["rig_coverage"]
    assert [entry["fingerprint"] for entry in recorded] == [rig.fingerprint() for rig in rigs]
    fractions = [entry["seen_fraction"] for entry in recorded]
    assert fractions == [round(build_lookup_table(rig, geometry).seen_fraction, 6) for rig in rigs]
    # six 10-degree gaps (to a column at each of the 12 image edges), then none
    assert fractions[0] == pytest.approx(50 / 60, abs=12 / 9600) and fractions[1] == 1.0

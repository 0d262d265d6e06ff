"""Build planning without pixels: shard cutting, --part selection, option validation."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from stitcher.build import BuildOptions, Part, plan_shards
from stitcher.camera import Camera, Rig
from stitcher.errors import OneBevError
from stitcher.sources.base import FrameRef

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
def test_bad_part_names_the_option(text: str) -> None:
    with pytest.raises(OneBevError, match=f"--part {text}"):
        Part.parse(text)


def test_part_parses() -> None:
    assert Part.parse("3/8") == Part(3, 8)


@pytest.mark.parametrize("field, value, option", [
    ("codec", "webp", "--codec"), ("quality", 0, "--quality"),
    ("shard_size", 0, "--shard-size"), ("limit", 0, "--limit"), ("workers", 0, "--workers"),
])


def test_bad_options_name_the_option(field: str, value, option: str) -> None:
    with pytest.raises(OneBevError, match=f"^{option} {value}:"):
        BuildOptions(**{field: value})


def test_content_excludes_how_the_build_runs() -> None:
    base = BuildOptions()
    assert BuildOptions(workers=7, part=Part(1, 3), skip_bad=True).content() == base.content()
    assert BuildOptions(codec="png").content() != base.content()

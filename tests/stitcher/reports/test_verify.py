"""stitcher.reports.verify on a real build of synthetic nuScenes data, whole and with real damage to its files."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from stitcher.classes import NUSCENES_CLASSES
from stitcher.errors import DataError
from stitcher.reports.verify import Problem, verify_shard_set
from tests.support import (build_synthetic_nuscenes, edit_manifest, flip_panorama_bytes, private_copy, set_label_value,
                           truncate_file)

SHARD = "mini_train/shard-00001.h5"  # the second shard of mini_train: 2 scenes x 3 frames, 2 frames a shard


@pytest.fixture(scope="module")
def built(tmp_path_factory) -> Path:
    return build_synthetic_nuscenes(tmp_path_factory.mktemp("verify"))


@pytest.fixture
def out(built, tmp_path) -> Path:
    """A private copy of the build that a test may damage."""
    return private_copy(built, tmp_path)


def problems(out: Path, deep: bool = False, workers: int = 1) -> list[Problem]:
    return verify_shard_set(out, deep=deep, workers=workers).all_problems()


@pytest.mark.parametrize("deep", [False, True])
def test_a_whole_build_is_clean_and_every_frame_is_counted(built, deep) -> None:
    counted: list[int] = []
    result = verify_shard_set(built, deep=deep, workers=2, progress=counted.append)
    assert result.ok and result.all_problems() == []
    assert {name: (s.frames, s.shards, len(s.scenes)) for name, s in result.splits.items()} == \
        {"mini_train": (3, 2, 1), "mini_val": (3, 2, 1)}
    assert sum(counted) == result.frames == 6
    if deep:
        assert len(counted) == 6  # one report per frame


def test_flipped_panorama_bytes_change_the_sha256_and_deep_names_the_frame(out) -> None:
    flip_panorama_bytes(out / SHARD, frame=0)  # the start of the JPEG: its header
    sha = f"{SHARD}: sha256 "
    assert [str(p)[:len(sha)] for p in problems(out)] == [sha]
    deep = problems(out, deep=True)
    assert [(p.file, p.frame) for p in deep] == [(SHARD, None), (SHARD, 0)]
    assert "not a readable image" in deep[1].what


def test_flipped_bytes_a_decoder_does_not_notice_are_found_by_the_sha256(out) -> None:
    flip_panorama_bytes(out / SHARD, frame=0, start=300_000)  # entropy-coded data: the JPEG still decodes
    for deep in (False, True):
        assert [(p.file, p.frame, p.what.split(" ")[0]) for p in problems(out, deep)] == [(SHARD, None, "sha256")]


def test_a_truncated_shard_is_unreadable(out) -> None:
    truncate_file(out / SHARD)
    found = problems(out, deep=True)
    assert [(p.file, p.frame) for p in found] == [(SHARD, None)] * 2
    assert "sha256" in found[0].what and "not a readable HDF5 file" in found[1].what
    assert str(out) not in found[1].what  # the file is named once, by the problem


def test_a_label_value_2_is_named_by_frame_and_class(out) -> None:
    set_label_value(out / SHARD, frame=0, value=2, cls=3)
    assert [p.what.split(" ")[0] for p in problems(out)] == ["sha256"]
    deep = problems(out, deep=True)
    assert str(deep[1]) == f"{SHARD}: frame 0: label values must be 0 or 1, found 2 in class {NUSCENES_CLASSES[3]}"


def test_a_wrong_frame_count(out) -> None:
    def one_more(manifest: dict) -> None:
        split = manifest["splits"]["mini_val"]
        split["frames"] += 1
        split["shards"][0]["frames"] += 1

    edit_manifest(out, one_more)
    result = verify_shard_set(out)
    assert result.splits["mini_train"].ok and not result.splits["mini_val"].ok
    assert [str(p) for p in result.all_problems()] == \
        ["mini_val/shard-00000.h5: holds 2 frames, the manifest says 3"]


def test_a_missing_shard(out) -> None:
    (out / SHARD).unlink()
    result = verify_shard_set(out, deep=True)
    assert [str(p) for p in result.all_problems()] == [f"{SHARD}: missing (listed in manifest.json)"]
    assert result.splits["mini_train"].frames == 2  # what the remaining shard holds


def test_a_foreign_class_list(out) -> None:
    edit_manifest(out, lambda manifest: manifest["classes"].reverse())
    found = problems(out)
    assert found[0].file == "manifest.json" and "are not the nuscenes-360 classes" in found[0].what
    assert len(found) == 5 and all("attribute classes is" in p.what for p in found[1:])  # every shard


def test_a_missing_manifest_is_an_error_naming_it(out) -> None:
    (out / "manifest.json").unlink()
    with pytest.raises(DataError, match="manifest.json: manifest is missing"):
        verify_shard_set(out)


@pytest.mark.parametrize("seed", range(12))
def test_damage_anywhere_in_a_shard_is_reported_and_never_raised(out, seed) -> None:
    """Bytes flipped at random in the metadata at the start or the end of a shard, or anywhere: whatever h5py
    raises while reading it becomes a problem of that shard."""
    rng = np.random.default_rng(seed)
    path = out / SHARD
    data = bytearray(path.read_bytes())
    start, stop = [(0, 20_000), (len(data) - 20_000, len(data)), (0, len(data))][seed % 3]
    for at in rng.integers(start, stop, size=int(rng.integers(1, 50))):
        data[at] ^= int(rng.integers(1, 256))
    path.write_bytes(bytes(data))
    found = problems(out, deep=True)
    assert found and {p.file for p in found} == {SHARD} and found[0].what.startswith("sha256 ")

"""``onebev-import dataset`` on small folders in the authors' release layout, for both releases.

The expected shard contents are read straight from the release files (bytes of each JPEG, h5
``labels``), not from the importer; training and evaluation then run on an imported set.
"""

from __future__ import annotations

import pickle
from pathlib import Path

import h5py
import numpy as np
import pytest
from click.testing import CliRunner, Result

from cli.eval import main as eval_main
from cli.import_ import main
from cli.train import main as train_main
from stitcher.formats.shards import ShardReader, manifest_shards, read_manifest
from stitcher.sources.release import LAYOUTS
from stitcher.synth.release import make_release, write_release_labels
from tests.support import assert_fails_naming, remount, small_file_system, temporaries

FRAMES = {"train": 3, "val": 2}


@pytest.fixture(scope="module", params=sorted(LAYOUTS))
def release(request, tmp_path_factory) -> tuple[str, Path, dict[str, list[str]]]:
    """(dataset, root, stems per split) of a small release."""
    root = tmp_path_factory.mktemp(request.param)
    return request.param, root, make_release(root, request.param, FRAMES)


@pytest.fixture
def broken_release(release, tmp_path) -> tuple[str, Path, dict[str, list[str]]]:
    """A private copy of the release that a test may damage."""
    dataset, root, stems = release
    copy = tmp_path / "release"
    for path in root.rglob("*"):
        if path.is_file():
            target = copy / path.relative_to(root)
            target.parent.mkdir(parents=True, exist_ok=True)
            target.write_bytes(path.read_bytes())
    return dataset, copy, stems


def run(root: Path, out: Path, *extra: str) -> Result:
    return CliRunner().invoke(main, ["dataset", "--root", str(root), "--out", str(out), "--workers", "1",
                                     "--shard-size", "2", *extra], catch_exceptions=False)


def frames_of(out: Path, split: str) -> list[tuple[str, int, str, bytes, np.ndarray]]:
    """(frame_id, timestamp, scene, panorama bytes, bev) of every frame of a split, in shard order."""
    frames = []
    for path in manifest_shards(read_manifest(out), out, split):
        with ShardReader(path) as shard:
            frames += [(shard.frame_id(i), shard.timestamp(i), shard.scene(i), shard.pano_bytes(i), shard.bev(i))
                       for i in range(len(shard))]
    return frames


def test_imported_shards_hold_the_release_bytes_and_labels(release, tmp_path):
    dataset, root, stems = release
    out = tmp_path / "out"
    result = run(root, out)
    assert result.exit_code == 0, result.output
    manifest = read_manifest(out)
    assert manifest["dataset"] == dataset and manifest["classes"] == list(LAYOUTS[dataset].classes)
    assert manifest["panorama"]["geometry"] == "paper" and manifest["source"]["name"] == "release"
    assert manifest["skipped"] == []
    for split, names in stems.items():
        frames = frames_of(out, split)
        assert [f[0] for f in frames] == names  # frame_id = file stem, split from the folder, in time order
        for frame_id, timestamp, scene, pano, bev in frames:
            assert pano == (root / split / f"{frame_id}.jpg").read_bytes()
            with h5py.File(root / "bev" / f"{frame_id}.h5") as file:
                source = file["labels"][()]
            assert bev.dtype == np.uint8 and np.array_equal(bev, source)
            if dataset == "nuscenes-360":
                assert timestamp == int(frame_id) and scene == "unknown"
            else:
                kind, rest = frame_id.split("-", 1)
                assert scene == f"{kind}/{rest.rsplit('_', 1)[0]}" and timestamp == int(rest.rsplit("_", 1)[1])


def test_rerun_keeps_the_complete_shards(release, tmp_path):
    _, root, _ = release
    out = tmp_path / "out"
    assert run(root, out).exit_code == 0
    before = {p: p.stat().st_mtime_ns for p in out.rglob("shard-*.h5")}
    again = run(root, out)
    assert again.exit_code == 0 and "0 to build" in again.output
    assert {p: p.stat().st_mtime_ns for p in out.rglob("shard-*.h5")} == before


def _truncate(root: Path, split: str, stem: str) -> Path:
    path = root / split / f"{stem}.jpg"
    path.write_bytes(path.read_bytes()[: len(path.read_bytes()) // 2])
    return path


def _wrong_size(root: Path, split: str, stem: str) -> Path:
    path = root / split / f"{stem}.jpg"
    data = bytearray(path.read_bytes())
    start = data.find(b"\xff\xc0")  # baseline start-of-frame: the height follows the length and precision
    data[start + 5:start + 7] = (300).to_bytes(2, "big")
    path.write_bytes(bytes(data))
    return path


def _no_labels(root: Path, split: str, stem: str) -> Path:
    path = root / "bev" / f"{stem}.h5"
    path.unlink()
    return path


def _misshapen(root: Path, split: str, stem: str) -> Path:
    path = root / "bev" / f"{stem}.h5"
    write_release_labels(path, np.zeros((3, 200, 200), dtype=np.int64))
    return path


def _not_binary(root: Path, split: str, stem: str) -> Path:
    path = root / "bev" / f"{stem}.h5"
    with h5py.File(path) as file:
        labels = file["labels"][()]
    labels[0, 0, 0] = 2
    write_release_labels(path, labels)
    return path


def _corrupt_chunk(root: Path, split: str, stem: str) -> Path:
    """Zeroes in one stored label chunk: the zlib path (stitcher.formats.h5deflate) finds no deflate stream."""
    path = root / "bev" / f"{stem}.h5"
    with h5py.File(path) as file:
        info = file["labels"].id.get_chunk_info(1)
    data = bytearray(path.read_bytes())
    data[info.byte_offset:info.byte_offset + info.size] = bytes(info.size)
    path.write_bytes(bytes(data))
    return path


@pytest.mark.parametrize("damage", [_truncate, _wrong_size, _no_labels, _misshapen, _not_binary, _corrupt_chunk])
def test_a_bad_frame_fails_naming_its_file_or_is_skipped(broken_release, tmp_path, damage):
    _, root, stems = broken_release
    stem = stems["val"][1]
    culprit = damage(root, "val", stem)
    out = tmp_path / "out"
    assert_fails_naming(run(root, out), culprit.name, out)
    skipped = run(root, out, "--skip-bad")
    assert skipped.exit_code == 0, skipped.output
    manifest = read_manifest(out)
    assert [item["frame_id"] for item in manifest["skipped"]] == [stem]
    assert culprit.name in manifest["skipped"][0]["reason"]
    assert [f[0] for f in frames_of(out, "val")] == [s for s in stems["val"] if s != stem]


@pytest.mark.parametrize("options", [{}, {"compression": "gzip", "shuffle": True, "chunks": (1, 100, 100)}],
                         ids=["contiguous", "shuffle"])
def test_label_files_of_another_layout_import_the_same(release, broken_release, tmp_path, options):
    """Labels h5py must read itself (not deflate-only chunks) give the shards, to the byte, that the
    authors' deflate-only files give through stitcher.formats.h5deflate."""
    _, root, stems = broken_release
    for stem in stems["train"]:
        path = root / "bev" / f"{stem}.h5"
        with h5py.File(path) as file:
            labels = file["labels"][()]
        path.unlink()
        with h5py.File(path, "w") as file:
            file.create_dataset("labels", data=labels, **options)
    shards = []
    for source, out in ((root, tmp_path / "other"), (release[1], tmp_path / "authors")):
        assert run(source, out).exit_code == 0
        shards.append([shard["sha256"] for shard in read_manifest(out)["splits"]["train"]["shards"]])
    assert shards[0] == shards[1] and len(shards[0]) == 2
    for frame_id, *_, bev in frames_of(tmp_path / "other", "train"):
        with h5py.File(root / "bev" / f"{frame_id}.h5") as file:
            assert np.array_equal(bev, file["labels"][()])


def test_a_class_list_other_than_ours_is_refused(broken_release, tmp_path):
    dataset, root, _ = broken_release
    info = root / LAYOUTS[dataset].info_name("train")
    content = pickle.loads(info.read_bytes())
    content["metainfo"]["map_classes"] = content["metainfo"]["map_classes"][::-1]
    info.write_bytes(pickle.dumps(content, protocol=2))
    out = tmp_path / "out"
    assert_fails_naming(run(root, out, "--skip-bad"), info.name, out)


def test_the_release_is_detected_or_must_be_named(release, tmp_path):
    dataset, root, _ = release
    empty = tmp_path / "empty"
    empty.mkdir()
    assert_fails_naming(run(empty, tmp_path / "out"), f"{empty}: no *_infos_<split>_mmengine.pkl; name its dataset")
    other = next(name for name in LAYOUTS if name != dataset)
    assert_fails_naming(run(root, tmp_path / "other", "--dataset", other), LAYOUTS[other].info_name("train"))


def test_training_and_evaluation_run_on_an_imported_release(tmp_path):
    root, out, run_dir = tmp_path / "release", tmp_path / "out", tmp_path / "run"
    make_release(root, "nuscenes-360", FRAMES)
    assert run(root, out).exit_code == 0
    options = ["--input-size", "32x512", "--epochs", "1", "--num-workers", "0", "--warmup-epochs", "0",
               "--cosine-epochs", "1", "--train-split", "train", "--val-split", "val", "--eval-every", "0"]
    trained = CliRunner().invoke(train_main, ["--data", str(out), "--config", "tiny", "--out", str(run_dir),
                                              "--device", "cpu", *options], catch_exceptions=False)
    assert trained.exit_code == 0, trained.output
    scored = CliRunner().invoke(eval_main, ["--data", str(out), "--checkpoint", str(run_dir / "last.pt"),
                                            "--split", "val", "--device", "cpu"], catch_exceptions=False)
    assert scored.exit_code == 0, scored.output
    assert "2 frames" in scored.output and "divider" in scored.output


def test_dry_run_of_an_import_writes_nothing(release, tmp_path):
    _, root, _ = release
    out = tmp_path / "out"
    result = run(root, out, "--dry-run")
    assert result.exit_code == 0, result.output
    assert not out.exists()
    rows = {line.split()[0]: line.split()[1:] for line in result.output.splitlines() if line.split()[:1] in
            (["train"], ["val"])}
    assert rows == {"train": ["3", "2", "2"], "val": ["2", "1", "1"]}
    assert "rigs" not in result.output and "estimate from 4 frames built in memory" in result.output


def test_an_import_that_clearly_does_not_fit_stops_before_writing(release, tmp_path):
    _, root, _ = release
    with small_file_system(tmp_path / "fs", 2 << 20) as fs:
        out = fs / "out"
        result = run(root, out)
        assert_fails_naming(result, f"{out}: needs about ", out)
        assert "for 5 frames" in result.output and "free space or pass --no-space-check" in result.output
        assert list(fs.iterdir()) == []


def test_an_import_into_a_full_disk_resumes_to_the_same_shards(release, tmp_path):
    _, root, _ = release
    complete = tmp_path / "complete"
    assert run(root, complete).exit_code == 0
    with small_file_system(tmp_path / "fs", 7 << 20) as fs:  # frames of 1.2 MB: the first shard, not all three
        out = fs / "out"
        full = run(root, out, "--no-space-check")
        assert_fails_naming(full, "cannot write: No space left on device (ENOSPC)", out)
        assert temporaries(fs) == [] and (out / "train/shard-00000.h5").is_file()
        remount(fs, "size=64m")
        assert run(root, out, "--no-space-check").exit_code == 0
        assert read_manifest(out)["splits"] == read_manifest(complete)["splits"]

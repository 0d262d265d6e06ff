"""``onebev-build deepaccident`` end to end on a synthetic DeepAccident root, and its error messages.

One small root (train 2, val 1, test 1 scenarios of 3 frames, 320x180 images, a 305 px BEV image
so the crop bounds are truncated) is written once per module; each build goes to its own OUT.
Expected frames, ids and labels are computed here from the raw files, independently of the source.
"""

from __future__ import annotations

import pickle
import shutil
from pathlib import Path

import cv2
import h5py
import numpy as np
import pytest
from click.testing import CliRunner

from cli.build import main
from cli.synth import main as synth_main
from stitcher.classes import DEEPACCIDENT_CAMERAS, DEEPACCIDENT_CLASSES, DEEPACCIDENT_TAGS
from stitcher.formats.codec import decode_panorama
from stitcher.formats.shards import file_sha256, read_manifest
from stitcher.reports.stats import raw_deepaccident_stats
from stitcher.sources.deepaccident import DeepAccidentSource
from stitcher.synth.deepaccident import make_deepaccident
from tests.support import assert_fails_naming

SCENARIOS = {"train": 2, "val": 1, "test": 1}
FRAMES = 3
SHARD_SIZE = 2


@pytest.fixture(scope="module")
def synth_root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("deepaccident-synth")
    make_deepaccident(root, scenarios_per_split=SCENARIOS, frames_per_scenario=FRAMES, image_size=(320, 180),
                      bev_size=305)
    return root


def build(root: Path, out: Path, *extra: str):
    args = ["deepaccident", "--root", str(root), "--out", str(out), "--shard-size", str(SHARD_SIZE), *extra]
    if "--workers" not in extra:
        args += ["--workers", "1"]
    return CliRunner().invoke(main, args, catch_exceptions=False)


def expected_frames(root: Path, split: str) -> list[tuple[str, str, Path]]:
    """(frame_id, scene, label file) of a split: split-file order, then the label folder's files."""
    frames = []
    listing = root / f"{split}.txt"
    for line in (listing if listing.is_file() else root / "split_txt_files" / f"{split}.txt").read_text().splitlines():
        scenario_type, scenario = line.split(" ")
        for label in sorted((root / scenario_type / "ego_vehicle" / "label" / scenario).iterdir()):
            frames.append((f"{scenario_type}-{label.stem}", f"{scenario_type}/{scenario}", label))
    return frames


def reference_labels(bev_npz: Path) -> np.ndarray:
    """The DeepAccident processing (docs/bev.md), step by step: crop, rotate clockwise, one-hot, nearest resize."""
    data = np.load(bev_npz)["data"]
    w = data.shape[0]
    s, e = np.int32(np.linspace(w * 0.1, w * 0.9, 2))
    data = cv2.rotate(data[s:e, s:e], cv2.ROTATE_90_CLOCKWISE)
    onehot = (data[:, :, 2][:, :, None] == np.array(DEEPACCIDENT_TAGS)).astype(int)
    return cv2.resize(onehot, (200, 200), interpolation=cv2.INTER_NEAREST).transpose(2, 0, 1)


def bev_file(label: Path) -> Path:
    return label.parents[2] / "BEV_instance_camera" / label.parent.name / f"{label.stem}.npz"


def check_build(root: Path, out: Path, splits: tuple[str, ...], geometry: str) -> None:
    manifest = read_manifest(out)
    assert manifest["dataset"] == "deepaccident-360" and manifest["classes"] == list(DEEPACCIDENT_CLASSES)
    assert manifest["bev"] == {"size": [200, 200], "resolution_m": 0.48, "range_m": [-48, 48, -48, 48]}
    assert manifest["panorama"]["geometry"] == geometry and manifest["source"]["rig"] == geometry
    assert manifest["skipped"] == [] and set(manifest["splits"]) == set(splits)
    for split in splits:
        frames = expected_frames(root, split)
        entry = manifest["splits"][split]
        assert entry["frames"] == len(frames) == SCENARIOS[split] * FRAMES
        assert entry["scenes"] == SCENARIOS[split]
        position = 0
        for shard in entry["shards"]:
            assert file_sha256(out / shard["file"]) == shard["sha256"]
            with h5py.File(out / shard["file"], "r") as h5:
                assert h5.attrs["dataset"] == "deepaccident-360" and h5.attrs["split"] == split
                for i, frame_id in enumerate(h5["frame_id"].asstr()[:]):
                    expected_id, scene, label = frames[position]
                    assert (frame_id, h5["scene"].asstr()[i], h5["timestamp"][i]) == \
                        (expected_id, scene, int(label.stem.rsplit("_", 1)[1]))
                    assert h5["bev"][i].dtype == np.uint8
                    np.testing.assert_array_equal(h5["bev"][i], reference_labels(bev_file(label)))
                    pano = decode_panorama(h5["pano"][i].tobytes())
                    assert pano.shape == (600, 9600, 3)
                    # Full panorama: every column is covered and (almost) no pixel is left black.
                    assert pano.max(axis=(0, 2)).min() > 0 and (pano.max(axis=2) < 8).mean() < 0.002
                    position += 1
        assert position == len(frames)


@pytest.fixture(scope="module")
def reference_build(synth_root, tmp_path_factory) -> Path:
    """A two-worker paper-geometry build of the default splits: the build other tests compare with."""
    out = tmp_path_factory.mktemp("reference") / "out"
    result = build(synth_root, out, "--workers", "2")
    assert result.exit_code == 0, result.output
    return out


def test_default_build_is_train_and_val(reference_build, synth_root) -> None:
    check_build(synth_root, reference_build, ("train", "val"), "paper")


def test_calibrated_build_of_val_and_test(synth_root, reference_build, tmp_path) -> None:
    out = tmp_path / "out"
    result = build(synth_root, out, "--geometry", "calibrated", "--splits", "val,test")
    assert result.exit_code == 0, result.output
    check_build(synth_root, out, ("val", "test"), "calibrated")
    rows = {line.split()[0]: line.split()[1:4] for line in result.output.splitlines()
            if line.split()[:1] in (["val"], ["test"])}
    assert rows == {"val": ["3", "1", "0"], "test": ["3", "1", "0"]}
    with h5py.File(out / "val/shard-00000.h5") as ours, h5py.File(reference_build / "val/shard-00000.h5") as paper:
        np.testing.assert_array_equal(ours["bev"][:], paper["bev"][:])  # labels do not depend on the rig
        difference = np.abs(decode_panorama(ours["pano"][0].tobytes()).astype(int)
                            - decode_panorama(paper["pano"][0].tobytes()).astype(int))
        assert difference.mean() > 1.0  # another rig and geometry: another panorama


def test_sphere_radius_of_a_calibrated_build(synth_root, tmp_path) -> None:
    out = tmp_path / "out"
    result = build(synth_root, out, "--geometry", "calibrated", "--sphere-radius", "inf", "--splits", "test",
                   "--limit", "1")
    assert result.exit_code == 0, result.output
    manifest = read_manifest(out)
    assert manifest["panorama"]["sphere_radius_m"] == "inf" and manifest["source"]["rig"] == "calibrated"
    refused = build(synth_root, tmp_path / "other", "--sphere-radius", "inf")
    assert refused.exit_code == 2
    assert refused.output.strip() == "Error: --sphere-radius inf: only the calibrated geometry has a sphere radius"


def test_limit(synth_root, tmp_path) -> None:
    out = tmp_path / "out"
    assert build(synth_root, out, "--limit", "4").exit_code == 0
    splits = read_manifest(out)["splits"]
    assert {s: v["frames"] for s, v in splits.items()} == {"train": 4, "val": 3}
    assert splits["train"]["scenes"] == 2


def test_camera_subset_never_reads_a_dropped_camera(broken_root, tmp_path) -> None:
    for folder in broken_root.glob("*/ego_vehicle/Camera_FrontLeft"):
        shutil.rmtree(folder)
    out = tmp_path / "out"
    result = build(broken_root, out, "--cameras", "Camera_Front,Camera_Back", "--limit", "1")
    assert result.exit_code == 0, result.output
    assert read_manifest(out)["panorama"]["cameras"] == ["Camera_Back", "Camera_Front"]
    unknown = build(broken_root, tmp_path / "x", "--cameras", "CAM_FRONT")
    assert unknown.exit_code == 2 and ", ".join(DEEPACCIDENT_CAMERAS) in unknown.output


# ---- errors ---------------------------------------------------------------------------------------


def val_frame(root: Path, position: int = 1) -> tuple[str, Path]:
    """(frame_id, label file) of a val frame."""
    frame_id, _, label = expected_frames(root, "val")[position]
    return frame_id, label


def frame_file(label: Path, folder: str, suffix: str) -> Path:
    return label.parents[2] / folder / label.parent.name / f"{label.stem}{suffix}"


def test_missing_split_file(broken_root, tmp_path) -> None:
    (broken_root / "val.txt").unlink()
    assert_fails_naming(build(broken_root, tmp_path / "out"), str(broken_root / "val.txt"))


def test_unknown_split(synth_root, tmp_path) -> None:
    assert_fails_naming(build(synth_root, tmp_path / "out", "--splits", "trainval"), "--splits trainval")


def test_malformed_split_line(broken_root, tmp_path) -> None:
    with open(broken_root / "train.txt", "a") as handle:
        handle.write("type1_subtype1_normal\n")
    result = build(broken_root, tmp_path / "out")
    assert_fails_naming(result, f"{broken_root / 'train.txt'}: line 3")


def test_listed_scenario_without_frames_folder(broken_root, tmp_path) -> None:
    _, label = val_frame(broken_root)
    shutil.rmtree(label.parent)
    assert_fails_naming(build(broken_root, tmp_path / "out"), str(label.parent))


def test_stray_file_in_label_folder(broken_root, tmp_path) -> None:
    _, label = val_frame(broken_root)
    stray = label.parent / "notes.md"
    stray.write_text("x")
    assert_fails_naming(build(broken_root, tmp_path / "out"), str(stray))


def damage(label: Path, what: str) -> Path:
    """Damage one input of the frame of ``label``; returns the damaged file."""
    if what == "image":
        path = frame_file(label, DEEPACCIDENT_CAMERAS[2], ".jpg")
        path.unlink()
    elif what == "npz":
        path = frame_file(label, "BEV_instance_camera", ".npz")
        path.write_bytes(path.read_bytes()[:200])
    elif what == "bev-shape":
        path = frame_file(label, "BEV_instance_camera", ".npz")
        np.savez(path, data=np.zeros((300, 301, 4), np.uint8))
    elif what == "pickle":
        path = frame_file(label, "calib", ".pkl")
        path.write_bytes(path.read_bytes()[:300])
    elif what == "pickle-code":
        path = frame_file(label, "calib", ".pkl")
        path.write_bytes(pickle.dumps({"lidar_to_ego": np.eye(4), "hook": print}))
    return path


@pytest.mark.parametrize("what, message", [
    ("image", "cannot read image"), ("npz", "not a readable npz"), ("bev-shape", "expected a square"),
    ("pickle", "not a readable pickle"), ("pickle-code", "builtins.print"),
])


def test_bad_frame_aborts_naming_the_file(broken_root, tmp_path, what: str, message: str) -> None:
    out = tmp_path / "out"
    _, label = val_frame(broken_root)
    path = damage(label, what)
    result = build(broken_root, out, "--splits", "val")
    assert_fails_naming(result, str(path), out)
    assert message in result.output


@pytest.mark.parametrize("what", ["image", "npz", "pickle"])
def test_skip_bad_records_the_frame(broken_root, tmp_path, what: str) -> None:
    out = tmp_path / "out"
    frame_id, label = val_frame(broken_root)
    path = damage(label, what)
    result = build(broken_root, out, "--splits", "val", "--skip-bad")
    assert result.exit_code == 0, result.output
    manifest = read_manifest(out)
    assert [s["frame_id"] for s in manifest["skipped"]] == [frame_id]
    assert str(path) in manifest["skipped"][0]["reason"]
    assert manifest["splits"]["val"]["frames"] == FRAMES - 1
    with h5py.File(out / "val/shard-00000.h5") as h5:
        assert frame_id not in list(h5["frame_id"].asstr()[:])


def test_scenario_without_any_readable_calib_fails_at_planning(broken_root, tmp_path) -> None:
    _, label = val_frame(broken_root)
    calib_dir = label.parents[2] / "calib" / label.parent.name
    for path in calib_dir.iterdir():
        path.write_bytes(b"")
    result = build(broken_root, tmp_path / "out", "--splits", "val", "--skip-bad")
    assert_fails_naming(result, str(calib_dir))


# ---- the authors' stitcher ----------------------------------------------------------------------------

AUTHORS_FRAME = Path(__file__).resolve().parents[1] / "data" / "deepaccident-synth-frame"


def test_paper_geometry_reproduces_the_authors_stitcher(tmp_path) -> None:
    """One 1600x900 frame in the real files' calib convention against their deepaccident_stitch.py output."""
    out = tmp_path / "out"
    result = build(AUTHORS_FRAME / "root", out, "--geometry", "paper", "--codec", "png", "--splits", "train")
    assert result.exit_code == 0, result.output
    with h5py.File(out / "train/shard-00000.h5") as h5:
        assert list(h5["frame_id"].asstr()[:]) == ["type1_subtype1_accident-Town03_type001_subtype0001_scenario00001_001"]
        ours = decode_panorama(h5["pano"][0].tobytes()).astype(np.float64)
    reference = cv2.imread(str(AUTHORS_FRAME / "reference_pano.webp")).astype(np.float64)
    mse = np.mean((ours - reference) ** 2)
    # Measured 59.83 dB, mean |difference| 0.068 grey levels, largest 5 (tests/data/deepaccident-synth-frame); the
    # bounds leave a margin for other OpenCV/BLAS builds, far above the 22 dB of the 0.1 focal-length bug.
    assert 10 * np.log10(255.0 ** 2 / max(mse, 1e-12)) >= 57.0
    assert np.mean(np.abs(ours - reference)) <= 0.1 and np.abs(ours - reference).max() <= 8


# ---- the root as the download ships it ----------------------------------------------------------------


@pytest.fixture(scope="module")
def shipped_root(tmp_path_factory) -> Path:
    """``onebev-synth deepaccident --as-shipped``: split_txt_files/, 3-channel BEV, float32 jittered calib, twins."""
    root = tmp_path_factory.mktemp("deepaccident-shipped") / "DeepAccident_data"
    result = CliRunner().invoke(synth_main, ["deepaccident", "--out", str(root), "--as-shipped", "--train", "1",
                                             "--val", "1", "--frames-per-scenario", str(FRAMES),
                                             "--image-size", "320x180", "--bev-size", "305"])
    assert result.exit_code == 0, result.output
    return root


def calibs(root: Path) -> list[dict]:
    return [pickle.loads(p.read_bytes()) for p in sorted(root.glob("*/ego_vehicle/calib/*/*.pkl"))]


def test_shipped_root_is_the_download_layout(shipped_root) -> None:
    assert sorted(p.name for p in shipped_root.glob("*.txt")) == []
    assert sorted(p.name for p in (shipped_root / "split_txt_files").iterdir()) == ["train.txt", "val.txt"]
    lines = (shipped_root / "split_txt_files" / "train.txt").read_text().split()
    assert lines[1] == lines[3] and {lines[0], lines[2]} == {"type1_subtype1_accident", "type1_subtype1_normal"}
    assert all(np.load(p)["data"].shape == (305, 305, 3) for p in shipped_root.glob("*/ego_vehicle/BEV*/*/*.npz"))
    values = calibs(shipped_root)
    assert all(v.dtype == np.float32 for calib in values for v in calib.values())
    extrinsics = np.stack([calib["lidar_to_Camera_Front"] for calib in values]).astype(np.float64)
    spread = np.abs(extrinsics - extrinsics[0]).max(axis=0)
    assert 1e-7 < spread[:3, 3].max() < 1e-4  # the same mounting, jittered as recomputed per frame


def test_shipped_root_builds_with_twin_scenes_and_one_table(shipped_root, tmp_path) -> None:
    out = tmp_path / "out"
    result = build(shipped_root, out)
    assert result.exit_code == 0, result.output
    assert "1 distinct camera rigs" in result.output
    manifest = read_manifest(out)
    assert manifest["source"]["rigs"] == 1
    planned = DeepAccidentSource(shipped_root).plan(["train", "val"])
    assert len({id(frame.rig) for frames in planned.values() for frame in frames}) == 1  # one table
    raw = raw_deepaccident_stats(shipped_root)  # the statistics read the same frames and scenes
    for split in ("train", "val"):
        frames = expected_frames(shipped_root, split)
        entry = manifest["splits"][split]
        assert entry["frames"] == len(frames) == 2 * FRAMES and entry["scenes"] == 2
        assert (raw.splits[split].frames, raw.splits[split].scenes) == (entry["frames"], entry["scenes"])
        with h5py.File(out / entry["shards"][0]["file"]) as h5:
            scenes = set(h5["scene"].asstr()[:])
            _, scene, label = frames[0]
            assert scene in scenes and h5["frame_id"].asstr()[0] == frames[0][0]
            np.testing.assert_array_equal(h5["bev"][0], reference_labels(bev_file(label)))


def test_a_really_different_rig_gets_its_own_table(shipped_root, tmp_path) -> None:
    root = tmp_path / "root"
    shutil.copytree(shipped_root, root)
    path = frame_file(expected_frames(root, "train")[-1][2], "calib", ".pkl")  # the normal twin's last frame
    calib = pickle.loads(path.read_bytes())
    calib["lidar_to_Camera_Front"][0, 3] += np.float32(0.01)  # the front camera 1 cm further back
    path.write_bytes(pickle.dumps(calib))
    out = tmp_path / "out"
    result = build(root, out, "--splits", "train")
    assert result.exit_code == 0, result.output
    assert read_manifest(out)["source"]["rigs"] == 2, result.output


def test_split_files_looked_for_in_both_places(shipped_root, tmp_path) -> None:
    result = build(shipped_root, tmp_path / "out", "--splits", "mini_train")
    assert_fails_naming(result, str(shipped_root / "train_mini.txt"))
    assert str(shipped_root / "split_txt_files" / "train_mini.txt") in result.output
    root = tmp_path / "root"
    shutil.copytree(shipped_root, root)
    (root / "split_txt_files" / "val.txt").rename(root / "val.txt")  # where the official code expects it
    (root / "split_txt_files" / "train.txt").unlink()
    assert_fails_naming(build(root, tmp_path / "out"), f"{root / 'train.txt'}: missing DeepAccident split file "
                                                       f"(also looked for {root / 'split_txt_files' / 'train.txt'})")
    assert build(root, tmp_path / "out", "--splits", "val").exit_code == 0

"""``onebev-build nuscenes`` end to end on synthetic and genuine nuScenes roots.

One small synthetic root (three scenes over both mini splits, 400x225 images) is built once per
session; each test builds into its own OUT. Expected values come from the devkit itself (scene
order by ``splits``, samples by the ``next`` chain, labels by ``NuScenesMap.get_map_mask``).
"""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import h5py
import numpy as np
import pytest
import shapely
from click.testing import CliRunner, Result
from nuscenes.map_expansion.map_api import NuScenesMap
from nuscenes.nuscenes import NuScenes
from nuscenes.utils.splits import create_splits_scenes
from pyquaternion import Quaternion

from cli.build import main
from stitcher.classes import NUSCENES_CAMERAS, NUSCENES_CLASS_LAYERS, NUSCENES_CLASSES, NUSCENES_OBJECT_CLASSES
from stitcher.formats.codec import decode_panorama
from stitcher.formats.shards import file_sha256, read_manifest
from stitcher.sources.nuscenes import NuScenesSource
from stitcher.sources.nuscenes_map import rasterizer_for
from stitcher.stitching.camera_subset import CameraSubset
from stitcher.stitching.geometry import PaperGeometry
from stitcher.stitching.lut import get_lookup_table
from stitcher.synth.map_builder import devkit_line_fix
from stitcher.synth.nuscenes import make_nuscenes
from tests.support import (assert_fails_naming, assert_reproduces_reference, independent_mask, levelled, remount,
                           small_file_system, temporaries)

SCENES = 3  # make_nuscenes: scene-0061, scene-0553 (mini_train), scene-0103 (mini_val), two locations
FRAMES_PER_SCENE = 3
SHARD_SIZE = 2


@pytest.fixture(scope="session")
def synth_root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("nuscenes-synth")
    make_nuscenes(root, version="v1.0-mini", scenes=SCENES, frames_per_scene=FRAMES_PER_SCENE,
                  image_size=(400, 225))
    return root


@pytest.fixture(scope="session")
def devkit(synth_root) -> NuScenes:
    return NuScenes("v1.0-mini", str(synth_root), verbose=False)


def build(*args: str) -> Result:
    """``onebev-build nuscenes ARGS`` in this process."""
    return CliRunner().invoke(main, ["nuscenes", *args], catch_exceptions=False)


def common(root: Path, out: Path, *extra: str, workers: int = 1) -> list[str]:
    return ["--root", str(root), "--version", "v1.0-mini", "--out", str(out), "--shard-size", str(SHARD_SIZE),
            "--workers", str(workers), *extra]


@pytest.fixture(scope="session")
def reference_build(synth_root, tmp_path_factory) -> Path:
    """An uninterrupted two-worker build with default options: the shards every other build is compared to."""
    out = tmp_path_factory.mktemp("reference") / "out"
    result = build(*common(synth_root, out, workers=2))
    assert result.exit_code == 0, result.output
    return out


def expected_frames(nusc: NuScenes, split: str) -> list[str]:
    by_name = {s["name"]: s for s in nusc.scene}
    tokens = []
    for name in create_splits_scenes()[split]:
        if name in by_name:
            token = by_name[name]["first_sample_token"]
            while token:
                tokens.append(token)
                token = nusc.get("sample", token)["next"]
    return tokens


def devkit_lidar2global(nusc: NuScenes, token: str) -> np.ndarray:
    """The sample's LIDAR_TOP -> global transform, from the devkit's records."""
    lidar = nusc.get("sample_data", nusc.get("sample", token)["data"]["LIDAR_TOP"])
    pose, calib = nusc.get("ego_pose", lidar["ego_pose_token"]), nusc.get("calibrated_sensor", lidar["calibrated_sensor_token"])
    matrix = np.eye(4)
    matrix[:3, :3] = Quaternion(pose["rotation"]).rotation_matrix @ Quaternion(calib["rotation"]).rotation_matrix
    matrix[:3, 3] = Quaternion(pose["rotation"]).rotate(calib["translation"]) + np.asarray(pose["translation"])
    return matrix


def devkit_labels(nusc: NuScenes, root: Path, token: str, drivable_area: str) -> np.ndarray:
    """The label as the authors' script computes it: get_map_mask around LIDAR_TOP, transposed (0, 2, 1)."""
    lidar2global = devkit_lidar2global(nusc, token)
    rotation, centre = lidar2global[:3, :3], lidar2global[:3, 3]
    location = nusc.get("log", nusc.get("scene", nusc.get("sample", token)["scene_token"])["log_token"])["location"]
    nusc_map = NuScenesMap(str(root), location)
    angle = math.degrees(math.atan2(rotation[1, 0], rotation[0, 0]))
    layers = NUSCENES_CLASS_LAYERS[drivable_area]
    channels = []
    with devkit_line_fix():
        for cls in NUSCENES_CLASSES:
            masks = nusc_map.get_map_mask((centre[0], centre[1], 100, 100), angle, list(layers[cls]), (200, 200))
            channels.append(masks.max(axis=0))
    return np.stack(channels).transpose(0, 2, 1)


def shard_files(out: Path) -> list[Path]:
    return sorted(out.glob("*/shard-*.h5"))


def check_build(out: Path, nusc: NuScenes, root: Path, drivable_area: str) -> None:
    manifest = read_manifest(out)
    assert manifest["dataset"] == "nuscenes-360" and manifest["classes"] == list(NUSCENES_CLASSES)
    assert manifest["source"]["drivable_area"] == drivable_area
    assert manifest["skipped"] == []
    for split in ("mini_train", "mini_val"):
        tokens = expected_frames(nusc, split)
        entry = manifest["splits"][split]
        assert entry["frames"] == len(tokens) and entry["scenes"] == len(tokens) // FRAMES_PER_SCENE
        assert [s["frames"] for s in entry["shards"]] == [len(tokens[i:i + SHARD_SIZE])
                                                         for i in range(0, len(tokens), SHARD_SIZE)]
        built = []
        for shard in entry["shards"]:
            path = out / shard["file"]
            assert file_sha256(path) == shard["sha256"]
            with h5py.File(path, "r") as h5:
                assert h5.attrs["split"] == split
                for i, token in enumerate(h5["frame_id"].asstr()[:]):
                    built.append(token)
                    np.testing.assert_array_equal(h5["bev"][i], devkit_labels(nusc, root, token, drivable_area))
                    assert h5["timestamp"][i] == nusc.get("sample", token)["timestamp"]
                    assert decode_panorama(h5["pano"][i].tobytes()).shape == (600, 9600, 3)
        assert built == tokens


def test_default_build_matches_devkit(reference_build, devkit, synth_root) -> None:
    check_build(reference_build, devkit, synth_root, "layer")
    manifest = read_manifest(reference_build)
    assert manifest["panorama"] == {"height": 600, "width": 9600, "codec": "jpeg", "quality": 95, "geometry": "paper",
                                   "sphere_radius_m": None}
    assert manifest["bev"] == {"size": [200, 200], "resolution_m": 0.5, "range_m": [-50, 50, -50, 50]}


def test_segments_and_calibrated_build_matches_devkit(synth_root, devkit, reference_build, tmp_path) -> None:
    out = tmp_path / "out"
    result = build(*common(synth_root, out, "--drivable-area", "segments", "--geometry", "calibrated"))
    assert result.exit_code == 0, result.output
    check_build(out, devkit, synth_root, "segments")
    assert read_manifest(out)["panorama"]["geometry"] == "calibrated"
    with h5py.File(out / "mini_train/shard-00000.h5") as ours, \
            h5py.File(reference_build / "mini_train/shard-00000.h5") as paper:
        assert not np.array_equal(decode_panorama(ours["pano"][0].tobytes()),
                                  decode_panorama(paper["pano"][0].tobytes()))


def test_summary_table(synth_root, devkit, tmp_path) -> None:
    result = build(*common(synth_root, tmp_path / "out", "--limit", "2"))
    assert result.exit_code == 0, result.output
    rows = {line.split()[0]: line.split()[1:] for line in result.output.splitlines() if line.startswith("mini_")}
    assert rows == {"mini_train": ["2", "1", "0", "1"], "mini_val": ["2", "1", "0", "1"]}
    assert "frames/s" in result.output


def test_map_and_objects_build(synth_root, devkit, reference_build, tmp_path) -> None:
    """The six map channels are the map build's; vehicle and pedestrian are the annotations' footprints."""
    out = tmp_path / "out"
    result = build(*common(synth_root, out, "--classes", "map+objects", "--min-visibility", "2"))
    assert result.exit_code == 0, result.output
    manifest = read_manifest(out)
    assert manifest["classes"] == [*NUSCENES_CLASSES, "vehicle", "pedestrian"]
    assert manifest["source"]["objects"] == {"classes": list(NUSCENES_OBJECT_CLASSES), "min_visibility": 2}
    assert "objects" not in read_manifest(reference_build)["source"]
    totals, parked = np.zeros(2), 0
    for ours_path, map_path in zip(shard_files(out), shard_files(reference_build)):
        with h5py.File(ours_path) as ours, h5py.File(map_path) as map_only:
            assert ours["bev"].shape[1] == 8 and list(ours["frame_id"]) == list(map_only["frame_id"])
            np.testing.assert_array_equal(ours["bev"][:, :6], map_only["bev"][:])
            for i, token in enumerate(ours["frame_id"].asstr()[:]):
                records = [devkit.get("sample_annotation", t) for t in devkit.get("sample", token)["anns"]]
                kept = [r for r in records if int(r["visibility_token"]) >= 2]
                pose = levelled(devkit_lidar2global(devkit, token))
                bev = ours["bev"][i]
                for c, prefix in enumerate(("vehicle.", "human.pedestrian.")):
                    expected, ambiguous = independent_mask(kept, pose, prefix)
                    assert not (((bev[6 + c] == 1) != expected) & ~ambiguous).any()
                totals += bev[6:].sum(axis=(1, 2))
                parking = bev[NUSCENES_CLASSES.index("carpark_area")] | bev[NUSCENES_CLASSES.index("drivable_area")]
                parked += int((bev[6] & parking).sum())
    assert totals.min() > 0  # the synthetic world's parked cars and walkers are there
    # Its cars are parked in car parks and roadside bays: the objects sit on the map in the same frame.
    assert parked >= 0.9 * totals[0]


def test_object_options_are_checked_at_the_edge(synth_root, tmp_path) -> None:
    result = build(*common(synth_root, tmp_path / "out", "--min-visibility", "2"))
    assert result.exit_code == 2 and result.output.strip() == ("Error: --min-visibility 2: needs a class set with "
                                                               "objects (map+objects)")
    result = build(*common(synth_root, tmp_path / "out", "--classes", "map+objects", "--min-visibility", "5"))
    assert result.exit_code == 2 and result.output.strip() == "Error: --min-visibility 5: choose from 1, 2, 3, 4"
    assert not (tmp_path / "out").exists()


FIVE_CAMERAS = "CAM_BACK,CAM_BACK_LEFT,CAM_FRONT,CAM_FRONT_RIGHT,CAM_BACK_RIGHT"  # CAM_FRONT_LEFT dropped


def test_five_camera_build_never_reads_the_dropped_camera(broken_root, synth_root, tmp_path) -> None:
    """Without CAM_FRONT_LEFT's images: pixels only kept cameras see equal the six-camera build's."""
    shutil.rmtree(broken_root / "samples" / "CAM_FRONT_LEFT")
    out, full = tmp_path / "five", tmp_path / "six"
    result = build(*common(broken_root, out, "--cameras", FIVE_CAMERAS, "--codec", "png", "--limit", "1"))
    assert result.exit_code == 0, result.output
    assert build(*common(synth_root, full, "--codec", "png", "--limit", "1")).exit_code == 0
    assert read_manifest(out)["panorama"]["cameras"] == FIVE_CAMERAS.split(",")
    assert "cameras" not in read_manifest(full)["panorama"]  # all six: the manifest of before
    frame = NuScenesSource(synth_root, "v1.0-mini").plan(["mini_train"], 1)["mini_train"][0]
    every = get_lookup_table(frame.rig, PaperGeometry()).coverage
    kept = get_lookup_table(frame.rig, PaperGeometry(), cameras=CameraSubset.parse(FIVE_CAMERAS, NUSCENES_CAMERAS))
    kept_only = (kept.coverage == every) & (every > 0)  # no dropped camera contributes there
    with h5py.File(out / "mini_train/shard-00000.h5") as five, h5py.File(full / "mini_train/shard-00000.h5") as six:
        assert five["frame_id"][0] == six["frame_id"][0] == frame.frame_id.encode()
        ours, theirs = (decode_panorama(h5["pano"][0].tobytes()) for h5 in (five, six))
        np.testing.assert_array_equal(five["bev"][0], six["bev"][0])
    assert kept_only.mean() > 0.6
    np.testing.assert_array_equal(ours[kept_only], theirs[kept_only])
    assert (ours[kept.coverage == 0] == 0).all() and (kept.coverage == 0).mean() > 0.05  # black columns
    # The camera list is part of the fingerprint: six cameras into the five-camera OUT are refused.
    again = build(*common(synth_root, out, "--codec", "png", "--limit", "1"))
    assert again.exit_code == 1 and "other input or options" in again.output


def test_an_unknown_camera_lists_the_valid_ones(synth_root, tmp_path) -> None:
    result = build(*common(synth_root, tmp_path / "out", "--cameras", "CAM_FRONT,CAM_TOP"))
    assert result.exit_code == 2 and "--cameras CAM_TOP: unknown camera" in result.output
    assert ", ".join(NUSCENES_CAMERAS) in result.output and not (tmp_path / "out").exists()


def wait_for(predicate, timeout: float = 120.0) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.01)


def test_resume_after_kill_gives_the_same_shards(broken_root, devkit, reference_build, tmp_path) -> None:
    # The last frame's CAM_FRONT image is a named pipe nobody writes: the build completes the shards before it and
    # then blocks reading it, so the kill always lands mid-build, however fast the machine.
    last = expected_frames(devkit, "mini_val")[-1]
    image = broken_root / devkit.get("sample_data", devkit.get("sample", last)["data"]["CAM_FRONT"])["filename"]
    original = image.read_bytes()
    image.unlink()
    os.mkfifo(image)
    out = tmp_path / "out"
    command = [str(Path(sys.executable).parent / "onebev-build"), "nuscenes", *common(broken_root, out)]
    process = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        wait_for(lambda: any((out / ".build" / "done").glob("*.json")) or process.poll() is not None)
        assert process.poll() is None, "the build ended although it cannot read its last frame"
        os.killpg(process.pid, signal.SIGKILL)
    finally:
        process.wait()
    image.unlink()
    image.write_bytes(original)
    assert not (out / "manifest.json").exists()
    for path in shard_files(out):  # whatever carries a final name is a complete shard
        with h5py.File(path, "r") as h5:
            assert len(h5["frame_id"]) == len(h5["pano"]) > 0
    done_before = {p.name for p in (out / ".build" / "done").glob("*.json")}
    stale = out / "mini_val" / ".shard-00000.h5.tmp-otherhost-999999-1"  # stitcher.formats.atomic's naming
    stale.parent.mkdir(exist_ok=True)
    stale.write_bytes(b"left by a killed writer")

    result = build(*common(broken_root, out))
    assert result.exit_code == 0, result.output
    assert f"{len(done_before)} already complete" in result.output
    assert not stale.exists()
    assert read_manifest(out)["splits"] == read_manifest(reference_build)["splits"]
    assert sorted(p.name for p in out.rglob("*") if p.is_file() and ".build" not in p.parts) == \
        sorted(p.name for p in reference_build.rglob("*") if p.is_file() and ".build" not in p.parts)


def test_parts_build_disjoint_shards_into_one_out(synth_root, reference_build, tmp_path) -> None:
    out = tmp_path / "out"
    first = build(*common(synth_root, out, "--part", "1/2"))
    assert first.exit_code == 0, first.output
    assert not (out / "manifest.json").exists()
    assert "manifest not written yet" in first.output
    # Ordinals: mini_train shards 0, 1, 2 then mini_val shards 3, 4; part 1/2 takes the odd ones.
    assert [p.relative_to(out).as_posix() for p in shard_files(out)] == ["mini_train/shard-00001.h5",
                                                                         "mini_val/shard-00000.h5"]
    second = build(*common(synth_root, out, "--part", "0/2"))
    assert second.exit_code == 0, second.output
    assert read_manifest(out)["splits"] == read_manifest(reference_build)["splits"]


def test_manifest_only(synth_root, tmp_path) -> None:
    out = tmp_path / "out"
    refused = build(*common(synth_root, out, "--manifest-only"))
    assert refused.exit_code != 0 and "not complete" in refused.output
    assert build(*common(synth_root, out)).exit_code == 0
    (out / "manifest.json").unlink()
    written = build(*common(synth_root, out, "--manifest-only"))
    assert written.exit_code == 0 and (out / "manifest.json").is_file()


def test_other_options_into_the_same_out_are_refused(synth_root, tmp_path) -> None:
    out = tmp_path / "out"
    assert build(*common(synth_root, out, "--limit", "1")).exit_code == 0
    result = build(*common(synth_root, out, "--limit", "1", "--codec", "png"))
    assert result.exit_code != 0
    assert "holds a build with other input or options" in result.output


def test_sphere_radius_reaches_the_manifest_and_the_fingerprint(synth_root, tmp_path) -> None:
    out = tmp_path / "out"
    result = build(*common(synth_root, out, "--limit", "1", "--geometry", "calibrated", "--sphere-radius", "inf"))
    assert result.exit_code == 0, result.output
    panorama = read_manifest(out)["panorama"]
    assert (panorama["geometry"], panorama["sphere_radius_m"]) == ("calibrated", "inf")
    other = build(*common(synth_root, out, "--limit", "1", "--geometry", "calibrated", "--sphere-radius", "20"))
    assert other.exit_code != 0 and "holds a build with other input or options" in other.output


# ---- errors ---------------------------------------------------------------------------------------


def test_wrong_root(tmp_path) -> None:
    assert_fails_naming(build(*common(tmp_path / "nowhere", tmp_path / "out")), str(tmp_path / "nowhere"))


@pytest.mark.parametrize("geometry, radius", [("calibrated", "0"), ("calibrated", "-3"), ("calibrated", "nan"),
                                              ("calibrated", "far"), ("paper", "20")])
def test_bad_sphere_radius_is_a_usage_error(synth_root, tmp_path, geometry: str, radius: str) -> None:
    out = tmp_path / "out"
    result = build(*common(synth_root, out, "--geometry", geometry, "--sphere-radius", radius))
    assert_fails_naming(result, f"--sphere-radius {radius}")
    assert result.exit_code == 2 and not out.exists()


def test_unknown_version(synth_root, tmp_path) -> None:
    result = build("--root", str(synth_root), "--version", "v2.0-mini", "--out", str(tmp_path / "out"))
    assert_fails_naming(result, "--version v2.0-mini")


def test_missing_version_folder_lists_found(broken_root, tmp_path) -> None:
    (broken_root / "v1.0-mini").rename(broken_root / "v1.0-trainval")
    result = build(*common(broken_root, tmp_path / "out"))
    assert_fails_naming(result, str(broken_root / "v1.0-mini"))
    assert "found: v1.0-trainval" in result.output


def test_missing_table(broken_root, tmp_path) -> None:
    (broken_root / "v1.0-mini" / "ego_pose.json").unlink()
    assert_fails_naming(build(*common(broken_root, tmp_path / "out")), str(broken_root / "v1.0-mini" / "ego_pose.json"))


def test_corrupt_table(broken_root, tmp_path) -> None:
    (broken_root / "v1.0-mini" / "sample.json").write_text("[{")
    assert_fails_naming(build(*common(broken_root, tmp_path / "out")), str(broken_root / "v1.0-mini" / "sample.json"))


def test_unknown_split(synth_root, tmp_path) -> None:
    assert_fails_naming(build(*common(synth_root, tmp_path / "out", "--splits", "train")), "--splits train")


def test_missing_map_expansion(broken_root, tmp_path) -> None:
    path = sorted((broken_root / "maps" / "expansion").glob("*.json"))[-1]
    path.unlink()
    assert_fails_naming(build(*common(broken_root, tmp_path / "out")), str(path), tmp_path / "out")


def a_camera_image(nusc: NuScenes, root: Path, split: str, position: int) -> tuple[str, Path]:
    token = expected_frames(nusc, split)[position]
    data = nusc.get("sample_data", nusc.get("sample", token)["data"]["CAM_FRONT_LEFT"])
    return token, root / data["filename"]


@pytest.mark.parametrize("damage, workers", [("missing", 1), ("corrupt", 2)])
def test_bad_image_aborts_naming_the_file(broken_root, devkit, tmp_path, damage: str, workers: int) -> None:
    out = tmp_path / "out"
    _, image = a_camera_image(devkit, broken_root, "mini_train", SHARD_SIZE + 1)  # in the second shard
    if damage == "missing":
        image.unlink()
    else:
        image.write_bytes(image.read_bytes()[:500])
    assert_fails_naming(build(*common(broken_root, out, workers=workers)), str(image), out)
    complete = [p.relative_to(out).as_posix() for p in shard_files(out)]
    if workers == 1:  # one process: the shard before the bad frame was committed, nothing after it
        assert complete == ["mini_train/shard-00000.h5"]
    else:  # the other worker may or may not have finished its shard before the abort
        assert "mini_train/shard-00001.h5" not in complete
        assert all((out / ".build" / "done" / f"mini_train-{Path(p).stem}.json").is_file() for p in complete)


def test_skip_bad_records_the_frame(broken_root, devkit, tmp_path) -> None:
    out = tmp_path / "out"
    token, image = a_camera_image(devkit, broken_root, "mini_val", 0)
    image.unlink()
    result = build(*common(broken_root, out, "--skip-bad"))
    assert result.exit_code == 0, result.output
    manifest = read_manifest(out)
    assert [s["frame_id"] for s in manifest["skipped"]] == [token]
    assert str(image) in manifest["skipped"][0]["reason"]
    assert manifest["splits"]["mini_val"]["frames"] == FRAMES_PER_SCENE - 1
    row = next(line.split() for line in result.output.splitlines() if line.startswith("mini_val"))
    assert row[1:4] == [str(FRAMES_PER_SCENE - 1), "1", "1"]
    with h5py.File(out / "mini_val/shard-00000.h5") as h5:
        assert token not in list(h5["frame_id"].asstr()[:])


def test_splits_without_frames(scene_0061, tmp_path) -> None:
    result = build("--root", str(scene_0061), "--version", "v1.0-mini", "--out", str(tmp_path / "out"),
                   "--splits", "mini_val")
    assert_fails_naming(result, "--splits mini_val: no frames", tmp_path / "out")


# ---- the genuine frame ----------------------------------------------------------------------------


@pytest.mark.parametrize("codec", ["png", "jpeg"])
def test_scene_0061_reproduces_the_authors_panorama(scene_0061, tmp_path, codec) -> None:
    out = tmp_path / "out"
    result = build("--root", str(scene_0061), "--version", "v1.0-mini", "--out", str(out), "--splits", "mini_train",
                   "--codec", codec, "--geometry", "paper", "--workers", "1")
    assert result.exit_code == 0, result.output
    with h5py.File(out / "mini_train/shard-00000.h5") as h5:
        assert list(h5["frame_id"].asstr()[:]) == ["ca9a282c9e77460f8360f564131a8af5"]
        ours = decode_panorama(h5["pano"][0].tobytes())
    assert_reproduces_reference(ours, cv2.imread(str(scene_0061 / "reference_pano.webp")), codec)


# ---- invalid map geometry ---------------------------------------------------------------------------


def frame_location(nusc: NuScenes, token: str) -> tuple[str, np.ndarray]:
    """The map location of a key frame and its LIDAR_TOP position (global x, y)."""
    lidar = nusc.get("sample_data", nusc.get("sample", token)["data"]["LIDAR_TOP"])
    pose = nusc.get("ego_pose", lidar["ego_pose_token"])
    location = nusc.get("log", nusc.get("scene", nusc.get("sample", token)["scene_token"])["log_token"])["location"]
    return location, np.asarray(pose["translation"][:2])


def bowtie(centre: np.ndarray, half: float = 10.0) -> shapely.Polygon:
    """A self-intersecting square ring crossing itself at ``centre``."""
    (x, y), h = centre, half
    return shapely.Polygon([(x - h, y - h), (x + h, y + h), (x + h, y - h), (x - h, y + h)])


def test_invalid_map_polygon_is_repaired_and_reported(broken_root, devkit, tmp_path) -> None:
    token = expected_frames(devkit, "mini_val")[0]
    location, centre = frame_location(devkit, token)
    path = broken_root / "maps" / "expansion" / f"{location}.json"
    body = json.loads(path.read_text())
    ring = list(bowtie(centre + 30.0).exterior.coords)[:-1]
    body["node"] += [{"token": f"bowtie-node-{k}", "x": x, "y": y} for k, (x, y) in enumerate(ring)]
    body["polygon"].append({"token": "bowtie-polygon", "holes": [],
                            "exterior_node_tokens": [f"bowtie-node-{k}" for k in range(len(ring))]})
    body["drivable_area"].append({"token": "bowtie-record", "polygon_tokens": ["bowtie-polygon"]})
    path.write_text(json.dumps(body))
    out = tmp_path / "out"
    result = build(*common(broken_root, out, "--splits", "mini_val"))
    assert result.exit_code == 0, result.output
    assert f"map {location}: repaired 1 invalid polygons (drivable_area 1)" in result.output
    manifest = read_manifest(out)
    assert manifest["source"]["map_repairs"][location] == {"repaired": {"drivable_area": 1}, "dropped": {}}
    assert manifest["skipped"] == [] and manifest["splits"]["mini_val"]["frames"] == FRAMES_PER_SCENE


def test_label_failure_names_frame_layer_and_record_and_skip_bad_skips_it(broken_root, devkit, tmp_path) -> None:
    tokens = expected_frames(devkit, "mini_val")
    location, centre = frame_location(devkit, tokens[0])
    # A geometry shapely fails on, planted behind the load-time repair in this process's rasterizer
    # (the build below runs in-process with one worker and uses it); it crosses the patch edge, where
    # records are clipped.
    layer = rasterizer_for(broken_root, location, "layer")._layers["drivable_area"]
    layer.geoms[0] = bowtie(centre, half=60.0)
    layer.tree = shapely.STRtree(layer.geoms)
    culprit = f"layer drivable_area record {layer.tokens[0]}"
    out = tmp_path / "out"
    result = build(*common(broken_root, out, "--splits", "mini_val"))
    assert_fails_naming(result, f"frame {tokens[0]}: ", out)
    assert culprit in result.output
    result = build(*common(broken_root, out, "--splits", "mini_val", "--skip-bad"))
    assert result.exit_code == 0, result.output
    skipped = read_manifest(out)["skipped"]
    assert skipped and [s["frame_id"] for s in skipped] == tokens[:len(skipped)]
    assert all(culprit in s["reason"] for s in skipped)


# ---- the plan before the build, a full disk, a read-only folder --------------------------------------------


UNITS = {"B": 1, "kB": 1e3, "MB": 1e6, "GB": 1e9}  # stitcher.build.format_bytes


def shard_bytes(out: Path) -> int:
    return sum(path.stat().st_size for path in shard_files(out))


def test_dry_run_prints_the_plan_and_an_estimate_and_writes_nothing(synth_root, reference_build, tmp_path) -> None:
    out = tmp_path / "out"
    result = build(*common(synth_root, out, "--dry-run"))
    assert result.exit_code == 0, result.output
    assert not out.exists()
    rows = {line.split()[0]: line.split()[1:] for line in result.output.splitlines() if line.startswith("mini_")}
    assert rows == {"mini_train": ["6", "3", "3"], "mini_val": ["3", "2", "2"]}  # frames, shards, to build
    assert "2 distinct camera rigs" in result.output
    line = next(line for line in result.output.splitlines() if line.startswith("estimate from 4 frames"))
    size, error = (float(value) * UNITS[unit] for value, unit in
                   re.findall(r"([\d.]+) (B|kB|MB|GB)", line.split(": ", 1)[1])[:2])
    assert abs(size - shard_bytes(reference_build)) <= 3 * error + 0.05 * shard_bytes(reference_build)
    assert f"{out}: " in result.output.splitlines()[-1] and "free" in result.output.splitlines()[-1]


def test_a_build_that_clearly_does_not_fit_stops_before_writing(synth_root, tmp_path) -> None:
    with small_file_system(tmp_path / "fs", 3 << 20) as fs:
        out = fs / "out"
        result = build(*common(synth_root, out))
        assert_fails_naming(result, f"{out}: needs about ", out)
        assert re.search(r"for 9 frames, its file system has 3\.\d MB free; free space or pass --no-space-check",
                         result.output)
        assert list(fs.iterdir()) == []


@pytest.mark.parametrize("workers", [1, 2])
def test_a_full_disk_fails_in_one_line_and_the_same_command_resumes_to_the_same_shards(
        synth_root, reference_build, tmp_path, workers) -> None:
    with small_file_system(tmp_path / "fs", 8 << 20) as fs:  # room for a shard or two of the nine frames' five
        out = fs / "out"
        command = common(synth_root, out, "--no-space-check", workers=workers)  # past the check, into the disk
        full = build(*command)
        assert_fails_naming(full, "cannot write: No space left on device (ENOSPC)", out)
        assert str(out) in full.output and "Traceback" not in full.output
        assert temporaries(fs) == []
        reference = {shard["file"]: shard["sha256"] for split in read_manifest(reference_build)["splits"].values()
                     for shard in split["shards"]}
        kept = {path.relative_to(out).as_posix(): file_sha256(path) for path in shard_files(out)}
        assert len(kept) < len(reference) and all(reference[name] == sha for name, sha in kept.items())
        assert kept or workers > 1  # one worker: the first shard fits (two may both fail at their start)
        remount(fs, "size=64m")  # space freed
        resumed = build(*command)
        assert resumed.exit_code == 0, resumed.output
        assert read_manifest(out)["splits"] == read_manifest(reference_build)["splits"]  # the same sha256s


def test_a_read_only_output_folder_fails_in_one_line(synth_root, tmp_path) -> None:
    with small_file_system(tmp_path / "fs", 8 << 20) as fs:
        out = fs / "out"
        remount(fs, "ro")
        result = build(*common(synth_root, out))
        assert_fails_naming(result, f"{out}/.build/plan.json: cannot write: Read-only file system (EROFS)")
        remount(fs, "rw")
        assert build(*common(synth_root, out, "--limit", "1")).exit_code == 0
        (out / ".build/done/mini_val-shard-00000.json").unlink()  # as if killed between rename and receipt
        remount(fs, "ro")
        again = build(*common(synth_root, out, "--limit", "1"))  # the unreceipted shard cannot be removed
        assert_fails_naming(again, f"{out}/mini_val/shard-00000.h5: cannot write: Read-only file system (EROFS)")


@pytest.mark.parametrize("workers", [1, 2])
def test_an_unwritable_table_cache_warns_once_and_the_build_goes_on(synth_root, tmp_path, workers) -> None:
    blocker = tmp_path / "not-a-folder"
    blocker.write_text("a file where the cache folder should be")
    out = tmp_path / "out"
    # a geometry no other test builds: its tables are in no cache, memory or disk, so they are built here
    options = ("--geometry", "calibrated", "--sphere-radius", "33", "--limit", "1", "--cache-dir", str(blocker / "t"))
    result = build(*common(synth_root, out, *options, workers=workers))
    assert result.exit_code == 0, result.output
    warnings = [line for line in result.output.splitlines() if line.startswith("warning:")]
    assert len(warnings) == 1 and str(blocker / "t") in warnings[0]
    assert "cannot write the lookup table cache" in warnings[0]
    assert read_manifest(out)["splits"]["mini_val"]["frames"] == 1 and blocker.read_text().startswith("a file")

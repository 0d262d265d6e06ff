"""``onebev-stitch`` end to end on rigs the synthetic far scene renders: panoramas, stitch.json, resume, errors."""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from cli.stitch import main
from stitcher.formats.codec import decode_image
from stitcher.stitching.rig_file import rig_document
from stitcher.synth.far_scene import far_scene
from stitcher.synth.rigs import fisheye_pair, gap5, ring7

FRAMES = ("000001", "000002")


def write_rig_folder(root: Path, rig, frames=FRAMES) -> tuple[Path, Path, np.ndarray]:
    """A rig file and IMAGES/<camera>/<frame>.png of the far scene; returns (rig file, images, ideal panorama)."""
    images, ideal = far_scene(rig)
    (root / "rig.json").write_text(json.dumps(rig_document(rig)))
    for name, image in zip(rig.names, images):
        (root / "images" / name).mkdir(parents=True)
        for frame in frames:
            cv2.imwrite(str(root / "images" / name / f"{frame}.png"), image)
    return root / "rig.json", root / "images", ideal


def stitch(tmp_path: Path, *args: str):
    return CliRunner().invoke(main, [*args, "--cache-dir", str(tmp_path / "cache")])


@pytest.fixture(scope="module")
def ring_folder(tmp_path_factory):
    root = tmp_path_factory.mktemp("ring7")
    return (*write_rig_folder(root, ring7(0.5)), root)


def test_a_seven_camera_ring_is_stitched_resumed_and_recorded(ring_folder):
    rig_path, images, ideal, root = ring_folder
    out = root / "out"
    args = ["--rig", str(rig_path), "--images", str(images), "--out", str(out), "--codec", "png",
            "--sphere-radius", "inf", "--workers", "1"]
    result = stitch(root, *args)
    assert result.exit_code == 0, result.output
    assert "2 panoramas" in result.output and "100.00 % of the panorama seen by the 7 cameras" in result.output
    summary = json.loads((out / "stitch.json").read_text())
    assert summary["frames"] == list(FRAMES) and summary["skipped"] == []
    assert summary["geometry"] == "calibrated" and summary["sphere_radius_m"] == "inf"
    assert summary["seen_fraction"] == 1.0 and summary["rig_file"]["front"] == "front"
    pano = decode_image(out / "000001.png")
    assert pano.shape == (600, 9600, 3)
    mse = np.mean((pano.astype(np.float64) - ideal) ** 2)
    assert 10 * math.log10(255**2 / mse) >= 35.0
    before = (out / "000001.png").stat().st_mtime_ns
    again = stitch(root, *args)
    assert again.exit_code == 0 and (out / "000001.png").stat().st_mtime_ns == before  # resumed: kept
    other = stitch(root, *args[:-4], "--sphere-radius", "50")
    assert other.exit_code == 1 and other.output.count("\n") == 1
    assert "panoramas of another run (sphere_radius_m 'inf', now 50.0)" in other.output


def test_a_frame_missing_a_camera_is_an_error_or_skipped(tmp_path):
    rig_path, images, _ = write_rig_folder(tmp_path, gap5(0.25))
    (images / "cam3" / "000002.png").unlink()
    args = ["--rig", str(rig_path), "--images", str(images), "--out", str(tmp_path / "out"), "--workers", "1",
            "--sphere-radius", "inf"]
    result = stitch(tmp_path, *args)
    assert result.exit_code == 1 and result.output.count("\n") == 1
    assert "frame 000002: no image for camera cam3" in result.output
    skipped = stitch(tmp_path, *args, "--skip-bad")
    assert skipped.exit_code == 0, skipped.output
    summary = json.loads((tmp_path / "out" / "stitch.json").read_text())
    assert summary["frames"] == ["000001"] and summary["skipped"][0]["frame"] == "000002"
    assert (tmp_path / "out" / "000001.jpg").exists() and not (tmp_path / "out" / "000002.jpg").exists()
    assert summary["seen_fraction"] == pytest.approx(5 / 6, abs=2e-4)  # five 60-degree views


def test_a_corrupt_or_wrongly_sized_image_names_frame_and_camera(tmp_path):
    rig_path, images, _ = write_rig_folder(tmp_path, gap5(0.25))
    (images / "cam1" / "000001.png").write_bytes(b"not a png")
    cv2.imwrite(str(images / "cam2" / "000002.png"), np.zeros((10, 10, 3), np.uint8))
    args = ["--rig", str(rig_path), "--images", str(images), "--out", str(tmp_path / "out"), "--workers", "1"]
    result = stitch(tmp_path, *args)
    assert result.exit_code == 1 and "frame 000001: camera cam1: " in result.output
    assert "not a readable image" in result.output
    skipped = stitch(tmp_path, *args, "--skip-bad")
    assert skipped.exit_code == 0, skipped.output
    summary = json.loads((tmp_path / "out" / "stitch.json").read_text())
    reasons = {item["frame"]: item["reason"] for item in summary["skipped"]}
    assert "frame 000002: camera cam2: image is 10x10 but the calibration is for 100x75" in reasons["000002"]


def test_fisheyes_stitch_the_same_with_two_workers(tmp_path):
    rig_path, images, _ = write_rig_folder(tmp_path, fisheye_pair(0.5))
    outs = []
    for workers in ("1", "2"):
        out = tmp_path / f"out{workers}"
        result = stitch(tmp_path, "--rig", str(rig_path), "--images", str(images), "--out", str(out),
                        "--workers", workers)
        assert result.exit_code == 0, result.output
        outs.append([(out / f"{frame}.jpg").read_bytes() for frame in FRAMES])
    assert outs[0] == outs[1]


@pytest.mark.parametrize("edit, message", [
    (lambda doc: doc["cameras"][0].update(model="kannala"), "camera front: model: model 'kannala' is unknown"),
    (lambda doc: doc["cameras"][1].update(distortion=[0.1]), "camera back: distortion: distortion has 1"),
    (lambda doc: doc.update(front="nose"), "front: 'nose' is not the name of a camera"),
])
def test_a_bad_rig_file_is_one_line_naming_the_camera_and_field(tmp_path, edit, message):
    document = rig_document(fisheye_pair(0.1))
    edit(document)
    (tmp_path / "rig.json").write_text(json.dumps(document))
    (tmp_path / "images").mkdir()
    result = stitch(tmp_path, "--rig", str(tmp_path / "rig.json"), "--images", str(tmp_path / "images"),
                    "--out", str(tmp_path / "out"))
    assert result.exit_code == 1 and result.output.count("\n") == 1
    assert message in result.output
    assert not (tmp_path / "out").exists()

"""Both geometries against the ideal panorama of a synthetic nuScenes frame (``onebev-synth``)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from stitcher.classes import NUSCENES_CAMERAS
from stitcher.codec import decode_image
from stitcher.geometry import CalibratedGeometry, PaperGeometry
from stitcher.lut import build_lookup_table
from stitcher.synth import make_nuscenes
from stitcher.synth.rig import nuscenes_rig

IMAGE = (400, 225)


def psnr(a: np.ndarray, b: np.ndarray, where: np.ndarray) -> float:
    """PSNR in dB over the pixels ``where`` is True."""
    mse = np.mean(((a.astype(np.float64) - b.astype(np.float64)) ** 2)[where])
    return float(10 * np.log10(255.0**2 / mse))


@pytest.fixture(scope="module")
def synthetic_frame(tmp_path_factory):
    """(six camera images C1..C6, ideal 600x9600 panorama) of one synchronous synthetic key frame."""
    out = tmp_path_factory.mktemp("synth")
    # Seed 0: a typical frame (seed 3's stands among zebra stripes right by the cameras, whose parallax swamps
    # either geometry: +1.9 dB there, +4.6 to +5.7 dB on seeds 0-2, 4 and 5).
    info = make_nuscenes(out / "root", seed=0, scenes=1, frames_per_scene=1, image_size=IMAGE,
                         gt_pano_dir=out / "gt", synchronous=True)
    records = json.loads((out / "root" / info["version"] / "sample_data.json").read_text())
    (ideal,) = sorted((out / "gt").glob("*.png"))
    files = {r["filename"].split("/")[1]: r["filename"] for r in records
             if r["sample_token"] == ideal.stem and r["filename"].startswith("samples/CAM_")}
    images = [decode_image(out / "root" / files[channel]) for channel in NUSCENES_CAMERAS]
    return images, decode_image(ideal)


def test_calibrated_beats_paper_on_a_synthetic_frame(synthetic_frame):
    images, ideal = synthetic_frame
    rig = nuscenes_rig(IMAGE)
    table = build_lookup_table(rig, CalibratedGeometry())
    seen = table.coverage > 0  # calibrated leaves the rig's thin gaps black: judged where a camera sees
    paper = psnr(build_lookup_table(rig, PaperGeometry()).stitch(images), ideal, seen)
    calibrated = psnr(table.stitch(images), ideal, seen)
    # 400x225 cameras are 4-5x coarser than the panorama, which caps either method near 22 dB.
    assert calibrated >= paper + 2.0

"""Stitch cost per frame of other rigs (7-camera ring, back-to-back fisheyes) against the same-run floor.

Rigs of ``stitcher.synth.rigs`` at full resolution (ring7: six 1600x900 cameras and a 900x1600 portrait
front one; fisheye_pair: two 1600x1600 190-degree fisheyes), and the nuScenes rig (six 1600x900) as the
reference, each in the calibrated geometry at infinity. Their images are the far scene's, JPEG q95. Per
rig, on one thread, the library's decode + stitch + JPEG q95 encode and the independent floor of
``benchlib.StitchFloor`` (OpenCV alone with prebuilt maps) are timed interleaved; medians (steady state)
and the ratio "x floor". "ns/sample" is the stitch time over the table's samples: a lens model only
changes how the table is built, so it should match the pinhole tables'.

    .venv/bin/python bench/bench_stitch_rigs.py [--quick]
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys

import cv2
import numba
from bench_stitch import our_frame
from benchlib import StitchFloor, load_average, timed

from stitcher.stitching.geometry import CalibratedGeometry
from stitcher.stitching.lut import build_lookup_table
from stitcher.synth.far_scene import far_scene
from stitcher.synth.rig import nuscenes_rig
from stitcher.synth.rigs import fisheye_pair, ring7

RIGS = {"nuScenes 6 (ref)": lambda: nuscenes_rig(), "ring7 portrait": lambda: ring7(4.0),
        "fisheye 2x190": lambda: fisheye_pair(4.0)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer repetitions")
    args = parser.parse_args()
    repeats = 3 if args.quick else 9
    print(load_average("start"))
    cv2.setNumThreads(1)
    numba.set_num_threads(1)
    geometry = CalibratedGeometry(math.inf)
    print(f"calibrated geometry at infinity -> 600x9600, one thread, median of {repeats} (steady); ms per frame")
    rows = [f"{'rig':<18}{'cams':>5}{'build s':>8}{'samples':>9}{'decode':>8}{'stitch':>8}{'encode':>8}"
            f"{'total':>8}{'floor':>8}{'x floor':>8}{'ns/sample':>10}"]
    for name, make in RIGS.items():
        rig = make()
        build_lookup_table(rig, geometry, pano_size=(60, 960))  # compile the numba kernels outside the timing
        table, build_ms = timed(build_lookup_table, rig, geometry)
        images, _ = far_scene(rig)
        jpegs = [cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 95])[1].tobytes() for image in images]
        floor = StitchFloor(table, jpegs)
        our_frame(jpegs, table, "cv2")  # warm-up
        ours, floors = [], []
        for _ in range(repeats):
            ours.append(our_frame(jpegs, table, "cv2"))
            floors.append(floor.frame(jpegs))
        med = {k: statistics.median(t[k] for t in ours) for k in ours[0]}
        floor_total = statistics.median(t["total"] for t in floors)
        rows.append(f"{name:<18}{len(rig):5d}{build_ms / 1e3:8.2f}{table.samples / 1e6:8.2f}M{med['decode']:8.1f}"
                    f"{med['stitch']:8.1f}{med['encode']:8.1f}{med['total']:8.1f}{floor_total:8.1f}"
                    f"{med['total'] / floor_total:8.2f}{med['stitch'] * 1e6 / table.samples:10.2f}")
    print("\n".join(rows))
    print("x floor: steady total / the floor's total (decode + prebuilt-map remap + encode), interleaved, this run")
    print(load_average("end"))
    sys.stdout.flush()


if __name__ == "__main__":
    main()

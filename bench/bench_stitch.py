"""Stitching speed per frame against the independent floor, table build/load cost, RSS, throughput.

Runs on the genuine scene-0061 frame (six 1600x900 JPEGs, real calibration, from tests/data) on one
thread: decode x6, stitch, JPEG q95 encode and total per method and kernel, and in the same process the
independent floor of ``benchlib.StitchFloor`` (6x cv2.imdecode + one cv2.remap per camera segment with
prebuilt maps of the faster OpenCV map type + 1x cv2.imencode q95). Stages are timed interleaved and the
median is reported (steady state), so load from other processes hits both sides alike; "whole" is the
mean total over every frame of the row, the first (cold) one included. Then 1- vs 2-process frames/s of
the full per-frame pipeline, whole (start-up and table load included) and steady.

    .venv/bin/python bench/bench_stitch.py [--quick]
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing
import resource
import statistics
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numba
import numpy as np
from benchlib import StitchFloor, load_average, load_scene_0061, timed

from stitcher.classes import NUSCENES_CAMERAS
from stitcher.formats.codec import decode_image_bytes, encode_panorama
from stitcher.stitching.geometry import CalibratedGeometry, Geometry, PaperGeometry
from stitcher.stitching.lut import KERNELS, LookupTable, build_lookup_table, get_lookup_table, load_table, save_table

GEOMETRIES = (PaperGeometry(), CalibratedGeometry())  # the default of each, as onebev-build uses them


def peak_rss_mb() -> float:
    """This process's peak resident set (VmHWM; ru_maxrss would include a forking parent's)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def decode_all(jpegs: list[bytes]) -> list[np.ndarray]:
    return [decode_image_bytes(data, f"camera {i}") for i, data in enumerate(jpegs)]


def our_frame(jpegs: list[bytes], table: LookupTable, kernel: str) -> dict[str, float]:
    """One frame through the library: decode x6, stitch, encode (ms per stage)."""
    images, decode_ms = timed(decode_all, jpegs)
    pano, stitch_ms = timed(table.stitch, images, kernel)
    _, encode_ms = timed(encode_panorama, pano)
    return {"decode": decode_ms, "stitch": stitch_ms, "encode": encode_ms,
            "total": decode_ms + stitch_ms + encode_ms}


def _worker(args) -> tuple[float, float, float]:
    """(frames/s whole, frames/s steady, peak RSS MB) of one process stitching ``frames`` frames, 1 thread.

    Whole: from the worker's start (imports done) through table load and a cold first frame; steady: the
    frames after that first one.
    """
    geometry, cache_dir, frames = args
    start = time.perf_counter()
    cv2.setNumThreads(1)
    numba.set_num_threads(1)
    rig, jpegs = load_scene_0061()
    table = get_lookup_table(rig, geometry, cache_dir=cache_dir)
    our_frame(jpegs, table, "cv2")
    steady = time.perf_counter()
    for _ in range(frames - 1):
        our_frame(jpegs, table, "cv2")
    end = time.perf_counter()
    return frames / (end - start), (frames - 1) / (end - steady), peak_rss_mb()


def throughput(geometry: Geometry, cache_dir: str, processes: int, frames: int) -> tuple[float, float, float]:
    """(total frames/s whole, total frames/s steady, largest peak RSS MB) of ``processes`` processes at once."""
    context = multiprocessing.get_context("spawn")
    with context.Pool(processes) as pool:
        results = pool.map(_worker, [(geometry, cache_dir, frames)] * processes)
    return sum(r[0] for r in results), sum(r[1] for r in results), max(r[2] for r in results)


def psnr(a: np.ndarray, b: np.ndarray, table: LookupTable) -> float:
    """PSNR in dB over the pixels some camera of ``table`` sees (the others are black, not stitched)."""
    error = (a.astype(np.float64) - b.astype(np.float64)) ** 2
    return float(10 * np.log10(255.0**2 / np.mean(error[table.coverage > 0])))


def quality_rows() -> list[str]:
    """PSNR of each geometry against ideal panoramas over the pixels it sees: synthetic frames, a sky at infinity."""
    from stitcher.synth.far_scene import far_scene
    from stitcher.synth.nuscenes import make_nuscenes
    from stitcher.synth.rig import nuscenes_rig

    variants = [PaperGeometry(), CalibratedGeometry(), CalibratedGeometry(math.inf)]
    rows = [f"{'PSNR dB vs ideal':<28}" + "".join(f"{g.name[:5]} r={g.sphere_radius_m or math.inf:g}".rjust(18)
                                                  for g in variants)]
    size = (400, 225)
    with tempfile.TemporaryDirectory() as out:
        info = make_nuscenes(Path(out) / "root", seed=1, scenes=1, frames_per_scene=2, image_size=size,
                             gt_pano_dir=Path(out) / "gt", synchronous=True)
        records = json.loads((Path(out) / "root" / info["version"] / "sample_data.json").read_text())
        rig = nuscenes_rig(size)
        tables = [build_lookup_table(rig, geometry) for geometry in variants]
        for ideal_path in sorted((Path(out) / "gt").glob("*.png")):
            files = {r["filename"].split("/")[1]: r["filename"] for r in records
                     if r["sample_token"] == ideal_path.stem and r["filename"].startswith("samples/CAM_")}
            images = [cv2.imread(str(Path(out) / "root" / files[ch])) for ch in NUSCENES_CAMERAS]
            ideal = cv2.imread(str(ideal_path))
            rows.append(f"{'synthetic 400x225 ' + ideal_path.stem[:8]:<28}"
                        + "".join(f"{psnr(t.stitch(images), ideal, t):18.2f}" for t in tables))
    rig = nuscenes_rig()
    images, ideal = far_scene(rig)
    tables = [build_lookup_table(rig, geometry) for geometry in variants]
    rows.append(f"{'sky at infinity 1600x900':<28}"
                + "".join(f"{psnr(t.stitch(images), ideal, t):18.2f}" for t in tables))
    rows.append(f"{'seen fraction':<28}" + "".join(f"{t.seen_fraction:18.5f}" for t in tables))
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer repetitions")
    parser.add_argument("--no-quality", action="store_true", help="skip the PSNR comparison")
    args = parser.parse_args()
    repeats, frames = (3, 4) if args.quick else (9, 12)
    print(load_average("start"))
    cv2.setNumThreads(1)
    numba.set_num_threads(1)
    rig, jpegs = load_scene_0061()
    cache_dir = tempfile.mkdtemp(prefix="onebev-bench-")
    print(f"scene-0061, 6 x 1600x900 JPEG -> 600x9600, one thread, median of {repeats} (steady); ms per frame")
    header = (f"{'method':<11}{'kernel':<7}{'decode':>8}{'stitch':>8}{'encode':>8}{'total':>8}{'whole':>8}"
              f"{'floor':>8}{'x floor':>8}")
    rows, builds = [header], []
    for geometry in GEOMETRIES:
        method = geometry.name
        build_lookup_table(rig, geometry, pano_size=(60, 960))  # compile the numba kernels outside the timing
        table, build_ms = timed(build_lookup_table, rig, geometry)
        path = Path(cache_dir) / "t.npz"
        save_table(table, path)
        _, load_ms = timed(load_table, path)
        get_lookup_table(rig, geometry, cache_dir=cache_dir)  # fills the cache for the throughput runs
        builds.append(f"{method:<11}build {build_ms / 1e3:5.2f} s   cache load {load_ms:6.1f} ms   "
                      f"samples {table.samples / 1e6:.2f} M   border pixels {len(table.border_pixels)}")
        floor = StitchFloor(table, jpegs)
        for kernel in KERNELS:
            ours, floors = [our_frame(jpegs, table, kernel)], []  # the first, cold frame counts in "whole" only
            for _ in range(repeats):
                ours.append(our_frame(jpegs, table, kernel))
                floors.append(floor.frame(jpegs))
            med = {k: statistics.median(t[k] for t in ours[1:]) for k in ours[0]}
            whole = statistics.fmean(t["total"] for t in ours)
            floor_total = statistics.median(t["total"] for t in floors)
            rows.append(f"{method:<11}{kernel:<7}{med['decode']:8.1f}{med['stitch']:8.1f}{med['encode']:8.1f}"
                        f"{med['total']:8.1f}{whole:8.1f}{floor_total:8.1f}{med['total'] / floor_total:8.2f}")
        floor_med = {k: statistics.median(t[k] for t in floors) for k in floors[0]}
        rows.append(f"{method:<11}{'floor':<7}{floor_med['decode']:8.1f}{floor_med['stitch']:8.1f}"
                    f"{floor_med['encode']:8.1f}{floor_med['total']:8.1f}{'':>8}  remap maps {floor.map_type}")
    print("\n".join(rows))
    print("x floor: steady total / the floor's total, measured interleaved in this process")
    print("\n".join(builds))
    print(f"peak RSS of this process (both tables built, kept and reloaded): {peak_rss_mb():.0f} MB")
    for geometry in GEOMETRIES:
        one, one_steady, _ = throughput(geometry, cache_dir, 1, frames)
        two, two_steady, rss = throughput(geometry, cache_dir, 2, frames)
        print(f"{geometry.name:<11}throughput frames/s whole / steady: 1 process {one:5.2f} / {one_steady:5.2f}, "
              f"2 processes {two:5.2f} / {two_steady:5.2f} ({two_steady / one_steady:.2f}x steady), "
              f"worker peak RSS {rss:.0f} MB")
    if not args.no_quality:
        print("\n".join(quality_rows()))
    print(load_average("end"))
    sys.stdout.flush()


if __name__ == "__main__":
    main()

"""Stitching speed per frame against the practical floor, table build/load cost, RSS, throughput.

Runs on the genuine scene-0061 frame (six 1600x900 JPEGs, real calibration) on one thread:
decode x6, stitch, JPEG q95 encode and total per method and kernel, and in the same process the
floor = 6x cv2.imdecode + one cv2.remap per camera segment with prebuilt float32 maps (bilinear)
+ 1x cv2.imencode q95. Stages are timed interleaved and the median is reported, so load from other
processes hits both sides alike. Then 1- vs 2-process frames/s of the full per-frame pipeline.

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

from stitcher.camera import Rig
from stitcher.classes import NUSCENES_CAMERAS
from stitcher.codec import decode_image_bytes, encode_panorama
from stitcher.geometry_calibrated import DEFAULT_SPHERE_RADIUS_M
from stitcher.lut import KERNELS, METHODS, LookupTable, build_lookup_table, get_lookup_table, load_table, save_table
from stitcher.remap import SEG_CAMERA, SEG_COL, SEG_HEIGHT, SEG_OFFSET, SEG_ROW, SEG_WIDTH

SCENE = Path(__file__).resolve().parents[1] / "tests" / "data" / "nuscenes-scene-0061"


def load_frame() -> tuple[Rig, list[bytes]]:
    """The real rig and the six encoded JPEGs of scene-0061 (C1..C6)."""
    tables = SCENE / "v1.0-mini"
    channel = {s["token"]: s["channel"] for s in json.loads((tables / "sensor.json").read_text())}
    records = {channel[r["sensor_token"]]: r for r in json.loads((tables / "calibrated_sensor.json").read_text())}
    jpegs = [next((SCENE / "samples" / ch).glob("*.jpg")).read_bytes() for ch in NUSCENES_CAMERAS]
    return Rig.from_nuscenes(records, (1600, 900)), jpegs


def peak_rss_mb() -> float:
    """This process's peak resident set (VmHWM; ru_maxrss would include a forking parent's)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def timed(function, *args):
    """(result, milliseconds) of one call."""
    start = time.perf_counter()
    result = function(*args)
    return result, (time.perf_counter() - start) * 1e3


def decode_all(jpegs: list[bytes]) -> list[np.ndarray]:
    return [decode_image_bytes(data, f"camera {i}") for i, data in enumerate(jpegs)]


def floor_maps(table: LookupTable) -> list[tuple[int, np.ndarray, np.ndarray]]:
    """(camera, float32 map x, map y) of every segment: the floor's prebuilt remap inputs."""
    maps = []
    for seg in table.segments:
        span = slice(seg[SEG_OFFSET], seg[SEG_OFFSET] + seg[SEG_HEIGHT] * seg[SEG_WIDTH])
        shape = (int(seg[SEG_HEIGHT]), int(seg[SEG_WIDTH]))
        mx, my = cv2.convertMaps(table.map1[span].reshape(*shape, 2), table.map2[span].reshape(shape),
                                 cv2.CV_32FC1)
        maps.append((int(seg[SEG_CAMERA]), mx, my))
    return maps


def floor_frame(jpegs: list[bytes], maps, table: LookupTable) -> dict[str, float]:
    """One frame at the practical floor: decode, bare remaps into a panorama, encode (ms per stage)."""
    images, decode_ms = timed(lambda: [cv2.imdecode(np.frombuffer(d, np.uint8), cv2.IMREAD_COLOR) for d in jpegs])
    start = time.perf_counter()
    pano = np.zeros(table.pano_size + (3,), dtype=np.uint8)
    for (cam, mx, my), seg in zip(maps, table.segments):
        rows = slice(seg[SEG_ROW], seg[SEG_ROW] + seg[SEG_HEIGHT])
        cols = slice(seg[SEG_COL], seg[SEG_COL] + seg[SEG_WIDTH])
        pano[rows, cols] = cv2.remap(images[cam], mx, my, cv2.INTER_LINEAR)
    remap_ms = (time.perf_counter() - start) * 1e3
    _, encode_ms = timed(cv2.imencode, ".jpg", pano, [cv2.IMWRITE_JPEG_QUALITY, 95])
    return {"decode": decode_ms, "stitch": remap_ms, "encode": encode_ms,
            "total": decode_ms + remap_ms + encode_ms}


def our_frame(jpegs: list[bytes], table: LookupTable, kernel: str) -> dict[str, float]:
    """One frame through the library: decode x6, stitch, encode (ms per stage)."""
    images, decode_ms = timed(decode_all, jpegs)
    pano, stitch_ms = timed(table.stitch, images, kernel)
    _, encode_ms = timed(encode_panorama, pano)
    return {"decode": decode_ms, "stitch": stitch_ms, "encode": encode_ms,
            "total": decode_ms + stitch_ms + encode_ms}


def _worker(args) -> tuple[float, float]:
    """(frames/s, peak RSS MB) of one process stitching ``frames`` frames from a cached table, 1 thread."""
    method, cache_dir, frames = args
    cv2.setNumThreads(1)
    numba.set_num_threads(1)
    rig, jpegs = load_frame()
    table = get_lookup_table(rig, method, cache_dir=cache_dir)
    our_frame(jpegs, table, "cv2")  # warm-up
    start = time.perf_counter()
    for _ in range(frames):
        our_frame(jpegs, table, "cv2")
    rate = frames / (time.perf_counter() - start)
    return rate, peak_rss_mb()


def throughput(method: str, cache_dir: str, processes: int, frames: int) -> tuple[float, float]:
    """(total frames/s, largest peak RSS MB) of ``processes`` processes working at once."""
    context = multiprocessing.get_context("spawn")
    with context.Pool(processes) as pool:
        results = pool.map(_worker, [(method, cache_dir, frames)] * processes)
    return sum(r for r, _ in results), max(m for _, m in results)


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    return float(10 * np.log10(255.0**2 / np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2)))


def checkerboard_sky(directions: np.ndarray) -> np.ndarray:
    """BGR texture at infinity: smooth 12-degree checks in azimuth/elevation (..., 3) -> uint8."""
    azimuth = np.arctan2(directions[..., 1], directions[..., 0])
    elevation = np.arcsin(np.clip(directions[..., 2], -1, 1))
    check = np.sin(azimuth * 30) * np.sin(elevation * 30)
    colours = np.stack([128 + 90 * check, 128 + 60 * np.cos(azimuth * 7), 128 + 60 * np.sin(elevation * 11)], -1)
    return np.clip(np.rint(colours), 0, 255).astype(np.uint8)


def quality_rows() -> list[str]:
    """PSNR of each geometry against ideal panoramas: synthetic frames and a sky at infinity."""
    from stitcher.geometry_calibrated import front_yaw, pixel_rays
    from stitcher.panorama import panorama_to_ego, ray_directions
    from stitcher.synth import make_nuscenes
    from stitcher.synth.rig import nuscenes_rig

    variants = [("paper", math.inf), ("calibrated", DEFAULT_SPHERE_RADIUS_M), ("calibrated", math.inf)]
    rows = [f"{'PSNR dB vs ideal':<28}" + "".join(f"{m[:5]} r={r:g}".rjust(18) for m, r in variants)]
    size = (400, 225)
    with tempfile.TemporaryDirectory() as out:
        info = make_nuscenes(Path(out) / "root", seed=1, scenes=1, frames_per_scene=2, image_size=size,
                             gt_pano_dir=Path(out) / "gt", synchronous=True)
        records = json.loads((Path(out) / "root" / info["version"] / "sample_data.json").read_text())
        rig = nuscenes_rig(size)
        tables = [build_lookup_table(rig, m, sphere_radius_m=r) for m, r in variants]
        for ideal_path in sorted((Path(out) / "gt").glob("*.png")):
            files = {r["filename"].split("/")[1]: r["filename"] for r in records
                     if r["sample_token"] == ideal_path.stem and r["filename"].startswith("samples/CAM_")}
            images = [cv2.imread(str(Path(out) / "root" / files[ch])) for ch in NUSCENES_CAMERAS]
            ideal = cv2.imread(str(ideal_path))
            rows.append(f"{'synthetic 400x225 ' + ideal_path.stem[:8]:<28}"
                        + "".join(f"{psnr(t.stitch(images), ideal):18.2f}" for t in tables))
    rig = nuscenes_rig()
    images = [checkerboard_sky(pixel_rays(cam)) for cam in rig]
    ideal = checkerboard_sky(ray_directions() @ panorama_to_ego(front_yaw(rig)).T)
    tables = [build_lookup_table(rig, m, sphere_radius_m=r) for m, r in variants]
    rows.append(f"{'sky at infinity 1600x900':<28}" + "".join(f"{psnr(t.stitch(images), ideal):18.2f}" for t in tables))
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer repetitions")
    parser.add_argument("--no-quality", action="store_true", help="skip the PSNR comparison")
    args = parser.parse_args()
    repeats, frames = (3, 4) if args.quick else (9, 12)
    cv2.setNumThreads(1)
    numba.set_num_threads(1)
    rig, jpegs = load_frame()
    cache_dir = tempfile.mkdtemp(prefix="onebev-bench-")
    print(f"scene-0061, 6 x 1600x900 JPEG -> 600x9600, one thread, median of {repeats}; ms per frame")
    header = f"{'method':<11}{'kernel':<7}{'decode':>8}{'stitch':>8}{'encode':>8}{'total':>8}{'floor':>8}{'ratio':>7}"
    rows, builds = [header], []
    for method in METHODS:
        build_lookup_table(rig, method, pano_size=(60, 960))  # compile the numba kernels outside the timing
        table, build_ms = timed(build_lookup_table, rig, method)
        path = Path(cache_dir) / "t.npz"
        save_table(table, path)
        _, load_ms = timed(load_table, path)
        get_lookup_table(rig, method, cache_dir=cache_dir)  # fills the cache for the throughput runs
        builds.append(f"{method:<11}build {build_ms / 1e3:5.2f} s   cache load {load_ms:6.1f} ms   "
                      f"samples {table.samples / 1e6:.2f} M   border pixels {len(table.border_pixels)}")
        maps = floor_maps(table)
        for kernel in KERNELS:
            our_frame(jpegs, table, kernel)  # warm-up
            ours, floor = [], []
            for _ in range(repeats):
                ours.append(our_frame(jpegs, table, kernel))
                floor.append(floor_frame(jpegs, maps, table))
            med = {k: statistics.median(t[k] for t in ours) for k in ours[0]}
            floor_total = statistics.median(t["total"] for t in floor)
            rows.append(f"{method:<11}{kernel:<7}{med['decode']:8.1f}{med['stitch']:8.1f}{med['encode']:8.1f}"
                        f"{med['total']:8.1f}{floor_total:8.1f}{med['total'] / floor_total:7.2f}")
        floor_med = {k: statistics.median(t[k] for t in floor) for k in floor[0]}
        rows.append(f"{method:<11}{'floor':<7}{floor_med['decode']:8.1f}{floor_med['stitch']:8.1f}"
                    f"{floor_med['encode']:8.1f}{floor_med['total']:8.1f}")
    print("\n".join(rows))
    print("\n".join(builds))
    print(f"peak RSS of this process (both tables built, kept and reloaded): {peak_rss_mb():.0f} MB")
    for method in METHODS:
        (one, _), (two, rss) = throughput(method, cache_dir, 1, frames), throughput(method, cache_dir, 2, frames)
        print(f"{method:<11}throughput: 1 process {one:5.2f} frames/s, 2 processes {two:5.2f} frames/s "
              f"({two / one:.2f}x), worker peak RSS {rss:.0f} MB")
    if not args.no_quality:
        print("\n".join(quality_rows()))
    sys.stdout.flush()


if __name__ == "__main__":
    main()

"""Whole-build speed of ``stitcher.build`` on synthetic 1600x900 nuScenes frames, against two floors.

Two references, measured here on one thread on the same frames: the library's own stitch (decode six
camera JPEGs, ``table.stitch``, encode: what a frame costs before labels, shards and process overheads;
column "x own stitch") and the independent floor of ``benchlib.StitchFloor`` (6x cv2.imdecode, one
cv2.remap per camera segment with prebuilt maps of the faster OpenCV map type, one cv2.imencode q95:
what a frame cannot avoid whatever the stitcher; column "x floor"). Per-frame cost is CPU time per frame
of a one-worker build on one thread (what each worker of a pool pays), so it compares with the floors
even when other jobs share the machine. "whole" covers the whole build (planning, worker start-up, numba
cache and map loading, manifest), "steady" the span between the first and the last finished frame, what
a long build runs at. The lookup-table cache is warmed first: a real build meets a few distinct rigs over
tens of thousands of frames.

    .venv/bin/python bench/bench_build.py [--quick]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import cv2
import numba
from benchlib import StitchFloor, load_average

from stitcher.build import BuildOptions, prepare_build, run_build
from stitcher.codec import decode_image, encode_panorama
from stitcher.lut import get_lookup_table
from stitcher.sources.base import DataSource
from stitcher.sources.nuscenes import NuScenesSource
from stitcher.synth import make_nuscenes

TARGET_FPS = 12.0
TARGET_RATIO = 1.5


@contextmanager
def one_thread() -> Iterator[None]:
    """Run cv2 and numba on one thread, as each build worker does."""
    threads = cv2.getNumThreads(), numba.get_num_threads()
    cv2.setNumThreads(1)
    numba.set_num_threads(1)
    try:
        yield
    finally:
        cv2.setNumThreads(threads[0])
        numba.set_num_threads(threads[1])


def stitch_floors(source: DataSource, cache_dir: Path, repeats: int) -> dict[str, float]:
    """Per frame on one thread: wall and CPU ms of the library's own stitch, CPU ms of the independent floor.

    The table is built (or loaded) first, so the cache is warm for the builds that follow.
    """
    frames = [f for split in source.plan(source.default_splits()).values() for f in split][:repeats]
    table = get_lookup_table(frames[0].rig, "paper", cache_dir=cache_dir)
    with one_thread():
        wall, cpu = time.perf_counter(), time.process_time()
        for frame in frames:
            encode_panorama(table.stitch([decode_image(p) for p in frame.image_paths]), "jpeg", 95)
        wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
        encoded = [[Path(p).read_bytes() for p in frame.image_paths] for frame in frames]
        floor = StitchFloor(table, encoded[0])
        floor_cpu = floor.cpu_ms(encoded)
    return {"own_wall": wall / len(frames) * 1000.0, "own_cpu": cpu / len(frames) * 1000.0, "floor_cpu": floor_cpu,
            "floor_maps": floor.map_type}


def timed_build(source: DataSource, out: Path, cache_dir: Path, workers: int, shard_size: int = 4) -> dict[str, float]:
    """One whole build: frames, wall s, frames/s (whole and steady), this process's CPU ms/frame (whole, steady)."""
    stamps: list[tuple[float, float]] = []
    wall, cpu = time.perf_counter(), time.process_time()
    options = BuildOptions(workers=workers, shard_size=shard_size, cache_dir=cache_dir)
    summary = run_build(prepare_build(source, out, options=options),
                        progress=lambda built, skipped: stamps.append((time.perf_counter(), time.process_time())))
    wall, cpu, frames = time.perf_counter() - wall, time.process_time() - cpu, summary.built_frames
    (wall_first, cpu_first), (wall_last, cpu_last) = stamps[0], stamps[-1]
    return {"frames": frames, "wall": wall, "fps": frames / wall, "steady_fps": (frames - 1) / (wall_last - wall_first),
            "cpu_ms": cpu / frames * 1000.0, "steady_cpu_ms": (cpu_last - cpu_first) / (frames - 1) * 1000.0}


BUILD_HEADER = ("run (cv2/numba on 1 thread)", "frames", "wall s", "frames/s whole", "frames/s steady",
                "CPU ms/frame whole", "CPU ms/frame steady", "x own stitch", "x floor")


def build_rows(source: DataSource, tmp: Path) -> list[tuple[str, ...]]:
    """Both floors, a one-worker and a two-worker build of ``source``, as rows under BUILD_HEADER.

    "x own stitch" and "x floor" divide the steady CPU ms per frame by the own stitch's and the floor's.
    """
    cache = tmp / "lut-cache"
    ref = stitch_floors(source, cache, repeats=8)
    own, floor = ref["own_cpu"], ref["floor_cpu"]
    rows = [("own stitch (decode, table.stitch, encode)", "-", "-", "-", f"{1000.0 / ref['own_wall']:.1f}", "-",
             f"{own:.0f}", "1.00", f"{own / floor:.2f}"),
            (f"floor (cv2 only, maps {ref['floor_maps']})", "-", "-", "-", "-", "-", f"{floor:.0f}", "-", "1.00")]
    with one_thread():
        single = timed_build(source, tmp / "out-1", cache, workers=1)
    pool = timed_build(source, tmp / "out-2", cache, workers=2)
    rows.append(("build, 1 worker", str(single["frames"]), f"{single['wall']:.2f}", f"{single['fps']:.1f}",
                 f"{single['steady_fps']:.1f}", f"{single['cpu_ms']:.0f}", f"{single['steady_cpu_ms']:.0f}",
                 f"{single['steady_cpu_ms'] / own:.2f}", f"{single['steady_cpu_ms'] / floor:.2f}"))
    rows.append(("build, 2 workers", str(pool["frames"]), f"{pool['wall']:.2f}", f"{pool['fps']:.1f}",
                 f"{pool['steady_fps']:.1f}", "-", "-", "-", "-"))
    return rows


def print_table(header: tuple[str, ...], rows: list[tuple[str, ...]]) -> None:
    """Columns padded to their widest cell, the first left-aligned."""
    widths = [max(len(r[i]) for r in (header, *rows)) for i in range(len(header))]
    for row in (header, *rows):
        print("  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(row, widths))))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="2 scenes x 4 frames instead of 3 x 8")
    args = parser.parse_args()
    scenes, per_scene = (2, 4) if args.quick else (3, 8)
    print(load_average("start"))
    with tempfile.TemporaryDirectory(prefix="bench-build-") as tmp:
        root = Path(tmp) / "root"
        make_nuscenes(root, version="v1.0-mini", scenes=scenes, frames_per_scene=per_scene, image_size=(1600, 900))
        rows = build_rows(NuScenesSource(root, "v1.0-mini"), Path(tmp))
    print_table(BUILD_HEADER, rows)
    print(f"targets: >= {TARGET_FPS:.0f} frames/s with 2 workers, per-frame cost <= {TARGET_RATIO}x the own stitch")
    print(load_average("end"))


if __name__ == "__main__":
    main()

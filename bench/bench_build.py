"""Whole-build speed of ``stitcher.build`` on synthetic 1600x900 nuScenes frames, against the stitch floor.

The floor is what a frame cannot avoid: decode six camera JPEGs, remap+blend into the 600x9600
panorama, encode it (measured here, on one thread, on the same frames). A build adds labels, shard
writing, planning, progress and process overheads on top. Per-frame cost is CPU time per frame
of a one-worker build on one thread (what each worker of a pool pays), so it compares with the
floor even when other jobs share the machine. "whole" covers the whole build (planning, worker
start-up, numba cache and map loading, manifest), "steady" the span between the first and the
last finished frame, what a long build runs at. The lookup-table cache is warmed first: a real build meets a few
distinct rigs over tens of thousands of frames.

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


def stitch_floor(source: DataSource, cache_dir: Path, repeats: int) -> tuple[float, float]:
    """(wall ms, CPU ms) per frame of decode x6 + stitch + encode on one thread.

    The table is built (or loaded) first, so the cache is warm for the builds that follow.
    """
    frames = [f for split in source.plan(source.default_splits()).values() for f in split][:repeats]
    table = get_lookup_table(frames[0].rig, "paper", cache_dir=cache_dir)
    with one_thread():
        wall, cpu = time.perf_counter(), time.process_time()
        for frame in frames:
            encode_panorama(table.stitch([decode_image(p) for p in frame.image_paths]), "jpeg", 95)
        wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    return wall / len(frames) * 1000.0, cpu / len(frames) * 1000.0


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
                "CPU ms/frame whole", "CPU ms/frame steady", "x floor")


def build_rows(source: DataSource, tmp: Path) -> list[tuple[str, ...]]:
    """The floor, a one-worker and a two-worker build of ``source``, as rows under BUILD_HEADER."""
    cache = tmp / "lut-cache"
    floor_wall, floor_cpu = stitch_floor(source, cache, repeats=8)
    rows = [("stitch floor", "-", "-", "-", f"{1000.0 / floor_wall:.1f}", "-", f"{floor_cpu:.0f}", "1.00")]
    with one_thread():
        single = timed_build(source, tmp / "out-1", cache, workers=1)
    pool = timed_build(source, tmp / "out-2", cache, workers=2)
    rows.append(("build, 1 worker", str(single["frames"]), f"{single['wall']:.2f}", f"{single['fps']:.1f}",
                 f"{single['steady_fps']:.1f}", f"{single['cpu_ms']:.0f}", f"{single['steady_cpu_ms']:.0f}",
                 f"{single['steady_cpu_ms'] / floor_cpu:.2f}"))
    rows.append(("build, 2 workers", str(pool["frames"]), f"{pool['wall']:.2f}", f"{pool['fps']:.1f}",
                 f"{pool['steady_fps']:.1f}", "-", "-", "-"))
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
    with tempfile.TemporaryDirectory(prefix="bench-build-") as tmp:
        root = Path(tmp) / "root"
        make_nuscenes(root, version="v1.0-mini", scenes=scenes, frames_per_scene=per_scene, image_size=(1600, 900))
        rows = build_rows(NuScenesSource(root, "v1.0-mini"), Path(tmp))
    print_table(BUILD_HEADER, rows)
    print(f"targets: >= {TARGET_FPS:.0f} frames/s with 2 workers, per-frame cost <= {TARGET_RATIO}x the stitch floor")


if __name__ == "__main__":
    main()

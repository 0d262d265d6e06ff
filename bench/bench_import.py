"""Import speed of ``onebev-import dataset`` on release-shaped folders, against reading the files.

The import keeps the release's JPEG bytes (header check only) and casts its h5 labels, so its floor
is reading the two files of a frame; a check by full decoding is shown for contrast. Files are read
once before timing (a warm page cache, as a second pass over a local copy sees). Panoramas are
1.2 MB like the real ones; labels are gzip-9 int64 (NuScenes-360, 6 classes) or int32 (DeepAccident-360,
17 classes) h5 files, as the authors' tools write them.

Columns: "ms/frame" is wall time per frame of that step alone on one thread; "x read" divides a
row's ms/frame by the "read files" row of the same dataset. Import rows are whole runs of the
pipeline: 1 worker in-process, shard size 256, "whole" from plan to manifest, "steady" between the
first and the last finished frame (what a long import runs at); 2 workers, shard size 128 (so that
both work), steady, ms/frame being wall time over all frames.

    .venv/bin/python bench/bench_import.py [--quick]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
from bench_build import one_thread, print_table, timed_build

from stitcher.sources.release import ReleaseSource
from stitcher.synth.release import make_release, release_panorama

TARGET_FPS = 200.0
SHARD_SIZE = 256
HEADER = ("dataset", "step or run (1 thread)", "frames", "ms/frame", "frames/s", "x read")


def per_frame_ms(frames: list, step: Callable) -> float:
    start = time.perf_counter()
    for frame in frames:
        step(frame)
    return (time.perf_counter() - start) / len(frames) * 1000.0


def read_files(frame) -> None:
    for path in frame.label_key:
        with open(path, "rb") as handle:
            handle.read()


def decode_check(frame) -> None:
    with open(frame.label_key.panorama, "rb") as handle:
        cv2.imdecode(np.frombuffer(handle.read(), np.uint8), cv2.IMREAD_COLOR)


def dataset_rows(dataset: str, frames: int, panoramas: list[bytes], tmp: Path) -> list[tuple[str, ...]]:
    root = tmp / dataset
    make_release(root, dataset, {"train": frames}, panoramas=panoramas)
    source = ReleaseSource(root, dataset)
    planned = source.plan(("train",))["train"]
    rows = []
    with one_thread():
        per_frame_ms(planned, read_files)  # warm the page cache
        floor = per_frame_ms(planned, read_files)
        steps = [("read files", floor), ("panorama: read + header check", per_frame_ms(planned, source.panorama)),
                 ("labels: read + check + uint8", per_frame_ms(planned, source.labels)),
                 ("panorama: full decode (not done)", per_frame_ms(planned[:16], decode_check))]
        rows += [(dataset, name, str(len(planned) if "decode" not in name else 16), f"{ms:.2f}", f"{1000 / ms:.0f}",
                  f"{ms / floor:.1f}") for name, ms in steps]
        single = timed_build(source, tmp / f"{dataset}-1", tmp / "cache", workers=1, shard_size=SHARD_SIZE)
    pool = timed_build(source, tmp / f"{dataset}-2", tmp / "cache", workers=2, shard_size=SHARD_SIZE // 2)
    for label, fps, frames in (("import, 1 worker, whole", single["fps"], single["frames"]),
                               ("import, 1 worker, steady", single["steady_fps"], single["frames"]),
                               ("import, 2 workers, steady", pool["steady_fps"], pool["frames"])):
        rows.append((dataset, label, str(frames), f"{1000 / fps:.2f}", f"{fps:.0f}", f"{1000 / fps / floor:.1f}"))
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="128 frames per dataset instead of 768")
    args = parser.parse_args()
    frames = 128 if args.quick else 768
    print(f"load average at start: {os.getloadavg()[0]:.2f} (1 min), {os.cpu_count()} cores")
    rng = np.random.default_rng(0)
    panoramas = [release_panorama(rng) for _ in range(4)]
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench-import-") as tmp:
        for dataset in ("nuscenes-360", "deepaccident-360"):
            rows += dataset_rows(dataset, frames, panoramas, Path(tmp))
    print(f"panorama JPEG: {np.mean([len(p) for p in panoramas]) / 1e6:.2f} MB")
    print_table(HEADER, rows)
    print(f"target: >= {TARGET_FPS:.0f} frames/s per worker (import, steady)")
    print(f"load average at end: {os.getloadavg()[0]:.2f} (1 min)")


if __name__ == "__main__":
    main()

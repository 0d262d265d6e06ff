"""Import speed of ``onebev-import dataset`` on release-shaped folders, against reading the files.

The import keeps the release's JPEG bytes (header check only) and casts its h5 labels, so its floor
is reading the two files of a frame; a check by full decoding is shown for contrast. The step rows
take a frame apart: panorama check, labels (inflated by ``stitcher.formats.h5deflate`` with zlib-ng, or zlib
where it is missing: the row names which), and the shard write (HDF5 append with gzip-1 labels, then
the commit: the sha256 of the whole file, computed while the fsync waits for the disk; per frame). The
sha256 of that shard file alone is shown below it, and added to the read floor as "best any import can
do here": work that no import writing the manifest of docs/shards.md can skip, so it bounds what
one worker reaches on this CPU (one without SHA instructions hashes at ~180 MB/s). Files are read once
before timing (a warm page cache, as a second pass over a local copy sees). Panoramas are 1.2 MB like
the real ones; labels are gzip-9 int64 (NuScenes-360, 6 classes) or int32 (DeepAccident-360, 17
classes) h5 files, as the authors' tools write them.

Columns: "ms/frame" is wall time per frame of that step alone on one thread; "frames/s per worker" is
1000 / ms/frame for one worker (for 2 workers: all frames over the wall time, halved); "x read" divides
a row's ms/frame by the "read files" row of the same dataset; "x h5py" divides a run's frames/s per
worker by the baseline run "import, 1 worker, steady, h5py labels" of the same dataset, measured just
before it in this process: the same pipeline with the labels read by h5py's own filter pipeline instead
of ``stitcher.formats.h5deflate`` (as before that module). Import rows are whole runs of the pipeline: 1 worker
in-process, shard size 256, "whole" from plan to manifest, "steady" between the first and the last
finished frame (what a long import runs at, less the last shard's commit: with --quick's single shard,
no commit at all); 2 workers, shard size 128 (so that both work), steady.
"CPU ms/frame" is this process's CPU time per frame of a steady 1-worker run (in-process, one thread):
what other jobs on a shared machine inflate less than wall time; 1000 / it is about the frames/s one
worker reaches on a core of its own. "load" is the 1-minute load average when the row was measured
(compare rows measured at a similar load).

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
import h5py
import numpy as np
from bench_build import one_thread, print_table, timed_build
from benchlib import load_average

from stitcher.formats.h5deflate import INFLATER
from stitcher.formats.shards import ShardWriter, file_sha256
from stitcher.sources.release import LABEL_DATASET, ReleaseSource, binary_labels
from stitcher.synth.release import make_release, release_panorama

TARGET_FPS = 200.0
SHARD_SIZE = 256
HEADER = ("dataset", "step or run", "frames", "ms/frame", "frames/s per worker", "x read", "x h5py", "CPU ms/frame",
          "load")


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


def shard_ms(source: ReleaseSource, frames: list, path: Path) -> float:
    """Wall ms per frame of writing ``frames`` (read beforehand) to one shard and committing it."""
    inputs = [(source.panorama(frame), source.labels(frame)) for frame in frames]
    start = time.perf_counter()
    with ShardWriter(path, dataset=source.dataset, split="train", classes=list(source.classes)) as writer:
        for frame, (pano, bev) in zip(frames, inputs):
            writer.append(pano=pano, bev=bev, frame_id=frame.frame_id, scene=frame.scene, timestamp=frame.timestamp)
        writer.commit()
    return (time.perf_counter() - start) / len(frames) * 1000.0


def sha256_ms(path: Path, frames: int) -> float:
    """Wall ms per frame of hashing the committed shard ``path``: what the manifest's checksum costs."""
    start = time.perf_counter()
    file_sha256(path)
    return (time.perf_counter() - start) / frames * 1000.0


class H5pyLabels(ReleaseSource):
    """The baseline: the same release with its labels read by h5py's own filter pipeline, then checked and
    cast as the import does."""

    def labels(self, frame) -> np.ndarray:
        path = frame.label_key.labels
        with h5py.File(path, "r", locking=False) as file:
            return binary_labels(file[LABEL_DATASET][()], frame.frame_id, path)


def load() -> str:
    return f"{os.getloadavg()[0]:.2f}"


def dataset_rows(dataset: str, frames: int, panoramas: list[bytes], tmp: Path) -> list[tuple[str, ...]]:
    root = tmp / dataset
    make_release(root, dataset, {"train": frames}, panoramas=panoramas)
    source, baseline = ReleaseSource(root, dataset), H5pyLabels(root, dataset)
    planned = source.plan(("train",))["train"]
    rows = []

    def row(name: str, frames: int, ms: float, workers: int = 1, base_fps: float | None = None,
            cpu_ms: float | None = None) -> None:
        fps = 1000 / ms / workers
        rows.append((dataset, name, str(frames), f"{ms:.2f}", f"{fps:.0f}", f"{ms / floor:.1f}",
                     f"{fps / base_fps:.2f}" if base_fps else "", f"{cpu_ms:.2f}" if cpu_ms else "", load()))

    with one_thread():
        per_frame_ms(planned, read_files)  # warm the page cache
        floor = per_frame_ms(planned, read_files)
        row("read files", len(planned), floor)
        row("panorama: read + header check", len(planned), per_frame_ms(planned, source.panorama))
        row(f"labels: read + check + uint8 ({INFLATER})", len(planned), per_frame_ms(planned, source.labels))
        row("labels: read + check + uint8 (h5py)", len(planned), per_frame_ms(planned, baseline.labels))
        row("panorama: full decode (not done)", 16, per_frame_ms(planned[:16], decode_check))
        shard = tmp / f"{dataset}.h5"
        row("shard: append + commit (sha256 during fsync)", len(planned), shard_ms(source, planned, shard))
        sha256 = sha256_ms(shard, len(planned))
        row("  of which sha256 of the shard file", len(planned), sha256)
        row("best any import can do here: read + sha256", len(planned), floor + sha256)
        base = timed_build(baseline, tmp / f"{dataset}-0", tmp / "cache", workers=1, shard_size=SHARD_SIZE)
        row("import, 1 worker, steady, h5py labels", base["frames"], 1000 / base["steady_fps"],
            base_fps=base["steady_fps"], cpu_ms=base["steady_cpu_ms"])
        single = timed_build(source, tmp / f"{dataset}-1", tmp / "cache", workers=1, shard_size=SHARD_SIZE)
        row("import, 1 worker, whole", single["frames"], 1000 / single["fps"], base_fps=base["steady_fps"])
        row("import, 1 worker, steady", single["frames"], 1000 / single["steady_fps"], base_fps=base["steady_fps"],
            cpu_ms=single["steady_cpu_ms"])
    pool = timed_build(source, tmp / f"{dataset}-2", tmp / "cache", workers=2, shard_size=SHARD_SIZE // 2)
    row("import, 2 workers, steady", pool["frames"], 1000 / pool["steady_fps"], workers=2,
        base_fps=base["steady_fps"])
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="128 frames per dataset instead of 768")
    args = parser.parse_args()
    frames = 128 if args.quick else 768
    print(f"{load_average('start')} (1, 5, 15 min), {os.cpu_count()} cores")
    rng = np.random.default_rng(0)
    panoramas = [release_panorama(rng) for _ in range(4)]
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench-import-") as tmp:
        for dataset in ("nuscenes-360", "deepaccident-360"):
            rows += dataset_rows(dataset, frames, panoramas, Path(tmp))
    print(f"panorama JPEG: {np.mean([len(p) for p in panoramas]) / 1e6:.2f} MB")
    print_table(HEADER, rows)
    print(f"target: >= {TARGET_FPS:.0f} frames/s per worker (import, 1 worker, whole); the manifest's sha256 of every "
          "shard is work no import can skip, so the 'best any import' row bounds what this CPU allows")
    print(load_average("end"))


if __name__ == "__main__":
    main()

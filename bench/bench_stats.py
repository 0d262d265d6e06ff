"""Throughput of ``onebev-stats`` on a shard set: frames per second on one core.

Target (issue 6): >= 2,000 frames/s for (6, 200, 200) labels, i.e. nuScenes-360's 34,149 frames in under
20 s. The shard set (>= 5,000 frames, in ``bench-out/``) is written once with the real shard writer and
reused; its labels are road-like bands and lines (compressible like real maps, unlike noise) and its
panoramas a few dummy bytes, since statistics never read them. Besides the full command path the table
splits the time into reading the ``bev`` chunks and counting their pixels; without ``--quick`` it also
compares HDF5 filters for the ``bev`` dataset (reading, i.e. decompressing, is where the time goes).

Run: ``.venv/bin/python bench/bench_stats.py [--quick] [--frames N]``.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import h5py
import numpy as np
from benchlib import load_average

from stitcher.classes import NUSCENES_CLASSES
from stitcher.formats.shards import (ShardReader, ShardWriter, make_manifest, read_manifest, shard_relpath,
                                     write_manifest)
from stitcher.reports.stats import class_pixels, shard_set_stats

DATASET = "nuscenes-360"
SHARD_FRAMES = 500
DISTINCT_FRAMES = 32  # label contents cycle; each frame is still its own compressed chunk
TARGET_FPS = 2000


def road_like_labels(rng: np.random.Generator) -> np.ndarray:
    """(6, 200, 200) uint8: random straight roads, crossings, walkways and thin dividers."""
    i, j = np.mgrid[0:200, 0:200].astype(np.float32)
    bev = np.zeros((len(NUSCENES_CLASSES), 200, 200), dtype=np.uint8)
    for _ in range(int(rng.integers(1, 4))):
        angle, offset = rng.uniform(0, np.pi), rng.uniform(-60, 60)
        across = (i - 100) * np.cos(angle) + (j - 100) * np.sin(angle) - offset
        along = -(i - 100) * np.sin(angle) + (j - 100) * np.cos(angle)
        half = rng.uniform(8, 20)
        bev[0] |= np.abs(across) < half  # drivable_area
        bev[2] |= (np.abs(across) >= half) & (np.abs(across) < half + 4)  # walkway
        bev[5] |= np.abs(across) < 0.7  # divider
        bev[1] |= (np.abs(across) < half) & (np.abs(along - rng.uniform(-80, 80)) < 3)  # ped_crossing
        bev[3] |= (np.abs(across) < half) & (np.abs(along - rng.uniform(-80, 80)) < 0.5)  # stop_line
    if rng.random() < 0.3:
        bev[4] = (np.abs(i - rng.uniform(0, 200)) < 20) & (np.abs(j - rng.uniform(0, 200)) < 15)
    return bev


def write_bench_set(out_dir: Path, frames: int) -> None:
    """A shard set of ``frames`` val frames, unless ``out_dir`` already holds one of that size."""
    try:
        if read_manifest(out_dir)["splits"]["val"]["frames"] == frames:
            return
    except Exception:  # anything but a matching set is rebuilt
        pass
    rng = np.random.default_rng(0)
    labels = [road_like_labels(rng) for _ in range(DISTINCT_FRAMES)]
    shards = []
    for index, start in enumerate(range(0, frames, SHARD_FRAMES)):
        rel = shard_relpath("val", index)
        count = min(SHARD_FRAMES, frames - start)
        with ShardWriter(out_dir / rel, dataset=DATASET, split="val", classes=NUSCENES_CLASSES) as writer:
            for k in range(start, start + count):
                writer.append(pano=b"\xff\xd8dummy\xff\xd9", bev=labels[k % DISTINCT_FRAMES],
                              frame_id=f"frame-{k:06d}", scene=f"scene-{k // 40:04d}", timestamp=k)
            digest = writer.commit()
        shards.append({"file": rel, "frames": count, "sha256": digest})
    manifest = make_manifest(
        dataset=DATASET, classes=NUSCENES_CLASSES, skipped=[], source={"bench": "bench_stats.py"},
        panorama={"height": 600, "width": 9600, "codec": "jpeg", "quality": 95, "geometry": "paper"},
        bev={"size": [200, 200], "resolution_m": 0.5, "range_m": [-50, 50, -50, 50]},
        splits={"val": {"frames": frames, "scenes": (frames + 39) // 40, "shards": shards}})
    write_manifest(out_dir, manifest)


def best_of(repeats: int, run) -> tuple[float, float, float]:
    """(wall, CPU) seconds of the fastest of ``repeats`` runs (steady), and the mean wall of all (whole run).

    The CPU time of this single-threaded process is its one-core cost even when other jobs share the cores;
    wall time is what a user waits."""
    times = []
    for _ in range(repeats):
        wall, cpu = time.perf_counter(), time.process_time()
        run()
        times.append((time.perf_counter() - wall, time.process_time() - cpu))
    return (*min(times), sum(wall for wall, _ in times) / len(times))


# HDF5 filters to compare for the bev dataset (the shard format uses BEV_COMPRESSION, gzip level 1).
FILTERS = {"gzip 1": {"compression": "gzip", "compression_opts": 1}, "gzip 4": {"compression": "gzip",
           "compression_opts": 4}, "lzf": {"compression": "lzf"}, "none": {}}


def filter_table(source: Path, repeats: int) -> None:
    """Read throughput of one shard's labels re-stored under each filter, one frame per chunk."""
    with h5py.File(source, "r") as f:
        labels = f["bev"][:]
    print(f"\n{'bev filter':<10} {'MB / 1000 frames':>17} {'read frames/CPU-s':>18}")
    for name, options in FILTERS.items():
        path = source.parent.parent / f"filter-{name.replace(' ', '')}.h5"
        with h5py.File(path, "w") as f:
            f.create_dataset("bev", data=labels, chunks=(1, *labels.shape[1:]), **options)

        def read(path: Path = path) -> None:
            with h5py.File(path, "r") as f:
                bev = f["bev"]
                for index in range(bev.shape[0]):
                    bev[index]

        cpu = best_of(repeats, read)[1]
        size = path.stat().st_size / 1e6 * 1000 / len(labels)
        print(f"{name:<10} {size:>17.1f} {len(labels) / cpu:>18,.0f}")
        path.unlink()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true",
                        help="one timed pass instead of three, and no filter comparison")
    parser.add_argument("--frames", type=int, default=5000, help="frames in the shard set (>= 5000)")
    parser.add_argument("--out", type=Path, default=Path("bench-out/stats-shards"))
    args = parser.parse_args()
    print(load_average("start"))
    start = time.perf_counter()
    write_bench_set(args.out, args.frames)
    print(f"shard set: {args.frames} frames in {args.out} (ready in {time.perf_counter() - start:.1f} s)")
    repeats = 1 if args.quick else 3
    paths = sorted(args.out.glob("val/shard-*.h5"))

    def read_only() -> None:
        for path in paths:
            with ShardReader(path) as reader:
                for _ in reader.iter_bev_chunks():
                    pass

    chunk = road_like_labels(np.random.default_rng(1))[None].repeat(64, axis=0)
    rows = [
        ("onebev-stats (shard_set_stats)", best_of(repeats, lambda: shard_set_stats(args.out)), args.frames),
        ("  read bev chunks only", best_of(repeats, read_only), args.frames),
        ("  count pixels only (in memory)", best_of(repeats, lambda: class_pixels(chunk)), len(chunk)),
    ]
    print(f"threads: OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS', 'unset')}; target {TARGET_FPS} frames/s")
    print(f"best of {repeats} runs (steady) and the mean of all of them (whole run)")
    print(f"{'stage':<34} {'wall s':>8} {'frames/s':>10} {'frames/s whole':>15} {'CPU s':>8} {'frames/CPU-s':>13}")
    for name, (wall, cpu, mean_wall), frames in rows:
        print(f"{name:<34} {wall:>8.3f} {frames / wall:>10,.0f} {frames / mean_wall:>15,.0f} {cpu:>8.3f}"
              f" {frames / max(cpu, 1e-9):>13,.0f}")
    fps = args.frames / rows[0][1][1]
    print(f"one core: nuScenes-360 (34,149 frames) in {34149 / fps:.1f} CPU-s, "
          f"{'meets' if fps >= TARGET_FPS else 'MISSES'} the {TARGET_FPS} frames/s target")
    if not args.quick:
        filter_table(paths[0], repeats)
    print(load_average("end"))


if __name__ == "__main__":
    main()

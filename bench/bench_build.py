"""Whole-build speed of ``stitcher.build`` on synthetic 1600x900 nuScenes frames, against the independent floor.

All in one process, on the same frames (>= 40 real-size frames, 8 with ``--quick``), cv2/numba on one thread:

1. the floor (``benchlib.StitchFloor``: 6x cv2.imdecode + one cv2.remap per camera over its covered
   columns with the fastest prebuilt maps + one cv2.imencode q95), CPU ms per frame;
2. one worker's frame, stage by stage as ``stitcher.build`` runs it (read files, decode, remap of the
   DIRECT and BASE segments straight into the panorama, remap of the BUFFERED segments into the sample
   buffer, blend of the shared columns, border rule, encode, labels, HDF5 append), CPU ms per stage, run one
   after another on this thread (the build overlaps read files and HDF5 append with the rest on a
   reader and a writer thread; their CPU time counts all the same);
3. whole builds: 1 frame (``--limit 1``), then N frames with 1 worker (in-process) and 2 workers, that pair
   three times back to back (the 2-worker figure is the median of the three ratios: on a shared machine a
   neighbour's burst during one build would otherwise decide it);
4. the machine's own ceiling for 2 workers: the floor run in 2 processes at once (each on one thread, 16
   frames) against 1 process alone, total frames/s over frames/s.

Columns: "CPU ms/frame" is this process's CPU time per frame (one thread, so other jobs on the machine
inflate it less than wall time); "share" divides a stage's CPU ms by the 1-worker build's steady CPU
ms/frame; "x floor" divides CPU ms/frame by the floor's CPU ms/frame of this run; "x own stitch" by the
sum of the stitch stages (read files..encode, the library's own stitch); "per-frame overhead" is the steady
build's CPU ms/frame minus the sum of the stages (progress, queue, threads, Python per frame).
For builds: "start-up s" is wall time from the call to the first finished frame (the --limit 1 build runs
first, so it also meets this process's cold caches), "steady frames/s"
counts frames between the first and the last finished one, "steady wall ms/frame" is its inverse (below
the CPU ms/frame where the reader and writer threads overlap with compute), "x 1 worker" divides steady frames/s by
the 1-worker build's. The lookup-table cache is warmed first: a real build meets a few distinct rigs
over tens of thousands of frames.

    .venv/bin/python bench/bench_build.py [--quick]
"""

from __future__ import annotations

import argparse
import multiprocessing
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from multiprocessing.queues import Queue
from multiprocessing.synchronize import Barrier
from pathlib import Path

import cv2
import numba
import numpy as np
from benchlib import StitchFloor, load_average

from stitcher.build import BuildOptions, prepare_build, run_build
from stitcher.formats.codec import decode_image_bytes, encode_panorama
from stitcher.formats.shards import ShardWriter
from stitcher.sources.base import DataSource, FrameRef
from stitcher.sources.nuscenes import NuScenesSource
from stitcher.stitching.camera import Rig
from stitcher.stitching.geometry import PaperGeometry
from stitcher.stitching.lut import get_lookup_table
from stitcher.stitching.remap import apply_border_rule, blend_cells, remap_segments
from stitcher.synth.nuscenes import make_nuscenes

TARGET_STITCH, TARGET_BUILD, TARGET_SCALING = 1.1, 1.3, 1.8
# 40 frames (24 mini_train + 16 mini_val) make 10 shards of 4, 5 for each of 2 workers; shards of 8 made 5, and the
# worker left with 2 sat idle through the other's third, which capped the 2-worker figure near 1.7x.
SHARD_SIZE = 4
SCALING_PAIRS = 3  # 1-worker and 2-worker builds run back to back, so a neighbour's burst spoils one ratio only
FLOOR_SCALING_FRAMES = 16
STAGES = ("read files", "decode", "remap into panorama", "remap into sample buffer", "blend", "border rule", "encode",
          "labels", "HDF5 append")
STITCH_STAGES = STAGES[:STAGES.index("encode") + 1]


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


def all_frames(source: DataSource) -> list[FrameRef]:
    return [f for split in source.plan(source.default_splits()).values() for f in split]


def frame_stages(source: DataSource, frames: list[FrameRef], cache_dir: Path, shard: Path) -> dict[str, float]:
    """Mean CPU ms per stage of one worker's frame, the stages of ``_Worker.frame`` and ``shard`` taken apart."""
    table = get_lookup_table(frames[0].rig, PaperGeometry(), cache_dir=cache_dir)
    pano, samples = np.empty((*table.pano_size, 3), dtype=np.uint8), table.sample_buffer()
    spent = dict.fromkeys(STAGES, 0.0)
    with ShardWriter(shard, dataset=source.dataset, split="bench", classes=list(source.classes)) as writer:
        for frame in frames:
            clock = [time.process_time()]
            data = [Path(p).read_bytes() for p in frame.image_paths]
            clock.append(time.process_time())
            images = tuple(decode_image_bytes(d, str(p)) for d, p in zip(data, frame.image_paths))
            clock.append(time.process_time())
            remap_segments(images, table.panorama_segments, table.map1, table.map2, pano)
            clock.append(time.process_time())
            remap_segments(images, table.buffered_segments, table.map1, table.map2, samples)
            clock.append(time.process_time())
            blend_cells(samples, table.weights, *table.blend_segments, *table.blend_cells, pano)
            clock.append(time.process_time())
            apply_border_rule(images, pano, table.border_pixels, table.border_starts, table.border_cameras,
                              table.border_x, table.border_y, table.border_weights, table.boxes)
            clock.append(time.process_time())
            encoded = encode_panorama(pano, "jpeg", 95)
            clock.append(time.process_time())
            bev = source.labels(frame)
            clock.append(time.process_time())
            writer.append(pano=encoded, bev=bev, frame_id=frame.frame_id, scene=frame.scene,
                          timestamp=frame.timestamp)
            clock.append(time.process_time())
            for stage, start, end in zip(STAGES, clock, clock[1:]):
                spent[stage] += (end - start) * 1e3
        writer.commit()
    if not np.array_equal(pano, table.stitch(images)):  # the stages are LookupTable.stitch taken apart
        raise SystemExit("bench_build: the staged stitch no longer equals LookupTable.stitch; update frame_stages")
    return {stage: ms / len(frames) for stage, ms in spent.items()}


def timed_build(source: DataSource, out: Path, cache_dir: Path, workers: int, shard_size: int = 4,
                limit: int | None = None) -> dict[str, float]:
    """One whole build: frames, wall s, start-up s (to the first frame), frames/s whole and steady,
    this process's CPU ms/frame (whole, steady)."""
    stamps: list[tuple[float, float]] = []
    wall, cpu = time.perf_counter(), time.process_time()
    options = BuildOptions(workers=workers, shard_size=shard_size, cache_dir=cache_dir, limit=limit)
    summary = run_build(prepare_build(source, out, options=options),
                        progress=lambda built, skipped: stamps.append((time.perf_counter(), time.process_time())))
    end, cpu_end, frames = time.perf_counter(), time.process_time(), summary.built_frames
    (wall_first, cpu_first), (wall_last, cpu_last) = stamps[0], stamps[-1]
    steady = frames > 1 and wall_last > wall_first
    return {"frames": frames, "wall": end - wall, "startup": wall_first - wall, "fps": frames / (end - wall),
            "steady_fps": (frames - 1) / (wall_last - wall_first) if steady else float("nan"),
            "cpu_ms": (cpu_end - cpu) / frames * 1000.0,
            "steady_cpu_ms": (cpu_last - cpu_first) / (frames - 1) * 1000.0 if steady else float("nan")}


def _floor_process(rig: Rig, cache_dir: Path, jpegs: list[list[bytes]], start: Barrier, results: Queue) -> None:
    """One process running the floor on ``jpegs`` on one thread, from when every process is ready."""
    cv2.setNumThreads(1)
    floor = StitchFloor(get_lookup_table(rig, PaperGeometry(), cache_dir=cache_dir), jpegs[0])
    floor.cpu_ms(jpegs[:2])  # warm-up
    start.wait()
    began = time.perf_counter()
    for frame in jpegs:
        floor.frame(frame)
    results.put(len(jpegs) / (time.perf_counter() - began))


def floor_scaling(rig: Rig, cache_dir: Path, jpegs: list[list[bytes]], processes: int = 2) -> float:
    """Total frames/s of ``processes`` floor processes at once over one such process alone: what this
    machine allows the build's workers (shared caches, memory bandwidth, other jobs)."""
    context = multiprocessing.get_context("forkserver")

    def total_fps(count: int) -> float:
        start, results = context.Barrier(count), context.Queue()
        children = [context.Process(target=_floor_process, args=(rig, cache_dir, jpegs, start, results))
                    for _ in range(count)]
        for child in children:
            child.start()
        rates = [results.get() for _ in children]
        for child in children:
            child.join()
        return sum(rates)

    return total_fps(processes) / total_fps(1)


def print_table(header: tuple[str, ...], rows: list[tuple[str, ...]]) -> None:
    """Columns padded to their widest cell, the first left-aligned."""
    widths = [max(len(r[i]) for r in (header, *rows)) for i in range(len(header))]
    for row in (header, *rows):
        print("  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(row, widths))))


def run(source: DataSource, tmp: Path) -> None:
    """Floor, stage breakdown and builds of ``source``, printed as two tables."""
    cache, frames = tmp / "lut-cache", all_frames(source)
    table = get_lookup_table(frames[0].rig, PaperGeometry(), cache_dir=cache)
    jpegs = [[Path(p).read_bytes() for p in f.image_paths] for f in frames]
    with one_thread():
        floor = StitchFloor(table, jpegs[0])
        floor_ms = floor.cpu_ms(jpegs)
        frame_stages(source, frames[:1], cache, tmp / "warm-up.h5")  # numba's cached kernels load on first use
        stages = frame_stages(source, frames, cache, tmp / "stages.h5")
        first = timed_build(source, tmp / "out-first", cache, workers=1, shard_size=SHARD_SIZE, limit=1)
        pairs = [(timed_build(source, tmp / f"out-1-{k}", cache, workers=1, shard_size=SHARD_SIZE),
                  timed_build(source, tmp / f"out-2-{k}", cache, workers=2, shard_size=SHARD_SIZE))
                 for k in range(SCALING_PAIRS)]
    single, pool = pairs[0]
    scalings = [two["steady_fps"] / one["steady_fps"] for one, two in pairs]
    scaling = float(np.median(scalings))
    ceiling = floor_scaling(frames[0].rig, cache, jpegs[:FLOOR_SCALING_FRAMES])
    build_ms = single["steady_cpu_ms"]
    stitch_ms = sum(stages[s] for s in STITCH_STAGES)
    overhead = build_ms - sum(stages.values())
    rows = [(stage, f"{ms:.1f}", f"{ms / build_ms:.1%}", "-", "-") for stage, ms in [*stages.items(),
                                                                                 ("per-frame overhead", overhead)]]
    rows += [("own stitch (read..encode)", f"{stitch_ms:.1f}", f"{stitch_ms / build_ms:.1%}",
              f"{stitch_ms / floor_ms:.2f}", "1.00"),
             ("build, 1 worker, steady", f"{build_ms:.1f}", "100.0%", f"{build_ms / floor_ms:.2f}",
              f"{build_ms / stitch_ms:.2f}"),
             (f"floor ({floor.map_type} maps, {floor.samples / 1e6:.2f} M samples)", f"{floor_ms:.1f}", f"{floor_ms / build_ms:.1%}", "1.00", "-")]
    print(f"{len(frames)} frames, 6 x 1600x900 JPEG -> 600x9600 q95, cv2/numba on 1 thread")
    print_table(("stage of one worker's frame", "CPU ms/frame", "share", "x floor", "x own stitch"), rows)
    print()
    build_rows = []
    for name, result in (("--limit 1 (1 frame a split), 1 worker", first), ("N frames, 1 worker", single),
                         ("N frames, 2 workers", pool)):
        build_rows.append((name, str(result["frames"]), f"{result['wall']:.2f}", f"{result['startup']:.2f}",
                           f"{result['fps']:.2f}", f"{result['steady_fps']:.2f}",
                           f"{1e3 / result['steady_fps']:.1f}", f"{result['steady_fps'] / single['steady_fps']:.2f}"))
    print_table(("build", "frames", "wall s", "start-up s", "frames/s whole", "steady frames/s",
                 "steady wall ms/frame", "x 1 worker"), build_rows)
    print(f"2 workers over 1 worker, steady frames/s, {len(pairs)} pairs run back to back: "
          f"{', '.join(f'{x:.2f}' for x in scalings)} (median {scaling:.2f}; the table shows the first pair)")
    print(f"floor, 2 processes at once: {ceiling:.2f}x the frames/s of 1 process alone (this machine's ceiling "
          f"for 2 workers; {min(len(jpegs), FLOOR_SCALING_FRAMES)} frames each)")
    print(f"targets: stitch <= {TARGET_STITCH}x floor (here {stitch_ms / floor_ms:.2f}), build <= {TARGET_BUILD}x "
          f"floor on 1 worker (here {build_ms / floor_ms:.2f}), 2 workers >= {TARGET_SCALING}x 1 worker "
          f"(here {scaling:.2f}, the median pair)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="2 scenes x 4 frames instead of 5 x 8")
    args = parser.parse_args()
    print(load_average("start"))
    scenes, per_scene = (2, 4) if args.quick else (5, 8)
    with tempfile.TemporaryDirectory(prefix="bench-build-") as tmp:
        root = Path(tmp) / "root"
        make_nuscenes(root, version="v1.0-mini", scenes=scenes, frames_per_scene=per_scene, image_size=(1600, 900))
        run(NuScenesSource(root, "v1.0-mini"), Path(tmp))
    print(load_average("end"))


if __name__ == "__main__":
    main()

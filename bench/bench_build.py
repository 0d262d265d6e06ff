"""Whole-build speed of ``stitcher.build`` on synthetic 1600x900 nuScenes frames, against the stitch floor.

The floor is what a frame cannot avoid: decode six camera JPEGs, remap+blend into the 600x9600
panorama, encode it (measured here, in this process, on the same frames). A build adds labels,
shard writing, progress and process overheads on top. The lookup-table cache is warmed first: a
real build meets a few distinct rigs over tens of thousands of frames.

    .venv/bin/python bench/bench_build.py [--quick]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from stitcher.build import BuildOptions, prepare_build, run_build
from stitcher.codec import decode_image, encode_panorama
from stitcher.lut import get_lookup_table
from stitcher.sources.nuscenes import NuScenesSource
from stitcher.synth import make_nuscenes

TARGET_FPS = 12.0
TARGET_RATIO = 1.5


def stitch_floor_ms(source: NuScenesSource, cache_dir: Path, repeats: int) -> float:
    """Mean ms per frame of decode x6 + stitch + encode in this process (the table built or loaded first)."""
    frames = [f for split in source.plan(source.default_splits()).values() for f in split][:repeats]
    table = get_lookup_table(frames[0].rig, "paper", cache_dir=cache_dir)
    start = time.perf_counter()
    for frame in frames:
        encode_panorama(table.stitch([decode_image(p) for p in frame.image_paths]), "jpeg", 95)
    return (time.perf_counter() - start) / len(frames) * 1000.0


def timed_build(source: NuScenesSource, out: Path, cache_dir: Path, workers: int) -> tuple[int, float]:
    """(frames built, wall seconds) of a whole build: plan, workers, shards, manifest."""
    start = time.perf_counter()
    options = BuildOptions(workers=workers, shard_size=4, cache_dir=cache_dir)
    summary = run_build(prepare_build(source, out, options=options))
    return summary.built_frames, time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="2 scenes x 6 frames instead of 4 x 8")
    args = parser.parse_args()
    scenes, per_scene = (2, 6) if args.quick else (4, 8)
    with tempfile.TemporaryDirectory(prefix="bench-build-") as tmp:
        root, cache = Path(tmp) / "root", Path(tmp) / "lut-cache"
        make_nuscenes(root, version="v1.0-mini", scenes=scenes, frames_per_scene=per_scene,
                      image_size=(1600, 900))
        source = NuScenesSource(root, "v1.0-mini")
        start = time.perf_counter()
        floor = stitch_floor_ms(source, cache, repeats=8)
        print(f"lookup table (paper, 1600x900) built and cached, then floor measured: "
              f"{time.perf_counter() - start:.1f} s")
        rows = [("stitch floor (1 process)", "-", "-", f"{1000.0 / floor:.1f}", f"{floor:.0f}", "1.00")]
        for workers in (1, 2):
            frames, wall = timed_build(source, Path(tmp) / f"out-{workers}", cache, workers)
            per_frame = wall / frames * workers * 1000.0  # CPU-ms each frame costs one worker
            rows.append((f"build, {workers} worker{'s' * (workers > 1)}", str(frames), f"{wall:.2f}",
                         f"{frames / wall:.1f}", f"{per_frame:.0f}", f"{per_frame / floor:.2f}"))
    header = ("run", "frames", "wall s", "frames/s", "ms/frame/worker", "x floor")
    widths = [max(len(r[i]) for r in (header, *rows)) for i in range(len(header))]
    for row in (header, *rows):
        print("  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(row, widths))))
    print(f"targets: >= {TARGET_FPS:.0f} frames/s with 2 workers, <= {TARGET_RATIO}x the stitch floor")


if __name__ == "__main__":
    main()

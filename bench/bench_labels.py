"""Benchmark: nuScenes map labels (MapRasterizer vs the devkit's get_map_mask) and shard throughput.

A synthetic city grid (blocks, two-lane roads, walkways, crossings with stop lines, car parks with
holes, driveways, road and lane dividers; >= 5,000 polygons) is written as a map-expansion JSON; the
same random lidar poses are labelled by MapRasterizer and by the plain (MultiLineString-fixed) devkit
in this process, the masks are asserted identical, and ms per frame are printed. The same frames are
then labelled with ``--classes map+objects`` (``OBJECT_BOXES`` annotated boxes around each frame, more
than a busy nuScenes key frame holds) and the extra cost per frame is compared with its 5 ms budget.
Then shards of those labels with 1.5 MB panoramas are written and read back (frames/s, MB/s), and the
label compression options are compared.

Run: ``.venv/bin/python bench/bench_labels.py [--quick]``.
"""

from __future__ import annotations

import argparse
import contextlib
import tempfile
import time
from pathlib import Path

import numpy as np
from benchlib import load_average

from stitcher.classes import NUSCENES_CLASSES
from stitcher.formats import shards
from stitcher.sources.nuscenes_map import MapRasterizer
from stitcher.sources.nuscenes_objects import rasterize_boxes
from stitcher.synth.map_builder import LOCATION, MapJson, devkit_labels, pose, rect

PITCH_M = 60.0  # block + road
ROAD_HALF_M = 6.0
TARGET_MS = 20.0
OBJECT_BOXES = 80
OBJECT_BUDGET_MS = 5.0


def city_map(blocks: int) -> MapJson:
    """A ``blocks`` x ``blocks`` grid city around the global origin; about 16 polygons per block."""
    m = MapJson()
    origin = (0.0, 0.0)
    r, p = ROAD_HALF_M, PITCH_M
    for bx in range(blocks):
        for by in range(blocks):
            x, y = bx * p, by * p  # crossing centre; the block lies in [x + r, x + p - r] x [y + r, y + p - r]
            east, north = rect(x - r, y - r, x + p - r, y + r, origin), rect(x - r, y + r, x + r, y + p - r, origin)
            driveway = rect(x + 25, y + r, x + 30, y + 18, origin)
            m.area("drivable_area", (east,), (north,), (driveway,))
            m.area("road_segment", (east,), is_intersection=False)
            m.area("road_segment", (north,), is_intersection=False)
            for lane in (rect(x - r, y - r, x + p - r, y, origin), rect(x - r, y, x + p - r, y + r, origin),
                         rect(x - r, y + r, x, y + p - r, origin), rect(x, y + r, x + r, y + p - r, origin)):
                m.area("lane", (lane,), left_lane_divider_segments=[], right_lane_divider_segments=[])
            for walk in (rect(x + r, y + r, x + p - r, y + r + 3, origin), rect(x + r, y + p - r - 3, x + p - r,
                         y + p - r, origin), rect(x + r, y + r + 3, x + r + 3, y + p - r - 3, origin),
                         rect(x + p - r - 3, y + r + 3, x + p - r, y + p - r - 3, origin)):
                m.area("walkway", (walk,))
            crossing = m.area("ped_crossing", (rect(x + r + 1, y - r, x + r + 5, y + r, origin),))
            m.area("ped_crossing", (rect(x - r, y + r + 1, x + r, y + r + 5, origin),))
            m.area("stop_line", (rect(x + r + 6, y - r, x + r + 7, y, origin),), stop_line_type="PED_CROSSING",
                   ped_crossing_tokens=[crossing], traffic_light_tokens=[])
            if (bx + by) % 2 == 0:
                m.area("carpark_area", (rect(x + 15, y + 20, x + 45, y + 45, origin),
                                        [rect(x + 25, y + 28, x + 35, y + 38, origin)]))
            m.line("road_divider", [(x - r, y), (x + p - r, y)])
            m.line("road_divider", [(x, y + r), (x, y + p - r)])
            wiggle = [(x - r + t, y - 3 + 0.8 * np.sin(t / 4)) for t in np.linspace(0, p, 16)]
            m.line("lane_divider", wiggle)
            m.line("lane_divider", [(x + 3, y + r), (x + 3, y + p - r)])
    return m


def random_poses(n: int, extent_m: float, seed: int) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [pose(*rng.uniform(100, extent_m - 100, 2), rng.uniform(-180, 180), rng.uniform(-2, 2)) for _ in range(n)]


def bench_map(blocks: int, frames: int, devkit_frames: int, tmp: Path) -> list[np.ndarray]:
    city = city_map(blocks)
    city.write(tmp)
    polygons = len(city.tables["polygon"])
    t0 = time.perf_counter()
    rasterizer = MapRasterizer(tmp, LOCATION)
    load_s = time.perf_counter() - t0
    poses = random_poses(frames, blocks * PITCH_M, seed=0)
    labels, ours = timed(lambda: [rasterizer.labels(p) for p in poses], frames)
    reference, devkit = timed(lambda: [devkit_labels(rasterizer.map, p, "layer") for p in poses[:devkit_frames]],
                              devkit_frames)
    for mine, ref in zip(labels, reference):
        assert np.array_equal(mine, ref), "MapRasterizer differs from the devkit"
    print(f"map: {blocks}x{blocks} blocks, {polygons} polygons, {len(city.tables['line'])} lines; "
          f"MapRasterizer load + index {load_s:.2f} s")
    # steady: the labelling alone; whole: with the rasteriser's load + index spread over the frames.
    whole = ours[0] + load_s * 1e3 / frames
    print(f"{'labels (6 classes)':<28}{'frames':>8}{'whole wall ms/f':>16}{'wall ms/f':>10}{'CPU ms/f':>10}"
          f"{'CPU speed-up':>13}")
    print(f"{'devkit get_map_mask':<28}{devkit_frames:>8}{'-':>16}{devkit[0]:>10.1f}{devkit[1]:>10.1f}{1.0:>13.1f}")
    print(f"{'MapRasterizer (STRtree)':<28}{frames:>8}{whole:>16.1f}{ours[0]:>10.1f}{ours[1]:>10.1f}"
          f"{devkit[1] / ours[1]:>13.1f}")
    print(f"masks identical on {devkit_frames} frames; target <= {TARGET_MS:.0f} ms/frame (CPU): "
          f"{'met' if ours[1] <= TARGET_MS else 'MISSED'}")
    return labels, rasterizer, poses


def random_boxes(pose: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` frame_boxes rows within 60 m of the lidar: 80 % cars/trucks (1.5-3 x 3.5-12 m), 20 % walkers."""
    vehicle = rng.random(n) < 0.8
    width = np.where(vehicle, rng.uniform(1.5, 3.0, n), rng.uniform(0.4, 0.9, n))
    length = np.where(vehicle, rng.uniform(3.5, 12.0, n), rng.uniform(0.4, 0.9, n))
    xy = pose[:2, 3] + rng.uniform(-60, 60, (n, 2))
    return np.column_stack([(~vehicle).astype(float), xy, width, length, rng.uniform(-np.pi, np.pi, n)])


def bench_objects(rasterizer: MapRasterizer, poses: list[np.ndarray]) -> None:
    """ms per frame of the map label alone and with the object channels (the build's two label paths)."""
    rng = np.random.default_rng(2)
    boxes = [random_boxes(p, OBJECT_BOXES, rng) for p in poses]
    _, plain = timed(lambda: [rasterizer.labels(p) for p in poses], len(poses))
    _, both = timed(lambda: [np.concatenate([rasterizer.labels(p), rasterize_boxes(b, p)])
                             for p, b in zip(poses, boxes)], len(poses))
    _, alone = timed(lambda: [rasterize_boxes(b, p) for p, b in zip(poses, boxes)], len(poses))
    print(f"\n{'labels, ' + str(OBJECT_BOXES) + ' boxes/frame':<28}{'frames':>8}{'wall ms/f':>10}{'CPU ms/f':>10}"
          f"{'+CPU ms/f':>10}")
    print(f"{'map (6 classes)':<28}{len(poses):>8}{plain[0]:>10.1f}{plain[1]:>10.1f}{0.0:>10.1f}")
    print(f"{'map+objects (8 classes)':<28}{len(poses):>8}{both[0]:>10.1f}{both[1]:>10.1f}"
          f"{both[1] - plain[1]:>10.1f}")
    print(f"{'object channels alone':<28}{len(poses):>8}{alone[0]:>10.1f}{alone[1]:>10.1f}{alone[1]:>10.1f}")
    print(f"+CPU ms/f = CPU ms per frame minus the map row's; budget <= {OBJECT_BUDGET_MS:.0f} ms/frame: "
          f"{'met' if alone[1] <= OBJECT_BUDGET_MS else 'MISSED'} (object channels alone, the steadier number)")


def timed(work, frames: int) -> tuple[object, tuple[float, float]]:
    """``work()``'s result and its (wall, CPU) milliseconds per frame; CPU time is what a busy machine hides."""
    wall, cpu = time.perf_counter(), time.process_time()
    result = work()
    return result, ((time.perf_counter() - wall) / frames * 1e3, (time.process_time() - cpu) / frames * 1e3)


@contextlib.contextmanager
def bev_compression(option: tuple[str, int | None]):
    """Write shards with another label compression, to compare against the chosen one."""
    chosen, shards.BEV_COMPRESSION = shards.BEV_COMPRESSION, option
    try:
        yield
    finally:
        shards.BEV_COMPRESSION = chosen


def bench_shards(labels: list[np.ndarray], frames: int, tmp: Path) -> None:
    rng = np.random.default_rng(1)
    pano = rng.integers(0, 256, 1_500_000, dtype=np.uint8).tobytes()  # a q95 600x9600 JPEG is ~1-2 MB
    bevs = [labels[i % len(labels)] for i in range(frames)]
    print(f"\n{'shards, ' + str(frames) + ' frames':<28}{'write f/s':>10}{'bev f/s':>10}{'bev MB/s':>10}"
          f"{'pano MB/s':>10}{'KB/label':>10}   (whole-run rates: one pass each, opening and commit included)")
    for option in (shards.BEV_COMPRESSION, ("lzf", None), ("gzip", 4)):
        path = tmp / f"shard-{option[0]}{option[1] or ''}.h5"
        with bev_compression(option):
            t0 = time.perf_counter()
            with shards.ShardWriter(path, dataset="nuscenes-360", split="train", classes=NUSCENES_CLASSES) as w:
                for i, bev in enumerate(bevs):
                    w.append(pano=pano, bev=bev, frame_id=f"f{i}", scene="s", timestamp=i)
                w.commit()
            write_s = time.perf_counter() - t0
        reader = shards.ShardReader(path)
        t0 = time.perf_counter()
        read = sum(int(b.sum()) for b in reader.iter_bev_chunks())
        bev_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        pano_bytes = sum(len(reader.pano_bytes(i)) for i in range(len(reader)))
        pano_s = time.perf_counter() - t0
        reader.close()
        assert read == sum(int(b.sum()) for b in bevs)
        label_kb = (path.stat().st_size - pano_bytes) / frames / 1024
        name = f"{option[0]} {option[1] or ''}" + (" (chosen)" if option == shards.BEV_COMPRESSION else "")
        print(f"{name:<28}{frames / write_s:>10.0f}{frames / bev_s:>10.0f}"
              f"{frames * bevs[0].nbytes / bev_s / 1e6:>10.0f}{pano_bytes / pano_s / 1e6:>10.0f}{label_kb:>10.1f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="smaller city and fewer frames")
    args = parser.parse_args()
    blocks, frames, devkit_frames, shard_frames = (18, 20, 3, 50) if args.quick else (20, 100, 10, 200)
    print(load_average("start"))
    with tempfile.TemporaryDirectory() as tmp:
        labels, rasterizer, poses = bench_map(blocks, frames, devkit_frames, Path(tmp))
        bench_objects(rasterizer, poses)
        bench_shards(labels, shard_frames, Path(tmp))
    print(load_average("end"))


if __name__ == "__main__":
    main()

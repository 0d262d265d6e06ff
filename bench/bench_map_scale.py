"""Benchmark: nuScenes map labels at the real maps' scale, per build worker (memory and time per frame).

The real map expansion files are far larger than the synthetic world's: singapore-onenorth holds about
37,700 nodes and 4,900 polygons over about 1.6 x 2.0 km. This writes synthetic maps of two sizes for each of
the four locations (a grid of city blocks with roads, lanes, walkways, crossings, stop lines, car parks with
holes, road and lane dividers), then, in a fresh process standing for one build worker per size, loads all
four with ``rasterizer_for`` (what a worker does when its frames span all four locations) and labels random
lidar poses in each:

* ``real size``: onenorth's node and polygon counts over its extent (16 x 20 blocks of 100 m);
* ``3x nodes, dense``: three times its nodes (curved, finely sampled borders) packed into 1.1 x 1.1 km, about
  2.7x the polygons per patch: a stress case.

Columns: ``RSS MB`` is the worker's resident memory (``VmRSS``) after importing the libraries, after
loading all four maps and after labelling; ``peak MB`` is ``VmHWM``; ``ms/frame`` is wall and CPU time of
``MapRasterizer.labels`` divided by the frames labelled; ``clips ms/f`` is the CPU time per frame, in the same
worker and on the same poses, of the GEOS work an exact label cannot skip (the devkit's two clips of the
records the rasterizer clips, alone: those crossing the patch edge, and those clipping would change), and ``x clips`` divides ``CPU ms/f`` by it. Targets: <= 1.5 GB per
worker; CPU per frame <= 10 ms at real size (issue 17), <= 20 ms on the dense map.

Run: ``.venv/bin/python bench/bench_map_scale.py [--quick]``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

LOCATIONS = ("singapore-onenorth", "singapore-hollandvillage", "singapore-queenstown", "boston-seaport")
REAL_NODES, REAL_POLYGONS = 37_700, 4_900  # singapore-onenorth, the smallest target per location
ROAD_HALF_M = 6.0
TARGET_MB = 1500.0


@dataclass(frozen=True)
class CityShape:
    """A synthetic city's size: about 15.5 polygons and 4 divider lines per block."""

    name: str
    blocks: tuple[int, int]  # along x, y
    pitch_m: float  # block + road
    edge_points: int  # vertices per rectangle edge: 1 plain corners; more bow the edges outwards
    line_points: int  # vertices per divider line
    target_ms: float
    nodes_at_least: int


SHAPES = (CityShape("real size", (16, 20), 100.0, 1, 14, 10.0, REAL_NODES),
          CityShape("3x nodes, dense", (18, 18), 60.0, 4, 24, 20.0, 3 * REAL_NODES))


class _CityMap:
    """Map-expansion v1.3 tables built record by record, tokens numbered per location."""

    def __init__(self, location: str, canvas_m: tuple[float, float]):
        self.prefix = location
        self.body: dict = {"version": "1.3", "canvas_edge": list(canvas_m),
                           "arcline_path_3": {}, "connectivity": {}, "node": [], "line": [], "polygon": []}
        for layer in ("drivable_area", "road_segment", "road_block", "lane", "ped_crossing", "walkway",
                      "stop_line", "carpark_area", "road_divider", "lane_divider", "traffic_light",
                      "lane_connector"):
            self.body[layer] = []

    def _token(self, table: str) -> str:
        return f"{self.prefix}-{table}-{len(self.body[table])}"

    def _nodes(self, points: np.ndarray) -> list[str]:
        tokens = []
        for x, y in points:
            tokens.append(self._token("node"))
            self.body["node"].append({"token": tokens[-1], "x": float(x), "y": float(y)})
        return tokens

    def polygon(self, ring: np.ndarray, hole: np.ndarray | None = None) -> str:
        token = self._token("polygon")
        holes = [] if hole is None else [{"node_tokens": self._nodes(hole)}]
        self.body["polygon"].append({"token": token, "exterior_node_tokens": self._nodes(ring), "holes": holes})
        return token

    def area(self, layer: str, *rings: np.ndarray, hole: np.ndarray | None = None, **extra) -> str:
        token = self._token(layer)
        if layer == "drivable_area":
            geometry = {"polygon_tokens": [self.polygon(r) for r in rings]}
        else:
            geometry = {"polygon_token": self.polygon(rings[0], hole)}
        self.body[layer].append({"token": token, **geometry, **extra})
        return token

    def line(self, layer: str, points: np.ndarray) -> None:
        line = self._token("line")
        self.body["line"].append({"token": line, "node_tokens": self._nodes(points)})
        self.body[layer].append({"token": self._token(layer), "line_token": line})


def _ring(x0: float, y0: float, x1: float, y1: float, bulge: float, edge_points: int) -> np.ndarray:
    """A rectangle with ``edge_points`` vertices per edge, its edges bowed outwards by ``bulge`` metres."""
    t = np.linspace(0.0, 1.0, edge_points, endpoint=False)
    bow = bulge * np.sin(np.pi * t)
    edges = [np.c_[x0 + (x1 - x0) * t, y0 - bow], np.c_[x1 + bow, y0 + (y1 - y0) * t],
             np.c_[x1 - (x1 - x0) * t, y1 + bow], np.c_[x0 - bow, y1 - (y1 - y0) * t]]
    return np.concatenate(edges)


def city_map(location: str, offset: tuple[float, float], shape: CityShape) -> dict:
    """One location's map: a grid of ``shape.blocks`` blocks starting at ``offset`` (global metres)."""
    r, p, k = ROAD_HALF_M, shape.pitch_m, shape.edge_points
    m = _CityMap(location, (shape.blocks[0] * p + 200.0, shape.blocks[1] * p + 200.0))

    def ring(x0: float, y0: float, x1: float, y1: float, bulge: float) -> np.ndarray:
        return _ring(x0, y0, x1, y1, bulge, k)

    for bx in range(shape.blocks[0]):
        for by in range(shape.blocks[1]):
            x, y = offset[0] + bx * p, offset[1] + by * p  # a crossing's centre
            east, north = ring(x - r, y - r, x + p - r, y + r, 0.3), ring(x - r, y + r, x + r, y + p - r, 0.3)
            m.area("drivable_area", east, north)
            m.area("road_segment", east, is_intersection=False)
            m.area("road_segment", north, is_intersection=False)
            for lane in ((x - r, y - r, x + p - r, y), (x - r, y, x + p - r, y + r),
                         (x - r, y + r, x, y + p - r), (x, y + r, x + r, y + p - r)):
                m.area("lane", ring(*lane, 0.2), left_lane_divider_segments=[], right_lane_divider_segments=[])
            for walk in ((x + r, y + r, x + p - r, y + r + 3), (x + r, y + p - r - 3, x + p - r, y + p - r),
                         (x + r, y + r + 3, x + r + 3, y + p - r - 3), (x + p - r - 3, y + r + 3, x + p - r,
                                                                        y + p - r - 3)):
                m.area("walkway", ring(*walk, 0.4))
            crossing = m.area("ped_crossing", ring(x + r + 1, y - r, x + r + 5, y + r, 0.0))
            m.area("ped_crossing", ring(x - r, y + r + 1, x + r, y + r + 5, 0.0))
            m.area("stop_line", ring(x + r + 6, y - r, x + r + 7, y, 0.0), stop_line_type="PED_CROSSING",
                   ped_crossing_tokens=[crossing], traffic_light_tokens=[])
            if (bx + by) % 2 == 0:
                m.area("carpark_area", ring(x + 15, y + 20, x + 45, y + 45, 1.0),
                       hole=ring(x + 25, y + 28, x + 35, y + 38, 0.5))
            t = np.linspace(0.0, p, shape.line_points)
            m.line("road_divider", np.c_[x - r + t, y + 0.3 * np.sin(t / 5)])
            m.line("road_divider", np.c_[x + 0.3 * np.sin(t / 5), y + r + t * (p - 2 * r) / p])
            m.line("lane_divider", np.c_[x - r + t, y - 3 + 0.8 * np.sin(t / 4)])
            m.line("lane_divider", np.c_[x + 3 + 0.5 * np.sin(t / 4), y + r + t * (p - 2 * r) / p])
    return m.body


def random_poses(n: int, offset: tuple[float, float], shape: CityShape, seed: int) -> list[list[list[float]]]:
    """``n`` lidar2global matrices inside the city, random yaw (as nested lists, for JSON)."""
    rng = np.random.default_rng(seed)
    poses = []
    extent = np.array(shape.blocks)[:, None] * shape.pitch_m
    for x, y, yaw in zip(*(rng.uniform(100, extent - 100, (2, n)) + np.array(offset)[:, None]),
                         rng.uniform(-math.pi, math.pi, n)):
        matrix = np.eye(4)
        matrix[:2, :2] = [[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]]
        matrix[:3, 3] = (x, y, 1.8)
        poses.append(matrix.tolist())
    return poses


def _memory_mb() -> dict[str, float]:
    """This process's VmRSS and VmHWM (peak) in MB, from /proc."""
    fields = {}
    for line in Path("/proc/self/status").read_text().splitlines():
        key, _, value = line.partition(":")
        if key in ("VmRSS", "VmHWM"):
            fields[key] = int(value.split()[0]) / 1024
    return fields


def worker(root: Path, shape: CityShape, frames: int) -> dict:
    """One worker's run: import, load all four maps, label ``frames`` poses per location."""
    from stitcher.sources.nuscenes_map import rasterizer_for

    report = {"imported": _memory_mb()["VmRSS"]}
    t0 = time.perf_counter()
    rasterizers = {location: rasterizer_for(root, location) for location in LOCATIONS}
    report["load_s"] = time.perf_counter() - t0
    report["loaded"] = _memory_mb()["VmRSS"]
    poses = [np.array(p) for i, location in enumerate(LOCATIONS)
             for p in random_poses(frames, _offset(i), shape, seed=i)]
    where = [location for location in LOCATIONS for _ in range(frames)]
    wall, cpu = time.perf_counter(), time.process_time()
    ink = sum(int(rasterizers[location].labels(pose).sum()) for location, pose in zip(where, poses))
    report["wall_ms"] = (time.perf_counter() - wall) / len(poses) * 1e3
    report["cpu_ms"] = (time.process_time() - cpu) / len(poses) * 1e3
    report["labelled"] = _memory_mb()["VmRSS"]
    report["peak"] = _memory_mb()["VmHWM"]
    report["frames"] = len(poses)
    report["ink"] = ink
    report["clips_ms"] = geos_clips_ms([rasterizers[location] for location in where], poses)
    return report


def geos_clips_ms(rasterizers: list, poses: list[np.ndarray]) -> float:
    """CPU ms per frame of the GEOS work no exact label can skip: the devkit's two clips (to the patch, then,
    turned into its frame, to the local patch) of every record the rasterizer must clip, in one call each. It
    picks the same records as the rasterizer, through its ``nearby``."""
    import shapely

    from stitcher.sources.map_patch import PatchFrame, to_patch_frame
    from stitcher.sources.nuscenes_map import lidar_patch

    cpu = time.process_time()
    for rasterizer, pose in zip(rasterizers, poses):
        frame = PatchFrame.of(*lidar_patch(pose), rasterizer.canvas)
        _, geoms, polygonal, unclipped = rasterizer.nearby(frame)
        crossing = frame.split(shapely.bounds(geoms), unclipped)[1]
        to_patch_frame(geoms[crossing], frame, polygonal[crossing])
    return (time.process_time() - cpu) / len(poses) * 1e3


def _offset(index: int) -> tuple[float, float]:
    return (300.0 + 500.0 * index, 400.0 + 300.0 * index)


def measure(shape: CityShape, frames: int) -> tuple[list[tuple], dict]:
    """Write ``shape``'s four maps and run one worker on them; returns per-location sizes and its report."""
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        (root / "maps" / "expansion").mkdir(parents=True)
        sizes = []
        for index, location in enumerate(LOCATIONS):
            body = city_map(location, _offset(index), shape)
            path = root / "maps" / "expansion" / f"{location}.json"
            path.write_text(json.dumps(body))
            sizes.append((location, len(body["node"]), len(body["polygon"]), len(body["line"]),
                          path.stat().st_size / 1e6))
        assert all(n >= shape.nodes_at_least and p >= REAL_POLYGONS for _, n, p, _, _ in sizes), "map below size"
        env = {**os.environ, "OMP_NUM_THREADS": "1"}
        command = [sys.executable, __file__, "--worker", str(root), "--shape", shape.name, "--frames", str(frames)]
        report = json.loads(subprocess.run(command, check=True, capture_output=True, text=True, env=env,
                                           cwd=Path(__file__).resolve().parents[1]).stdout)
    return sizes, report


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer labelled frames (same map sizes)")
    parser.add_argument("--worker", type=Path, help=argparse.SUPPRESS)  # internal: run as the worker
    parser.add_argument("--shape", help=argparse.SUPPRESS)
    parser.add_argument("--frames", type=int, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker is not None:
        shape = next(shape for shape in SHAPES if shape.name == args.shape)
        print(json.dumps(worker(args.worker, shape, args.frames)))
        return
    from benchlib import load_average  # here, not at the top: the worker's memory is what is measured

    print(load_average("start"))
    frames = 25 if args.quick else 100
    rows = []
    for shape in SHAPES:
        sizes, report = measure(shape, frames)
        print(f"\n{shape.name}: {shape.blocks[0]} x {shape.blocks[1]} blocks of {shape.pitch_m:.0f} m")
        print(f"{'location':<26}{'nodes':>8}{'polygons':>10}{'lines':>8}{'JSON MB':>9}")
        for location, nodes, polygons, lines, megabytes in sizes:
            print(f"{location:<26}{nodes:>8,}{polygons:>10,}{lines:>8,}{megabytes:>9.1f}")
        rows.append((shape, report))
    print(f"\none worker per map size, all {len(LOCATIONS)} locations loaded, {frames} frames labelled per location")
    print(f"{'map':<18}{'load s':>7}{'RSS MB imported':>16}{'loaded':>9}{'labelled':>10}{'peak MB':>9}"
          f"{'wall ms/f':>11}{'CPU ms/f':>10}{'target ms':>10}{'clips ms/f':>11}{'x clips':>8}")
    for shape, report in rows:
        print(f"{shape.name:<18}{report['load_s']:>7.1f}{report['imported']:>16.0f}{report['loaded']:>9.0f}"
              f"{report['labelled']:>10.0f}{report['peak']:>9.0f}{report['wall_ms']:>11.1f}{report['cpu_ms']:>10.1f}"
              f"{shape.target_ms:>10.0f}{report['clips_ms']:>11.1f}{report['cpu_ms'] / report['clips_ms']:>8.2f}")
    for shape, report in rows:
        memory_ok, time_ok = report["peak"] <= TARGET_MB, report["cpu_ms"] <= shape.target_ms
        print(f"targets, {shape.name}: peak <= {TARGET_MB:.0f} MB per worker: {'met' if memory_ok else 'MISSED'}; "
              f"<= {shape.target_ms:.0f} ms per frame (CPU): {'met' if time_ok else 'MISSED'}")
    print(load_average("end"))


if __name__ == "__main__":
    main()

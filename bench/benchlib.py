"""What the benchmarks share: the genuine test frame, the independent stitch floor, the load-average lines.

The floor is what stitching a frame cannot avoid, written with OpenCV alone (none of the library's stitch
code): 6x ``cv2.imdecode``, one ``cv2.remap`` per camera window (a run of panorama columns the camera
covers, as the lookup table's segments of that camera span them) with prebuilt maps of the fastest map
type OpenCV offers (fixed-point ``CV_16SC2`` or float ``CV_32FC1``, whichever measures faster here, in CPU
time after a warm-up), written straight into one panorama buffer reused from frame to frame, no blending,
and one ``cv2.imencode`` at JPEG quality 95.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import cv2
import numpy as np

from stitcher.classes import NUSCENES_CAMERAS
from stitcher.stitching.camera import Rig
from stitcher.stitching.lut import LookupTable
from stitcher.stitching.remap import SEG_CAMERA, SEG_COL, SEG_HEIGHT, SEG_ROW, SEG_WIDTH

SCENE_0061 = Path(__file__).resolve().parents[1] / "tests" / "data" / "nuscenes-scene-0061"


def load_average(when: str) -> str:
    """``load average at WHEN: 1, 5 and 15 min`` of this machine, printed at a bench's start and end."""
    return f"load average at {when}: " + " ".join(f"{value:.2f}" for value in os.getloadavg())


def load_scene_0061() -> tuple[Rig, list[bytes]]:
    """The real rig and the six encoded JPEGs (C1..C6) of the genuine test frame, scene-0061."""
    tables = SCENE_0061 / "v1.0-mini"
    channel = {s["token"]: s["channel"] for s in json.loads((tables / "sensor.json").read_text())}
    records = {channel[r["sensor_token"]]: r for r in json.loads((tables / "calibrated_sensor.json").read_text())}
    jpegs = [next((SCENE_0061 / "samples" / ch).glob("*.jpg")).read_bytes() for ch in NUSCENES_CAMERAS]
    return Rig.from_nuscenes(records, (1600, 900)), jpegs


def timed(function, *args):
    """(result, milliseconds) of one call."""
    start = time.perf_counter()
    result = function(*args)
    return result, (time.perf_counter() - start) * 1e3


def cpu_ms(function, *args) -> float:
    """CPU milliseconds of this process spent in one call."""
    start = time.process_time()
    function(*args)
    return (time.process_time() - start) * 1e3


def camera_windows(table: LookupTable) -> list[tuple[int, slice, slice, np.ndarray, np.ndarray]]:
    """(camera, rows, columns, map1, map2) of each run of columns a camera's segments cover.

    However the table cuts a camera's samples into segments, a window is the bounding rectangle of one
    contiguous column run of them, with the segments' OpenCV maps pasted in (0 elsewhere), so the
    floor samples what the table does in the fewest remap calls.
    """
    windows = []
    for camera in np.unique(table.segments[:, SEG_CAMERA]):
        own = table.segments[table.segments[:, SEG_CAMERA] == camera]
        own = own[np.argsort(own[:, SEG_COL], kind="stable")]
        groups: list[list[np.ndarray]] = []
        for seg in own:
            if groups and seg[SEG_COL] <= max(s[SEG_COL] + s[SEG_WIDTH] for s in groups[-1]):
                groups[-1].append(seg)
            else:
                groups.append([seg])
        for group in groups:
            row0, col0 = min(s[SEG_ROW] for s in group), min(s[SEG_COL] for s in group)
            row1 = max(s[SEG_ROW] + s[SEG_HEIGHT] for s in group)
            col1 = max(s[SEG_COL] + s[SEG_WIDTH] for s in group)
            size = (row1 - row0, col1 - col0)
            map1 = np.zeros(size + table.map1.shape[1:], dtype=table.map1.dtype)
            map2 = np.zeros(size + table.map2.shape[1:], dtype=table.map2.dtype)
            for _, row, col, height, width, offset in group:
                span = slice(offset, offset + height * width)
                rows, cols = slice(row - row0, row - row0 + height), slice(col - col0, col - col0 + width)
                map1[rows, cols] = table.map1[span].reshape(height, width, *table.map1.shape[1:])
                map2[rows, cols] = table.map2[span].reshape(height, width, *table.map2.shape[1:])
            windows.append((int(camera), slice(int(row0), int(row1)), slice(int(col0), int(col1)), map1, map2))
    return windows


class StitchFloor:
    """The independent floor for the sampling of ``table``: prebuilt OpenCV maps, one remap per camera window."""

    def __init__(self, table: LookupTable, jpegs: list[bytes], trials: int = 5):
        self.pano = np.zeros((*table.pano_size, 3), dtype=np.uint8)
        windows = camera_windows(table)
        self.windows = [(camera, rows, cols) for camera, rows, cols, _, _ in windows]
        self.samples = sum(map1.shape[0] * map1.shape[1] for *_, map1, _ in windows)
        fixed = [cv2.convertMaps(map1, map2, cv2.CV_16SC2) for *_, map1, map2 in windows]
        floats = [cv2.convertMaps(map1, map2, cv2.CV_32FC1) for *_, map1, map2 in windows]
        images = self._decode(jpegs)
        speed = {}
        for name, maps in (("CV_16SC2", fixed), ("CV_32FC1", floats)):
            self._remap(images, maps)  # warm-up: first touches of the maps
            speed[name] = min(cpu_ms(self._remap, images, maps) for _ in range(trials))
        self.map_type = min(speed, key=speed.get)
        self.maps = fixed if self.map_type == "CV_16SC2" else floats

    @staticmethod
    def _decode(jpegs: list[bytes]) -> list[np.ndarray]:
        return [cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR) for data in jpegs]

    def _remap(self, images: list[np.ndarray], maps) -> np.ndarray:
        for (camera, rows, cols), (map_a, map_b) in zip(self.windows, maps):
            cv2.remap(images[camera], map_a, map_b, cv2.INTER_LINEAR, dst=self.pano[rows, cols])
        return self.pano

    def frame(self, jpegs: list[bytes]) -> dict[str, float]:
        """One frame at the floor: milliseconds of decode, remap, encode and their total."""
        images, decode_ms = timed(self._decode, jpegs)
        pano, remap_ms = timed(self._remap, images, self.maps)
        _, encode_ms = timed(cv2.imencode, ".jpg", pano, [cv2.IMWRITE_JPEG_QUALITY, 95])
        return {"decode": decode_ms, "stitch": remap_ms, "encode": encode_ms,
                "total": decode_ms + remap_ms + encode_ms}

    def cpu_ms(self, frames: list[list[bytes]]) -> float:
        """Mean CPU milliseconds per frame over ``frames`` (each a list of six JPEGs)."""
        start = time.process_time()
        for jpegs in frames:
            self.frame(jpegs)
        return (time.process_time() - start) / len(frames) * 1e3

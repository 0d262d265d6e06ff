"""What the benchmarks share: the genuine test frame, the independent stitch floor, the load-average lines.

The floor is what stitching a frame cannot avoid, written with OpenCV alone (none of the library's stitch
code): 6x ``cv2.imdecode``, one ``cv2.remap`` per camera segment (the columns a camera covers) with prebuilt
maps of the fastest map type OpenCV offers (fixed-point ``CV_16SC2`` or float ``CV_32FC1``, whichever
measures faster here), no blending, and one ``cv2.imencode`` at JPEG quality 95.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import cv2
import numpy as np

from stitcher.camera import Rig
from stitcher.classes import NUSCENES_CAMERAS
from stitcher.lut import LookupTable
from stitcher.remap import SEG_CAMERA, SEG_COL, SEG_HEIGHT, SEG_OFFSET, SEG_ROW, SEG_WIDTH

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


class StitchFloor:
    """The independent floor for the sampling of ``table``: prebuilt OpenCV maps, one remap per segment."""

    def __init__(self, table: LookupTable, jpegs: list[bytes], trials: int = 3):
        self.pano_size = table.pano_size
        self.windows, fixed, floats = [], [], []
        for seg in table.segments:
            span = slice(seg[SEG_OFFSET], seg[SEG_OFFSET] + seg[SEG_HEIGHT] * seg[SEG_WIDTH])
            shape = (int(seg[SEG_HEIGHT]), int(seg[SEG_WIDTH]))
            m1, m2 = table.map1[span].reshape(*shape, 2), table.map2[span].reshape(shape)
            self.windows.append((int(seg[SEG_CAMERA]), slice(seg[SEG_ROW], seg[SEG_ROW] + shape[0]),
                                 slice(seg[SEG_COL], seg[SEG_COL] + shape[1])))
            fixed.append(cv2.convertMaps(m1, m2, cv2.CV_16SC2))
            floats.append(cv2.convertMaps(m1, m2, cv2.CV_32FC1))
        images = self._decode(jpegs)
        speed = {name: min(timed(self._remap, images, maps)[1] for _ in range(trials))
                 for name, maps in (("CV_16SC2", fixed), ("CV_32FC1", floats))}
        self.map_type = min(speed, key=speed.get)
        self.maps = fixed if self.map_type == "CV_16SC2" else floats

    @staticmethod
    def _decode(jpegs: list[bytes]) -> list[np.ndarray]:
        return [cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR) for data in jpegs]

    def _remap(self, images: list[np.ndarray], maps) -> np.ndarray:
        pano = np.zeros((*self.pano_size, 3), dtype=np.uint8)
        for (camera, rows, cols), (map_a, map_b) in zip(self.windows, maps):
            pano[rows, cols] = cv2.remap(images[camera], map_a, map_b, cv2.INTER_LINEAR)
        return pano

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

"""A shard set of procedural frames written straight in the shard format: no source data set, no devkit.

For measuring the training input pipeline where no build can run (``bench/gpu_check.py`` on a machine
without the nuScenes devkit): panoramas with photo-like structure and sensor noise at the real size,
JPEG-encoded as a build encodes them (so decoding costs what it costs on real data), and random
labels. The frames mean nothing; only their formats and sizes are real.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

import cv2
import numpy as np

from stitcher.formats.codec import encode_panorama
from stitcher.formats.shards import ShardWriter, make_manifest, shard_relpath, write_manifest

QUALITY = 95
"""JPEG quality of the panoramas (the build's default)."""

Frame = Callable[[np.random.Generator], tuple[np.ndarray, np.ndarray]]
"""Makes one frame from the set's random generator: a (H, W, 3) BGR uint8 panorama and its uint8 label."""


NOISE_TILE = 256
"""Side of the square of sensor noise drawn per panorama and repeated over it."""


def photo_like_panorama(rng: np.random.Generator, height: int, width: int) -> np.ndarray:
    """A BGR uint8 image with smooth structure plus sensor-like noise (JPEG cost depends on content).

    The noise (Gaussian, sigma 6) is drawn for one ``NOISE_TILE`` square and repeated: every 8x8 JPEG
    block still holds noise, so encoding costs what it did with noise drawn per pixel, while a 600x9600
    frame draws 0.2 M numbers instead of 17 M (0.02-0.03 s a frame instead of 0.25-0.7 s on a busy
    2-core machine).
    """
    coarse = rng.integers(0, 256, size=(max(1, height // 20), max(1, width // 20), 3), dtype=np.uint8)
    smooth = cv2.resize(coarse, (width, height), interpolation=cv2.INTER_CUBIC)
    tile = np.rint(rng.normal(0, 6, size=(NOISE_TILE, NOISE_TILE, 3))).astype(np.int16)
    noise = np.tile(tile, (-(-height // NOISE_TILE), -(-width // NOISE_TILE), 1))[:height, :width]
    return cv2.add(smooth, noise, dtype=cv2.CV_8U)  # saturating: clipped to 0..255


def write_procedural_shards(out_dir: str | Path, frames: dict[str, int], *, dataset: str, classes: Sequence[str],
                            pano_size: tuple[int, int], bev_size: tuple[int, int] = (200, 200),
                            shard_frames: int = 32, seed: int = 0, frame: Frame | None = None) -> Path:
    """Write a complete shard folder (shards, then the manifest) with ``frames[split]`` frames per split.

    By default panoramas are photo-like ``pano_size`` (H, W) images and labels ``(len(classes),
    *bev_size)`` with about 20% of the cells set; ``frame`` makes other content (of those sizes).
    Panoramas are stored as JPEG; two frames per scene. Returns ``out_dir``.
    """
    out_dir = Path(out_dir)
    rng = np.random.default_rng(seed)

    def photo_like_frame(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        return photo_like_panorama(rng, *pano_size), (rng.random((len(classes), *bev_size)) < 0.2).astype(np.uint8)

    make_frame = frame or photo_like_frame
    splits = {}
    for split, count in frames.items():
        shards = []
        for index, start in enumerate(range(0, count, shard_frames)):
            relpath = shard_relpath(split, index)
            size = min(shard_frames, count - start)
            with ShardWriter(out_dir / relpath, dataset=dataset, split=split, classes=classes,
                             bev_size=bev_size) as writer:
                for k in range(start, start + size):
                    pano, bev = make_frame(rng)
                    writer.append(pano=encode_panorama(pano, "jpeg", QUALITY), bev=bev, frame_id=f"{split}-{k}",
                                  scene=f"scene-{k // 2}", timestamp=k)
                digest = writer.commit()
            shards.append({"file": relpath, "frames": size, "sha256": digest})
        splits[split] = {"frames": count, "scenes": (count + 1) // 2, "shards": shards}
    manifest = make_manifest(
        dataset=dataset, classes=classes,
        panorama={"height": pano_size[0], "width": pano_size[1], "codec": "jpeg", "quality": QUALITY,
                  "geometry": "procedural"},
        bev={"size": list(bev_size), "resolution_m": 100 / bev_size[0], "range_m": [-50, 50, -50, 50]},
        splits=splits, skipped=[], source={"procedural": True, "seed": seed})
    write_manifest(out_dir, manifest)
    return out_dir

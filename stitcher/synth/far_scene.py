"""A textured scene at infinity: what each camera of a rig sees of it, and its ideal panorama.

With the scene at infinity only directions matter, so a rig sees it without parallax and a stitcher
can be judged against the exact panorama (``onebev-build --sphere-radius inf`` should match it).
"""

from __future__ import annotations

import numpy as np

from stitcher.stitching.camera import Rig
from stitcher.stitching.geometry_calibrated import front_yaw, pixel_rays
from stitcher.stitching.panorama import PANO_HEIGHT, PANO_WIDTH, panorama_to_ego, ray_directions


def checkerboard_sky(directions: np.ndarray) -> np.ndarray:
    """BGR texture at infinity: smooth 12-degree checks in azimuth/elevation, (..., 3) ego rays -> uint8."""
    azimuth = np.arctan2(directions[..., 1], directions[..., 0])
    elevation = np.arcsin(np.clip(directions[..., 2], -1, 1))
    check = np.sin(azimuth * 30) * np.sin(elevation * 30)
    colours = np.stack([128 + 90 * check, 128 + 60 * np.cos(azimuth * 7), 128 + 60 * np.sin(elevation * 11)], -1)
    return np.clip(np.rint(colours), 0, 255).astype(np.uint8)


def far_scene(rig: Rig, pano_size: tuple[int, int] = (PANO_HEIGHT, PANO_WIDTH)) -> tuple[list[np.ndarray], np.ndarray]:
    """The six camera images (C1..C6, BGR uint8) of :func:`checkerboard_sky` and its ideal (H, W) panorama."""
    images = [checkerboard_sky(pixel_rays(cam)) for cam in rig]
    ideal = checkerboard_sky(ray_directions(*pano_size) @ panorama_to_ego(front_yaw(rig)).T)
    return images, ideal

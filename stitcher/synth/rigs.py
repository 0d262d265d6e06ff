"""Example camera rigs other than the datasets' six cameras, for tests, benches and the docs.

Rings of level cameras around the ego origin (any count, sizes, portrait cameras, lens models) and a
pair of back-to-back fisheyes. Each rig has the ``calibrated`` convention, its front camera looking
along ego +x; with :func:`stitcher.synth.far_scene.far_scene` they render a scene at infinity.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from stitcher.stitching import lens
from stitcher.stitching.camera import Camera, Rig

MOUNT_RADIUS_M, MOUNT_HEIGHT_M = 0.4, 1.6


@dataclass(frozen=True)
class Mount:
    """One camera of an example rig: where it looks (yaw, degrees, left positive), image size and lens."""

    name: str
    yaw_deg: float
    width: int
    height: int
    hfov_deg: float
    model: str = "pinhole"
    distortion: tuple[float, ...] = ()


def level_rotation(yaw_deg: float) -> np.ndarray:
    """Camera->ego rotation of a level camera looking at ``yaw_deg`` (ego frame, left positive)."""
    yaw = math.radians(yaw_deg)
    forward = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    right = np.array([math.sin(yaw), -math.cos(yaw), 0.0])
    return np.column_stack([right, [0.0, 0.0, -1.0], forward])


def mounted_camera(mount: Mount) -> Camera:
    """The camera of ``mount``: centred principal point, its focal length giving ``hfov_deg`` across the
    image width through the lens model, on a circle of MOUNT_RADIUS_M around the ego origin."""
    half = math.radians(mount.hfov_deg) / 2
    if mount.model == "fisheye":
        k1, k2, k3, k4 = mount.distortion
        t2 = half * half
        reach = half * (1 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4))))  # distorted radius at the edge
    else:
        reach = lens.project(mount.model, mount.distortion, np.eye(3), math.tan(half), 0.0, 1.0)[0]
    focal = (mount.width / 2 - 0.5) / float(reach)
    intrinsics = np.array([[focal, 0.0, (mount.width - 1) / 2], [0.0, focal, (mount.height - 1) / 2], [0, 0, 1.0]])
    yaw = math.radians(mount.yaw_deg)
    position = np.array([MOUNT_RADIUS_M * math.cos(yaw), MOUNT_RADIUS_M * math.sin(yaw), MOUNT_HEIGHT_M])
    return Camera(mount.name, mount.width, mount.height, intrinsics, level_rotation(mount.yaw_deg), position, None,
                  model=mount.model, distortion=mount.distortion)


def example_rig(mounts: Sequence[Mount], front: str) -> Rig:
    """A rig of ``mounts`` with the camera named ``front`` defining azimuth 0."""
    cameras = tuple(mounted_camera(mount) for mount in mounts)
    return Rig(cameras, convention="calibrated", front=[cam.name for cam in cameras].index(front))


def ring7(scale: float = 1.0) -> Rig:
    """Seven cameras as Argoverse 2's ring: a portrait front camera, six landscape ones around it."""
    landscape = (round(400 * scale), round(225 * scale))
    mounts = [Mount("front", 0.0, round(225 * scale), round(400 * scale), 60.0)]
    for side, sign in (("left", 1), ("right", -1)):
        for n, yaw in enumerate((52.0, 103.0, 154.0)):
            mounts.append(Mount(f"{side}{n + 1}", sign * yaw, *landscape, 66.0))
    return example_rig(mounts, "front")


def gap5(scale: float = 1.0) -> Rig:
    """Five 60-degree cameras 72 degrees apart: 12-degree gaps between neighbours that no camera sees."""
    size = (round(400 * scale), round(300 * scale))
    mounts = [Mount(f"cam{n}", 72.0 * n if n <= 2 else 72.0 * (n - 5), *size, 60.0) for n in range(5)]
    return example_rig(mounts, "cam0")


RADTAN_BARREL = (-0.28, 0.09, 0.0012, -0.0008, -0.012)


def distorted_ring(scale: float = 1.0) -> Rig:
    """Six 80-degree cameras 60 degrees apart with OpenCV radial-tangential barrel distortion."""
    size = (round(400 * scale), round(300 * scale))
    mounts = [Mount(f"cam{n}", 60.0 * n if n <= 3 else 60.0 * (n - 6), *size, 80.0, "radtan", RADTAN_BARREL)
              for n in range(6)]
    return example_rig(mounts, "cam0")


FISHEYE = (0.02, -0.004, 0.0005, -0.0001)


def fisheye_pair(scale: float = 1.0, fov_deg: float = 190.0) -> Rig:
    """Two back-to-back equidistant fisheyes of ``fov_deg`` each, looking forward and backward."""
    side = round(400 * scale)
    mounts = [Mount("front", 0.0, side, side, fov_deg, "fisheye", FISHEYE),
              Mount("back", 180.0, side, side, fov_deg, "fisheye", FISHEYE)]
    return example_rig(mounts, "front")


EXAMPLE_RIGS = {"ring7": ring7, "gap5": gap5, "distorted_ring": distorted_ring, "fisheye_pair": fisheye_pair}
"""Name -> rig maker (``scale`` resizes every image)."""

"""Pinhole cameras and six-camera rigs, the inputs of every stitching geometry.

A :class:`Camera` carries what affects a lookup table: image size, intrinsics, the camera->ego
rotation and translation (camera axes in OpenCV convention: x right, y down, z along the optical
axis; ego axes: x forward, y left, z up, metres) and the nominal field of view used by the paper
geometry. A :class:`Rig` is six cameras in the C1..C6 order of ``stitcher.classes``.
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from pyquaternion import Quaternion

from stitcher.classes import NOMINAL_FOV_DEG, NUSCENES_CAMERAS
from stitcher.errors import CalibrationError


@dataclass(frozen=True, eq=False)
class Camera:
    """One calibrated pinhole camera.

    Attributes:
        name: sensor channel, e.g. ``CAM_FRONT`` or ``Camera_Front``.
        width, height: image size in pixels that ``intrinsics`` refers to.
        intrinsics: 3x3 matrix K (fx, fy, cx, cy in pixels).
        rotation: 3x3 camera->ego rotation matrix.
        translation: camera centre in the ego frame, metres, shape (3,).
        nominal_fov_deg: horizontal FOV the paper geometry assumes (70 or 110 degrees).
    """

    name: str
    width: int
    height: int
    intrinsics: np.ndarray
    rotation: np.ndarray
    translation: np.ndarray
    nominal_fov_deg: float

    def __post_init__(self) -> None:
        for field in ("intrinsics", "rotation", "translation"):
            value = np.array(getattr(self, field), dtype=np.float64)
            value.setflags(write=False)
            object.__setattr__(self, field, value)
        self.validate()

    def validate(self) -> None:
        """Raise :class:`CalibrationError` naming this camera if its calibration is degenerate."""
        problem = None
        if self.width <= 0 or self.height <= 0:
            problem = f"image size {self.width}x{self.height} is not positive"
        elif self.intrinsics.shape != (3, 3) or self.rotation.shape != (3, 3):
            problem = "intrinsics and rotation must be 3x3"
        elif self.translation.shape != (3,):
            problem = "translation must have 3 values"
        elif not all(np.isfinite(a).all() for a in (self.intrinsics, self.rotation, self.translation)):
            problem = "calibration contains NaN or infinite values"
        elif self.intrinsics[0, 0] <= 0 or self.intrinsics[1, 1] <= 0:
            problem = f"focal length must be positive (fx={self.intrinsics[0, 0]}, fy={self.intrinsics[1, 1]})"
        elif not np.allclose(self.rotation @ self.rotation.T, np.eye(3), atol=1e-5):
            problem = "rotation is not orthonormal"
        elif not 0 < self.nominal_fov_deg < 180:
            problem = f"nominal FOV {self.nominal_fov_deg} is not in (0, 180) degrees"
        if problem:
            raise CalibrationError(f"camera {self.name}: {problem}")

    @property
    def fx(self) -> float:
        return float(self.intrinsics[0, 0])

    @property
    def fy(self) -> float:
        return float(self.intrinsics[1, 1])

    @property
    def cx(self) -> float:
        return float(self.intrinsics[0, 2])

    @property
    def cy(self) -> float:
        return float(self.intrinsics[1, 2])

    def scaled(self, width: int, height: int) -> Camera:
        """The same camera with its image resized to ``width`` x ``height`` (intrinsics scaled)."""
        sx, sy = width / self.width, height / self.height
        scale = np.diag([sx, sy, 1.0])
        K = scale @ self.intrinsics
        # Pixel centres move with the resize: (c + 0.5) * s - 0.5.
        K[0, 2] = (self.cx + 0.5) * sx - 0.5
        K[1, 2] = (self.cy + 0.5) * sy - 0.5
        return Camera(self.name, width, height, K, self.rotation, self.translation, self.nominal_fov_deg)


@dataclass(frozen=True, eq=False)
class Rig:
    """Six cameras in C1..C6 order (BACK, BACK_LEFT, FRONT_LEFT, FRONT, FRONT_RIGHT, BACK_RIGHT)."""

    cameras: tuple[Camera, ...]

    def __post_init__(self) -> None:
        object.__setattr__(self, "cameras", tuple(self.cameras))
        if len(self.cameras) != 6:
            raise CalibrationError(f"a rig needs 6 cameras, got {len(self.cameras)}")

    def __len__(self) -> int:
        return len(self.cameras)

    def __iter__(self):
        return iter(self.cameras)

    def __getitem__(self, index: int) -> Camera:
        return self.cameras[index]

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(c.name for c in self.cameras)

    @property
    def mean_translation(self) -> np.ndarray:
        """Mean of the six camera centres in the ego frame (metres): the panorama's viewpoint."""
        return np.mean([c.translation for c in self.cameras], axis=0)

    def fingerprint(self) -> str:
        """A stable hex digest of everything in the rig that affects a lookup table."""
        digest = hashlib.sha256()
        for cam in self.cameras:
            digest.update(f"{cam.name}|{cam.width}|{cam.height}|{cam.nominal_fov_deg!r}|".encode())
            for array in (cam.intrinsics, cam.rotation, cam.translation):
                digest.update(np.ascontiguousarray(array, dtype="<f8").tobytes())
        return digest.hexdigest()[:16]

    @classmethod
    def from_nuscenes(
        cls,
        calibrated_sensors: Mapping[str, Mapping],
        image_sizes: Mapping[str, tuple[int, int]] | tuple[int, int],
        channels: Sequence[str] = NUSCENES_CAMERAS,
    ) -> Rig:
        """Build a rig from nuScenes ``calibrated_sensor`` records keyed by channel.

        ``image_sizes`` is (width, height) for all cameras or a per-channel mapping. Records hold
        ``translation`` (metres), ``rotation`` (quaternion w, x, y, z, camera->ego) and
        ``camera_intrinsic`` (3x3).
        """
        cameras = []
        for index, channel in enumerate(channels):
            if channel not in calibrated_sensors:
                raise CalibrationError(f"camera {channel}: no calibrated_sensor record")
            record = calibrated_sensors[channel]
            size = image_sizes[channel] if isinstance(image_sizes, Mapping) else image_sizes
            try:
                rotation = Quaternion(np.asarray(record["rotation"], dtype=np.float64)).rotation_matrix
            except (ValueError, ZeroDivisionError) as error:
                raise CalibrationError(f"camera {channel}: bad rotation quaternion ({error})") from None
            cameras.append(Camera(
                name=channel, width=int(size[0]), height=int(size[1]),
                intrinsics=np.asarray(record["camera_intrinsic"], dtype=np.float64),
                rotation=rotation, translation=np.asarray(record["translation"], dtype=np.float64),
                nominal_fov_deg=NOMINAL_FOV_DEG[index],
            ))
        return cls(tuple(cameras))

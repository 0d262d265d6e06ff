"""Calibrated cameras and camera rigs, the inputs of every stitching geometry.

A :class:`Camera` carries what affects a lookup table: image size, intrinsics, lens model and
distortion (``stitcher.stitching.lens``), the camera->ego rotation and translation (camera axes in OpenCV
convention: x right, y down, z along the optical axis; ego axes: x forward, y left, z up, metres) and
the nominal field of view used by the paper geometry. A :class:`Rig` is 2 to 12 cameras with a named
front camera (the datasets' rigs: six in the C1..C6 order of ``stitcher.classes``, C4 in front); a
:class:`RigPool` makes rigs that differ only by calibration noise one rig (one lookup table).
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from pyquaternion import Quaternion

from stitcher.classes import NOMINAL_FOV_DEG, NUSCENES_CAMERAS, REFERENCE_CAMERA_INDEX
from stitcher.errors import CalibrationError
from stitcher.stitching import lens

# Two cameras closer than this are one camera (DeepAccident recomputes its calibration per frame in
# float32 from world transforms, so one rig jitters by 1e-6..1e-5 from frame to frame).
POSITION_TOLERANCE_M = 1e-4
ROTATION_TOLERANCE_RAD = 1e-5
INTRINSICS_TOLERANCE = 1e-5  # relative to the largest intrinsic entry (0.01 px at f = 1000 px)
MIN_CAMERAS, MAX_CAMERAS = 2, 12


@dataclass(frozen=True, eq=False)
class Camera:
    """One calibrated camera.

    Attributes:
        name: sensor channel, e.g. ``CAM_FRONT`` or ``Camera_Front``.
        width, height: image size in pixels that ``intrinsics`` refers to.
        intrinsics: 3x3 matrix K (fx, fy, cx, cy in pixels).
        rotation: 3x3 camera->ego rotation matrix.
        translation: camera centre in the ego frame, metres, shape (3,).
        nominal_fov_deg: horizontal FOV the paper geometry assumes (70 or 110 degrees); None for a
            camera of a user's rig, which the paper geometry does not stitch.
        raw_focal: ``K[0,0], K[1,1]`` of the intrinsic matrix as the dataset file stores it, where
            that is not a plain pinhole K (DeepAccident folds the UE -> optical axis swap into it,
            so these are cx and 0); the paper geometry's radius offset reads these raw entries, as
            the authors' stitcher does. None: they are fx, fy.
        model: lens model, ``pinhole``, ``radtan`` or ``fisheye`` (``stitcher.stitching.lens``).
        distortion: the model's coefficients in OpenCV's order (empty for ``pinhole``).
    """

    name: str
    width: int
    height: int
    intrinsics: np.ndarray
    rotation: np.ndarray
    translation: np.ndarray
    nominal_fov_deg: float | None
    raw_focal: tuple[float, float] | None = None
    model: str = "pinhole"
    distortion: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        for field in ("intrinsics", "rotation", "translation"):
            value = np.array(getattr(self, field), dtype=np.float64)
            value.setflags(write=False)
            object.__setattr__(self, field, value)
        if self.raw_focal is not None:
            object.__setattr__(self, "raw_focal", tuple(float(v) for v in self.raw_focal))
        object.__setattr__(self, "distortion", tuple(float(v) for v in self.distortion))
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
        elif not all(np.isfinite(a).all() for a in (self.intrinsics, self.rotation, self.translation,
                                                    self.stored_focal)):
            problem = "calibration contains NaN or infinite values"
        elif self.intrinsics[0, 0] <= 0 or self.intrinsics[1, 1] <= 0:
            problem = f"focal length must be positive (fx={self.intrinsics[0, 0]}, fy={self.intrinsics[1, 1]})"
        elif not np.allclose(self.rotation @ self.rotation.T, np.eye(3), atol=1e-5):
            problem = "rotation is not orthonormal"
        elif self.nominal_fov_deg is not None and not 0 < self.nominal_fov_deg < 180:
            problem = f"nominal FOV {self.nominal_fov_deg} is not in (0, 180) degrees"
        else:
            problem = lens.problem(self.model, self.distortion)
        if problem:
            raise CalibrationError(f"camera {self.name}: {problem}")

    @property
    def fx(self) -> float:
        return float(self.intrinsics[0, 0])

    @property
    def fy(self) -> float:
        return float(self.intrinsics[1, 1])

    @property
    def stored_focal(self) -> tuple[float, float]:
        """``K[0,0], K[1,1]`` as the dataset stores them (:attr:`raw_focal`, else fx, fy)."""
        return self.raw_focal if self.raw_focal is not None else (self.fx, self.fy)

    def matches(self, other: Camera) -> bool:
        """Whether ``other`` is this camera up to calibration noise (the module's tolerances).

        Same name, image size, nominal FOV and lens model; centres within POSITION_TOLERANCE_M; rotations
        within ROTATION_TOLERANCE_RAD of each other; intrinsics (and raw focal entries) within
        INTRINSICS_TOLERANCE of the largest entry, distortion coefficients within INTRINSICS_TOLERANCE.
        Compared as values, so -0.0 equals 0.0.
        """
        if (self.name, self.width, self.height, self.nominal_fov_deg, self.model, len(self.distortion)) != \
                (other.name, other.width, other.height, other.nominal_fov_deg, other.model, len(other.distortion)):
            return False
        if np.abs(np.subtract(self.distortion, other.distortion)).max(initial=0.0) > INTRINSICS_TOLERANCE:
            return False
        if (self.raw_focal is None) != (other.raw_focal is None):
            return False
        scale = INTRINSICS_TOLERANCE * max(np.abs(self.intrinsics).max(), np.abs(self.stored_focal).max(), 1.0)
        # ||R1 - R2||_F = 2 sqrt(2) sin(angle / 2) for rotations: well conditioned at tiny angles.
        angle = 2.0 * np.arcsin(min(1.0, np.linalg.norm(self.rotation - other.rotation) / (2.0 * np.sqrt(2.0))))
        return bool(np.linalg.norm(self.translation - other.translation) <= POSITION_TOLERANCE_M
                    and angle <= ROTATION_TOLERANCE_RAD
                    and np.abs(self.intrinsics - other.intrinsics).max() <= scale
                    and np.abs(np.subtract(self.stored_focal, other.stored_focal)).max() <= scale)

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
        return Camera(self.name, width, height, K, self.rotation, self.translation, self.nominal_fov_deg,
                      self.raw_focal, self.model, self.distortion)


@dataclass(frozen=True, eq=False)
class Rig:
    """2 to 12 cameras; ``front`` is the index of the camera that defines the panorama's forward direction.

    The datasets' rigs are six cameras in C1..C6 order (BACK, BACK_LEFT, FRONT_LEFT, FRONT, FRONT_RIGHT,
    BACK_RIGHT) with C4 in front, the default for six cameras; other rigs must name their front camera.
    ``convention`` names the geometry convention the rig was built for when its source builds a
    different rig per geometry (DeepAccident: ``paper`` or ``calibrated``, the geometry's
    ``rig_convention``); None (true camera->ego poses, e.g. nuScenes) fits every geometry. A geometry
    refuses a rig of another convention. It is not part of :meth:`fingerprint`.
    """

    cameras: tuple[Camera, ...]
    convention: str | None = None
    front: int | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "cameras", tuple(self.cameras))
        count = len(self.cameras)
        if not MIN_CAMERAS <= count <= MAX_CAMERAS:
            raise CalibrationError(f"a rig needs {MIN_CAMERAS} to {MAX_CAMERAS} cameras, got {count}")
        if self.front is None:
            if count != 6:
                raise CalibrationError(f"a rig of {count} cameras needs a front camera")
            object.__setattr__(self, "front", REFERENCE_CAMERA_INDEX)
        elif not 0 <= self.front < count:
            raise CalibrationError(f"front camera index {self.front} is not one of the {count} cameras")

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
        """Mean of the camera centres in the ego frame (metres): the panorama's viewpoint."""
        return np.mean([c.translation for c in self.cameras], axis=0)

    def fingerprint(self) -> str:
        """A stable hex digest of everything in the rig that affects a lookup table.

        The lens and the front camera enter only where they differ from a pinhole and from C4 of six
        cameras, so the datasets' rigs keep the digests (and cached tables) they always had.
        """
        digest = hashlib.sha256()
        if (len(self), self.front) != (6, REFERENCE_CAMERA_INDEX):
            digest.update(f"front={self.front}|".encode())
        for cam in self.cameras:
            digest.update(f"{cam.name}|{cam.width}|{cam.height}|{cam.nominal_fov_deg!r}|".encode())
            for array in (cam.intrinsics, cam.rotation, cam.translation):
                digest.update(np.ascontiguousarray(array, dtype="<f8").tobytes())
            if cam.raw_focal is not None:
                digest.update(np.asarray(cam.raw_focal, dtype="<f8").tobytes())
            if cam.model != "pinhole":
                digest.update(f"{cam.model}|".encode() + np.asarray(cam.distortion, dtype="<f8").tobytes())
        return digest.hexdigest()[:16]

    def matches(self, other: Rig) -> bool:
        """Whether ``other`` has this rig's convention and every camera matches (:meth:`Camera.matches`)."""
        return self.convention == other.convention and len(self) == len(other) and self.front == other.front \
            and all(a.matches(b) for a, b in zip(self, other))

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


class RigPool:
    """One :class:`Rig` object per distinct rig: a rig that :meth:`Rig.matches` one already seen is
    replaced by that one, so frames whose calibration differs only by noise share one lookup table.

    Matching is within a tolerance, not by rounding to a grid (noise straddling a grid line would
    split one rig). The first rig seen of a group represents it, so the same frames in the same
    order always give the same tables.
    """

    def __init__(self) -> None:
        self._rigs: list[Rig] = []

    def get(self, rig: Rig) -> Rig:
        """The pooled rig equal to ``rig`` within tolerance (``rig`` itself if it is new)."""
        for index, known in enumerate(self._rigs):
            if known is rig or known.matches(rig):
                if index:  # frames come scene by scene: keep the last match in front
                    self._rigs.insert(0, self._rigs.pop(index))
                return known
        self._rigs.insert(0, rig)
        return rig

    def __len__(self) -> int:
        return len(self._rigs)

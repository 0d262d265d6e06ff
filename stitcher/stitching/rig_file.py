"""Rig files: a user's own camera rig as JSON, read into a :class:`stitcher.stitching.camera.Rig`.

The format is documented in docs/panorama.md ("Your own rig")::

    {"front": "front",
     "cameras": [{"name": "front", "width": 1920, "height": 1080,
                  "K": [[fx, 0, cx], [0, fy, cy], [0, 0, 1]],
                  "model": "pinhole" | "radtan" | "fisheye", "distortion": [...],
                  "rotation": [w, x, y, z] or a 3x3 matrix, "translation": [x, y, z]}, ...]}

``rotation`` and ``translation`` are camera->ego (metres); camera axes are OpenCV's (x right, y down,
z forward), the ego frame is x forward, y left, z up. A rig file's rig has the ``calibrated``
convention: the paper geometry, defined for the datasets' rigs only, refuses it.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
from pyquaternion import Quaternion

from stitcher.errors import CalibrationError, DataError
from stitcher.stitching.camera import MAX_CAMERAS, MIN_CAMERAS, Camera, Rig

_FIELDS = ("name", "width", "height", "K", "model", "distortion", "rotation", "translation")
_REQUIRED = ("name", "width", "height", "K", "rotation", "translation")
UNIT_TOLERANCE = 1e-3  # how far a quaternion's norm, or a matrix's R R^T, may be from unit


def read_rig(path: str | Path) -> Rig:
    """The rig of a rig file.

    Raises:
        DataError: one line naming the file, and the camera and field where one is at fault (unreadable
            file, bad JSON, missing or unknown field, unknown model, wrong number of coefficients, a
            non-rotation, a missing front camera, duplicate names).
    """
    path = Path(path)
    try:
        document = json.loads(path.read_text(encoding="utf-8"))
    except OSError as error:
        raise DataError(f"{path}: cannot read the rig file ({error.strerror or error})") from None
    except (UnicodeDecodeError, json.JSONDecodeError) as error:
        raise DataError(f"{path}: not a JSON rig file ({error})") from None
    try:
        return parse_rig(document)
    except CalibrationError as error:
        raise DataError(f"{path}: {error}") from None


def parse_rig(document: Any) -> Rig:
    """The rig of a parsed rig file; CalibrationError naming the camera and field at fault."""
    if not isinstance(document, dict) or not isinstance(document.get("cameras"), list):
        raise CalibrationError('a rig file is an object with a "cameras" list')
    unknown = sorted(set(document) - {"front", "cameras"})
    if unknown:
        raise CalibrationError(f"unknown field {unknown[0]!r} (a rig file has \"front\" and \"cameras\")")
    entries = document["cameras"]
    if not MIN_CAMERAS <= len(entries) <= MAX_CAMERAS:
        raise CalibrationError(f"cameras: a rig has {MIN_CAMERAS} to {MAX_CAMERAS} cameras, got {len(entries)}")
    cameras = [_camera(entry, position) for position, entry in enumerate(entries)]
    names = [cam.name for cam in cameras]
    for position, name in enumerate(names):
        if name in names[:position]:
            raise CalibrationError(f"camera {name}: name: used by two cameras")
    front = document.get("front")
    if front not in names:
        raise CalibrationError(f"front: {front!r} is not the name of a camera (cameras: {', '.join(names)})")
    return Rig(tuple(cameras), convention="calibrated", front=names.index(front))


def _camera(entry: Any, position: int) -> Camera:
    """One camera entry; errors name the camera (or its position when it has no usable name) and the field."""
    if not isinstance(entry, dict):
        raise CalibrationError(f"cameras[{position}]: must be an object")
    name = entry.get("name")
    label = f"camera {name}" if isinstance(name, str) and name else f"cameras[{position}]"
    for field in _REQUIRED:
        if field not in entry:
            raise CalibrationError(f"{label}: {field}: missing")
    unknown = sorted(set(entry) - set(_FIELDS))
    if unknown:
        raise CalibrationError(f"{label}: {unknown[0]}: unknown field (fields: {', '.join(_FIELDS)})")
    if not isinstance(name, str) or not name or "/" in name or name in (".", ".."):
        raise CalibrationError(f"{label}: name: must be a non-empty folder name")

    def numbers(field: str, shape: tuple[int, ...] | None) -> np.ndarray:
        try:
            value = np.array(entry[field], dtype=np.float64)
        except (TypeError, ValueError):
            value = None
        if value is None or (shape is not None and value.shape != shape) or not np.isfinite(value).all():
            wanted = "x".join(map(str, shape)) if shape else "a list of"
            raise CalibrationError(f"{label}: {field}: must be {wanted} finite numbers")
        return value

    size = []
    for field in ("width", "height"):
        value = entry[field]
        if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
            raise CalibrationError(f"{label}: {field}: must be a positive whole number of pixels")
        size.append(value)
    intrinsics = numbers("K", (3, 3))
    if intrinsics[0, 0] <= 0 or intrinsics[1, 1] <= 0 or intrinsics[1, 0] != 0 \
            or not np.array_equal(intrinsics[2], [0.0, 0.0, 1.0]):
        raise CalibrationError(f"{label}: K: must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0")
    model = entry.get("model", "pinhole")
    distortion = tuple(numbers("distortion", None).reshape(-1)) if "distortion" in entry else ()
    rotation = _rotation(entry["rotation"], label)
    translation = numbers("translation", (3,))
    try:
        return Camera(name, size[0], size[1], intrinsics, rotation, translation, None, model=model,
                      distortion=distortion)
    except CalibrationError as error:  # lens problems: "camera NAME: model ..." / "distortion ..."
        text = str(error).split(": ", 1)[1]
        field = "model" if text.startswith("model") else "distortion"
        raise CalibrationError(f"{label}: {field}: {text}") from None


def _rotation(value: Any, label: str) -> np.ndarray:
    """A camera->ego rotation from a unit quaternion [w, x, y, z] or a 3x3 rotation matrix."""
    try:
        array = np.array(value, dtype=np.float64)
    except (TypeError, ValueError):
        array = np.zeros(0)
    if array.shape == (4,) and np.isfinite(array).all():
        if abs(np.linalg.norm(array) - 1.0) > UNIT_TOLERANCE:
            raise CalibrationError(f"{label}: rotation: quaternion [w, x, y, z] has norm "
                                   f"{np.linalg.norm(array):.6g}, not 1")
        return Quaternion(array / np.linalg.norm(array)).rotation_matrix
    if array.shape == (3, 3) and np.isfinite(array).all():
        if not np.allclose(array @ array.T, np.eye(3), atol=UNIT_TOLERANCE) or np.linalg.det(array) < 0:
            raise CalibrationError(f"{label}: rotation: not a rotation matrix (orthonormal, determinant +1)")
        if np.allclose(array @ array.T, np.eye(3), atol=1e-12, rtol=0):
            return array  # as written, so a rig file written from a rig reads back to the same fingerprint
        u, _, vt = np.linalg.svd(array)  # the nearest rotation to a matrix rounded in the file
        return u @ vt
    raise CalibrationError(f"{label}: rotation: must be a quaternion [w, x, y, z] or a 3x3 matrix")


def rig_document(rig: Rig) -> dict[str, Any]:
    """The rig-file JSON object of ``rig`` (rotations as 3x3 matrices): :func:`parse_rig` reads it back."""
    return {"front": rig[rig.front].name,
            "cameras": [{"name": cam.name, "width": cam.width, "height": cam.height, "K": cam.intrinsics.tolist(),
                         "model": cam.model, "distortion": list(cam.distortion), "rotation": cam.rotation.tolist(),
                         "translation": cam.translation.tolist()} for cam in rig]}


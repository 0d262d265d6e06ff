"""Lens models: how a camera-frame ray becomes an image pixel, and back.

Three models, with OpenCV's conventions and coefficient order (camera axes x right, y down, z forward):

- ``pinhole``: no distortion, ``u = fx x/z + s y/z + cx``, ``v = fy y/z + cy``;
- ``radtan``: OpenCV's radial-tangential model, coefficients ``k1, k2, p1, p2[, k3[, k4, k5, k6]]``
  (4, 5 or 8 values; the rational k4-k6 divide the radial factor), as ``cv2.projectPoints``;
- ``fisheye``: the equidistant model of ``cv2.fisheye``, ``k1..k4``: a ray at angle theta from the
  optical axis lands at distorted radius ``theta (1 + k1 theta^2 + k2 theta^4 + k3 theta^6 + k4 theta^8)``
  in normalised coordinates. Unlike ``cv2.fisheye`` it also projects rays behind the image plane
  (theta > 90 degrees), so lenses with fields of view beyond 180 degrees work.

A distortion polynomial folds back beyond some radius (its value stops growing): rays past that
point are not seen by the camera (:func:`project` marks them invalid), so a fold can never paint a
pixel twice. The lens only changes how a lookup table is built; stitching a frame costs the same.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np

MODELS = ("pinhole", "radtan", "fisheye")
COEFFICIENT_COUNTS = {"pinhole": (0,), "radtan": (4, 5, 8), "fisheye": (4,)}
_FOLD_SEARCH_STEPS = 20000  # samples of the radial curve when looking for its fold


def problem(model: str, distortion: tuple[float, ...]) -> str | None:
    """Why ``model`` with ``distortion`` is not a lens (unknown model, wrong count, not finite), or None."""
    if model not in MODELS:
        return f"model {model!r} is unknown (choose from {', '.join(MODELS)})"
    counts = COEFFICIENT_COUNTS[model]
    if len(distortion) not in counts:
        wanted = " or ".join(str(n) for n in counts)
        return f"distortion has {len(distortion)} coefficients, the {model} model takes {wanted}"
    if not all(math.isfinite(k) for k in distortion):
        return "distortion contains NaN or infinite values"
    return None


def _radtan_terms(coefficients: tuple[float, ...], r2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Numerator 1 + k1 r^2 + k2 r^4 + k3 r^6 and denominator 1 + k4 r^2 + k5 r^4 + k6 r^6 of the radial factor."""
    k1, k2, _, _, k3, k4, k5, k6 = tuple(coefficients) + (0.0,) * (8 - len(coefficients))
    return 1 + r2 * (k1 + r2 * (k2 + r2 * k3)), 1 + r2 * (k4 + r2 * (k5 + r2 * k6))


def _radtan_radial(coefficients: tuple[float, ...], r2: np.ndarray) -> np.ndarray:
    """The radial factor of the radtan model (numerator over denominator)."""
    numerator, denominator = _radtan_terms(coefficients, r2)
    return numerator / denominator


def _fisheye_radius(coefficients: tuple[float, ...], theta: np.ndarray) -> np.ndarray:
    """Distorted normalised radius theta (1 + k1 theta^2 + ... + k4 theta^8) of the equidistant model."""
    k1, k2, k3, k4 = coefficients
    t2 = theta * theta
    return theta * (1 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4))))


def _radial_curve(model: str, distortion: tuple[float, ...], radius: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(distorted radius, where the curve has ended) at undistorted ``radius`` (radtan: r; fisheye: theta);
    a radtan curve ends where its rational denominator reaches 0."""
    if model == "fisheye":
        return _fisheye_radius(distortion, radius), np.zeros(len(radius), dtype=bool)
    numerator, denominator = _radtan_terms(distortion, radius**2)
    ends = denominator <= 0
    return radius * numerator / np.where(ends, 1.0, denominator), ends


@lru_cache(maxsize=64)
def fold_limit(model: str, distortion: tuple[float, ...]) -> float:
    """Largest undistorted radius (radtan: |(x, y)| / z; fisheye: theta in radians, at most pi) up to which
    the distorted radius keeps growing, so that the lens maps rays to pixels one to one.

    Found on a grid, refined twice around the first fall (to about 1e-10 of the search range).
    """
    if model == "pinhole":
        return math.inf
    lo, hi = 0.0, math.pi if model == "fisheye" else 20.0  # radtan: r = 20 is 87 degrees off axis
    for round_ in range(3):
        radius = np.linspace(lo, hi, _FOLD_SEARCH_STEPS + 1)
        distorted, ends = _radial_curve(model, distortion, radius)
        falling = np.flatnonzero((np.diff(distorted) <= 0) | ends[1:])
        if not len(falling):
            if round_ == 0:
                return math.pi if model == "fisheye" else math.inf
            break
        first = falling[0]
        lo, hi = float(radius[max(first - 1, 0)]), float(radius[first + 1])
    return lo


def project(model: str, distortion: tuple[float, ...], intrinsics: np.ndarray, x: np.ndarray, y: np.ndarray,
            z: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Camera-frame points (x, y, z) -> image pixels (u, v) and whether the lens sees them.

    Arrays of any one shape, float64 arithmetic. Invalid points (behind a pinhole or radtan camera, past
    the lens's fold, or on a fisheye's axis behind it) get u = v = 0.
    """
    x, y, z = (np.asarray(a, dtype=np.float64) for a in (x, y, z))
    limit = fold_limit(model, tuple(distortion))
    if model == "fisheye":
        rho = np.hypot(x, y)
        theta = np.arctan2(rho, z)
        valid = (theta < limit) & ((rho > 0) | (z > 0))
        scale = _fisheye_radius(distortion, theta) / np.where(rho > 0, rho, 1.0)  # on the axis x = y = 0
        xd, yd = x * scale, y * scale
    else:
        valid = z > 0
        safe_z = np.where(valid, z, 1.0)
        a, b = x / safe_z, y / safe_z
        if model == "radtan":
            r2 = a * a + b * b
            valid &= r2 < limit * limit
            xd, yd = _radtan_distort(distortion, a, b)
        else:
            xd, yd = a, b
    K = np.asarray(intrinsics, dtype=np.float64)
    u = np.where(valid, K[0, 0] * xd + K[0, 1] * yd + K[0, 2], 0.0)
    v = np.where(valid, K[1, 1] * yd + K[1, 2], 0.0)
    return u, v, valid


def unproject(model: str, distortion: tuple[float, ...], intrinsics: np.ndarray, u: np.ndarray,
              v: np.ndarray) -> np.ndarray:
    """Image pixels (u, v) -> unit camera-frame rays (..., 3): the inverse of :func:`project` within the fold.

    The distortion is undone by Newton's method (fisheye: on theta; radtan: on both coordinates), which
    converges within the fold, where the lens is one to one.
    """
    K = np.asarray(intrinsics, dtype=np.float64)
    yd = (np.asarray(v, dtype=np.float64) - K[1, 2]) / K[1, 1]
    xd = (np.asarray(u, dtype=np.float64) - K[0, 2] - K[0, 1] * yd) / K[0, 0]
    if model == "fisheye":
        distorted = np.hypot(xd, yd)
        theta = np.minimum(distorted, fold_limit(model, tuple(distortion)))
        for _ in range(50):
            step = 1e-6
            value = _fisheye_radius(distortion, theta) - distorted
            slope = (_fisheye_radius(distortion, theta + step) - _fisheye_radius(distortion, theta - step)) / (2 * step)
            theta = np.clip(theta - value / np.where(slope > 0, slope, 1.0), 0.0, math.pi)
        scale = np.where(distorted > 0, np.sin(theta) / np.where(distorted > 0, distorted, 1.0), 0.0)
        rays = np.stack([xd * scale, yd * scale, np.cos(theta)], axis=-1)
    else:
        a, b = xd.copy(), yd.copy()
        if model == "radtan":
            for _ in range(30):  # Newton's method on the 2-D distortion, its Jacobian by central differences
                ea, eb = (d - t for d, t in zip(_radtan_distort(distortion, a, b), (xd, yd)))
                step = 1e-7
                ja = [(p - m) / (2 * step) for p, m in zip(_radtan_distort(distortion, a + step, b),
                                                           _radtan_distort(distortion, a - step, b))]
                jb = [(p - m) / (2 * step) for p, m in zip(_radtan_distort(distortion, a, b + step),
                                                           _radtan_distort(distortion, a, b - step))]
                det = ja[0] * jb[1] - jb[0] * ja[1]
                det = np.where(np.abs(det) > 1e-12, det, 1e-12)
                a, b = a - (jb[1] * ea - jb[0] * eb) / det, b - (ja[0] * eb - ja[1] * ea) / det
        rays = np.stack([a, b, np.ones_like(a)], axis=-1)
    return rays / np.linalg.norm(rays, axis=-1, keepdims=True)


def _radtan_distort(distortion: tuple[float, ...], a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Undistorted normalised coordinates (a, b) -> distorted ones (OpenCV's radial-tangential model)."""
    p1, p2 = distortion[2], distortion[3]
    r2 = a * a + b * b
    radial = _radtan_radial(distortion, r2)
    return (a * radial + 2 * p1 * a * b + p2 * (r2 + 2 * a * a),
            b * radial + p1 * (r2 + 2 * b * b) + 2 * p2 * a * b)

"""The stitching geometries as typed objects: the one place a geometry choice is resolved.

A geometry is a frozen (hashable) dataclass that carries everything the choice implies: its name,
how each camera samples the panorama, the rig convention it needs (DeepAccident builds a different
rig for each geometry), the tag that tells its lookup-table cache files apart, its own parameters
(the calibrated sphere radius) and what the build fingerprint and the manifest record of it.
:func:`resolve` turns a geometry name and a sphere radius (text or metres) into one; everything below the
CLI takes the object.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from stitcher.errors import CalibrationError, ConfigError
from stitcher.stitching import geometry_calibrated, geometry_paper
from stitcher.stitching.camera import Rig
from stitcher.stitching.panorama import CameraSampling

DEFAULT_SPHERE_RADIUS_M = geometry_calibrated.DEFAULT_SPHERE_RADIUS_M


class Geometry(ABC):
    """A stitching geometry with its parameters (see :data:`GEOMETRIES` for the concrete ones)."""

    name: ClassVar[str]
    rig_convention: ClassVar[str]
    """Which rig this geometry stitches correctly; a :class:`Rig` tagged with another is refused."""

    @property
    @abstractmethod
    def sphere_radius_m(self) -> float | None:
        """Radius (metres, ``inf`` allowed) of the surface the panorama is projected from; None if none."""

    @abstractmethod
    def sampling(self, rig: Rig, index: int, pano_size: tuple[int, int], columns: np.ndarray) -> CameraSampling:
        """Where camera ``index`` is sampled, with what weight, for the given panorama columns."""

    @property
    def cache_tag(self) -> str:
        """Suffix of this geometry's lookup-table cache names after the panorama size ('' if none)."""
        return ""

    def content(self) -> dict[str, Any]:
        """What the build fingerprint records of this geometry (JSON-serialisable)."""
        return {"geometry": self.name}

    def manifest_entry(self) -> dict[str, Any]:
        """The manifest ``panorama`` keys of this geometry: ``geometry`` and ``sphere_radius_m``.

        An infinite radius is the string ``"inf"`` (JSON has no infinity); no radius is null.
        """
        radius = self.sphere_radius_m
        return {"geometry": self.name,
                "sphere_radius_m": "inf" if radius is not None and math.isinf(radius) else radius}

    def check_rig(self, rig: Rig) -> None:
        """Refuse a rig built for another geometry's convention (an untagged rig fits every geometry).

        Raises:
            CalibrationError: naming both conventions.
        """
        if rig.convention is not None and rig.convention != self.rig_convention:
            raise CalibrationError(f"a rig built for the {rig.convention!r} convention cannot be stitched "
                                   f"with the {self.name!r} geometry (it needs {self.rig_convention!r} rigs)")


@dataclass(frozen=True)
class PaperGeometry(Geometry):
    """The authors' stitching model, quirks included (``stitcher.stitching.geometry_paper``); no parameters."""

    name: ClassVar[str] = "paper"
    rig_convention: ClassVar[str] = "paper"

    @property
    def sphere_radius_m(self) -> None:
        return None

    def sampling(self, rig: Rig, index: int, pano_size: tuple[int, int], columns: np.ndarray) -> CameraSampling:
        return geometry_paper.camera_sampling(rig, index, pano_size, columns)

    def check_rig(self, rig: Rig) -> None:
        """Also refuse any rig but the datasets' six pinhole cameras with C4 in front, the only rigs the
        authors' model is defined for (nominal FOVs per camera, yaw and pitch measured from C4).

        Raises:
            CalibrationError: one line naming the geometry.
        """
        super().check_rig(rig)
        if not geometry_paper.is_dataset_rig(rig):
            raise CalibrationError(f"the {self.name!r} geometry is defined for the six-camera nuScenes and "
                                   f"DeepAccident rigs only (six pinhole cameras, C4 in front), not this rig "
                                   f"of {len(rig)} cameras; use the calibrated geometry")


@dataclass(frozen=True)
class CalibratedGeometry(Geometry):
    """Full intrinsics and poses projecting a sphere of ``sphere_radius_m`` metres (``inf``: directions
    only, no parallax for far scenes), feathered blend (``stitcher.stitching.geometry_calibrated``).

    Raises:
        ConfigError: naming the field ``sphere_radius`` unless the radius is positive (or ``inf``).
    """

    sphere_radius_m: float = DEFAULT_SPHERE_RADIUS_M
    name: ClassVar[str] = "calibrated"
    rig_convention: ClassVar[str] = "calibrated"

    def __post_init__(self) -> None:
        radius = self.sphere_radius_m
        if isinstance(radius, bool) or not isinstance(radius, (int, float)) or not radius > 0:
            raise ConfigError("sphere_radius", radius, "must be a positive number of metres or inf")
        object.__setattr__(self, "sphere_radius_m", float(radius))

    def sampling(self, rig: Rig, index: int, pano_size: tuple[int, int], columns: np.ndarray) -> CameraSampling:
        return geometry_calibrated.camera_sampling(rig, index, pano_size, self.sphere_radius_m, columns)

    @property
    def cache_tag(self) -> str:
        return "-inf" if math.isinf(self.sphere_radius_m) else f"-r{self.sphere_radius_m:g}m"

    def content(self) -> dict[str, Any]:
        # The default radius is left out so that builds made before the radius was an option resume.
        if self.sphere_radius_m == DEFAULT_SPHERE_RADIUS_M:
            return super().content()
        return {**super().content(), "sphere_radius_m": self.manifest_entry()["sphere_radius_m"]}


GEOMETRIES: dict[str, type[Geometry]] = {"paper": PaperGeometry, "calibrated": CalibratedGeometry}
"""Registry: geometry name -> geometry class."""
GEOMETRY_NAMES = tuple(GEOMETRIES)


def resolve(name: str, sphere_radius: str | float | None = None) -> Geometry:
    """The geometry the user chose: its ``name`` and ``sphere_radius`` (text or metres), checked here once.

    ``sphere_radius`` None means the geometry's default; it is accepted for ``calibrated`` only
    (``paper`` has no sphere radius, so giving one is refused rather than silently ignored). Text is
    a number of metres or ``inf``.

    Raises:
        ConfigError: naming the field (``geometry`` or ``sphere_radius``) for an unknown name, an
            unparsable or non-positive radius (0, negative, nan), or a radius given with ``paper``.
    """
    if name not in GEOMETRIES:
        raise ConfigError("geometry", name, f"choose from {', '.join(GEOMETRY_NAMES)}")
    if sphere_radius is None:
        return GEOMETRIES[name]()
    if name != CalibratedGeometry.name:
        raise ConfigError("sphere_radius", sphere_radius,
                          f"only the {CalibratedGeometry.name} geometry has a sphere radius")
    if isinstance(sphere_radius, str):
        try:
            sphere_radius = float(sphere_radius)
        except ValueError:
            raise ConfigError("sphere_radius", sphere_radius, "not a number of metres (or inf)") from None
    return CalibratedGeometry(sphere_radius)

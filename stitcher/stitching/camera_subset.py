"""The cameras of the rig a build stitches, the others dropped as if they had failed.

A subset keeps the rig whole (the paper geometry measures every camera against C4, CAM_FRONT, which
may itself be dropped) and only leaves the dropped cameras out of the lookup table: where a kept and a
dropped camera overlap, the kept one alone is used, and a panorama pixel no kept camera sees is black.
Dropped cameras' images are never read.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from stitcher.errors import ConfigError


@dataclass(frozen=True)
class CameraSubset:
    """Kept cameras as indices into the rig's order (C1..C6 for the datasets), with the cameras' names.

    Attributes:
        names: every camera of the rig: the dataset's C1..C6 (``NUSCENES_CAMERAS`` or ``DEEPACCIDENT_CAMERAS``),
            or a rig file's camera names.
        kept: indices of the kept cameras, ascending, at least one.
    """

    names: tuple[str, ...]
    kept: tuple[int, ...]

    @classmethod
    def parse(cls, text: str | None, names: Sequence[str]) -> CameraSubset:
        """The cameras chosen as text ``NAME,...`` among ``names``; None or empty text keeps all of them.

        Raises:
            ConfigError: naming the field ``cameras`` and the first unknown camera, listing the valid ones.
        """
        names = tuple(names)
        chosen = [part.strip() for part in (text or "").split(",") if part.strip()]
        for name in chosen:
            if name not in names:
                raise ConfigError("cameras", name, f"unknown camera (valid: {', '.join(names)})")
        kept = tuple(sorted({names.index(name) for name in chosen})) or tuple(range(len(names)))
        return cls(names, kept)

    @property
    def is_full(self) -> bool:
        return len(self.kept) == len(self.names)

    @property
    def kept_names(self) -> list[str]:
        return [self.names[i] for i in self.kept]

    def keeps(self, index: int) -> bool:
        return index in self.kept

    def content(self) -> dict[str, Any]:
        """What the build fingerprint records: nothing for all cameras, so full builds resume as before."""
        return {} if self.is_full else {"cameras": self.kept_names}

    @property
    def cache_tag(self) -> str:
        """Suffix of a lookup-table cache name: '' for all cameras, else e.g. ``-cams01345``."""
        return "" if self.is_full else "-cams" + "".join(str(i) for i in self.kept)

"""``onebev-synth``: a procedural world written in the real nuScenes and DeepAccident on-disk formats.

``make_nuscenes`` and ``make_deepaccident`` write whole datasets; ``make_district`` (a nuScenes scene's own
road layout), ``make_world`` (the template town of the DeepAccident scenarios), ``Scene`` and the render
functions are reusable (e.g. to judge a stitcher against the ideal panorama). ``procedural_shards`` writes
shards directly, without a dataset, for the GPU check.

The names are loaded on first use, so that ``stitcher.synth.procedural_shards`` imports neither the world
nor the camera model (the GPU machine has no pyquaternion).
"""

from __future__ import annotations

import importlib
from typing import Any

_HOMES = {"make_nuscenes": "nuscenes", "make_deepaccident": "deepaccident", "make_district": "world",
          "make_world": "world", "World": "world", "Scene": "render", "render_camera": "render",
          "render_rays": "render", "cast_rays": "render", "render_panorama": "render"}
__all__ = list(_HOMES)


def __getattr__(name: str) -> Any:
    if name not in _HOMES:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(f"{__name__}.{_HOMES[name]}"), name)

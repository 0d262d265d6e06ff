"""The BEV label grids of the two benchmarks (DESIGN.md section 4), shared by the raw and the release sources."""

from __future__ import annotations

from stitcher.sources.base import BevGrid

NUSCENES_BEV = BevGrid(size=(200, 200), resolution_m=0.5, range_m=(-50.0, 50.0, -50.0, 50.0))
# The raw 1200 px BEV image spans 120 m; the 10%..90% crop keeps 96 m, 0.48 m per output pixel.
DEEPACCIDENT_BEV = BevGrid(size=(200, 200), resolution_m=0.48, range_m=(-48.0, 48.0, -48.0, 48.0))

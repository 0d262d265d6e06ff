"""Stitching: camera rigs and lens models, the panorama frame, the paper and calibrated geometries, their
lookup tables and the per-frame remap (numba/OpenCV)."""

"""The bounds within which our stitch reproduces the authors' panorama of the genuine frame (scene-0061).

Measured (OpenCV 4.11, paper geometry): lossless (in memory or ``--codec png``) 53.0 dB PSNR with 738 of
5,760,000 pixels off by more than 5 grey levels in some channel; the default JPEG q95 path 46.6 dB with
15,126 such pixels. The bounds sit just below, so a regression of a fraction of a dB fails.
"""

from __future__ import annotations

import numpy as np

# codec -> (minimum PSNR in dB, most pixels with a channel off by more than 5 grey levels)
BOUNDS = {"png": (52.0, 1_000), "jpeg": (46.0, 18_000)}


def assert_reproduces_reference(ours: np.ndarray, reference: np.ndarray, codec: str) -> None:
    """``ours`` (H, W, 3) matches the authors' panorama within the bounds measured for ``codec``."""
    min_psnr, max_off = BOUNDS[codec]
    assert ours.shape == reference.shape == (600, 9600, 3)
    error = np.abs(ours.astype(np.int16) - reference.astype(np.int16))
    psnr = 10 * np.log10(255.0**2 / max(np.mean(error.astype(np.float64) ** 2), 1e-12))
    off = int((error > 5).any(axis=2).sum())
    assert psnr >= min_psnr and off <= max_off, f"{codec}: {psnr:.2f} dB, {off} pixels off by more than 5"

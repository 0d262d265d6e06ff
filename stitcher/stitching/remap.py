"""Per-frame stitching kernels: bilinear sampling of the six images through a lookup table + blend.

A table stores, per camera segment (a panorama rectangle the camera covers), OpenCV fixed-point
sampling maps (``map1`` int16 (x0, y0), ``map2`` uint16 fraction index in 1/32 pixel, what
``cv2.convertMaps`` makes, which cv2.remap reads without converting) and blend weights in units of
1/``WEIGHT_ONE``. ``WEIGHT_ONE`` = 65520 is divisible by 1..6, so the plain average of up to six
cameras is exact and a constant colour stays constant. A panorama pixel is round(sum of weight x
sample / WEIGHT_ONE), 0 where no camera contributes; a weight of WEIGHT_ONE gives the sample itself.
Two interchangeable kernels compute it:

- ``cv2``: a *direct* segment (full height, every weight WEIGHT_ONE: the columns one camera sees
  alone) is ``cv2.remap``-ed straight into its panorama rectangle, and so is one *base* segment per
  shared column run; the other segments are remapped into a small sample buffer, and a numba pass
  blends the shared columns cell by cell (:func:`blend_cells`: rectangles the same segments cover, most
  of them two cameras, the base one blended in place in a single vectorised pass);
- ``numba``: one fused numba pass that gathers, interpolates and blends (no sample buffer).

Pixels whose result depends on pixel values (the authors' border rule, see
``stitcher.stitching.panorama.CameraSampling``) are recomputed afterwards by :func:`apply_border_rule`.
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numba
import numpy as np

WEIGHT_ONE = 65520
_SUBPIXEL_BITS = 5  # cv2.remap's INTER_BITS
SUBPIXEL = 1 << _SUBPIXEL_BITS  # its 1/32 pixel grid (INTER_TAB_SIZE)
_COEF_BITS = 15  # cv2.remap's fixed-point bilinear coefficients for 8-bit images
# Segment row layout: camera, first panorama row, first column, rows, columns, offset in the flat arrays.
SEG_CAMERA, SEG_ROW, SEG_COL, SEG_HEIGHT, SEG_WIDTH, SEG_OFFSET = range(6)


def _bilinear_coefficients() -> np.ndarray:
    """(1024, 4) int32 coefficients of cv2's 8-bit bilinear table, rows indexed by 32 * y and x fractions.

    Each row sums to 2^15; like OpenCV, the rounding remainder goes to the largest coefficient.
    """
    frac = np.arange(SUBPIXEL) / SUBPIXEL
    ay, ax = np.meshgrid(frac, frac, indexing="ij")
    ax, ay = ax.ravel(), ay.ravel()
    exact = np.stack([(1 - ax) * (1 - ay), ax * (1 - ay), (1 - ax) * ay, ax * ay], axis=1)
    coef = np.rint(exact * (1 << _COEF_BITS)).astype(np.int32)
    rows = np.arange(len(coef))
    coef[rows, exact.argmax(axis=1)] += (1 << _COEF_BITS) - coef.sum(axis=1)
    return coef


BILINEAR = _bilinear_coefficients()


def remap_segments(images: Sequence[np.ndarray], segments: np.ndarray, map1: np.ndarray, map2: np.ndarray,
                   dst: np.ndarray) -> None:
    """Bilinear samples of every segment with ``cv2.remap``, written into ``dst`` without a copy.

    ``dst`` is the (H, W, 3) uint8 panorama (each segment into its own rectangle, a strided view that
    cv2.remap fills in place) or a (samples, 3) uint8 buffer (each segment at its offset).
    """
    into_panorama = dst.ndim == 3
    for cam, row, col, height, width, offset in segments:
        span = slice(offset, offset + height * width)
        target = dst[row:row + height, col:col + width] if into_panorama else dst[span].reshape(height, width, 3)
        cv2.remap(images[cam], map1[span].reshape(height, width, 2), map2[span].reshape(height, width),
                  cv2.INTER_LINEAR, dst=target, borderMode=cv2.BORDER_REPLICATE)


# Blend cell layout: first panorama row, rows, first column, columns, first member, members.
CELL_ROW, CELL_HEIGHT, CELL_COL, CELL_WIDTH, CELL_FIRST, CELL_COUNT = range(6)
_HALF, _ONE = np.uint32(WEIGHT_ONE // 2), np.uint32(WEIGHT_ONE)


@numba.njit(cache=True, nogil=True)
def blend_cells(samples: np.ndarray, weights: np.ndarray, segments: np.ndarray, in_panorama: np.ndarray,
                cells: np.ndarray, members: np.ndarray, out: np.ndarray) -> None:
    """out = round(sum over segments of weight * sample / WEIGHT_ONE) over every pixel of ``cells``.

    A cell is a panorama rectangle covered by the same segments throughout, ``members[first:first +
    count]`` (indices into ``segments``, the one in the panorama first); every pixel of the cells is
    written (0 where no segment covers). A segment's samples are ``samples`` at its offset, or where
    ``in_panorama`` says so, ``out`` itself at its rectangle (remapped there beforehand; at most one
    such segment per cell). One row of a cell at a time, in a few contiguous passes that LLVM
    vectorises: the common cell of two cameras, the panorama one first, in one pass in place. Serial:
    a build worker runs one thread, and a parallel loop compiles measurably slower on one.
    """
    flat = samples.reshape(-1)
    acc = np.empty(3 * out.shape[1], dtype=np.uint32)  # <= 6 x WEIGHT_ONE x 255 + WEIGHT_ONE / 2 < 2^32
    for cell in range(cells.shape[0]):
        row0, col0, cols = cells[cell, CELL_ROW], cells[cell, CELL_COL], cells[cell, CELL_WIDTH]
        first, count = cells[cell, CELL_FIRST], cells[cell, CELL_COUNT]
        for r in range(row0, row0 + cells[cell, CELL_HEIGHT]):
            target = out[r].reshape(-1)[3 * col0:3 * (col0 + cols)]
            if count == 0:
                target[:] = 0
            elif count == 2 and in_panorama[members[first]]:
                own, _ = _member_row(flat, weights, segments, in_panorama, members[first], r, col0, target)
                other, source = _member_row(flat, weights, segments, in_panorama, members[first + 1], r, col0, target)
                _blend_pair_in_place(target, own, other, source)
            else:
                for m in range(count):
                    weight, source = _member_row(flat, weights, segments, in_panorama, members[first + m], r, col0,
                                                 target)
                    _accumulate(acc, weight, source, m == 0, m == count - 1, target)


@numba.njit(cache=True, nogil=True)
def _member_row(flat: np.ndarray, weights: np.ndarray, segments: np.ndarray, in_panorama: np.ndarray, s: int,
                r: int, col0: int, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Segment ``s``'s weights and samples under ``target`` (panorama row ``r`` from column ``col0``):
    its part of the flat sample buffer, or ``target`` itself for a segment remapped into the panorama."""
    cols = target.shape[0] // 3
    i = segments[s, SEG_OFFSET] + (r - segments[s, SEG_ROW]) * segments[s, SEG_WIDTH] + col0 - segments[s, SEG_COL]
    return weights[i:i + cols], (target if in_panorama[s] else flat[3 * i:3 * (i + cols)])


@numba.njit(cache=True, nogil=True)
def _blend_pair_in_place(target: np.ndarray, own: np.ndarray, other: np.ndarray, source: np.ndarray) -> None:
    """target = round((own * target + other * source) / WEIGHT_ONE), pixel by pixel (3 channels each)."""
    for c in range(own.shape[0]):
        a, b = np.uint32(own[c]), np.uint32(other[c])
        for k in range(3):
            j = 3 * c + k
            target[j] = np.uint32(a * np.uint32(target[j]) + b * np.uint32(source[j]) + _HALF) // _ONE


@numba.njit(cache=True, nogil=True)
def _accumulate(acc: np.ndarray, weights: np.ndarray, source: np.ndarray, first: bool, last: bool,
                target: np.ndarray) -> None:
    """One segment's weighted samples added to ``acc`` (started at WEIGHT_ONE / 2 by the first), the last
    one rounding the sums into ``target`` (uint32 narrowing lets LLVM divide in vector lanes)."""
    for c in range(weights.shape[0]):
        w = np.uint32(weights[c])
        for k in range(3):
            j = 3 * c + k
            total = np.uint32((_HALF if first else acc[j]) + w * np.uint32(source[j]))
            if last:
                target[j] = total // _ONE
            else:
                acc[j] = total


@numba.njit(parallel=True, cache=True, nogil=True)
def gather_blend_rows(images: tuple, segments: np.ndarray, map1: np.ndarray, map2: np.ndarray,
                      weights: np.ndarray, coef: np.ndarray, out: np.ndarray) -> None:
    """The fused kernel: cv2.remap's 8-bit bilinear arithmetic (replicated border) and the blend."""
    height, width = out.shape[0], out.shape[1]
    half = 1 << (_COEF_BITS - 1)
    for r in numba.prange(height):
        acc = np.zeros((width, 3), dtype=np.int32)
        for s in range(segments.shape[0]):
            row0, col0 = segments[s, SEG_ROW], segments[s, SEG_COL]
            seg_h, seg_w = segments[s, SEG_HEIGHT], segments[s, SEG_WIDTH]
            if r < row0 or r >= row0 + seg_h:
                continue
            image = images[segments[s, SEG_CAMERA]]
            last_x, last_y = image.shape[1] - 1, image.shape[0] - 1
            base = segments[s, SEG_OFFSET] + (r - row0) * seg_w
            for c in range(seg_w):
                i = base + c
                w = np.int32(weights[i])
                if not w:
                    continue
                x0, y0 = np.int64(map1[i, 0]), np.int64(map1[i, 1])
                xa, xb = min(max(x0, 0), last_x), min(max(x0 + 1, 0), last_x)
                ya, yb = min(max(y0, 0), last_y), min(max(y0 + 1, 0), last_y)
                f = map2[i]
                c00, c01, c10, c11 = coef[f, 0], coef[f, 1], coef[f, 2], coef[f, 3]
                for k in range(3):
                    v = (c00 * np.int32(image[ya, xa, k]) + c01 * np.int32(image[ya, xb, k])
                         + c10 * np.int32(image[yb, xa, k]) + c11 * np.int32(image[yb, xb, k]))
                    acc[col0 + c, k] += w * min((v + half) >> _COEF_BITS, 255)
        for c in range(width):
            for k in range(3):
                out[r, c, k] = (acc[c, k] + WEIGHT_ONE // 2) // WEIGHT_ONE


@numba.njit(cache=True, nogil=True)
def apply_border_rule(images: tuple, out: np.ndarray, pixels: np.ndarray, starts: np.ndarray,
                      cameras: np.ndarray, xs: np.ndarray, ys: np.ndarray, weights: np.ndarray,
                      boxes: np.ndarray) -> None:
    """Recompute border pixels with the authors' float arithmetic and border rule.

    Pixel ``pixels[p]`` (flat index r * W + c) has entries ``starts[p]:starts[p + 1]``: camera,
    source x, y and weight. Each entry is sampled bilinearly on cv2's 1/32 grid in float, a tap
    outside the camera's ``boxes`` row (x_lo, y_lo, x_hi, y_hi) reading -1; entries whose blue
    channel comes out below 0 are dropped; the rest are averaged with their weights, rounded and
    saturated (0 when none is left). Only the listed pixels of ``out`` are touched, with scalar
    accumulators (no buffer of any size is allocated).
    """
    width = out.shape[1]
    for p in range(pixels.shape[0]):
        total0 = total1 = total2 = 0.0
        weight_sum = 0.0
        for e in range(starts[p], starts[p + 1]):
            cam = cameras[e]
            image = images[cam]
            qx = np.floor(xs[e] * SUBPIXEL + 0.5)
            qy = np.floor(ys[e] * SUBPIXEL + 0.5)
            x0, y0 = int(np.floor(qx / SUBPIXEL)), int(np.floor(qy / SUBPIXEL))
            fx, fy = qx / SUBPIXEL - x0, qy / SUBPIXEL - y0
            value0 = value1 = value2 = 0.0
            for dy in range(2):
                wy = fy if dy else 1.0 - fy
                yy = y0 + dy
                for dx in range(2):
                    w = (fx if dx else 1.0 - fx) * wy
                    if w == 0.0:
                        continue
                    xx = x0 + dx
                    if boxes[cam, 0] <= xx <= boxes[cam, 2] and boxes[cam, 1] <= yy <= boxes[cam, 3]:
                        value0 += w * image[yy, xx, 0]
                        value1 += w * image[yy, xx, 1]
                        value2 += w * image[yy, xx, 2]
                    else:
                        value0 -= w
                        value1 -= w
                        value2 -= w
            if value0 >= 0.0:
                weight_sum += weights[e]
                total0 += weights[e] * value0
                total1 += weights[e] * value1
                total2 += weights[e] * value2
        r, c = pixels[p] // width, pixels[p] % width
        for k, total in enumerate((total0, total1, total2)):
            v = np.floor(total / weight_sum + 0.5) if weight_sum > 0 else 0.0
            out[r, c, k] = min(max(v, 0.0), 255.0)

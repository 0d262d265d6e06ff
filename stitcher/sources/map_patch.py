"""The devkit's per-patch map geometry (``get_map_geom`` + ``_*_geom_to_mask``), for many records at once.

For each record near a patch the devkit clips it to the patch (global metres), turns and shifts the piece into
the patch's own frame, clips it again to the patch there, shifts and scales it to pixels and draws it. This
module does the same floating-point operations, batched over all records of several layers, and leaves out
the two clips where they cannot change anything:

* a record whose bounding box lies strictly inside the patch is not clipped if GEOS gives it back unchanged
  when clipping it to any polygon around it (:func:`unchanged_by_clipping`, checked once per record at load;
  a self-crossing line, for one, is cut at its crossings): then its rings may come back starting elsewhere
  or turned round, which neither ``cv2.fillPoly`` nor ``cv2.polylines`` can see, so its own vertices go
  straight through the affine steps;
* a record whose bounding box lies strictly outside the patch is dropped: its clip is empty, which the devkit
  skips.

Only the records crossing the patch edge go through GEOS, all in one call per clip. The affine steps are
``shapely.affinity``'s, written out with the same operations in the same order (:func:`rotation`,
:func:`translation`, :func:`scaling`, :func:`apply_affine`), so each vertex gets the same bits.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import cv2
import numpy as np
import shapely
from nuscenes.map_expansion.map_api import NuScenesMapExplorer
from shapely.errors import GEOSException
from shapely.geometry import MultiPolygon, Polygon
from shapely.geometry.base import BaseGeometry

PatchBox = tuple[float, float, float, float]
Affine = tuple[float, float, float, float, float, float]  # shapely's 2-D [a, b, d, e, xoff, yoff]
# How far (metres) a bounding box must lie inside or outside the patch to skip its clip: far above the
# rounding error of the patch test (coordinates of a few km, float64), far below any map feature.
MARGIN_M = 1e-6
_POLYGON, _MULTIPOLYGON = 3, 6  # shapely.get_type_id codes


def rotation(angle_deg: float, origin: tuple[float, float]) -> Affine:
    """``shapely.affinity.rotate``'s matrix: ``angle_deg`` counter-clockwise about ``origin``."""
    angle = angle_deg * math.pi / 180.0
    cosp, sinp = math.cos(angle), math.sin(angle)
    cosp = 0.0 if abs(cosp) < 2.5e-16 else cosp
    sinp = 0.0 if abs(sinp) < 2.5e-16 else sinp
    x0, y0 = origin
    return (cosp, -sinp, sinp, cosp, x0 - x0 * cosp + y0 * sinp, y0 - x0 * sinp - y0 * cosp)


def translation(dx: float, dy: float) -> Affine:
    """``shapely.affinity.affine_transform``'s matrix ``[1, 0, 0, 1, dx, dy]``, as the devkit passes it."""
    return (1.0, 0.0, 0.0, 1.0, dx, dy)


def scaling(xfact: float, yfact: float) -> Affine:
    """``shapely.affinity.scale``'s matrix about the origin ``(0, 0)``."""
    return (xfact, 0.0, 0.0, yfact, 0 - 0 * xfact, 0 - 0 * yfact)


def apply_affine(coords: np.ndarray, *steps: Affine) -> np.ndarray:
    """(n, 2) float64 coordinates after each step in turn, computed as ``shapely.affinity`` computes them."""
    x, y = coords[:, 0], coords[:, 1]
    for a, b, d, e, xoff, yoff in steps:
        x, y = a * x + b * y + xoff, d * x + e * y + yoff
    return np.stack([x, y], axis=1)


@dataclass(frozen=True)
class PatchFrame:
    """One frame's patch: the polygons the devkit clips with and the affine steps between its frames.

    Attributes:
        patch: the patch in global metres, turned by the patch angle (``get_patch_coord``).
        local_patch: the same patch in its own frame, centred on 0.
        to_local: global metres -> patch frame (turn by -angle about the centre, then shift it to 0).
        to_pixels: patch frame -> mask pixels (shift the corner to 0, scale to the canvas).
        centre: the patch centre, global metres.
        half_size: half the patch's extent along its own x and y axes, metres.
        angle_rad: the patch's turn, counter-clockwise from global x.
    """

    patch: Polygon
    local_patch: Polygon
    to_local: tuple[Affine, Affine]
    to_pixels: tuple[Affine, Affine]
    centre: tuple[float, float]
    half_size: tuple[float, float]
    angle_rad: float

    @classmethod
    def of(cls, patch_box: PatchBox, patch_angle: float, canvas: tuple[int, int]) -> PatchFrame:
        """The frame of the devkit's ``patch_box`` (x, y, height, width; metres) at ``patch_angle`` degrees,
        drawn on a ``canvas`` of (height, width) pixels."""
        x, y, height, width = patch_box
        return cls(patch=NuScenesMapExplorer.get_patch_coord(patch_box, patch_angle),
                   local_patch=_local_patch(height, width),
                   to_local=(rotation(-patch_angle, (x, y)), translation(-x, -y)),
                   to_pixels=(translation(width / 2.0, height / 2.0), scaling(canvas[1] / width, canvas[0] / height)),
                   centre=(x, y), half_size=(width / 2.0, height / 2.0), angle_rad=math.radians(patch_angle))

    def split(self, bounds: np.ndarray, unclipped: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Which records need no clip, lying inside the patch, and which must be clipped; the rest lie outside.

        Args:
            bounds: (n, 4) bounding boxes (minx, miny, maxx, maxy), global metres.
            unclipped: which records GEOS gives back unchanged (:func:`unchanged_by_clipping`); all if None.
                A record inside the patch but not among them is clipped.

        Inside and outside are decided with :data:`MARGIN_M` to spare, so both are certain; a NaN box (an
        empty geometry) counts as crossing and is left to GEOS.
        """
        cos, sin = math.cos(self.angle_rad), math.sin(self.angle_rad)
        dx = bounds[:, [0, 2, 2, 0]] - self.centre[0]
        dy = bounds[:, [1, 1, 3, 3]] - self.centre[1]
        u, v = dx * cos + dy * sin, dy * cos - dx * sin  # the corners in the patch's axes
        (hu, hv), m = self.half_size, MARGIN_M
        inside = (np.abs(u).max(axis=1) < hu - m) & (np.abs(v).max(axis=1) < hv - m)
        outside = ((u.min(axis=1) > hu + m) | (u.max(axis=1) < -hu - m) |
                   (v.min(axis=1) > hv + m) | (v.max(axis=1) < -hv - m))
        if unclipped is not None:
            inside &= unclipped
        return inside, ~inside & ~outside


@functools.lru_cache(maxsize=8)
def _local_patch(height: float, width: float) -> Polygon:
    """The devkit's patch of this size in its own frame (the same for every frame; shapely geometries are
    immutable, so one is shared)."""
    return NuScenesMapExplorer.get_patch_coord((0.0, 0.0, height, width))


def unchanged_by_clipping(geoms: np.ndarray) -> np.ndarray:
    """Which geometries GEOS clips to themselves, up to where their rings start and which way they run.

    Clipping a geometry to a polygon that contains it nodes only the geometry's own edges (the polygon's
    edges meet none of them), so one clip, to a box 1 m around it, tells for every patch that contains it,
    and for the geometry turned into the patch frame (which moves vertices by a few ulps: it could only
    matter where two of its edges come that close without touching). A geometry shapely cannot clip at all
    counts as changed.
    """
    bounds = shapely.bounds(geoms)
    around = shapely.box(bounds[:, 0] - 1.0, bounds[:, 1] - 1.0, bounds[:, 2] + 1.0, bounds[:, 3] + 1.0)
    try:
        clipped = shapely.intersection(geoms, around)
    except GEOSException:  # clip one at a time; those that fail stay None
        clipped = np.array([_clip_or_none(geometry, box) for geometry, box in zip(geoms, around)], dtype=object)
    return shapely.equals_exact(shapely.normalize(geoms), shapely.normalize(clipped), tolerance=0.0)


def _clip_or_none(geometry: BaseGeometry, box: Polygon | None) -> BaseGeometry | None:
    try:
        return shapely.intersection(geometry, box)
    except GEOSException:
        return None


def clip(pieces: np.ndarray, patch: Polygon, polygonal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The non-empty clips of ``pieces`` to ``patch`` (polygonal parts only, where ``polygonal``: the pieces
    of polygon layers), and the positions in ``pieces`` they come from."""
    clipped = _polygonal(shapely.intersection(pieces, patch), polygonal)
    kept = np.flatnonzero(~shapely.is_empty(clipped))
    return clipped[kept], kept


def _polygonal(pieces: np.ndarray, polygonal: np.ndarray) -> np.ndarray:
    """Clipped polygons without the lines and points where they only touch the patch edge.

    The devkit raises ``AttributeError`` on such a zero-area or mixed clip (a polygon edge lying exactly
    on the patch edge); a Polygon or MultiPolygon, all the devkit can draw, and the pieces of line layers
    (not ``polygonal``) pass unchanged.
    """
    out = pieces.copy()
    types = shapely.get_type_id(pieces)
    for k in np.flatnonzero(polygonal & (types != _POLYGON) & (types != _MULTIPOLYGON)):
        out[k] = polygonal_parts(pieces[k])
    return out


def polygonal_parts(geometry: BaseGeometry) -> Polygon | MultiPolygon:
    """The Polygon parts of a geometry (a collection, a multi-part), as one Polygon or MultiPolygon (empty if
    it has none): what is left to draw of a clip or a ``make_valid`` repair."""
    polygons = [part for part in shapely.get_parts(shapely.get_parts(geometry)) if part.geom_type == "Polygon"]
    return polygons[0] if len(polygons) == 1 else MultiPolygon(polygons)


def to_patch_frame(geoms: np.ndarray, frame: PatchFrame, polygonal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The devkit's ``get_map_geom`` + second clip for records crossing the patch edge: clip to the patch,
    turn and shift into the patch frame, clip to the local patch. ``polygonal`` says which records belong to
    polygon layers. Returns the pieces (patch frame, metres) and the positions in ``geoms`` they come from.
    Raises ``GEOSException`` as shapely does."""
    pieces, kept = clip(geoms, frame.patch, polygonal)
    if len(pieces):
        pieces = shapely.transform(pieces, lambda coords: apply_affine(coords, *frame.to_local))
    pieces, kept_again = clip(pieces, frame.local_patch, polygonal[kept])
    return pieces, kept[kept_again]


@dataclass
class Runs:
    """The vertex runs the devkit draws for some pieces, as int32 pixels, in drawing order.

    A run is one ring of a polygon piece or one part (line or point) of a line piece.

    Attributes:
        arrays: each run's (k, 2) int32 pixels: rounded for polygons, truncated for lines, as the devkit.
        piece: the piece each run belongs to, ascending (stable: a piece's runs keep their order).
        exterior: for a polygon ring, whether it is an exterior ring (filled with 1) or a hole (0).
    """

    arrays: list[np.ndarray]
    piece: np.ndarray
    exterior: np.ndarray

    @classmethod
    def of(cls, inside: np.ndarray, inside_pieces: np.ndarray, clipped: np.ndarray, clipped_pieces: np.ndarray,
           frame: PatchFrame, is_polygon: bool) -> Runs:
        """The runs of records lying inside the patch (global metres, not clipped) and of clipped pieces
        (:func:`to_patch_frame`, patch frame), numbered by ``inside_pieces`` and ``clipped_pieces``."""
        geoms = np.concatenate([inside, clipped])
        parts, part_of = shapely.get_parts(geoms, return_index=True)
        if is_polygon:
            rings, polygon_of_ring = shapely.get_rings(parts, return_index=True)
            exterior = np.r_[True, polygon_of_ring[1:] != polygon_of_ring[:-1]][:len(rings)]
            parts, part_of = rings, part_of[polygon_of_ring]
        else:
            exterior = np.zeros(len(parts), bool)
        coords, lengths = shapely.get_coordinates(parts), shapely.get_num_coordinates(parts)
        in_global = int(lengths[:np.searchsorted(part_of, len(inside))].sum())  # the inside records' vertices
        coords[:in_global] = apply_affine(coords[:in_global], *frame.to_local)
        pixels = apply_affine(coords, *frame.to_pixels)
        pixels = (pixels.round() if is_polygon else pixels).astype(np.int32)
        piece = np.concatenate([inside_pieces, clipped_pieces])[part_of]
        order = np.argsort(piece, kind="stable")
        ends = np.cumsum(lengths)
        arrays = [pixels[start:stop] for start, stop in zip((ends - lengths)[order].tolist(), ends[order].tolist())]
        return cls(arrays, piece[order], exterior[order])

    def draw(self, mask: np.ndarray, pieces: tuple[int, int], is_polygon: bool) -> None:
        """Draw the runs of pieces ``pieces[0] <= piece < pieces[1]`` into ``mask`` as the devkit's
        ``mask_for_polygons`` / fixed ``mask_for_lines`` do.

        Lines: open polylines, value 1, 2 px thick; drawing 1 is a union, so one call draws them all.
        Polygons: piece after piece (the devkit's record order, which matters because a later piece's hole
        erases an earlier piece), its exterior rings filled with 1, then its holes with 0.
        """
        lo, hi = np.searchsorted(self.piece, pieces).tolist()
        if lo == hi:
            return
        if not is_polygon:
            cv2.polylines(mask, self.arrays[lo:hi], False, 1, 2)
            return
        piece, arrays, exterior = self.piece[lo:hi], self.arrays[lo:hi], self.exterior[lo:hi].tolist()
        bounds = np.flatnonzero(np.r_[True, piece[1:] != piece[:-1], True]).tolist()
        for start, stop in zip(bounds[:-1], bounds[1:]):
            cv2.fillPoly(mask, [arrays[r] for r in range(start, stop) if exterior[r]], 1)
            if not all(exterior[start:stop]):
                cv2.fillPoly(mask, [arrays[r] for r in range(start, stop) if not exterior[r]], 0)

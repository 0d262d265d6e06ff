"""nuScenes-360 BEV labels from the map expansion: the devkit's ``get_map_mask``, fixed and fast.

The label of a frame is the devkit's map mask of a 100 m x 100 m patch centred on LIDAR_TOP and turned
with the lidar's yaw (docs/bev.md), one channel per class of ``NUSCENES_CLASSES``; a class made of
several map layers (``divider``, ``drivable_area`` with ``segments``) is the OR of their masks.

Four things differ from calling the devkit directly; none changes a mask the devkit can draw:

* nuscenes-devkit 1.2.0 crashes on Shapely 2 when a line leaves and re-enters the patch (the clipped
  line is a ``MultiLineString``, which Shapely 2 no longer iterates, in ``NuScenesMapExplorer.mask_for_lines``);
  here every piece of a clipped line is drawn as the devkit draws a line. The devkit itself is left as it
  is: the reference labels of the tests fix it only for the duration of a call
  (``stitcher.synth.map_builder.devkit_line_fix``).
* the devkit rebuilds and clips every record of a layer for every patch, which costs about half a second
  per frame on a city map. :class:`MapRasterizer` builds each layer's geometries and an STRtree once and
  keeps only the records whose bounding box meets the patch's bounding box (a superset of those that
  intersect it). On those, in the devkit's record order, it runs the devkit's own sequence of operations
  (:mod:`stitcher.sources.map_patch`: the same shapely clips, skipped where they cannot change a vertex,
  and the same affine arithmetic, batched over all records of all layers, then the fills and
  polylines of ``mask_for_polygons`` / fixed ``mask_for_lines`` with the same vertex rounding, piece after
  piece), so the masks are the same bits; the tests and the bench compare them with the devkit.
* a polygon whose edge lies exactly on the patch edge clips to a line or a mixed collection, on which the
  devkit raises ``AttributeError``; only the clip's polygonal parts are kept.
* real maps hold invalid polygons (self-intersecting rings). The devkit drops them from every layer but
  ``drivable_area``, where clipping one raises ``GEOSException``. Here each is repaired once, at load,
  with ``shapely.make_valid`` (its polygonal parts kept) and counted in :attr:`MapRasterizer.repairs`, so
  it is drawn rather than dropped or fatal. A polygon ``make_valid`` itself fails on (an infinite
  coordinate) is left out, and its record token listed there too. Should shapely still fail on a
  record while labelling a frame, :class:`MapGeometryError` names the layer and the record token.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import shapely
from nuscenes.map_expansion import map_api
from nuscenes.map_expansion.map_api import NuScenesMap
from shapely.errors import GEOSException
from shapely.geometry import MultiPolygon, Polygon

from stitcher.classes import NUSCENES_CLASS_LAYERS, NUSCENES_CLASSES
from stitcher.errors import ConfigError, DataError
from stitcher.sources.map_patch import (PatchBox, PatchFrame, Runs, polygonal_parts, to_patch_frame,
                                        unchanged_by_clipping)

PATCH_SIZE_M = (100.0, 100.0)
CANVAS = (200, 200)


class MapGeometryError(DataError):
    """A map record whose geometry shapely cannot clip or transform for some patch."""


@dataclass
class MapRepairs:
    """What :class:`MapRasterizer` found wrong in a map's polygons at load, per layer.

    Attributes:
        repaired: invalid polygons made valid (``shapely.make_valid``, polygonal parts kept); one
            that keeps no area is drawn as nothing, as it would be by a valid map.
        dropped: record tokens whose polygon ``make_valid`` fails on, left out of the labels.
    """

    repaired: dict[str, int] = field(default_factory=dict)
    dropped: dict[str, list[str]] = field(default_factory=dict)

    def count(self) -> int:
        return sum(self.repaired.values())

    def to_json(self) -> dict[str, Any]:
        return {"repaired": dict(self.repaired), "dropped": {k: list(v) for k, v in self.dropped.items()}}


def lidar_patch(lidar2global: np.ndarray, *, patch_size_m: tuple[float, float] = PATCH_SIZE_M
                ) -> tuple[PatchBox, float]:
    """The devkit's ``patch_box`` and ``patch_angle`` for a LIDAR_TOP pose.

    Args:
        lidar2global: (4, 4) lidar -> global transform (ego2global @ lidar2ego), metres.
        patch_size_m: (height, width) of the patch in metres.

    Returns:
        ``((x, y, height, width), angle)``: the lidar origin in global metres, and the yaw in degrees of
        the lidar x-axis in the global frame (counter-clockwise from global x). Roll and pitch are ignored.
    """
    pose = np.asarray(lidar2global, dtype=np.float64)
    if pose.shape != (4, 4) or not np.all(np.isfinite(pose)):
        raise ValueError(f"lidar2global must be a finite (4, 4) matrix, got shape {pose.shape}")
    x_axis = pose[:3, 0]
    angle = math.degrees(math.atan2(x_axis[1], x_axis[0]))
    return (float(pose[0, 3]), float(pose[1, 3]), *map(float, patch_size_m)), angle


class _LayerIndex:
    """One map layer's geometries in the devkit's record order, with an STRtree over them.

    Holds the geometries the devkit's ``_get_layer_polygon`` / ``_get_layer_line`` would clip: every
    polygon of every ``drivable_area`` record, the polygon of each other polygon record, the non-empty
    line of each line record; invalid polygons repaired (module docstring) and counted in ``repairs``.
    ``tokens`` holds the record token of each geometry, for error messages; ``unclipped`` which geometries
    need no clip where they lie inside a patch (``map_patch.unchanged_by_clipping``).
    """

    def __init__(self, nusc_map: NuScenesMap, layer: str, repairs: MapRepairs):
        self.layer = layer
        self.is_polygon = layer in nusc_map.non_geometric_polygon_layers
        records = getattr(nusc_map, layer)
        explorer = nusc_map.explorer
        if layer == "drivable_area":
            pairs = [(r["token"], explorer.extract_polygon(t)) for r in records for t in r["polygon_tokens"]]
        elif self.is_polygon:
            pairs = [(r["token"], explorer.extract_polygon(r["polygon_token"])) for r in records]
        else:
            pairs = [(r["token"], g) for r in records if not (g := explorer.extract_line(r["line_token"])).is_empty]
        if self.is_polygon:
            pairs = [(token, fixed) for token, polygon in pairs
                     if (fixed := self._repaired(token, polygon, repairs)) is not None]
        self.tokens = [token for token, _ in pairs]
        self.geoms = np.array([geometry for _, geometry in pairs], dtype=object)
        self.tree = shapely.STRtree(self.geoms)
        self.unclipped = unchanged_by_clipping(self.geoms)

    def _repaired(self, token: str, polygon: Polygon, repairs: MapRepairs) -> Polygon | MultiPolygon | None:
        """``polygon`` if valid, else its repair, else None; the last two are recorded in ``repairs``."""
        if polygon.is_valid:
            return polygon
        try:
            fixed = polygonal_parts(shapely.make_valid(polygon))
        except GEOSException:  # e.g. an infinite coordinate
            repairs.dropped.setdefault(self.layer, []).append(token)
            return None
        repairs.repaired[self.layer] = repairs.repaired.get(self.layer, 0) + 1
        return fixed

    def candidates(self, patch: Polygon) -> np.ndarray:
        """Indices of the geometries whose envelope meets ``patch``, in record order."""
        # Envelope overlap is necessary for a non-empty intersection, so nothing the devkit keeps is lost;
        # sorting keeps the devkit's drawing order, which matters because a later polygon's hole erases.
        return np.sort(self.tree.query(patch))


class MapRasterizer:
    """The six nuScenes-360 label classes of one map location, for any lidar pose.

    Loads ``<dataroot>/maps/expansion/<location>.json`` once and indexes the layers it needs once; each
    :meth:`labels` call then touches only the records near the patch.
    """

    def __init__(self, dataroot: str | Path, location: str, *, drivable_area: str = "layer",
                 canvas: tuple[int, int] = CANVAS, patch_size_m: tuple[float, float] = PATCH_SIZE_M):
        """
        Args:
            dataroot: nuScenes data root (the folder holding ``maps/``).
            location: one of the four nuScenes map names, e.g. ``singapore-onenorth``.
            drivable_area: ``layer`` (the devkit's drivable_area layer, as the released dataset) or
                ``segments`` (road_segment + lane, as the paper's text).
            canvas: (height, width) of the devkit mask in pixels.
            patch_size_m: (height, width) of the patch in metres.
        """
        if drivable_area not in NUSCENES_CLASS_LAYERS:
            raise ConfigError("drivable_area", drivable_area, f"choose from {', '.join(NUSCENES_CLASS_LAYERS)}")
        self.class_layers = NUSCENES_CLASS_LAYERS[drivable_area]
        self.canvas = (int(canvas[0]), int(canvas[1]))
        self.patch_size_m = (float(patch_size_m[0]), float(patch_size_m[1]))
        self.map = _load_map(Path(dataroot), location)
        needed = dict.fromkeys(layer for cls in NUSCENES_CLASSES for layer in self.class_layers[cls])
        self.repairs = MapRepairs()
        try:
            self._layers = {layer: _LayerIndex(self.map, layer, self.repairs) for layer in needed}
        except (KeyError, TypeError, ValueError) as exc:  # a record naming a missing node, a 2-point ring, ...
            raise DataError(f"{self.map.json_fname}: broken map geometry ({type(exc).__name__}: {exc})") from exc

    def labels(self, lidar2global: np.ndarray) -> np.ndarray:
        """The frame's BEV label, (6, W, H) uint8 in {0, 1} (6, 200, 200 by default).

        ``labels[c, i, j]``: class ``NUSCENES_CLASSES[c]``, i = lidar x index (0 = 50 m to the left),
        j = lidar y index (0 = 50 m behind): the devkit's ``get_map_mask`` transposed (0, 2, 1).

        Raises:
            MapGeometryError: naming the map file, layer and record token when shapely fails on a
                record crossing the patch edge (only an unrepaired polygon is known to).
        """
        patch_box, patch_angle = lidar_patch(lidar2global, patch_size_m=self.patch_size_m)
        masks = self._layer_masks(PatchFrame.of(patch_box, patch_angle, self.canvas))
        out = np.empty((len(NUSCENES_CLASSES), self.canvas[1], self.canvas[0]), np.uint8)
        for c, cls in enumerate(NUSCENES_CLASSES):
            first, *others = self.class_layers[cls]
            mask = masks[first]
            for layer in others:
                mask = mask | masks[layer]
            cv2.transpose(mask, out[c])
        return out

    def _layer_masks(self, frame: PatchFrame) -> dict[str, np.ndarray]:
        """The (H, W) mask of every needed layer for one patch, the records of all layers batched.

        Each record near the patch is one piece, numbered layer after layer in record order, the order the
        devkit draws them in; only the pieces crossing the patch edge are clipped (module ``map_patch``).
        """
        layers = list(self._layers.values())
        picked, geoms, polygonal, unclipped = self.nearby(frame)
        first_piece = np.cumsum([0, *(len(indices) for indices in picked)])
        inside, crossing = frame.split(shapely.bounds(geoms), unclipped)
        pieces = np.arange(len(geoms))
        try:
            clipped, kept = to_patch_frame(geoms[crossing], frame, polygonal[crossing])
        except GEOSException as error:  # redo the batch one record at a time to name the culprit
            raise self._culprit(layers, picked, first_piece, pieces[crossing], frame, error) from None
        kept = pieces[crossing][kept]
        runs = {kind: Runs.of(geoms[inside & (polygonal == kind)], pieces[inside & (polygonal == kind)],
                              clipped[polygonal[kept] == kind], kept[polygonal[kept] == kind], frame, kind)
                for kind in (True, False)}
        masks = {}
        for k, layer in enumerate(layers):
            masks[layer.layer] = np.zeros(self.canvas, np.uint8)
            runs[layer.is_polygon].draw(masks[layer.layer], first_piece[k:k + 2], layer.is_polygon)
        return masks

    def nearby(self, frame: PatchFrame) -> tuple[list[np.ndarray], np.ndarray, np.ndarray, np.ndarray]:
        """The records of every layer whose box meets the patch, layer after layer in record order: each
        layer's record indices, then over all of them the geometries, whether each is a polygon, and whether
        clipping leaves it unchanged (``_LayerIndex.unclipped``)."""
        layers = self._layers.values()
        picked = [layer.candidates(frame.patch) for layer in layers]
        counts = [len(indices) for indices in picked]
        geoms = np.concatenate([layer.geoms[indices] for layer, indices in zip(layers, picked)])
        polygonal = np.repeat([layer.is_polygon for layer in layers], counts)
        unclipped = np.concatenate([layer.unclipped[indices] for layer, indices in zip(layers, picked)])
        return picked, geoms, polygonal, unclipped

    def _culprit(self, layers: list[_LayerIndex], picked: list[np.ndarray], first_piece: np.ndarray,
                 crossing: np.ndarray, frame: PatchFrame, error: GEOSException) -> MapGeometryError:
        """The error naming the first crossing piece shapely fails on alone (pieces as in :meth:`_layer_masks`)."""
        for piece in crossing:
            k = int(np.searchsorted(first_piece, piece, side="right")) - 1
            layer, record = layers[k], int(picked[k][piece - first_piece[k]])
            try:
                to_patch_frame(layer.geoms[[record]], frame, np.array([layer.is_polygon]))
            except GEOSException:
                return MapGeometryError(f"{self.map.json_fname}: layer {layer.layer} record {layer.tokens[record]}: "
                                        f"shapely fails on it ({error})")
        return MapGeometryError(f"{self.map.json_fname}: shapely fails on a batch of records near the patch, "
                                f"on none alone ({error})")


def _load_map(dataroot: Path, location: str) -> NuScenesMap:
    """``NuScenesMap(dataroot, location)``, with every failure a ``DataError`` naming the JSON file."""
    path = dataroot / "maps" / "expansion" / f"{location}.json"
    if location not in map_api.locations:
        raise DataError(f"{path}: unknown nuScenes map location {location!r} (known: {', '.join(map_api.locations)})")
    if not path.is_file():
        raise DataError(f"{path}: nuScenes map expansion file is missing")
    try:
        return NuScenesMap(dataroot=str(dataroot), map_name=location)
    except Exception as exc:  # the devkit raises bare Exception, KeyError, JSONDecodeError, ...
        raise DataError(f"{path}: not a readable v1.3 nuScenes map expansion ({type(exc).__name__}: {exc})") from exc


@functools.lru_cache(maxsize=None)
def _cached_rasterizer(dataroot: str, location: str, drivable_area: str) -> MapRasterizer:
    return MapRasterizer(dataroot, location, drivable_area=drivable_area)


def rasterizer_for(dataroot: str | Path, location: str, drivable_area: str = "layer") -> MapRasterizer:
    """This process's :class:`MapRasterizer` for a location, loaded on first use only.

    Real map JSONs take seconds and hundreds of MB to load, so each worker loads each location it
    actually meets at most once.
    """
    return _cached_rasterizer(str(Path(dataroot).resolve()), location, drivable_area)

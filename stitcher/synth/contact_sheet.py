"""Contact sheet of a data root's first key frame: the six cameras as a surround view beside its BEV map.

Layout (BGR, pixels): a title band; two rows of three camera tiles, each under a caption band -- front
row FRONT_LEFT, FRONT, FRONT_RIGHT, back row BACK_LEFT, BACK, BACK_RIGHT (C3 C4 C5 / C2 C1 C6) -- so the
left cameras sit on the left as in a bird's-eye view; to their right a square map panel as tall as the two
rows, forward up and the ego's left on the left (:func:`stitcher.reports.palette.bev_to_screen`), the ego marked at
its centre by a triangle pointing forward; then the class legend. Tiles are the decoded JPEGs,
shrunk with ``cv2.INTER_AREA`` when wider than the tile width (never enlarged), so a tile shows exactly
what the dataset holds.

nuScenes map: the devkit's map mask of the 100 m patch around LIDAR_TOP for the six nuScenes-360 classes
(:class:`stitcher.sources.nuscenes_map.MapRasterizer`, the devkit's ``get_map_mask`` made Shapely 2 proof).
DeepAccident map: the ``BEV_instance_camera`` CARLA tag image (120 m, already forward up), CARLA colours.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from pyquaternion import Quaternion

from stitcher.classes import CARLA_TAGS, DEEPACCIDENT_CAMERAS, NUSCENES_CAMERAS, NUSCENES_CLASSES
from stitcher.errors import DataError, OneBevError
from stitcher.reports.palette import bev_to_screen, colorize, palette
from stitcher.sources.deepaccident_layout import DeepAccidentLayout, read_bev_image
from stitcher.synth.deepaccident import BEV_RESOLUTION_M
from stitcher.synth.files import write_image

# C1..C6 indices in sheet order: front row FRONT_LEFT, FRONT, FRONT_RIGHT; back row BACK_LEFT, BACK, BACK_RIGHT.
SURROUND_ORDER = (2, 3, 4, 1, 0, 5)
TILE_WIDTH = 400  # px, default width of a camera tile
CAPTION_H = 22  # px, band above each tile and panel for its name
TITLE_H = 30  # px
LEGEND_ROW_H = 22  # px per legend entry
LEGEND_W = 190  # px
MARKER_RADIUS = 12  # px: the ego marker lies within this distance of the map panel's centre
_FONT = cv2.FONT_HERSHEY_SIMPLEX
_TEXT_BGR = (235, 235, 235)
_BAND_BGR = (40, 40, 40)
_MARKER_BGR = (0, 0, 230)
_OUTLINE_BGR = (255, 255, 255)


@dataclass(frozen=True)
class SheetLayout:
    """Where everything sits on the sheet: pixel boxes as (top, left, height, width)."""

    tile_height: int
    tile_width: int

    @property
    def panel_side(self) -> int:
        """Side of the square map panel: as tall as the two camera rows with their captions."""
        return 2 * (CAPTION_H + self.tile_height) - CAPTION_H

    def tile_box(self, slot: int) -> tuple[int, int, int, int]:
        """Box of the camera tile in sheet slot ``slot`` (0..5, ``SURROUND_ORDER``)."""
        row, col = divmod(slot, 3)
        return TITLE_H + CAPTION_H + row * (CAPTION_H + self.tile_height), col * self.tile_width, \
            self.tile_height, self.tile_width

    @property
    def map_box(self) -> tuple[int, int, int, int]:
        """Box of the map panel, right of the tiles, level with the first tile's top."""
        return TITLE_H + CAPTION_H, 3 * self.tile_width, self.panel_side, self.panel_side

    def size(self, legend_entries: int) -> tuple[int, int]:
        """(height, width) of the whole sheet."""
        body = max(CAPTION_H + self.panel_side, CAPTION_H + legend_entries * LEGEND_ROW_H)
        return TITLE_H + body + 4, 3 * self.tile_width + self.panel_side + LEGEND_W


def _tile(image: np.ndarray, width: int) -> np.ndarray:
    if image.shape[1] <= width:
        return image
    height = max(1, round(image.shape[0] * width / image.shape[1]))
    return cv2.resize(image, (width, height), interpolation=cv2.INTER_AREA)


def _text(canvas: np.ndarray, text: str, left: int, top: int, width: int, height: int) -> None:
    """``text`` in the band (left, top, width, height), shrunk to fit its width."""
    scale = 0.5
    (w, h), _ = cv2.getTextSize(text, _FONT, scale, 1)
    if w > width - 6:
        scale *= (width - 6) / w
        (w, h), _ = cv2.getTextSize(text, _FONT, scale, 1)
    cv2.putText(canvas, text, (left + 3, top + (height + h) // 2), _FONT, scale, _TEXT_BGR, 1, cv2.LINE_AA)


def _mark_ego(panel: np.ndarray) -> None:
    """The ego at the panel's centre: a red triangle pointing forward (up), outlined so it shows on any class."""
    cx, cy, r = panel.shape[1] // 2, panel.shape[0] // 2, MARKER_RADIUS - 2
    triangle = np.array([(cx, cy - r), (cx - r * 2 // 3, cy + r * 2 // 3), (cx + r * 2 // 3, cy + r * 2 // 3)],
                        dtype=np.int32)
    cv2.polylines(panel, [triangle], True, _OUTLINE_BGR, 3, cv2.LINE_AA)
    cv2.fillPoly(panel, [triangle], _MARKER_BGR, cv2.LINE_AA)


def compose(images: Sequence[np.ndarray], names: Sequence[str], map_rgb: np.ndarray,
            legend: Sequence[tuple[str, tuple[int, int, int]]], title: str, map_caption: str,
            tile_width: int = TILE_WIDTH) -> tuple[np.ndarray, SheetLayout]:
    """The contact sheet (module docstring) and its layout.

    Args:
        images: six BGR camera images in C1..C6 order, all the same size.
        names: their camera names, C1..C6.
        map_rgb: (H, W, 3) RGB map in screen orientation (forward up), ego at the centre.
        legend: (name, RGB colour) per legend entry.
        title: text of the title band.
        map_caption: text above the map panel.
        tile_width: widest camera tile, pixels.
    """
    if len(images) != len(SURROUND_ORDER) or len(names) != len(images):
        raise DataError(f"a contact sheet needs six camera images and names, got {len(images)} and {len(names)}")
    for name, image in zip(names, images):
        if image.shape != images[0].shape:
            raise DataError(f"camera {name}: image is {image.shape[1]}x{image.shape[0]}, "
                            f"{names[0]} is {images[0].shape[1]}x{images[0].shape[0]}; a sheet needs one size")
    tiles = [_tile(image, tile_width) for image in images]
    layout = SheetLayout(*tiles[0].shape[:2])
    sheet = np.full((*layout.size(len(legend)), 3), _BAND_BGR, dtype=np.uint8)
    _text(sheet, title, 0, 0, sheet.shape[1], TITLE_H)
    for slot, index in enumerate(SURROUND_ORDER):
        top, left, h, w = layout.tile_box(slot)
        sheet[top:top + h, left:left + w] = tiles[index]
        _text(sheet, names[index], left, top - CAPTION_H, w, CAPTION_H)
    top, left, side, _ = layout.map_box
    panel = cv2.resize(np.ascontiguousarray(map_rgb[..., ::-1]), (side, side), interpolation=cv2.INTER_NEAREST)
    _mark_ego(panel)
    sheet[top:top + side, left:left + side] = panel
    _text(sheet, map_caption, left, top - CAPTION_H, side + LEGEND_W, CAPTION_H)
    legend_left = left + side + 8
    for k, (name, rgb) in enumerate(legend):
        row_top = top + k * LEGEND_ROW_H
        swatch = tuple(int(v) for v in rgb[::-1])
        cv2.rectangle(sheet, (legend_left, row_top + 4), (legend_left + 14, row_top + LEGEND_ROW_H - 4), swatch, -1)
        _text(sheet, name, legend_left + 18, row_top, LEGEND_W - 26, LEGEND_ROW_H)
    return sheet, layout


def _read_jpeg(path: Path) -> np.ndarray:
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise DataError(f"{path}: missing or not a readable image")
    return image


def _load_table(folder: Path, name: str) -> dict[str, dict]:
    path = folder / f"{name}.json"
    try:
        return {record["token"]: record for record in json.loads(path.read_text())}
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise DataError(f"{path}: not a readable nuScenes table ({type(exc).__name__})") from exc


def _matrix(record: dict) -> np.ndarray:
    """4x4 from a record's ``translation`` and [w, x, y, z] ``rotation``."""
    matrix = np.eye(4)
    matrix[:3, :3], matrix[:3, 3] = Quaternion(record["rotation"]).rotation_matrix, record["translation"]
    return matrix


def nuscenes_contact_sheet(root: str | Path, version: str, tile_width: int = TILE_WIDTH
                           ) -> tuple[np.ndarray, SheetLayout]:
    """The sheet of the first key frame of the first scene of a nuScenes root (BGR, and its layout).

    Reads the tables as plain JSON (only six of them); the map panel is the devkit's mask of the 100 m
    patch around LIDAR_TOP (lidar2global = ego2global @ lidar2ego).
    """
    # Imports the devkit, so only when a sheet is drawn; not the cached ``rasterizer_for``, since a root
    # synthesised again into the same folder would then show the map of the earlier one.
    from stitcher.sources.nuscenes_map import MapRasterizer

    root = Path(root)
    tables = {name: _load_table(root / version, name)
              for name in ("scene", "sample_data", "calibrated_sensor", "sensor", "ego_pose", "log")}
    if not tables["scene"]:
        raise DataError(f"{root / version / 'scene.json'}: no scenes")
    scene = next(iter(tables["scene"].values()))
    sample_token = scene["first_sample_token"]
    try:
        sensors, calibrations = tables["sensor"], tables["calibrated_sensor"]
        data = {sensors[calibrations[sd["calibrated_sensor_token"]]["sensor_token"]]["channel"]: sd
                for sd in tables["sample_data"].values() if sd["sample_token"] == sample_token and sd["is_key_frame"]}
        missing = [ch for ch in (*NUSCENES_CAMERAS, "LIDAR_TOP") if ch not in data]
        if missing:
            raise DataError(f"{root / version / 'sample_data.json'}: sample {sample_token} lacks {', '.join(missing)}")
        lidar = data["LIDAR_TOP"]
        lidar2global = (_matrix(tables["ego_pose"][lidar["ego_pose_token"]])
                        @ _matrix(calibrations[lidar["calibrated_sensor_token"]]))
        location = tables["log"][scene["log_token"]]["location"]
    except KeyError as exc:
        raise DataError(f"{root / version}: a table links to a missing record or field ({exc})") from exc
    images = [_read_jpeg(root / data[channel]["filename"]) for channel in NUSCENES_CAMERAS]
    labels = MapRasterizer(root, location).labels(lidar2global)
    colours = palette("nuscenes-360")
    return compose(images, NUSCENES_CAMERAS, colorize(bev_to_screen(labels), "nuscenes-360"),
                   list(zip(NUSCENES_CLASSES, map(tuple, colours))),
                   f"{version}  {scene['name']}  {location}  sample {sample_token}",
                   "map mask 100 m x 100 m, forward up", tile_width)


def deepaccident_contact_sheet(root: str | Path, tile_width: int = TILE_WIDTH) -> tuple[np.ndarray, SheetLayout]:
    """The sheet of the first frame of the first scenario listed in a DeepAccident root's split files.

    The map panel is the frame's ``BEV_instance_camera`` tag image (channel 2) in CARLA colours; the
    legend lists the tags it contains.
    """
    layout = DeepAccidentLayout(root)
    first = next((frame for split in layout.splits() for frame in layout.frames(split, limit=1)), None)
    if first is None:
        raise DataError(f"{layout.root}: no frame of a scenario listed in its split files")
    images = [_read_jpeg(Path(path)) for path in layout.image_paths(first)]
    tags = read_bev_image(layout.bev_path(first))[..., 2]
    colours = palette("deepaccident")
    present = [int(t) for t in np.unique(tags) if t < len(CARLA_TAGS)]
    side_m = tags.shape[0] * BEV_RESOLUTION_M
    known = np.where(tags < len(colours), tags, 0)  # a tag beyond CARLA's 23 shows as unlabelled
    return compose(images, DEEPACCIDENT_CAMERAS, colours[known],
                   [(f"{t} {CARLA_TAGS[t]}", tuple(colours[t])) for t in present],
                   f"DeepAccident  {first.scenario_type}  {first.stem}",
                   f"BEV_instance_camera tags {side_m:.0f} m x {side_m:.0f} m, forward up", tile_width)


def write_contact_sheet(path: str | Path, sheet: np.ndarray) -> None:
    """Write a sheet as PNG (temporary name, then ``os.replace``)."""
    path = Path(path)
    if path.suffix.lower() != ".png":
        raise OneBevError(f"{path}: a contact sheet is written as PNG, name it *.png")
    write_image(path, sheet)

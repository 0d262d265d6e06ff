"""Pictures of the benchmarks: a frame preview, prediction beside ground truth, the class-ratio chart, and a
rig's coverage (which camera sees each panorama pixel).

Everything is drawn with matplotlib's object API (``Figure`` + Agg, never pyplot), so the library leaves
the global backend alone and works without a display. Every picture has a fixed pixel size given by the
``*_size_px`` functions (no tight bounding box), and is written to a temporary name first, then renamed.
BEV maps are shown forward up and left on the left (:func:`stitcher.reports.palette.bev_to_screen`), with the ego
vehicle as a dot at the centre and an arrow pointing forward.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import matplotlib.style
import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from matplotlib.patches import Patch

from stitcher.errors import ConfigError, OneBevError
from stitcher.formats.atomic import write_atomic
from stitcher.formats.codec import decode_image_bytes
from stitcher.formats.shards import ShardReader, manifest_shards, read_manifest
from stitcher.reports.palette import bev_to_screen, colorize, palette
from stitcher.reports.stats import PRESENCE_MIN_PIXELS
from stitcher.stitching.panorama import PANO_HEIGHT, PANO_WIDTH, column_azimuth

_DPI = 100
_PAD = 20  # px, outer margin of every picture
_TITLE_H = 40  # px, band for the figure title
_PANEL = 560  # px, side of one BEV map
_PANEL_GAP = 100  # px between BEV maps (room for the next map's tick labels)
_AXIS_LEFT = 70  # px left of a BEV map for its y tick labels
_AXIS_BOTTOM = 55  # px below a BEV map for its x tick labels
_PANEL_TITLE_H = 30  # px above a BEV map for its name
_LEGEND_W = 230  # px right of the maps for the class legend
_PANO_ASPECT = PANO_WIDTH // PANO_HEIGHT  # 16
_PANO_TICKS_H = 25  # px below the panorama for its azimuth labels
_MIN_WIDTH = 1200  # px, so the 16:1 panorama is not shown too small


@dataclass(frozen=True)
class _Layout:
    """Pixel geometry of a BEV figure: optional panorama band on top, maps in a row, legend on the right."""

    n_panels: int
    with_pano: bool

    @property
    def width(self) -> int:
        maps = _AXIS_LEFT + self.n_panels * _PANEL + (self.n_panels - 1) * _PANEL_GAP
        return max(_MIN_WIDTH, _PAD + maps + _LEGEND_W)

    @property
    def pano_size(self) -> tuple[int, int]:
        """(width, height) in px of the scaled panorama."""
        width = self.width - 2 * _PAD
        return width, width // _PANO_ASPECT

    @property
    def height(self) -> int:
        return self.panel_top + _PANEL + _AXIS_BOTTOM

    def rect(self, left: float, top: float, width: float, height: float) -> list[float]:
        """A px box measured from the top-left corner, as matplotlib's bottom-left figure fractions."""
        return [left / self.width, 1 - (top + height) / self.height, width / self.width, height / self.height]

    def panel_left(self, k: int) -> int:
        return _PAD + _AXIS_LEFT + k * (_PANEL + _PANEL_GAP)

    @property
    def panel_top(self) -> int:
        pano = self.pano_size[1] + _PANO_TICKS_H if self.with_pano else 0
        return _TITLE_H + pano + _PANEL_TITLE_H


def frame_figure_size_px(with_pano: bool = True) -> tuple[int, int]:
    """(width, height) in px of :func:`frame_figure`'s picture."""
    layout = _Layout(1, with_pano)
    return layout.width, layout.height


def prediction_figure_size_px(with_pano: bool, with_gt: bool) -> tuple[int, int]:
    """(width, height) in px of :func:`prediction_figure`'s picture."""
    layout = _Layout(2 if with_gt else 1, with_pano)
    return layout.width, layout.height


def preview_frame(out_dir: str | Path, split: str, index: int, out_path: str | Path) -> str:
    """Draw frame ``index`` (0-based, in shard order) of ``split`` of a shard set with :func:`frame_figure`.

    Returns the frame's id. Only the one shard holding the frame is opened.

    Raises:
        ConfigError: an index outside the split.
        DataError: an unknown split, a bad manifest, shard or panorama (naming the file).
    """
    manifest = read_manifest(out_dir)
    paths = manifest_shards(manifest, out_dir, split)
    frames = manifest["splits"][split]["frames"]
    if not 0 <= index < frames:
        raise ConfigError("index", index, f"outside split {split} of {out_dir} ({frames} frames: 0..{frames - 1})")
    for path, shard in zip(paths, manifest["splits"][split]["shards"]):  # always breaks: index < frames
        if index < shard["frames"]:
            break
        index -= shard["frames"]
    with ShardReader(path) as reader:
        frame_id = reader.frame_id(index)
        pano = decode_image_bytes(reader.pano_bytes(index), f"{path} frame {index} pano")
        scene = reader.scene(index)
        # DeepAccident frame ids already hold the scenario name; nuScenes tokens say nothing of the scene.
        where = frame_id if scene in frame_id else f"{frame_id} (scene {scene})"
        frame_figure(pano, reader.bev(index), manifest["dataset"], manifest["classes"], out_path,
                     title=f"{manifest['dataset']} {split}: {where}", range_m=manifest["bev"]["range_m"])
    return frame_id


def frame_figure(pano_bgr: np.ndarray | None, bev_masks: np.ndarray, dataset: str,
                 classes: Sequence[str], out_path: str | Path, *, title: str = "",
                 range_m: Sequence[float] | None = None) -> None:
    """Write a PNG preview of one frame: the panorama (scaled down) above its coloured BEV label map.

    Args:
        pano_bgr: (H, W, 3) uint8 BGR panorama (as cv2 decodes it), or None to leave it out.
        bev_masks: (C, S, S) label masks in the shard layout ``[c, i, j]`` (docs/bev.md).
        dataset: palette name ("nuscenes-360", "deepaccident-360").
        classes: the C class names, in label order (legend text).
        out_path: the PNG to write.
        title: text above the picture.
        range_m: the manifest's ``bev.range_m`` [xmin, xmax, ymin, ymax] in metres (x right, y forward)
            for axes in metres; None labels the axes in cells from the ego position.
    """
    _bev_figure(pano_bgr, [("label", bev_masks)], dataset, classes, out_path, title, range_m)


def prediction_figure(pano_bgr: np.ndarray | None, pred_masks: np.ndarray, gt_masks: np.ndarray | None,
                      dataset: str, classes: Sequence[str], out_path: str | Path, *, title: str = "",
                      range_m: Sequence[float] | None = None) -> None:
    """Write a PNG of a BEV prediction, beside its ground truth when given, with one class legend.

    ``pred_masks`` (and ``gt_masks``) are (C, S, S) in the shard layout ``[c, i, j]``: bool, {0, 1} or
    probabilities (a cell is in class c where the value is >= 0.5). Other arguments as :func:`frame_figure`.
    """
    panels = [("prediction", pred_masks)]
    if gt_masks is not None:
        panels.append(("ground truth", gt_masks))
    _bev_figure(pano_bgr, panels, dataset, classes, out_path, title, range_m)


def _default_style(draw: Callable[..., None]) -> Callable[..., None]:
    """Draw with matplotlib's default style: importing the nuScenes devkit switches the global style
    to seaborn-whitegrid, which would put grid lines over the maps."""
    @functools.wraps(draw)
    def drawn_in_default_style(*args, **kwargs) -> None:
        with matplotlib.style.context("default"):
            draw(*args, **kwargs)
    return drawn_in_default_style


@_default_style
def _bev_figure(pano_bgr: np.ndarray | None, panels: list[tuple[str, np.ndarray]], dataset: str,
                classes: Sequence[str], out_path: str | Path, title: str,
                range_m: Sequence[float] | None) -> None:
    colours = palette(dataset, classes)
    layout = _Layout(len(panels), pano_bgr is not None)
    fig = Figure(figsize=(layout.width / _DPI, layout.height / _DPI), dpi=_DPI)
    if title:
        fig.text(0.5, 1 - (_TITLE_H / 2) / layout.height, title, ha="center", va="center", fontsize=13)
    if pano_bgr is not None:
        pano_w, pano_h = layout.pano_size
        _draw_panorama(fig.add_axes(layout.rect(_PAD, _TITLE_H, pano_w, pano_h)), pano_bgr, (pano_w, pano_h))
    for k, (name, masks) in enumerate(panels):
        ax = fig.add_axes(layout.rect(layout.panel_left(k), layout.panel_top, _PANEL, _PANEL))
        _draw_bev(ax, masks, dataset, classes, range_m)
        ax.set_title(name, fontsize=12)
    handles = [Patch(facecolor=colours[c] / 255, edgecolor="black", linewidth=0.5, label=name)
               for c, name in enumerate(classes)]
    legend_left = layout.panel_left(len(panels) - 1) + _PANEL + 15
    fig.legend(handles=handles, loc="upper left", fontsize=10, frameon=False,
               bbox_to_anchor=(legend_left / layout.width, 1 - layout.panel_top / layout.height))
    save_png(fig, out_path)


def _draw_panorama(ax: Axes, pano_bgr: np.ndarray, size: tuple[int, int]) -> None:
    """The panorama on an azimuth axis in degrees (0 = forward, positive to the right)."""
    if pano_bgr.ndim != 3 or pano_bgr.shape[2] != 3:
        raise OneBevError(f"panorama must be (H, W, 3) BGR, got shape {pano_bgr.shape}")
    small = cv2.cvtColor(cv2.resize(pano_bgr, size, interpolation=cv2.INTER_AREA), cv2.COLOR_BGR2RGB)
    left, right = np.degrees(column_azimuth(np.array([-0.5, size[0] - 0.5]), size[0]))
    ax.imshow(small, extent=(left, right, 0, 1), aspect="auto", interpolation="nearest")
    ax.set_xticks([-180, -90, 0, 90, 180], ["back", "left", "front", "right", "back"], fontsize=9)
    ax.set_yticks([])


def _draw_bev(ax: Axes, masks: np.ndarray, dataset: str, classes: Sequence[str],
              range_m: Sequence[float] | None) -> None:
    """One BEV map forward up, with the ego vehicle marked; axes in metres or in cells."""
    image = colorize(bev_to_screen(np.asarray(masks)), dataset, classes)
    if range_m is None:
        rows, cols = image.shape[:2]
        xmin, xmax, ymin, ymax = -cols / 2, cols / 2, -rows / 2, rows / 2
        unit = "cells"
    else:
        xmin, xmax, ymin, ymax = (float(v) for v in range_m)
        unit = "m"
    ax.imshow(image, extent=(xmin, xmax, ymin, ymax), interpolation="nearest")
    ax.set_xlabel(f"right ({unit})", fontsize=9)
    ax.set_ylabel(f"forward ({unit})", fontsize=9)
    ax.tick_params(labelsize=8)
    # Ego at the grid centre (the label patch is centred on the vehicle), arrow 8% of the span forward.
    length = 0.08 * (ymax - ymin)
    ax.arrow(0, 0, 0, length, width=0.12 * length, head_length=0.35 * length,
             length_includes_head=True, facecolor="black", edgecolor="white", linewidth=0.8, zorder=3)
    ax.plot([0], [0], "o", markersize=6, markerfacecolor="black", markeredgecolor="white", zorder=4)


def ratio_chart_size_px(n_classes: int) -> tuple[int, int]:
    """(width, height) in px of :func:`ratio_chart`'s picture: 55 px per class, at least 800."""
    return max(800, 160 + 55 * n_classes), 520


@_default_style
def ratio_chart(dataset: str, classes: Sequence[str], pixel_ratio: np.ndarray, presence_ratio: np.ndarray,
                frames: int, out_path: str | Path) -> None:
    """Write the paper's Figure 5 for one dataset: pixel and presence ratio (%) of each class as bars.

    Both bars of a class take the class colour: the pixel ratio solid, the presence ratio hatched. Each
    bar carries its value, so ratios too small to see (thin markings) can still be read.
    """
    colours = palette(dataset, classes) / 255
    if not len(classes) == len(pixel_ratio) == len(presence_ratio):
        raise OneBevError(f"{dataset}: {len(classes)} classes but "
                         f"{len(pixel_ratio)} pixel ratios, {len(presence_ratio)} presence ratios")
    width, height = ratio_chart_size_px(len(classes))
    fig = Figure(figsize=(width / _DPI, height / _DPI), dpi=_DPI)
    ax = fig.add_axes([90 / width, 115 / height, 1 - 110 / width, 1 - 190 / height])
    x = np.arange(len(classes))
    bar_w = 0.4
    pixel = ax.bar(x - bar_w / 2, 100 * np.asarray(pixel_ratio), bar_w, color=colours, edgecolor="black",
                   linewidth=0.5)
    presence = ax.bar(x + bar_w / 2, 100 * np.asarray(presence_ratio), bar_w, color=colours, alpha=0.55,
                      hatch="///", edgecolor="black", linewidth=0.5)
    for bars, ratios in ((pixel, pixel_ratio), (presence, presence_ratio)):
        ax.bar_label(bars, [_percent_text(100 * r) for r in ratios], fontsize=7, rotation=90, padding=2)
    ax.set_xticks(x, classes, rotation=45, ha="right", fontsize=9)
    ax.set_xlim(-0.6, len(classes) - 0.4)
    ax.set_ylim(0, 115)  # room above a 100% bar for its label
    ax.set_ylabel("%")
    fig.suptitle(f"{dataset}: class distribution over {frames:,} frames", y=1 - 8 / height, va="top")
    # Above the axes, where no bar can hide under it.
    ax.legend(handles=[Patch(facecolor="0.6", edgecolor="black", label="pixel ratio"),
                       Patch(facecolor="0.6", alpha=0.55, hatch="///", edgecolor="black",
                             label=f"presence ratio (>= {PRESENCE_MIN_PIXELS} pixels)")],
              loc="lower center", bbox_to_anchor=(0.5, 1.0), ncols=2, fontsize=9, frameon=False)
    save_png(fig, out_path)


@_default_style
def learning_chart(dataset: str, classes: Sequence[str], evaluations: Sequence[dict], out_path: str | Path,
                   title: str) -> None:
    """Write a learning curve: held-out mIoU@max (left) and each class's IoU@max (right) against optimiser steps,
    each with its prior baseline as a flat dashed line of the same colour.

    ``evaluations`` are training's evaluation records (``RUN/metrics.jsonl`` lines): ``step``, ``miou@max``,
    ``iou@max`` per class, ``prior_miou@max`` and ``prior_iou@max`` per class.
    """
    if not evaluations:
        raise OneBevError(f"{out_path}: no evaluation to draw a learning curve from")
    colours = palette(dataset, classes) / 255
    steps = [record["step"] for record in evaluations]
    fig = Figure(figsize=(1300 / _DPI, 520 / _DPI), dpi=_DPI)
    overall, per_class = fig.subplots(1, 2, gridspec_kw={"width_ratios": [1, 1.5]})
    last = evaluations[-1]
    overall.plot(steps, [100 * r["miou@max"] for r in evaluations], "o-", color="black", label="model")
    overall.axhline(100 * last["prior_miou@max"], color="black", linestyle="--", label="prior baseline")
    overall.set_title("mIoU@max")
    for c, name in enumerate(classes):
        per_class.plot(steps, [100 * r["iou@max"][name] for r in evaluations], "o-", color=colours[c],
                       markersize=3, label=name)
        if "prior_iou@max" in last:
            per_class.axhline(100 * last["prior_iou@max"][name], color=colours[c], linestyle="--", linewidth=0.8)
    per_class.set_title("IoU@max per class (dashed: its prior)")
    for ax in (overall, per_class):
        ax.set_xlabel("optimiser steps")
        ax.set_ylabel("%")
        ax.set_ylim(0, 100)
        ax.grid(alpha=0.3)
    overall.legend(fontsize=9)
    per_class.legend(fontsize=8, loc="center left", bbox_to_anchor=(1.01, 0.5), frameon=False)
    fig.suptitle(title, fontsize=12)
    fig.subplots_adjust(left=0.06, right=0.86, bottom=0.12, top=0.86, wspace=0.2)
    save_png(fig, out_path)


def coverage_size_px() -> tuple[int, int]:
    """(width, height) in px of :func:`coverage_figure`'s picture."""
    width = _MIN_WIDTH + _LEGEND_W
    return width, _TITLE_H + (_MIN_WIDTH - 2 * _PAD) // _PANO_ASPECT * 2 + _PANO_TICKS_H + _PAD


def coverage_image(seen_by: np.ndarray, colours: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 RGB: each pixel the mean colour of the cameras that see it (``seen_by``: (cameras,
    H, W) bool; ``colours``: (cameras, 3) uint8 RGB), lightened where several do, black where none does."""
    count = seen_by.sum(axis=0)
    mean = np.tensordot(seen_by.astype(np.float32), colours.astype(np.float32), axes=(0, 0))
    mean /= np.maximum(count, 1)[..., None]
    overlap = (count > 1)[..., None]
    return np.rint(np.where(overlap, mean + 0.45 * (255 - mean), mean)).astype(np.uint8)


@_default_style
def coverage_figure(seen_by: np.ndarray, names: Sequence[str], out_path: str | Path, *, title: str = "") -> None:
    """Which camera(s) see each panorama pixel: one colour per camera, overlaps lighter, gaps black.

    The legend gives each camera's share of the panorama; the title, after ``title``, the part any sees.
    """
    count = len(names)
    colours = (np.array([matplotlib.colormaps["tab10" if count <= 10 else "tab20"](k)[:3] for k in range(count)])
               * 255).round().astype(np.uint8)
    width, height = coverage_size_px()
    fig = Figure(figsize=(width / _DPI, height / _DPI), dpi=_DPI)
    seen = seen_by.any(axis=0).mean()
    overlap = (seen_by.sum(axis=0) > 1).mean()
    heading = f"{title}: " if title else ""
    fig.text(0.5, 1 - (_TITLE_H / 2) / height,
             f"{heading}{100 * seen:.2f} % of the panorama seen, {100 * overlap:.2f} % by two or more cameras",
             ha="center", va="center", fontsize=12)
    pano_w = _MIN_WIDTH - 2 * _PAD
    ax = fig.add_axes([_PAD / width, (_PANO_TICKS_H + _PAD) / height, pano_w / width,
                       (height - _TITLE_H - _PANO_TICKS_H - _PAD) / height])
    picture = cv2.resize(coverage_image(seen_by, colours), (pano_w, (pano_w // _PANO_ASPECT) * 2),
                         interpolation=cv2.INTER_NEAREST)
    _draw_panorama(ax, cv2.cvtColor(picture, cv2.COLOR_RGB2BGR), picture.shape[1::-1])
    handles = [Patch(facecolor=colours[k] / 255, edgecolor="black", linewidth=0.5,
                     label=f"{name} ({100 * seen_by[k].mean():.1f} %)") for k, name in enumerate(names)]
    handles += [Patch(facecolor="white", edgecolor="black", linewidth=0.5, label="lighter: overlap"),
                Patch(facecolor="black", edgecolor="black", linewidth=0.5, label="black: no camera")]
    fig.legend(handles=handles, loc="upper left", fontsize=9, frameon=False,
               bbox_to_anchor=((_MIN_WIDTH - _PAD + 10) / width, 1 - _TITLE_H / height))
    save_png(fig, out_path)


def _percent_text(value: float) -> str:
    """A bar label: one decimal, but a tiny non-zero ratio keeps one significant digit (0 means none)."""
    if value == 0:
        return "0"
    return f"{value:.1f}" if value >= 0.1 else f"{value:.1g}"


def save_png(fig: Figure, out_path: str | Path) -> None:
    """Render atomically (:func:`stitcher.formats.atomic.write_atomic`): a killed run leaves no half PNG."""
    try:
        write_atomic(out_path, lambda temporary: fig.savefig(temporary, format="png", dpi=_DPI))
    except OSError as err:
        raise OneBevError(f"{out_path}: cannot write the picture ({err.strerror or err})") from err

"""How much a dataset's scenes differ in layout: the mean pairwise label IoU within a scene and across scenes.

For each class, the IoU of two frames' BEV masks is averaged over all pairs of frames of one scene
(``within``) and over all pairs of frames of two different scenes (``across``); a pair in which neither
frame has the class has no IoU and is left out. Scenes that repeat one layout give the two figures alike, and
a model can score well on held-out scenes by remembering that layout; held-out scenes test generalisation
where ``across`` is far below ``within``.

The labels come from a built benchmark's shards (:func:`shard_labels`) or straight from a nuScenes root
through the builder's own map rasterisation, no panorama stitched (:func:`root_labels`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from stitcher.formats.shards import ShardReader, manifest_shards, read_manifest


@dataclass(frozen=True)
class Variety:
    """Per-class mean pairwise IoU of frame pairs within one scene and across scenes (nan: no such pair)."""

    classes: tuple[str, ...]
    within: np.ndarray
    across: np.ndarray
    pairs_within: int
    pairs_across: int

    def mean(self, figures: np.ndarray) -> float:
        """The mean over the classes that have a figure."""
        return float(np.nanmean(figures)) if np.isfinite(figures).any() else float("nan")


def label_variety(labels: np.ndarray, scenes: Sequence[str], classes: Sequence[str]) -> Variety:
    """The variety of ``labels`` ((N, C, H, W), 0/1) whose frames belong to ``scenes`` (N names)."""
    labels = np.asarray(labels)
    if labels.ndim != 4 or labels.shape[:2] != (len(scenes), len(classes)):
        raise ValueError(f"labels {labels.shape} do not match {len(scenes)} scenes x {len(classes)} classes")
    names = np.asarray(scenes)
    upper = np.triu(np.ones((len(names), len(names)), bool), k=1)
    same = (names[:, None] == names[None, :]) & upper
    other = (names[:, None] != names[None, :]) & upper
    within, across = np.full(len(classes), np.nan), np.full(len(classes), np.nan)
    for c in range(len(classes)):
        masks = labels[:, c].reshape(len(names), -1).astype(np.float32)  # counts stay exact below 2**24 cells
        inter = masks @ masks.T
        area = masks.sum(axis=1)
        union = area[:, None] + area[None, :] - inter
        with np.errstate(invalid="ignore", divide="ignore"):
            iou = inter / union
        for figures, pairs in ((within, same), (across, other)):
            defined = pairs & (union > 0)
            if defined.any():
                figures[c] = float(iou[defined].mean())
    return Variety(tuple(classes), within, across, int(same.sum()), int(other.sum()))


def shard_labels(data_dir: str | Path) -> tuple[np.ndarray, list[str], tuple[str, ...]]:
    """(labels (N, C, H, W), scene of each frame, classes) of every frame of a built benchmark, split by split."""
    manifest = read_manifest(data_dir)
    labels, scenes = [], []
    for split in manifest["splits"]:
        for path in manifest_shards(manifest, data_dir, split):
            with ShardReader(path) as shard:
                for index in range(len(shard)):
                    labels.append(shard.bev(index))
                    scenes.append(f"{split}/{shard.scene(index)}")
    return np.stack(labels), scenes, tuple(manifest["classes"])


def root_labels(root: str | Path, version: str) -> tuple[np.ndarray, list[str], tuple[str, ...]]:
    """(labels, scene of each frame, classes) of every key frame of a nuScenes root, by the builder's map labels."""
    from stitcher.sources.nuscenes import NuScenesSource  # imports the devkit

    source = NuScenesSource(root, version)
    frames = [frame for split in source.plan(source.default_splits()).values() for frame in split]
    return np.stack([source.labels(frame) for frame in frames]), [frame.scene for frame in frames], source.classes

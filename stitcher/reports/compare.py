"""Two shard sets of one dataset, frame by frame: which frames each holds, panorama PSNR, label IoU.

This is how a build is checked against another, e.g. ``onebev-build --geometry paper`` from the raw
data against the authors' release brought in by ``onebev-import dataset``. Frames are paired by
``frame_id``, except in NuScenes-360, where they are paired by timestamp: our frame ids are sample
tokens, the release's are the sample timestamps.

PSNR is over all pixels and the three channels of the decoded panoramas, 10 log10(255^2 / MSE) in dB,
infinite for identical pictures. Label agreement per class is the IoU of the two sets' masks summed
over every paired frame of the split (|A and B| / |A or B|), undefined where neither has the class.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from matplotlib.figure import Figure

from stitcher.errors import ConfigError, DataError
from stitcher.formats.codec import decode_panorama
from stitcher.formats.shards import ShardReader, manifest_shards, read_manifest
from stitcher.reports.preview import save_png

# Datasets whose frames are paired by timestamp, not by frame_id.
PAIRED_BY_TIMESTAMP = frozenset({"nuscenes-360"})
WORST_FRAMES = 5
# Identical panoramas have an infinite PSNR; the plot draws them at this value.
PLOT_CAP_DB = 100.0

Progress = Callable[[int], None]
"""Called with the number of frame pairs compared since the previous call."""


@dataclass(frozen=True)
class StoredFrame:
    """Where one frame of a shard set is: shard file, index in it, and its id."""

    shard: Path
    index: int
    frame_id: str


@dataclass(frozen=True)
class FramePair:
    """One frame present in both sets, and the PSNR of B's panorama against A's (inf: identical)."""

    a: str
    b: str
    psnr_db: float


@dataclass
class SplitComparison:
    """The comparison of one split present in both sets."""

    split: str
    frames_a: int
    frames_b: int
    only_in_a: list[str]
    only_in_b: list[str]
    pairs: list[FramePair] = field(default_factory=list)
    intersection: np.ndarray | None = None
    union: np.ndarray | None = None

    def psnr(self) -> np.ndarray:
        return np.array([pair.psnr_db for pair in self.pairs], dtype=np.float64)

    def psnr_summary(self, worst: int = WORST_FRAMES) -> dict[str, Any]:
        """Median, 5th percentile (nearest lower rank), minimum, count of identical frames, the worst pairs."""
        values = self.psnr()
        if values.size == 0:
            return {"median": None, "p5": None, "min": None, "identical": 0, "worst": []}
        order = np.argsort(values, kind="stable")
        return {"median": float(np.median(values)), "p5": float(np.percentile(values, 5, method="lower")),
                "min": float(values[order[0]]), "identical": int(np.isinf(values).sum()),
                "worst": [self.pairs[i] for i in order[:worst]]}

    def iou(self) -> np.ndarray:
        """Per-class IoU of the two label sets (nan where neither set has the class)."""
        if self.intersection is None or self.union is None:
            return np.array([])
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(self.union > 0, self.intersection / np.maximum(self.union, 1), np.nan)


@dataclass
class Comparison:
    """Everything :func:`compare_shard_sets` found."""

    a: Path
    b: Path
    dataset: str
    classes: tuple[str, ...]
    paired_by: str
    splits: dict[str, SplitComparison]
    splits_only_in_a: list[str]
    splits_only_in_b: list[str]

    def to_json(self) -> dict[str, Any]:
        """JSON-able view; an infinite PSNR (identical panoramas) is written as null."""
        def db(value: float | None) -> float | None:
            return None if value is None or math.isinf(value) else round(value, 4)

        splits = {}
        for name, split in self.splits.items():
            summary = split.psnr_summary()
            iou = split.iou()
            splits[name] = {
                "frames_a": split.frames_a, "frames_b": split.frames_b, "paired": len(split.pairs),
                "only_in_a": split.only_in_a, "only_in_b": split.only_in_b,
                "psnr_db": {"median": db(summary["median"]), "p5": db(summary["p5"]), "min": db(summary["min"]),
                            "identical": summary["identical"],
                            "worst": [{"a": p.a, "b": p.b, "psnr_db": db(p.psnr_db)} for p in summary["worst"]]},
                "label_iou": {c: (None if np.isnan(v) else float(v)) for c, v in zip(self.classes, iou)},
                "frames": [{"a": p.a, "b": p.b, "psnr_db": db(p.psnr_db)} for p in split.pairs],
            }
        return {"a": str(self.a), "b": str(self.b), "dataset": self.dataset, "classes": list(self.classes),
                "paired_by": self.paired_by, "splits": splits, "splits_only_in_a": self.splits_only_in_a,
                "splits_only_in_b": self.splits_only_in_b}


def psnr_db(a: np.ndarray, b: np.ndarray) -> float:
    """PSNR of ``b`` against ``a`` (uint8 images of one shape) in dB; inf when they are equal."""
    mse = cv2.norm(a, b, cv2.NORM_L2SQR) / a.size
    return math.inf if mse == 0 else 10.0 * math.log10(255.0**2 / mse)


def frame_index(out_dir: Path, manifest: dict, split: str, key: str) -> dict[str | int, StoredFrame]:
    """Every frame of one split by its pairing key (``frame_id`` or ``timestamp``); DataError on a repeat."""
    frames: dict[str | int, StoredFrame] = {}
    for path in manifest_shards(manifest, out_dir, split):
        with ShardReader(path) as shard:
            for index in range(len(shard)):
                frame_id = shard.frame_id(index)
                value = shard.timestamp(index) if key == "timestamp" else frame_id
                if value in frames:
                    raise DataError(f"{path}: two frames of split {split!r} have {key} {value} "
                                    f"({frames[value].frame_id}, {frame_id}); they cannot be paired")
                frames[value] = StoredFrame(path, index, frame_id)
    return frames


def _compare_split(split: str, frames_a: dict, frames_b: dict, classes: int,
                   progress: Progress | None) -> SplitComparison:
    common = [k for k in frames_a if k in frames_b]
    result = SplitComparison(split=split, frames_a=len(frames_a), frames_b=len(frames_b),
                             only_in_a=[frames_a[k].frame_id for k in frames_a if k not in frames_b],
                             only_in_b=[frames_b[k].frame_id for k in frames_b if k not in frames_a],
                             intersection=np.zeros(classes, np.int64), union=np.zeros(classes, np.int64))
    readers: dict[Path, ShardReader] = {}
    try:
        for k in common:
            a, b = frames_a[k], frames_b[k]
            shard_a = readers.setdefault(a.shard, ShardReader(a.shard))
            shard_b = readers.setdefault(b.shard, ShardReader(b.shard))
            pano_a, pano_b = decode_panorama(shard_a.pano_bytes(a.index)), decode_panorama(shard_b.pano_bytes(b.index))
            if pano_a.shape != pano_b.shape:
                raise DataError(f"{b.shard}: frame {b.frame_id} is {pano_b.shape}, its pair {a.frame_id} in "
                                f"{a.shard} is {pano_a.shape}")
            bev_a, bev_b = shard_a.bev(a.index).astype(bool), shard_b.bev(b.index).astype(bool)
            result.intersection += (bev_a & bev_b).sum(axis=(1, 2))
            result.union += (bev_a | bev_b).sum(axis=(1, 2))
            result.pairs.append(FramePair(a.frame_id, b.frame_id, psnr_db(pano_a, pano_b)))
            if progress is not None:
                progress(1)
    finally:
        for reader in readers.values():
            reader.close()
    return result


def compare_shard_sets(a: str | Path, b: str | Path, splits: Sequence[str] | None = None,
                       progress: Progress | None = None) -> Comparison:
    """Compare shard set ``b`` against ``a`` split by split (``splits``: those named, else every common one).

    Raises:
        ConfigError: a named split is in neither set (field ``splits``).
        DataError: a manifest is missing or invalid, the sets are of different datasets or classes, two
            frames share a pairing key, or paired panoramas differ in size.
    """
    a, b = Path(a), Path(b)
    manifest_a, manifest_b = read_manifest(a), read_manifest(b)
    if manifest_a["dataset"] != manifest_b["dataset"] or manifest_a["classes"] != manifest_b["classes"]:
        raise DataError(f"{b}: holds {manifest_b['dataset']} with classes {manifest_b['classes']}, but {a} holds "
                        f"{manifest_a['dataset']} with {manifest_a['classes']}; only one dataset can be compared")
    dataset, classes = manifest_a["dataset"], tuple(manifest_a["classes"])
    key = "timestamp" if dataset in PAIRED_BY_TIMESTAMP else "frame_id"
    in_a, in_b = list(manifest_a["splits"]), list(manifest_b["splits"])
    chosen = list(splits) if splits else [s for s in in_a if s in in_b]
    unknown = [s for s in chosen if s not in in_a and s not in in_b]
    if unknown:
        raise ConfigError("splits", unknown[0], f"in neither {a} ({', '.join(in_a)}) nor {b} ({', '.join(in_b)})")
    compared = {}
    for split in chosen:
        frames_a = frame_index(a, manifest_a, split, key) if split in in_a else {}
        frames_b = frame_index(b, manifest_b, split, key) if split in in_b else {}
        compared[split] = _compare_split(split, frames_a, frames_b, len(classes), progress)
    return Comparison(a=a, b=b, dataset=dataset, classes=classes, paired_by=key, splits=compared,
                      splits_only_in_a=[s for s in in_a if s not in in_b],
                      splits_only_in_b=[s for s in in_b if s not in in_a])


def plot_psnr(comparison: Comparison, path: str | Path) -> None:
    """A PNG of each split's PSNR distribution: histogram (left) and cumulative distribution (right)."""
    figure = Figure(figsize=(11, 4), dpi=100)
    histogram, cdf = figure.subplots(1, 2)
    for name, split in comparison.splits.items():
        values = np.minimum(split.psnr(), PLOT_CAP_DB)
        if values.size == 0:
            continue
        label = f"{name} ({values.size} frames)"
        histogram.hist(values, bins=40, alpha=0.6, label=label)
        ordered = np.sort(values)
        cdf.step(ordered, np.arange(1, ordered.size + 1) / ordered.size, where="post", label=label)
    for ax, ylabel in ((histogram, "frames"), (cdf, "fraction of frames with PSNR <= x")):
        ax.set_xlabel(f"panorama PSNR of B against A (dB; identical drawn at {PLOT_CAP_DB:g})")
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(loc="upper left")
    figure.suptitle(f"{comparison.dataset}: {comparison.b} against {comparison.a}", fontsize=9)
    figure.tight_layout()
    save_png(figure, path)

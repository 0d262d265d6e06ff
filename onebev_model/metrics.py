"""The paper's BEV metric (the authors' evaluation code; docs/facts.md) and the class-prior baseline.

Counts are dataset-level: true/false positives and false negatives are summed over every pixel of
every frame of the split, per class and threshold, and IoU is computed once at the end (not a mean
of per-frame IoUs). ``iou@max`` takes each class's best threshold, as the paper's tables do (picked
on the evaluated split); ``iou@0.5`` is the threshold fixed in advance, as in BEVFusion's tables.
:class:`SplitScores` adds the same counts by distance ring from the ego (:data:`RING_EDGES_M`): a
panorama's ground resolution falls with distance, and the rings show where a model breaks down.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

THRESHOLDS = (0.35, 0.40, 0.45, 0.50, 0.55, 0.60, 0.65)
IOU_EPS = 1e-7
RING_EDGES_M = (0.0, 20.0, 35.0, 50.0)
"""Distance rings from the ego, metres: [0, 20), [20, 35), [35, 50); cells beyond 50 m (the grid's
corners) are in no ring."""


class BevIoU:
    """Accumulates TP/FP/FN per class and threshold over a split of multi-label BEV masks."""

    def __init__(self, num_classes: int, thresholds: Sequence[float] = THRESHOLDS):
        self.thresholds = torch.tensor(thresholds, dtype=torch.float64)
        shape = (num_classes, len(thresholds))
        self.tp = torch.zeros(shape, dtype=torch.int64)
        self.fp = torch.zeros(shape, dtype=torch.int64)
        self.fn = torch.zeros(shape, dtype=torch.int64)
        self.frames = 0

    @torch.no_grad()
    def update(self, probs: torch.Tensor, targets: torch.Tensor) -> None:
        """Add a batch: ``probs`` (B, C, H, W) sigmoid outputs in [0, 1] (or (B, C, N): a selection of
        cells), ``targets`` the same shape in {0, 1}."""
        if probs.shape != targets.shape or probs.dim() < 3 or probs.shape[1] != self.tp.shape[0]:
            raise ValueError(f"probs {tuple(probs.shape)} and targets {tuple(targets.shape)} must be (B, C, H, W), "
                             f"C = {self.tp.shape[0]}")
        truth = targets.bool().transpose(0, 1).flatten(1).unsqueeze(1)  # (C, 1, B*H*W)
        scores = probs.float().transpose(0, 1).flatten(1).unsqueeze(1)
        predicted = scores >= self.thresholds.to(scores.device, torch.float32).view(1, -1, 1)  # (C, T, B*H*W)
        tp = (predicted & truth).sum(2)
        counts = torch.stack([tp, predicted.sum(2) - tp, truth.sum(2) - tp]).cpu()
        self.add_counts(counts, probs.shape[0])

    def counts(self) -> torch.Tensor:
        """(3, C, T) int64 stack of TP, FP, FN; what a distributed run all-reduces."""
        return torch.stack([self.tp, self.fp, self.fn])

    def add_counts(self, counts: torch.Tensor, frames: int) -> None:
        """Merge counts accumulated elsewhere (another process's :meth:`counts`)."""
        self.tp += counts[0]
        self.fp += counts[1]
        self.fn += counts[2]
        self.frames += frames

    def iou(self) -> torch.Tensor:
        """(C, T) float64 IoU = TP / (TP + FP + FN + 1e-7)."""
        return self.tp.double() / (self.tp + self.fp + self.fn).double().add(IOU_EPS)

    def summary(self, classes: Sequence[str]) -> dict[str, object]:
        """The ``--json`` report: mIoU and per-class IoU at each class's best threshold and at 0.5, and every
        class's IoU at every threshold (``iou_by_threshold``: class -> {"0.35": IoU, ...})."""
        iou = self.iou()
        best = iou.max(dim=1).values
        half = iou[:, self._threshold_index(0.5)]
        labels = [f"{t:.2f}" for t in self.thresholds.tolist()]
        return {
            "miou@max": float(best.mean()),
            "miou@0.5": float(half.mean()),
            "iou@max": {name: float(v) for name, v in zip(classes, best)},
            "iou@0.5": {name: float(v) for name, v in zip(classes, half)},
            "best_threshold": {name: float(self.thresholds[k]) for name, k in zip(classes, iou.argmax(dim=1))},
            "iou_by_threshold": {name: dict(zip(labels, row.tolist())) for name, row in zip(classes, iou)},
            "frames": self.frames,
        }

    def _threshold_index(self, value: float) -> int:
        matches = torch.nonzero(torch.isclose(self.thresholds, torch.tensor(value, dtype=torch.float64)))
        if len(matches) == 0:
            raise ValueError(f"threshold {value} is not among {self.thresholds.tolist()}")
        return int(matches[0, 0])


def ring_masks(grid_size: Sequence[int], range_m: Sequence[float],
               edges_m: Sequence[float] = RING_EDGES_M) -> dict[str, torch.Tensor]:
    """Cells of an (X, Y) BEV grid by distance ring: ``"0-20m"`` -> (X, Y) bool, and so on for each pair of
    ``edges_m``. A cell's distance is that of its centre from the ego (the grid's metric origin);
    ``range_m`` is the manifest's ``[xmin, xmax, ymin, ymax]`` and cell ``i`` is centred at
    ``xmin + i * cell`` (the devkit's pixel centres, docs/bev.md)."""
    size_x, size_y = grid_size
    xmin, xmax, ymin, ymax = range_m
    x = xmin + torch.arange(size_x, dtype=torch.float64) * (xmax - xmin) / size_x
    y = ymin + torch.arange(size_y, dtype=torch.float64) * (ymax - ymin) / size_y
    distance = torch.hypot(x[:, None], y[None, :])
    return {f"{lo:g}-{hi:g}m": (distance >= lo) & (distance < hi) for lo, hi in zip(edges_m[:-1], edges_m[1:])}


class SplitScores:
    """The paper's counts over the whole grid and, when rings are given, within each distance ring."""

    def __init__(self, num_classes: int, rings: dict[str, torch.Tensor] | None = None,
                 thresholds: Sequence[float] = THRESHOLDS):
        self.whole = BevIoU(num_classes, thresholds)
        self.ring_cells = rings or {}
        self.rings = {name: BevIoU(num_classes, thresholds) for name in self.ring_cells}

    @property
    def frames(self) -> int:
        return self.whole.frames

    def empty_like(self) -> SplitScores:
        """A zero-count copy with the same classes, rings and thresholds."""
        return SplitScores(self.whole.tp.shape[0], self.ring_cells, self.whole.thresholds.tolist())

    @torch.no_grad()
    def update(self, probs: torch.Tensor, targets: torch.Tensor) -> None:
        """Add a batch of (B, C, X, Y) probabilities and {0, 1} targets."""
        self.whole.update(probs, targets)
        for name, cells in self.ring_cells.items():
            cells = cells.to(probs.device)
            self.rings[name].update(probs[..., cells], targets[..., cells])

    def counts(self) -> torch.Tensor:
        """(1 + rings, 3, C, T) int64: the whole grid's counts, then each ring's; what a distributed run sums."""
        return torch.stack([self.whole.counts(), *(ring.counts() for ring in self.rings.values())])

    def add_counts(self, counts: torch.Tensor, frames: int) -> None:
        """Merge counts accumulated elsewhere (another process's :meth:`counts`)."""
        for metric, part in zip([self.whole, *self.rings.values()], counts):
            metric.add_counts(part, frames)

    def summary(self, classes: Sequence[str]) -> dict[str, object]:
        """:meth:`BevIoU.summary` of the whole grid, with ``rings`` -> {ring: its summary} when rings are given."""
        record = self.whole.summary(classes)
        if self.rings:
            record["rings"] = {name: ring.summary(classes) for name, ring in self.rings.items()}
        return record


def format_table(classes: Sequence[str], rows: dict[str, tuple[dict[str, float], float]]) -> str:
    """A per-class IoU table in percent, like the paper's Tables 2-3.

    ``rows`` maps a row label to (IoU per class, mean IoU), e.g. ``summary["iou@max"]`` and
    ``summary["miou@max"]`` of :meth:`BevIoU.summary`.
    """
    width = max(len(label) for label in rows) + 2
    column = max(9, *(len(name) + 2 for name in classes))
    lines = [f"{'':<{width}}" + "".join(f"{name:>{column}}" for name in classes) + f"{'mIoU':>{column}}"]
    for label, (per_class, mean) in rows.items():
        values = "".join(f"{100 * per_class[name]:>{column}.1f}" for name in classes)
        lines.append(f"{label:<{width}}{values}{100 * mean:>{column}.1f}")
    return "\n".join(lines)

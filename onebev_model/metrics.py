"""The paper's BEV metric (spec/model.md section 1.8) and the class-prior baseline.

Counts are dataset-level: true/false positives and false negatives are summed over every pixel of
every frame of the split, per class and threshold, and IoU is computed once at the end (not a mean
of per-frame IoUs). ``iou@max`` takes each class's best threshold, as the paper's tables do.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

THRESHOLDS = (0.35, 0.40, 0.45, 0.50, 0.55, 0.60, 0.65)
IOU_EPS = 1e-7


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
        """Add a batch: ``probs`` (B, C, H, W) sigmoid outputs in [0, 1], ``targets`` same shape in {0, 1}."""
        if probs.shape != targets.shape or probs.shape[1] != self.tp.shape[0]:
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
        """The ``--json`` report: mIoU and per-class IoU at each class's best threshold and at 0.5."""
        iou = self.iou()
        best = iou.max(dim=1).values
        half = iou[:, self._threshold_index(0.5)]
        return {
            "miou@max": float(best.mean()),
            "miou@0.5": float(half.mean()),
            "iou@max": {name: float(v) for name, v in zip(classes, best)},
            "iou@0.5": {name: float(v) for name, v in zip(classes, half)},
            "best_threshold": {name: float(self.thresholds[k]) for name, k in zip(classes, iou.argmax(dim=1))},
            "frames": self.frames,
        }

    def _threshold_index(self, value: float) -> int:
        matches = torch.nonzero(torch.isclose(self.thresholds, torch.tensor(value, dtype=torch.float64)))
        if len(matches) == 0:
            raise ValueError(f"threshold {value} is not among {self.thresholds.tolist()}")
        return int(matches[0, 0])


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

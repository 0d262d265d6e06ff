"""A trained checkpoint at work: its network with what it was trained on, BEV predictions of panoramas,
and the paper's scores on a split (what ``onebev-predict`` draws and ``onebev-eval`` prints).

Everything reads the run's resolved configuration back from the checkpoint (network input size, classes,
evaluation batch, precision), so a checkpoint is used the way it was trained.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from onebev_model.checkpointing import Checkpoint
from onebev_model.data import ShardDataset, to_network_input
from onebev_model.metrics import format_table
from onebev_model.model import OneBEV
from onebev_model.training import Reporter, autocast_context, evaluate
from onebev_model.training_config import TrainConfig
from stitcher.errors import ConfigError, DataError, OneBevError
from stitcher.formats.atomic import write_text_atomic
from stitcher.formats.codec import decode_image
from stitcher.formats.shards import read_manifest


@dataclass(frozen=True)
class TrainedModel:
    """A checkpoint's network (eval mode, on ``device``) and what it was trained on."""

    path: Path
    config: TrainConfig
    model: OneBEV
    classes: tuple[str, ...]
    dataset: str
    label_prior: torch.Tensor | None
    """Each class's mean training mask (C, X, Y), the prior baseline's constant prediction; None in a
    checkpoint not written by training (an imported one)."""
    device: torch.device

    def open_split(self, data_dir: str | Path, split: str) -> ShardDataset:
        """A split of a shard folder read at the network's input size; its classes must be the trained ones."""
        dataset = ShardDataset.from_manifest(data_dir, split, self.config.model.input_size)
        if list(dataset.classes) != list(self.classes):
            raise OneBevError(f"{data_dir}: has classes {list(dataset.classes)} but {self.path} was trained "
                              f"on {list(self.classes)}")
        return dataset


def load_trained(path: str | Path, device: torch.device) -> TrainedModel:
    """Read a checkpoint written by training or an import (version 0.1 included) and rebuild its network on
    ``device``."""
    checkpoint = Checkpoint.load(path)
    return TrainedModel(path=Path(path), config=checkpoint.train_config, model=checkpoint.network().to(device),
                        classes=checkpoint.classes, dataset=checkpoint.dataset, label_prior=checkpoint.label_prior,
                        device=device)


@torch.no_grad()
def predict_probabilities(trained: TrainedModel, pano_bgr: np.ndarray) -> np.ndarray:
    """(C, X, Y) float32 class probabilities of one BGR panorama of any size (resized to the network input)."""
    rgb = to_network_input(pano_bgr, trained.config.model.input_size)
    batch = torch.from_numpy(rgb).permute(2, 0, 1)[None].float().to(trained.device)
    return torch.sigmoid(trained.model(batch).float())[0].cpu().numpy()


@dataclass(frozen=True)
class FramePrediction:
    """One panorama, its predicted class probabilities and, for a stored frame, its ground truth."""

    image: np.ndarray
    """The panorama as read, (H, W, 3) uint8 BGR."""
    probabilities: np.ndarray
    """(C, X, Y) float32."""
    truth: np.ndarray | None
    """(C, X, Y) label masks of a stored frame, else None."""
    title: str
    range_m: list[float] | None
    """The BEV grid's extent in metres from the shard manifest, None for a loose image."""


def predict_image(trained: TrainedModel, pano_bgr: np.ndarray, title: str) -> FramePrediction:
    """The prediction for a panorama already in memory (e.g. cut from an equirectangular photo)."""
    return FramePrediction(pano_bgr, predict_probabilities(trained, pano_bgr), None, title, None)


def predict_image_file(trained: TrainedModel, path: str | Path) -> FramePrediction:
    """The prediction for a panorama image file."""
    return predict_image(trained, decode_image(path), Path(path).name)


def predict_stored_frame(trained: TrainedModel, data_dir: str | Path, split: str, index: int) -> FramePrediction:
    """The prediction for frame ``index`` of ``split`` in a shard folder, with its ground truth."""
    dataset = trained.open_split(data_dir, split)
    if not 0 <= index < len(dataset):
        raise ConfigError("index", index, f"outside 0..{len(dataset) - 1} of split {split!r} in {data_dir}")
    image, truth = dataset.frame(index)
    probabilities = predict_probabilities(trained, image)
    if truth.shape != probabilities.shape:
        raise DataError(f"{data_dir}: labels of shape {truth.shape} do not match the predicted {probabilities.shape}")
    return FramePrediction(image, probabilities, truth, f"{split} frame {index}",
                           read_manifest(data_dir)["bev"]["range_m"])


@dataclass(frozen=True)
class EvalReport:
    """The paper's scores of a checkpoint on a split and, if asked for, the prior baseline's."""

    checkpoint: str
    split: str
    classes: tuple[str, ...]
    scores: dict[str, Any]
    """:meth:`SplitScores.summary` of the network (per-threshold and per-ring IoU included)."""
    prior: dict[str, Any] | None
    """:meth:`SplitScores.summary` of the prior baseline, or None."""

    def table(self) -> str:
        """Per-class IoU in percent: the network and the prior at their best thresholds (the paper's number,
        picked on this split) and at 0.5 (fixed in advance), then the network's IoU@max by distance ring."""
        rows = {}
        for name, scores in (("OneBEV", self.scores), ("prior", self.prior)):
            if scores is not None:
                rows[f"{name} IoU@max"] = (scores["iou@max"], scores["miou@max"])
                rows[f"{name} IoU@0.5"] = (scores["iou@0.5"], scores["miou@0.5"])
        for ring, scores in self.scores.get("rings", {}).items():
            rows[f"OneBEV IoU@max {ring}"] = (scores["iou@max"], scores["miou@max"])
        return format_table(self.classes, rows)

    def to_dict(self) -> dict[str, Any]:
        """The ``--json`` record: the scores, the checkpoint and split, and the prior's scores when computed."""
        record = {**self.scores, "checkpoint": self.checkpoint, "split": self.split}
        if self.prior is not None:
            record["prior"] = self.prior
        return record

    def write_json(self, path: Path) -> None:
        """Write :meth:`to_dict` to ``path`` (complete or not at all)."""
        write_text_atomic(path, json.dumps(self.to_dict(), indent=2) + "\n")


def evaluate_split(trained: TrainedModel, data_dir: str | Path, split: str, *, baseline: bool = False,
                   batch_size: int | None = None, num_workers: int | None = None,
                   reporter: Reporter | None = None) -> EvalReport:
    """Score the checkpoint on a split; batch size and workers default to the run's evaluation settings."""
    cfg = trained.config
    if baseline and trained.label_prior is None:
        raise ConfigError("baseline", None, f"{trained.path} holds no label prior (it comes from a training run, "
                          "an imported checkpoint has none)")
    dataset = trained.open_split(data_dir, split)
    scores, prior = evaluate(trained.model, dataset, batch_size=batch_size or cfg.eval_batch_size,
                             num_workers=cfg.num_workers if num_workers is None else num_workers,
                             device=trained.device, autocast=autocast_context(cfg, trained.device),
                             prior=trained.label_prior if baseline else None, reporter=reporter)
    return EvalReport(str(trained.path), split, trained.classes, scores.summary(trained.classes),
                      prior.summary(trained.classes) if prior is not None else None)

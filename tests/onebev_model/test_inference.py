"""A checkpoint at work: predictions of image files and stored frames, the class check, the eval report."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from onebev_model import OneBEV
from onebev_model.checkpointing import Checkpoint
from onebev_model.data import ShardDataset
from onebev_model.inference import evaluate_split, load_trained, predict_image_file, predict_stored_frame
from onebev_model.training_config import resolve
from stitcher.classes import NUSCENES_CLASSES
from stitcher.errors import ConfigError, OneBevError
from tests.support import write_toy_shards

CPU = torch.device("cpu")


@pytest.fixture(scope="module")
def toy(tmp_path_factory) -> Path:
    return write_toy_shards(tmp_path_factory.mktemp("toy"), {"train": 2, "val": 3})


def write_checkpoint(path: Path, classes: list[str], *, prior: bool = True) -> Path:
    """A checkpoint of an untrained `tiny` network at 32x512 with what inference reads (without the label prior,
    as an imported one)."""
    cfg = resolve("tiny", {"input_size": "32x512"}).for_classes(len(classes))
    torch.manual_seed(0)
    model = OneBEV(cfg.model)
    label_prior = torch.rand(len(classes), *cfg.model.logits_size) if prior else None
    Checkpoint(model=model.state_dict(), train_config=cfg, classes=classes, dataset="nuscenes-360",
               label_prior=label_prior).save(path)
    return path


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    return load_trained(write_checkpoint(tmp_path_factory.mktemp("run") / "last.pt", list(NUSCENES_CLASSES)), CPU)


def test_an_image_file_predicts_as_the_same_stored_frame(toy, trained, tmp_path):
    stored = predict_stored_frame(trained, toy, "val", 2)
    image, truth = ShardDataset.from_manifest(toy, "val", (32, 512)).frame(2)
    assert np.array_equal(stored.truth, truth) and np.array_equal(stored.image, image)
    assert stored.probabilities.shape == (len(NUSCENES_CLASSES), 200, 200)
    assert stored.probabilities.min() >= 0 and stored.probabilities.max() <= 1
    cv2.imwrite(str(tmp_path / "pano.png"), image)  # lossless: the same pixels as the stored frame
    loose = predict_image_file(trained, tmp_path / "pano.png")
    assert np.array_equal(loose.probabilities, stored.probabilities)
    assert loose.truth is None and loose.range_m is None and stored.range_m == [-50, 50, -50, 50]
    with pytest.raises(ConfigError, match="^index 3: outside 0..2 of split 'val'"):
        predict_stored_frame(trained, toy, "val", 3)


def test_data_with_other_classes_is_refused(toy, tmp_path):
    other = load_trained(write_checkpoint(tmp_path / "other.pt", list(reversed(NUSCENES_CLASSES))), CPU)
    with pytest.raises(OneBevError, match="trained on"):
        evaluate_split(other, toy, "val")
    with pytest.raises(OneBevError, match="trained on"):
        predict_stored_frame(other, toy, "val", 0)


def test_eval_report_holds_the_prior_only_when_asked(toy, trained):
    plain = evaluate_split(trained, toy, "val", num_workers=0)
    assert plain.prior is None and "prior" not in plain.to_dict() and plain.scores["frames"] == 3
    with_prior = evaluate_split(trained, toy, "val", baseline=True, num_workers=0)
    assert with_prior.scores == plain.scores
    assert with_prior.to_dict()["prior"] == with_prior.prior and with_prior.prior != with_prior.scores
    assert with_prior.to_dict()["checkpoint"] == str(trained.path) and with_prior.to_dict()["split"] == "val"
    # Header, IoU@max and IoU@0.5 of each scorer, then the network's IoU@max in each of the three rings.
    assert len(with_prior.table().splitlines()) == 8 and len(plain.table().splitlines()) == 6
    assert "OneBEV IoU@max 0-20m" in plain.table() and "prior IoU@0.5" in with_prior.table()


def test_eval_json_holds_every_threshold_and_ring(toy, trained):
    record = evaluate_split(trained, toy, "val", num_workers=0).to_dict()
    by_threshold = record["iou_by_threshold"]
    assert list(by_threshold) == list(NUSCENES_CLASSES)
    for name in NUSCENES_CLASSES:
        assert list(by_threshold[name]) == ["0.35", "0.40", "0.45", "0.50", "0.55", "0.60", "0.65"]
        assert max(by_threshold[name].values()) == record["iou@max"][name]
        assert by_threshold[name]["0.50"] == record["iou@0.5"][name]
    assert list(record["rings"]) == ["0-20m", "20-35m", "35-50m"]
    assert all(ring["frames"] == record["frames"] for ring in record["rings"].values())


def test_the_baseline_needs_a_label_prior(toy, tmp_path):
    imported = load_trained(write_checkpoint(tmp_path / "imported.pt", list(NUSCENES_CLASSES), prior=False), CPU)
    assert imported.label_prior is None and evaluate_split(imported, toy, "val", num_workers=0).prior is None
    with pytest.raises(ConfigError, match="^baseline: .*imported.pt holds no label prior"):
        evaluate_split(imported, toy, "val", baseline=True)

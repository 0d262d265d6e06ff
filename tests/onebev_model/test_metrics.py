"""The paper's BEV IoU (the authors' evaluation code) against hand computations and its laws."""

from __future__ import annotations

import pytest
import torch
from hypothesis import given, settings, strategies as st

from onebev_model.metrics import RING_EDGES_M, THRESHOLDS, BevIoU, SplitScores, format_table, ring_masks

EPS = 1e-7


def test_one_class_by_hand():
    # Scores 0.3, 0.5, 0.7, 0.9 on truths 0, 1, 1, 0.
    probs = torch.tensor([0.3, 0.5, 0.7, 0.9]).view(1, 1, 2, 2)
    truth = torch.tensor([0.0, 1.0, 1.0, 0.0]).view(1, 1, 2, 2)
    metric = BevIoU(1)
    metric.update(probs, truth)
    # thresholds 0.35..0.50 keep {0.5, 0.7, 0.9}: TP 2, FP 1, FN 0; 0.55..0.65 keep {0.7, 0.9}: TP 1, FP 1, FN 1.
    expected = [2 / (3 + EPS)] * 4 + [1 / (3 + EPS)] * 3
    assert metric.iou()[0].tolist() == pytest.approx(expected, rel=1e-12)
    summary = metric.summary(["road"])
    assert summary["miou@max"] == pytest.approx(2 / 3)
    assert summary["iou@0.5"]["road"] == pytest.approx(2 / 3)
    assert summary["best_threshold"]["road"] == 0.35
    assert summary["frames"] == 1


def test_counts_are_dataset_level_not_a_mean_of_frames():
    # Frame 1: one true pixel, found (IoU 1). Frame 2: three true pixels, none found (IoU 0).
    probs = torch.tensor([[0.9, 0.1, 0.1, 0.1], [0.1, 0.1, 0.1, 0.1]]).view(2, 1, 2, 2)
    truth = torch.tensor([[1.0, 0, 0, 0], [1.0, 1, 1, 0]]).view(2, 1, 2, 2)
    metric = BevIoU(1)
    metric.update(probs[:1], truth[:1])
    metric.update(probs[1:], truth[1:])
    # Dataset level: TP 1, FP 0, FN 3 -> 0.25 (a per-frame mean would say 0.5).
    assert metric.summary(["c"])["miou@max"] == pytest.approx(0.25)


def test_two_classes_take_their_own_best_threshold():
    # Class 0 is best at low thresholds, class 1 at high ones; mIoU@max averages each class's maximum.
    probs = torch.tensor([[0.4, 0.4], [0.62, 0.62]]).view(1, 2, 1, 2)
    truth = torch.tensor([[1.0, 1.0], [0.0, 1.0]]).view(1, 2, 1, 2)
    metric = BevIoU(2)
    metric.update(probs, truth)
    iou = metric.iou()
    assert iou[0, 0] == pytest.approx(1.0) and iou[0, -1] == 0.0  # 0.4 >= 0.35 but < 0.65
    assert iou[1, 0] == pytest.approx(0.5)  # both predicted, one true: TP 1 FP 1
    summary = metric.summary(["a", "b"])
    assert summary["miou@max"] == pytest.approx((1.0 + 0.5) / 2)
    assert summary["miou@0.5"] == pytest.approx((0.0 + 0.5) / 2)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 10_000), split=st.integers(1, 3))
def test_counts_add_over_batches_and_obey_their_laws(seed, split):
    generator = torch.Generator().manual_seed(seed)
    probs = torch.rand(4, 3, 5, 6, generator=generator)
    truth = (torch.rand(4, 3, 5, 6, generator=generator) < 0.3).float()
    whole, parts = BevIoU(3), BevIoU(3)
    whole.update(probs, truth)
    parts.update(probs[:split], truth[:split])
    parts.update(probs[split:], truth[split:])
    assert torch.equal(whole.counts(), parts.counts()) and parts.frames == 4
    tp, fp, fn = whole.counts()
    positives = truth.sum(dim=(0, 2, 3)).long()
    assert torch.equal(tp + fn, positives[:, None].expand_as(tp))
    predicted = tp + fp
    assert (predicted[:, 1:] <= predicted[:, :-1]).all()  # a higher threshold predicts less
    assert torch.equal(predicted[:, 0], (probs >= THRESHOLDS[0]).sum(dim=(0, 2, 3)))


def test_shape_mismatch_is_refused():
    with pytest.raises(ValueError, match="targets"):
        BevIoU(2).update(torch.rand(1, 2, 4, 4), torch.rand(1, 2, 4, 5))


def test_table_shows_percentages_per_class():
    table = format_table(["road", "lane"], {"model": ({"road": 0.5, "lane": 0.25}, 0.375)})
    header, row = table.splitlines()
    assert header.split() == ["road", "lane", "mIoU"]
    assert row.split() == ["model", "50.0", "25.0", "37.5"]


def test_rings_split_the_grid_by_distance_from_the_ego():
    rings = ring_masks((200, 200), (-50.0, 50.0, -50.0, 50.0))
    assert list(rings) == ["0-20m", "20-35m", "35-50m"]
    stacked = torch.stack(list(rings.values())).int()
    assert stacked.sum(0).max() == 1  # disjoint
    # Cell i is centred at -50 + 0.5 i m: cell 100 is the ego, cell 140 is 20 m away, cell 199 49.5 m.
    assert rings["0-20m"][100, 100] and rings["0-20m"][139, 100] and rings["20-35m"][140, 100]
    assert rings["35-50m"][199, 100] and rings["35-50m"][100, 1] and not rings["35-50m"][100, 0]  # 50 m: outside
    assert not stacked[:, 0, 0].any()  # a corner, 70.7 m away
    covered = stacked.sum(0).bool()
    assert covered.float().mean() == pytest.approx(torch.pi * 50**2 / 100**2, abs=0.01)
    assert RING_EDGES_M == (0.0, 20.0, 35.0, 50.0)


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 10_000))
def test_ring_counts_add_up_to_the_grid_inside_50_m(seed):
    generator = torch.Generator().manual_seed(seed)
    rings = ring_masks((40, 40), (-50.0, 50.0, -50.0, 50.0))
    inside = torch.stack(list(rings.values())).any(0)
    probs = torch.rand(3, 2, 40, 40, generator=generator) * inside
    truth = (torch.rand(3, 2, 40, 40, generator=generator) > 0.5).float() * inside
    scores = SplitScores(2, rings)
    scores.update(probs, truth)
    # Outside the rings nothing is predicted or true, so the rings' TP/FP/FN sum to the whole grid's.
    counts = scores.counts()
    assert torch.equal(counts[1:].sum(0), counts[0])
    merged = scores.empty_like()
    merged.add_counts(counts, scores.frames)
    assert merged.summary(["a", "b"]) == scores.summary(["a", "b"])
    assert set(scores.summary(["a", "b"])["rings"]) == set(rings)

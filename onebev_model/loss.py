"""Sigmoid focal loss over multi-label BEV maps (the reference's FocalLossBEV, alpha off, gamma 2)."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from onebev_model.precision import autocast_off


def focal_loss(logits: torch.Tensor, targets: torch.Tensor, gamma: float = 2.0) -> torch.Tensor:
    """Sum over classes of the per-class mean focal loss; logits/targets (B, C, H, W), targets in {0, 1}.

    Per pixel ``BCE(logit, t) * (1 - p_t)**gamma`` with p_t the probability given to the true label;
    the mean runs over batch and grid for each class, and the class losses are added (the reference
    logs one loss per class and mmengine sums them). Computed in fp32.
    """
    if logits.shape != targets.shape:
        raise ValueError(f"focal loss: logits {tuple(logits.shape)} and targets {tuple(targets.shape)} differ")
    with autocast_off(logits.device):
        logits, targets = logits.float(), targets.float()
        ce = F.binary_cross_entropy_with_logits(logits, targets, reduction="none")
        p = torch.sigmoid(logits)
        p_t = p * targets + (1 - p) * (1 - targets)
        return (ce * (1 - p_t) ** gamma).mean(dim=(0, 2, 3)).sum()

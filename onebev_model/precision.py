"""Regions that must run in fp32 even when the caller enabled mixed-precision autocast."""

from __future__ import annotations

import contextlib

import torch


def autocast_off(device: torch.device) -> contextlib.AbstractContextManager[None]:
    """Disable autocast for ``device`` inside the block (no-op on devices without autocast, e.g. meta)."""
    if torch.amp.is_autocast_available(device.type):
        return torch.autocast(device.type, enabled=False)
    return contextlib.nullcontext()

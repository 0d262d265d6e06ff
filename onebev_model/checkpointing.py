"""Training checkpoints: atomic writes, safe loading, RNG state capture, model rebuild.

A checkpoint is a plain dict of tensors and JSON-able values (loadable with
``torch.load(weights_only=True)``) with the keys ``model`` (weights), ``train_config`` (the resolved
:class:`TrainConfig` of the run, network config included), ``optimizer``, ``scheduler``, ``scaler``,
``epoch`` (epochs completed), ``step`` (optimiser steps done), ``rng`` (one entry per process),
``best_miou``, ``classes``, ``dataset`` and ``label_prior`` (each class's mean training mask, (C, X, Y)
float32). Version 0.1 checkpoints stored the network config apart, under ``model_config`` (and the
model preset under ``model_name``); :func:`checkpoint_config` reads both layouts.
"""

from __future__ import annotations

import random
import shutil
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np
import torch

from onebev_model import OneBEV
from onebev_model.training_config import TrainConfig
from stitcher.errors import DataError, OneBevError
from stitcher.formats.atomic import write_atomic


class _ErrorKeepingFile:
    """A binary file for ``torch.save`` that keeps the OSError of a write the file system refused.

    torch turns a failed write into its own RuntimeError (``unexpected pos ...``) without the errno;
    the kept OSError says why (ENOSPC, EROFS, ...), so the caller can name the cause.
    """

    def __init__(self, handle: BinaryIO):
        self.handle = handle
        self.error: OSError | None = None

    def write(self, data: bytes) -> int:
        try:
            return self.handle.write(data)
        except OSError as error:
            self.error = error
            raise

    def flush(self) -> None:
        self.handle.flush()


def save_atomic(state: dict[str, Any], path: Path) -> None:
    """Write ``state`` to ``path`` atomically: the file is whole or untouched.

    A write the file system refuses raises the :class:`~stitcher.formats.atomic.WriteError` naming ``path`` and the
    cause, and leaves no temporary file.
    """

    def write(temporary: Path) -> None:
        with open(temporary, "wb") as handle:
            kept = _ErrorKeepingFile(handle)
            try:
                torch.save(state, kept)
            except RuntimeError:
                if kept.error is None:
                    raise
                raise kept.error from None

    write_atomic(path, write)


def copy_atomic(source: Path, target: Path) -> None:
    """Copy ``source`` to ``target`` atomically (RUN/last.pt from a new RUN/best.pt)."""
    write_atomic(target, lambda temporary: shutil.copyfile(source, temporary))


def load_checkpoint(path: str | Path, option: str = "--checkpoint") -> dict[str, Any]:
    """Read a checkpoint on the CPU; a missing or unreadable file raises naming it and the option."""
    path = Path(path)
    if not path.is_file():
        raise OneBevError(f"{option}: no checkpoint at {path}")
    try:
        checkpoint = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:  # torch raises many kinds for a damaged or foreign file
        raise DataError(f"{path}: not a readable onebev checkpoint ({type(error).__name__}: {error})") from None
    missing = {"model", "train_config", "classes"} - set(checkpoint if isinstance(checkpoint, dict) else ())
    if missing:
        raise DataError(f"{path}: not an onebev checkpoint (missing {', '.join(sorted(missing))})")
    try:
        checkpoint_config(checkpoint)
    except (OneBevError, ValueError, KeyError, TypeError) as error:
        raise DataError(f"{path}: its training config is not readable ({error})") from None
    return checkpoint


def checkpoint_config(checkpoint: dict[str, Any]) -> TrainConfig:
    """The resolved configuration the checkpoint was trained with (a 0.1 checkpoint's too)."""
    return TrainConfig.from_dict(checkpoint["train_config"], legacy_model=checkpoint.get("model_config"))


def rebuild_model(checkpoint: dict[str, Any]) -> OneBEV:
    """The trained network, rebuilt from the checkpoint's own config and weights (CPU, eval mode)."""
    model = OneBEV(checkpoint_config(checkpoint).model)
    model.load_state_dict(checkpoint["model"])
    return model.eval()


def capture_rng() -> dict[str, Any]:
    """This process's Python, numpy and torch (CPU and CUDA) generator states, as tensors and ints."""
    kind, keys, position, has_gauss, gauss = np.random.get_state()
    state = {
        "python": random.getstate(),
        "numpy": {"kind": kind, "keys": torch.from_numpy(keys.astype(np.int64)), "position": position,
                  "has_gauss": has_gauss, "gauss": gauss},
        "torch": torch.get_rng_state(),
    }
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def restore_rng(state: dict[str, Any]) -> None:
    """Inverse of :func:`capture_rng`."""
    version, internal, gauss = state["python"]
    random.setstate((version, tuple(internal), gauss))
    saved = state["numpy"]
    keys = saved["keys"].numpy().astype(np.uint32)
    np.random.set_state((saved["kind"], keys, saved["position"], saved["has_gauss"], saved["gauss"]))
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])

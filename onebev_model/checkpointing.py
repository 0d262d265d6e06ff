"""Checkpoints: the one type that owns their schema (:class:`Checkpoint`), atomic writes, safe loading, RNG state.

A checkpoint file is a plain dict of tensors and JSON-able values (loadable with
``torch.load(weights_only=True)``), one key per field of :class:`Checkpoint`, in the fields' order; a field
that is None is not written. Training writes every field but ``imported_from``; an import of the authors'
weights writes ``model``, ``train_config``, ``classes``, ``dataset`` and ``imported_from``. Version 0.1
checkpoints stored the network config apart, under ``model_config`` (and the model preset under
``model_name``); :meth:`Checkpoint.load` reads them into the current layout.
"""

from __future__ import annotations

import dataclasses
import random
import shutil
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np
import torch

from onebev_model import OneBEV
from onebev_model.training_config import TrainConfig
from stitcher.errors import DataError, OneBevError
from stitcher.formats.atomic import write_atomic


@dataclass(frozen=True, kw_only=True)
class Checkpoint:
    """Everything a checkpoint holds, one field per key of the file, in the file's key order.

    The fields from ``optimizer`` to ``label_prior`` are the training state that ``--resume`` continues from
    (None in an imported checkpoint); ``imported_from`` is set by an import only.
    """

    model: dict[str, torch.Tensor]
    """The network's ``state_dict()``."""
    train_config: TrainConfig
    """The run's resolved configuration, network included (stored as :meth:`TrainConfig.to_dict`)."""
    optimizer: dict[str, Any] | None = None
    """``AdamW.state_dict()``."""
    scheduler: dict[str, Any] | None = None
    """``LambdaLR.state_dict()`` of the warm-up + cosine schedule."""
    scaler: dict[str, Any] | None = None
    """``GradScaler.state_dict()`` (empty unless fp16 on CUDA)."""
    epoch: int | None = None
    """Epochs completed."""
    step: int | None = None
    """Optimiser steps completed."""
    rng: list[dict[str, Any]] | None = None
    """Every training process's generator states (:func:`capture_rng`), in rank order."""
    best_miou: float | None = None
    """Best validation mIoU@max so far; -1.0 before the first evaluation."""
    classes: tuple[str, ...]
    """Class names in the order of the network's output channels (stored as a list)."""
    dataset: str
    """The data set trained on (the manifest's ``dataset``)."""
    label_prior: torch.Tensor | None = None
    """Each class's mean training mask, (C, X, Y) float32: the prior baseline's constant prediction."""
    imported_from: dict[str, Any] | None = None
    """Where imported weights came from (:func:`onebev_model.authors_checkpoint.write_checkpoint`)."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "classes", tuple(self.classes))  # frozen: a list given is kept as a tuple

    @property
    def resumable(self) -> bool:
        """Whether it holds the whole training state a run continues from (an imported checkpoint does not)."""
        state = (self.optimizer, self.scheduler, self.scaler, self.epoch, self.step, self.rng, self.best_miou,
                 self.label_prior)
        return all(value is not None for value in state)

    def to_dict(self) -> dict[str, Any]:
        """The dict :meth:`save` hands to ``torch.save``: the fields in order, None ones left out."""
        values = {field.name: getattr(self, field.name) for field in dataclasses.fields(self)}
        values.update(train_config=self.train_config.to_dict(), classes=list(self.classes))
        return {key: value for key, value in values.items() if value is not None}

    @classmethod
    def from_dict(cls, saved: Mapping[str, Any]) -> Checkpoint:
        """The checkpoint a ``torch.load``ed dict holds, a 0.1 one's upgraded (keys of no field are dropped)."""
        known = {field.name for field in dataclasses.fields(cls)}
        values = {key: value for key, value in saved.items() if key in known}
        return cls(**{**values, "train_config": checkpoint_config(saved)})

    def save(self, path: str | Path) -> None:
        """Write the checkpoint to ``path`` atomically: the file is whole or untouched.

        A write the file system refuses raises the :class:`~stitcher.formats.atomic.WriteError` naming ``path``
        and the cause, and leaves no temporary file.
        """
        _save_atomic(self.to_dict(), Path(path))

    @classmethod
    def load(cls, path: str | Path) -> Checkpoint:
        """Read a checkpoint on the CPU without running any code from it (torch's weights-only loader).

        Raises:
            DataError: naming the file: none there, not a torch file, a key missing, or a config that does not read.
        """
        path = Path(path)
        if not path.is_file():
            raise DataError(f"{path}: no checkpoint there")
        try:
            saved = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as error:  # torch raises many kinds for a damaged or foreign file
            raise DataError(f"{path}: not a readable onebev checkpoint ({type(error).__name__}: {error})") from None
        required = {field.name for field in dataclasses.fields(cls) if field.default is dataclasses.MISSING}
        missing = required - set(saved if isinstance(saved, dict) else ())
        if missing:
            raise DataError(f"{path}: not an onebev checkpoint (missing {', '.join(sorted(missing))})")
        try:
            return cls.from_dict(saved)
        except (OneBevError, ValueError, KeyError, TypeError) as error:
            raise DataError(f"{path}: its training config is not readable ({error})") from None

    def network(self) -> OneBEV:
        """The trained network, rebuilt from the checkpoint's own config and weights (CPU, eval mode)."""
        model = OneBEV(self.train_config.model)
        model.load_state_dict(self.model)
        return model.eval()


def checkpoint_config(saved: Mapping[str, Any]) -> TrainConfig:
    """The resolved configuration of a ``torch.load``ed checkpoint dict (a 0.1 one's: its network config was
    apart, under ``model_config``)."""
    return TrainConfig.from_dict(saved["train_config"], legacy_model=saved.get("model_config"))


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


def _save_atomic(state: dict[str, Any], path: Path) -> None:
    """``torch.save`` ``state`` to ``path`` through :func:`~stitcher.formats.atomic.write_atomic`, a refused write
    raised as its OSError (which write_atomic names)."""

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

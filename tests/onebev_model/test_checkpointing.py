"""The checkpoint type: a training checkpoint read and written back unchanged, the 0.1 layout read into the
current one, files that are no checkpoint refused naming them; and writes on a real small tmpfs that fills up or
turns read-only: a one-line WriteError naming the file and the cause, the previous checkpoint whole and loadable,
no temporary file left."""

from __future__ import annotations

import contextlib
from pathlib import Path
from typing import Any

import pytest
import torch

from onebev_model.checkpointing import Checkpoint, copy_atomic
from onebev_model.training import train
from onebev_model.training_config import resolve
from stitcher.errors import DataError
from stitcher.formats.atomic import WriteError
from tests.support import remount, small_file_system, temporaries, write_toy_shards, write_v01_checkpoint

TRAINING_KEYS = ["model", "train_config", "optimizer", "scheduler", "scaler", "epoch", "step", "rng", "best_miou",
                 "classes", "dataset", "label_prior"]
"""The keys training writes, in order (docs/checkpoint.md)."""


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> Path:
    """``last.pt`` of one evaluated epoch of ``tiny`` on toy frames."""
    base = tmp_path_factory.mktemp("run")
    toy = write_toy_shards(base / "toy", {"mini_train": 2, "mini_val": 1})
    train(toy, base / "run", resolve("tiny", {"input_size": "32x256", "epochs": "1", "num_workers": "0",
                                              "eval_every": "1"}), device="cpu")
    return base / "run" / "last.pt"


def raw(path: Path) -> dict[str, Any]:
    return torch.load(path, map_location="cpu", weights_only=True)


def assert_same(saved: Any, again: Any, where: str = "checkpoint") -> None:
    """Equal nested values: dict keys in the same order, tensors of the same dtype, shape and values."""
    assert type(saved) is type(again), where
    if isinstance(saved, dict):
        assert list(saved) == list(again), where
        for key, value in saved.items():
            assert_same(value, again[key], f"{where}.{key}")
    elif isinstance(saved, (list, tuple)):
        assert len(saved) == len(again), where
        for index, (value, other) in enumerate(zip(saved, again)):
            assert_same(value, other, f"{where}[{index}]")
    elif isinstance(saved, torch.Tensor):
        assert saved.dtype == again.dtype and torch.equal(saved, again), where
    else:
        assert saved == again, where


def test_a_training_checkpoint_round_trips_unchanged(trained, tmp_path):
    checkpoint = Checkpoint.load(trained)
    assert checkpoint.resumable and checkpoint.epoch == 1 and checkpoint.imported_from is None
    checkpoint.save(tmp_path / "again.pt")
    saved = raw(trained)
    assert list(saved) == TRAINING_KEYS
    assert_same(saved, raw(tmp_path / "again.pt"))
    assert_same(saved, checkpoint.to_dict())


def test_a_v01_checkpoint_loads_into_the_current_layout(trained, tmp_path):
    """0.1 kept the network config apart (``model_config``, ``model_name``) and the model fields among the training
    ones; read, it is the current checkpoint, and written back, the current layout."""
    old, current = Checkpoint.load(write_v01_checkpoint(raw(trained), tmp_path / "v01.pt")), Checkpoint.load(trained)
    assert old.train_config == current.train_config and list(old.to_dict()) == TRAINING_KEYS
    assert_same(old.to_dict(), current.to_dict())
    network = old.network()
    assert not network.training and network.state_dict().keys() == current.model.keys()


def test_what_is_no_checkpoint_is_refused_naming_the_file(trained, tmp_path):
    with pytest.raises(DataError, match=f"^{tmp_path}/none.pt: no checkpoint there$"):
        Checkpoint.load(tmp_path / "none.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(DataError, match=f"^{tmp_path}/junk.pt: not a readable onebev checkpoint"):
        Checkpoint.load(tmp_path / "junk.pt")
    partial = {key: value for key, value in raw(trained).items() if key not in ("classes", "dataset")}
    torch.save(partial, tmp_path / "partial.pt")
    with pytest.raises(DataError, match=r"partial.pt: not an onebev checkpoint \(missing classes, dataset\)$"):
        Checkpoint.load(tmp_path / "partial.pt")


def small(epoch: int, weights: torch.Tensor) -> Checkpoint:
    return Checkpoint(model={"weights": weights}, train_config=resolve("tiny"), classes=["a"], dataset="toy",
                      epoch=epoch)


SMALL = small(1, torch.arange(10))
LARGE = small(2, torch.zeros(1 << 19))  # 2 MiB, twice the file system


def test_a_checkpoint_that_does_not_fit_is_a_write_error_and_the_previous_one_stays(tmp_path):
    with small_file_system(tmp_path / "fs", 1 << 20) as fs:
        last, best = fs / "run" / "last.pt", fs / "run" / "best.pt"
        SMALL.save(last)
        with pytest.raises(WriteError) as raised:
            LARGE.save(last)
        assert str(raised.value) == f"{last}: cannot write: No space left on device (ENOSPC)"
        assert Checkpoint.load(last).epoch == 1 and temporaries(fs) == []
        with contextlib.suppress(OSError):  # fills the file system up to its last byte
            (fs / "filler").write_bytes(bytes(1 << 20))
        with pytest.raises(WriteError, match=f"^{best}: cannot write: No space left on device"):
            copy_atomic(last, best)
        assert not best.exists() and temporaries(fs) == []


def test_a_checkpoint_into_a_read_only_folder_is_a_write_error(tmp_path):
    with small_file_system(tmp_path / "fs", 1 << 20) as fs:
        last = fs / "run" / "last.pt"
        SMALL.save(last)
        remount(fs, "ro")
        with pytest.raises(WriteError, match=f"^{last}: cannot write: Read-only file system \\(EROFS\\)$"):
            SMALL.save(last)
        assert Checkpoint.load(last).epoch == 1

"""Checkpoint writes on a real small tmpfs that fills up or turns read-only: a one-line WriteError naming the
file and the cause, the previous checkpoint whole and loadable, no temporary file left."""

from __future__ import annotations

import pytest
import torch

from onebev_model.checkpointing import copy_atomic, save_atomic
from stitcher.formats.atomic import WriteError
from tests.support import remount, small_file_system, temporaries

SMALL = {"weights": torch.arange(10), "epoch": 1}
LARGE = {"weights": torch.zeros(1 << 19), "epoch": 2}  # 2 MiB, twice the file system


def test_a_checkpoint_that_does_not_fit_is_a_write_error_and_the_previous_one_stays(tmp_path):
    with small_file_system(tmp_path / "fs", 1 << 20) as fs:
        last, best = fs / "run" / "last.pt", fs / "run" / "best.pt"
        save_atomic(SMALL, last)
        with pytest.raises(WriteError) as raised:
            save_atomic(LARGE, last)
        assert str(raised.value) == f"{last}: cannot write: No space left on device (ENOSPC)"
        assert torch.load(last, weights_only=True)["epoch"] == 1 and temporaries(fs) == []
        (fs / "filler").write_bytes(bytes((1 << 20) - 3 * last.stat().st_size))
        with pytest.raises(WriteError, match=f"^{best}: cannot write: No space left on device"):
            copy_atomic(last, best)
        assert not best.exists() and temporaries(fs) == []


def test_a_checkpoint_into_a_read_only_folder_is_a_write_error(tmp_path):
    with small_file_system(tmp_path / "fs", 1 << 20) as fs:
        last = fs / "run" / "last.pt"
        save_atomic(SMALL, last)
        remount(fs, "ro")
        with pytest.raises(WriteError, match=f"^{last}: cannot write: Read-only file system \\(EROFS\\)$"):
            save_atomic(SMALL, last)
        assert torch.load(last, weights_only=True)["epoch"] == 1

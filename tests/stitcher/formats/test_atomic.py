"""The atomic writer: whole files only, no leftovers, one naming, safe when two processes race, and a full or
read-only file system met in one line (WriteError)."""

from __future__ import annotations

import errno
import json
import multiprocessing
import os
import pickle
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from stitcher.formats.atomic import (WriteError, commit, stale_temporaries, temporary_path, write_atomic,
                                     write_bytes_atomic, write_failure)
from stitcher.formats.shards import MANIFEST_NAME, make_manifest, read_manifest, write_manifest
from tests.support import remount, small_file_system, temporaries


def test_temporary_name_carries_host_and_pid_beside_the_target(tmp_path) -> None:
    target = tmp_path / "manifest.json"
    temporary = temporary_path(target)
    assert temporary.parent == tmp_path and temporary.name.startswith(".manifest.json.tmp-")
    assert socket.gethostname().replace(os.sep, "_") in temporary.name and f"-{os.getpid()}-" in temporary.name
    assert temporary.suffix != ".json"
    assert stale_temporaries(target) == []
    temporary.write_text("left by a killed writer")
    (tmp_path / ".other.json.tmp-h-1-2").write_text("another file's temporary")
    assert stale_temporaries(target) == [temporary]


def test_write_replaces_whole_and_creates_parents(tmp_path) -> None:
    target = tmp_path / "a" / "b" / "file.bin"
    write_bytes_atomic(target, b"first")
    write_bytes_atomic(target, b"second, longer")
    assert target.read_bytes() == b"second, longer"
    assert sorted(p.name for p in target.parent.iterdir()) == ["file.bin"]


def test_failed_writer_leaves_the_old_file_and_no_temporary(tmp_path) -> None:
    target = tmp_path / "file.txt"
    target.write_text("old")

    def half_then_fail(temporary: Path) -> None:
        temporary.write_text("half")
        raise RuntimeError("killed")

    with pytest.raises(RuntimeError, match="killed"):
        write_atomic(target, half_then_fail)
    assert target.read_text() == "old" and stale_temporaries(target) == []


def test_commit_runs_alongside_before_the_rename_and_returns_its_result(tmp_path) -> None:
    target = tmp_path / "shard.h5"
    temporary = temporary_path(target)
    temporary.write_bytes(b"frames")

    def checksum() -> bytes:  # what a shard's sha256 does: read the file still under its temporary name
        assert not target.exists()
        return temporary.read_bytes()[::-1]

    assert commit(temporary, target, alongside=checksum) == b"semarf"
    assert target.read_bytes() == b"frames" and not temporary.exists()


def test_commit_renames_nothing_when_alongside_fails(tmp_path) -> None:
    target = tmp_path / "shard.h5"
    temporary = temporary_path(target)
    temporary.write_bytes(b"frames")

    def unreadable() -> None:
        raise OSError("disk error")

    with pytest.raises(OSError, match="disk error"):
        commit(temporary, target, alongside=unreadable)
    assert not target.exists() and temporary.read_bytes() == b"frames"


def _manifest(frames: int) -> dict:
    return make_manifest(
        dataset="nuscenes-360", classes=["drivable_area"],
        panorama={"height": 600, "width": 9600, "codec": "jpeg", "quality": 95, "geometry": "paper",
                  "sphere_radius_m": None},
        bev={"size": [200, 200], "resolution_m": 0.5, "range_m": [-50, 50, -50, 50]},
        splits={"train": {"frames": frames, "scenes": 1,
                          "shards": [{"file": "train/shard-00000.h5", "frames": frames, "sha256": "0" * 64}]}},
        skipped=[], source={"name": "nuscenes", "padding": "x" * 200_000})  # big enough to be written in pieces


def _write_manifest_repeatedly(out: str, times: int, start) -> None:
    start.wait()
    for _ in range(times):
        write_manifest(out, _manifest(frames=7))


def test_two_processes_writing_the_manifest_at_once(tmp_path) -> None:
    """Two --part jobs finishing together both write manifest.json: a reader only ever sees it whole."""
    context = multiprocessing.get_context("spawn")
    start = context.Event()
    writers = [context.Process(target=_write_manifest_repeatedly, args=(str(tmp_path), 60, start))
               for _ in range(2)]
    for writer in writers:
        writer.start()
    start.set()
    expected, reads = _manifest(frames=7), 0
    while any(writer.is_alive() for writer in writers):
        if (tmp_path / MANIFEST_NAME).exists():
            assert read_manifest(tmp_path) == expected
            reads += 1
    for writer in writers:
        writer.join()
        assert writer.exitcode == 0
    assert json.loads((tmp_path / MANIFEST_NAME).read_text()) == expected
    assert stale_temporaries(tmp_path / MANIFEST_NAME) == []
    assert reads > 0


# ---- a full disk and a read-only folder, on a real (tmpfs) file system ------------------------------------


def test_a_full_disk_is_a_write_error_naming_the_file_and_the_old_file_stays(tmp_path) -> None:
    with small_file_system(tmp_path / "fs", 256 << 10) as fs:
        target = fs / "a" / "file.bin"
        write_bytes_atomic(target, b"old")
        with pytest.raises(WriteError) as raised:
            write_bytes_atomic(target, bytes(1 << 20))
        assert str(raised.value) == f"{target}: cannot write: No space left on device (ENOSPC)"
        assert raised.value.errno == errno.ENOSPC and isinstance(raised.value, OSError)
        assert target.read_bytes() == b"old" and temporaries(fs) == []


def test_a_read_only_folder_is_a_write_error_naming_the_file(tmp_path) -> None:
    with small_file_system(tmp_path / "fs", 256 << 10) as fs:
        remount(fs, "ro")
        with pytest.raises(WriteError, match=r"fs/out/manifest.json: cannot write: Read-only file system \(EROFS\)"):
            write_manifest(fs / "out", _manifest(frames=1))


def test_a_write_error_crosses_processes_whole() -> None:
    error = write_failure("/data/out/train/shard-00003.h5", OSError(errno.ENOSPC, "No space left on device"))
    again = pickle.loads(pickle.dumps(error))
    assert type(again) is WriteError and str(again) == str(error) and again.errno == errno.ENOSPC


# The shard writer in a process of its own: HDF5 must never have failed a write, or closing crashes the process.
_FILL_A_SHARD = """
import sys
import numpy as np
from stitcher.formats.atomic import WriteError
from stitcher.formats.shards import ShardWriter
rng = np.random.default_rng(0)
try:
    with ShardWriter(sys.argv[1], dataset="nuscenes-360", split="train", classes=["a", "b"]) as writer:
        for index in range(int(sys.argv[2])):
            writer.append(pano=rng.bytes(700_000), bev=np.zeros((2, 200, 200), np.uint8), frame_id=f"f{index}",
                          scene="s", timestamp=index)
        writer.commit()
except WriteError as error:
    print(error)
"""


@pytest.mark.parametrize("frames, filler, fits", [(1, 4 << 20, False), (12, 0, False), (3, 0, True)],
                         ids=["at-the-first-frame", "mid-shard", "fits"])
def test_the_shard_writer_meets_a_full_disk_cleanly(tmp_path, frames, filler, fits) -> None:
    with small_file_system(tmp_path / "fs", 7 << 20) as fs:  # frames of 0.7 MB and a 4 MB reservation
        (fs / "filler").write_bytes(bytes(filler))
        shard = fs / "train" / "shard-00000.h5"
        done = subprocess.run([sys.executable, "-c", _FILL_A_SHARD, str(shard), str(frames)], capture_output=True,
                              text=True, cwd=Path(__file__).resolve().parents[3])
        assert done.returncode == 0, done.stderr  # no crash at exit
        if fits:
            assert done.stdout == "" and shard.is_file()
        else:
            assert done.stdout.strip() == f"{shard}: cannot write: No space left on device (ENOSPC)"
            assert not shard.exists()
        assert temporaries(fs) == []

"""``onebev-verify`` on a real build and on an imported release: verdicts, problem lines, exit codes."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
from click.testing import CliRunner, Result

from cli.import_ import main as import_main
from cli.verify import main
from stitcher.synth.release import make_release
from tests.support import (assert_fails_naming, build_synthetic_nuscenes, flip_panorama_bytes, private_copy,
                           set_label_value, truncate_file)


@pytest.fixture(scope="module")
def built(tmp_path_factory) -> Path:
    return build_synthetic_nuscenes(tmp_path_factory.mktemp("verify-cli"))


@pytest.fixture
def out(built, tmp_path) -> Path:
    """A private copy of the build that a test may damage."""
    return private_copy(built, tmp_path)


def verify(out: Path, *extra: str) -> Result:
    return CliRunner().invoke(main, [str(out), "--workers", "1", *extra], catch_exceptions=False)


def test_a_clean_build_passes_with_a_verdict_per_split(built) -> None:
    script = Path(sys.executable).parent / "onebev-verify"  # the installed entry point
    done = subprocess.run([str(script), str(built), "--workers", "2"], capture_output=True, text=True)
    assert done.returncode == 0, done.stdout + done.stderr
    lines = done.stdout.splitlines()
    assert lines[:2] == ["mini_train: ok (3 frames, 2 shards)", "mini_val: ok (3 frames, 2 shards)"]
    assert lines[2].startswith(f"nuscenes-360 {built}: OK (sha256, attributes, counts; 6 frames in")
    deep = verify(built, "--deep")
    assert deep.exit_code == 0 and "every panorama decoded, every label read" in deep.output


def test_each_bad_shard_and_frame_on_its_own_line(out) -> None:
    set_label_value(out / "mini_train/shard-00000.h5", frame=1, value=2)
    flip_panorama_bytes(out / "mini_val/shard-00001.h5", frame=0)
    (out / "mini_val/shard-00000.h5").unlink()
    result = verify(out, "--deep", "--workers", "2")
    assert result.exit_code == 1
    lines = result.output.splitlines()
    starts = [i for i, line in enumerate(lines) if not line.startswith(" ")]  # a verdict line per split, then the total
    train, val = starts[:2]
    assert lines[train] == "mini_train: BAD, 2 problems (3 frames, 2 shards)"
    assert lines[train + 1].startswith(f"  {out}/mini_train/shard-00000.h5: sha256 ")
    assert lines[train + 2] == (f"  {out}/mini_train/shard-00000.h5: frame 1: label values must be 0 or 1, "
                                "found 2 in class drivable_area")
    assert lines[val] == "mini_val: BAD, 3 problems (3 frames, 2 shards)"
    assert lines[val + 1] == f"  {out}/mini_val/shard-00000.h5: missing (listed in manifest.json)"
    assert lines[val + 2].startswith(f"  {out}/mini_val/shard-00001.h5: sha256 ")
    assert lines[val + 3].startswith(f"  {out}/mini_val/shard-00001.h5: frame 0: panorama: not a readable image")
    assert lines[-1].startswith(f"nuscenes-360 {out}: 5 problems")
    shallow = verify(out)  # without --deep the damaged shards are named, not their frames
    assert shallow.exit_code == 1 and "frame " not in shallow.output.replace("frames", "")


def test_an_imported_release(tmp_path) -> None:
    root, out = tmp_path / "release", tmp_path / "imported"
    make_release(root, "deepaccident-360", {"train": 3, "val": 2})
    imported = CliRunner().invoke(import_main, ["dataset", "--root", str(root), "--out", str(out), "--workers", "1",
                                                "--shard-size", "2"], catch_exceptions=False)
    assert imported.exit_code == 0, imported.output
    clean = verify(out, "--deep")
    assert clean.exit_code == 0, clean.output
    assert clean.output.splitlines()[:2] == ["train: ok (3 frames, 2 shards)", "val: ok (2 frames, 1 shards)"]
    truncate_file(out / "val/shard-00000.h5")
    broken = verify(out, "--deep")
    assert broken.exit_code == 1
    assert "train: ok" in broken.output and "val: BAD, 2 problems" in broken.output
    assert f"{out}/val/shard-00000.h5: not a readable HDF5 file" in broken.output


def test_a_folder_without_manifest_is_a_one_line_error(tmp_path) -> None:
    result = verify(tmp_path)
    assert_fails_naming(result, str(tmp_path / "manifest.json"))
    assert result.exit_code == 1

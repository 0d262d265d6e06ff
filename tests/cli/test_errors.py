"""Every command refuses a bad flag the same way: one ``Error:`` line naming the flag, exit 2, nothing written."""

from __future__ import annotations

from pathlib import Path

import pytest
from click.testing import CliRunner

from cli import build, compare, eval as evaluate, import_, predict, show, stats, summary, synth, train
from cli.errors import user_error
from stitcher.errors import ConfigError, DataError
from tests.support import write_toy_shards

TOY = "{toy}"  # placeholders filled per test: a shard folder, and a fresh output path under tmp_path
NEW = "{new}"
TRAIN = [train.main, "--data", TOY, "--config", "tiny", "--out", NEW]

CASES = {
    "train model normalization": (*TRAIN, "--normalization", "bgr", "--normalization"),
    "train model drop path": (*TRAIN, "--drop-path-rate", "1", "--drop-path-rate"),
    "train model preset": (*TRAIN, "--model", "onebev-huge", "--model"),
    "train epochs": (*TRAIN, "--epochs", "0", "--epochs"),
    "train unreadable value": (*TRAIN, "--lr", "fast", "--lr"),
    "train split": (*TRAIN, "--val-split", "nope", "--val-split"),
    "train choice": (*TRAIN, "--device", "tpu", "--device"),
    "train unknown flag": (*TRAIN, "--epoch", "1", "--epoch"),
    "eval range": (evaluate.main, "--data", TOY, "--checkpoint", NEW, "--batch-size", "0", "--batch-size"),
    "eval split": (evaluate.main, "--data", TOY, "--checkpoint", NEW, "--split", "nope", "--split"),
    "predict range": (predict.main, "--checkpoint", NEW, "--pano", NEW, "--out", NEW, "--threshold", "2",
                      "--threshold"),
    "predict split": (predict.main, "--checkpoint", NEW, "--data", TOY, "--split", "test", "--index", "0",
                      "--out", NEW, "--split"),
    "stats split": (stats.main, TOY, "--split", "nope", "--plot", NEW, "--split"),
    "stats range": (stats.main, TOY, "--workers", "0", "--workers"),
    "show split": (show.main, TOY, "--split", "../up", "--out", NEW, "--split"),
    "show index": (show.main, TOY, "--split", "mini_val", "--index", "2", "--out", NEW, "--index"),
    "synth size": (synth.main, "nuscenes", "--out", NEW, "--image-size", "3x3", "--image-size"),
    "synth scenes": (synth.main, "nuscenes", "--out", NEW, "--scenes", "11", "--scenes"),
    "synth unknown command": (synth.main, "carla", "--out", NEW, "carla"),
    "build part": (build.main, "nuscenes", "--root", TOY, "--out", NEW, "--part", "2/2", "--part"),
    "build quality": (build.main, "deepaccident", "--root", TOY, "--out", NEW, "--quality", "0", "--quality"),
    "build radius": (build.main, "deepaccident", "--root", TOY, "--out", NEW, "--geometry", "calibrated",
                     "--sphere-radius", "0", "--sphere-radius"),
    "build classes": (build.main, "nuscenes", "--root", TOY, "--out", NEW, "--min-visibility", "2",
                      "--min-visibility"),
    "synth scenarios": (synth.main, "deepaccident", "--out", NEW, "--train", "0", "--val", "0", "--train/--val/--test"),
    "import range": (import_.main, "dataset", "--root", TOY, "--out", NEW, "--workers", "0", "--workers"),
    "compare split": (compare.main, TOY, TOY, "--split", "nope", "--json", NEW, "--split"),
    "summary choice": (summary.main, "onebev-huge", "onebev-huge"),
}


@pytest.fixture(scope="module")
def toy(tmp_path_factory) -> Path:
    return write_toy_shards(tmp_path_factory.mktemp("toy"), {"mini_train": 2, "mini_val": 2})


@pytest.mark.parametrize("case", CASES.values(), ids=CASES.keys())
def test_bad_flag_is_one_line_naming_it_with_exit_2(case, toy, tmp_path):
    command, *args, flag = case
    new = tmp_path / "new"
    result = CliRunner().invoke(command, [a.format(toy=toy, new=new) for a in args])
    assert result.exit_code == 2, result.output
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("Error: ") and flag in lines[0], result.output
    assert list(tmp_path.iterdir()) == []  # nothing written


def test_help_and_a_bare_group_still_show_the_usage():
    assert CliRunner().invoke(train.main, ["--help"]).exit_code == 0
    bare = CliRunner().invoke(build.main, [])
    assert "Usage:" in bare.output and "nuscenes" in bare.output


def test_a_missing_input_folder_is_a_bad_input_naming_it_with_exit_1(tmp_path):
    missing = tmp_path / "missing"
    result = CliRunner().invoke(build.main, ["deepaccident", "--root", str(missing), "--out", str(tmp_path / "out")])
    assert result.exit_code == 1 and result.output.strip() == f"Error: {missing}: not a directory"
    assert list(tmp_path.iterdir()) == []


def test_a_refused_field_is_shown_under_its_flag():
    refused = user_error(ConfigError("sphere_radius", 0, "must be positive"))
    assert refused.exit_code == 2 and refused.format_message() == "--sphere-radius 0: must be positive"
    renamed = user_error(ConfigError("class_set", "objects", "choose from map"), {"class_set": "--classes"})
    assert renamed.exit_code == 2 and renamed.format_message() == "--classes objects: choose from map"
    bad_input = user_error(DataError("/data/root: not a directory"))
    assert bad_input.exit_code == 1 and bad_input.format_message() == "/data/root: not a directory"
    assert str(ConfigError("sphere_radius", 0, "why")) == "sphere_radius 0: why"

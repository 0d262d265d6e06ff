"""Training end to end on toy shards (CPU, ``tiny`` at 32x512): loss, logs, checkpoints, exact resume,
NaN stop, torchrun with two gloo processes, and the eval / predict commands on the trained run; a full disk,
a read-only folder and damaged shards met by training and evaluation, on real file systems and real files."""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import json
import math
import re
import shutil
import subprocess
import sys
import time
import warnings
from pathlib import Path

import click
import cv2
import numpy as np
import pytest
import torch
from click.testing import CliRunner

from cli.eval import main as eval_main
from cli.predict import main as predict_main
from cli.summary import main as summary_main
from cli.train import draw_learning_curve, main as train_main
from onebev_model import OneBEV, list_presets
from onebev_model.checkpointing import checkpoint_config
from onebev_model.model_config import preset_config
from onebev_model.training import TrainingDiverged, WarmupCosine, open_tensorboard, train
from onebev_model.training_config import PRESETS, TrainConfig, parse_value, resolve
from stitcher.errors import OneBevError
from stitcher.reports.preview import prediction_figure_size_px
from tests.support import (assert_fails_naming, flip_panorama_bytes, remount, small_file_system, temporaries,
                           truncate_file, write_toy_shards, write_v01_checkpoint)

# Two optimiser steps per epoch on four frames; a high drop-path rate makes the losses depend on the RNG state.
TOY_OPTIONS = {"input_size": "32x512", "epochs": "3", "num_workers": "0", "warmup_epochs": "0",
               "cosine_epochs": "6", "drop_path_rate": "0.5", "eval_every": "1"}


def losses(run: Path) -> list[float]:
    with (run / "train_log.csv").open() as handle:
        return [float(row["loss"]) for row in csv.DictReader(handle)]


def checkpoint(run: Path, name: str = "last.pt") -> dict:
    return torch.load(run / name, map_location="cpu", weights_only=True)


@pytest.fixture(scope="module")
def toy(tmp_path_factory) -> Path:
    return write_toy_shards(tmp_path_factory.mktemp("toy"), {"mini_train": 4, "mini_val": 2})


@pytest.fixture(scope="module")
def trained(toy, tmp_path_factory) -> Path:
    """Three epochs of two optimiser steps, evaluated after each."""
    run = tmp_path_factory.mktemp("run")
    train(toy, run, resolve("tiny", TOY_OPTIONS), device="cpu")
    return run


def test_schedule_warms_up_linearly_then_follows_a_cosine():
    schedule = WarmupCosine(warmup_steps=10, cosine_steps=20, factor=0.1)
    assert schedule(0) == pytest.approx(0.1)
    assert schedule(5) == pytest.approx(0.55)
    assert schedule(10) == pytest.approx(1.0)
    assert schedule(20) == pytest.approx(0.5)
    assert schedule(30) == pytest.approx(0.0, abs=1e-12) and schedule(40) == pytest.approx(0.0, abs=1e-12)
    values = [schedule(s) for s in range(10, 31)]
    assert all(a >= b for a, b in zip(values, values[1:]))


def test_presets_follow_the_released_schedules():
    nuscenes, deep = PRESETS["nuscenes-360"], PRESETS["deepaccident-360"]
    assert (nuscenes.lr, nuscenes.warmup_epochs, nuscenes.cosine_epochs, nuscenes.epochs) == (5e-4, 22, 28, 50)
    assert (deep.lr, deep.warmup_epochs, deep.cosine_epochs, deep.epochs) == (8e-4, 2, 48, 50)
    for cfg in (nuscenes, deep):
        assert cfg.model.input_size == (180, 3200) and cfg.batch_size == 2 and cfg.grad_clip == 35
        assert cfg.global_batch == 8 and cfg.amp == "bf16"
        assert cfg.warmup_factor == 0.1 and cfg.weight_decay == 0.01 and cfg.betas == (0.9, 0.999)


def test_overrides_are_parsed_and_checked():
    cfg = resolve("nuscenes-360", {"input_size": "90x1600", "betas": "0.8,0.9", "mirror_augment": "yes",
                                   "lr": "1e-4"})
    assert (cfg.model.input_size, cfg.betas, cfg.mirror_augment, cfg.lr) == ((90, 1600), (0.8, 0.9), True, 1e-4)
    assert TrainConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
    with pytest.raises(OneBevError, match="^input_size big: cannot read as tuple"):
        parse_value("input_size", "big")
    with pytest.raises(OneBevError, match="amp"):
        resolve("tiny", {"amp": "fp8"})
    with pytest.raises(OneBevError, match="nuscenes-360, deepaccident-360, tiny"):
        resolve("imagenet")


def test_short_training_lowers_the_loss(trained):
    values = losses(trained)
    assert len(values) == 6 and all(math.isfinite(v) for v in values)
    assert sum(values[-2:]) < sum(values[:2])  # last epoch against the first


def test_run_folder_has_config_metrics_and_checkpoints(trained):
    config = json.loads((trained / "config.json").read_text())
    assert TrainConfig.from_dict(config["train"]) == resolve("tiny", TOY_OPTIONS)
    assert config["train"]["model"]["input_size"] == [32, 512] and config["steps_per_epoch"] == 2
    assert checkpoint_config(checkpoint(trained)) == resolve("tiny", TOY_OPTIONS)
    records = [json.loads(line) for line in (trained / "metrics.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in records] == [1, 2, 3] and [r["step"] for r in records] == [2, 4, 6]
    assert all(r["frames"] == 2 and set(r["iou@max"]) == set(config["classes"]) for r in records)
    last, best = checkpoint(trained), checkpoint(trained, "best.pt")
    assert (last["epoch"], last["step"]) == (3, 6)
    assert best["best_miou"] == max(r["miou@max"] for r in records)
    assert records[best["epoch"] - 1]["miou@max"] == best["best_miou"]
    assert last["label_prior"].shape == (6, 200, 200)


def test_resume_continues_with_the_same_losses_and_weights(toy, trained, tmp_path):
    # The schedule depends on warm-up and cosine lengths, not on --epochs: stopping after 2 epochs
    # and resuming to 3 must replay the uninterrupted run.
    train(toy, tmp_path, resolve("tiny", {**TOY_OPTIONS, "epochs": "2"}), device="cpu")
    assert checkpoint(tmp_path)["epoch"] == 2
    result = CliRunner().invoke(train_main, ["--data", str(toy), "--out", str(tmp_path), "--resume",
                                             "--epochs", "3", "--device", "cpu"])
    assert result.exit_code == 0, result.output
    assert losses(tmp_path) == pytest.approx(losses(trained), abs=1e-6)
    resumed, straight = checkpoint(tmp_path)["model"], checkpoint(trained)["model"]
    assert all(torch.allclose(resumed[k].float(), straight[k].float(), atol=1e-6) for k in straight)


def test_nan_loss_stops_and_leaves_the_last_checkpoint(toy, trained, tmp_path, monkeypatch):
    run = tmp_path / "run"
    shutil.copytree(trained, run)
    before = (run / "last.pt").read_bytes()
    monkeypatch.setattr(OneBEV, "loss", lambda self, logits, targets: logits.sum() * float("nan"))
    cfg = resolve("tiny", {**TOY_OPTIONS, "epochs": "4"})
    with pytest.raises(TrainingDiverged, match=r"nan at epoch 4, step 7.*last\.pt \(after epoch 3\) is intact"):
        train(toy, run, cfg, device="cpu", resume=True)
    assert (run / "last.pt").read_bytes() == before


def test_train_command_errors_are_one_line(toy, tmp_path):
    runner = CliRunner()
    unknown = runner.invoke(train_main, ["--data", str(toy), "--config", "big", "--out", str(tmp_path)])
    assert unknown.exit_code != 0 and "choose one of nuscenes-360, deepaccident-360, tiny" in unknown.output
    nothing = runner.invoke(train_main, ["--data", str(toy), "--out", str(tmp_path / "none"), "--resume"])
    assert nothing.exit_code == 1 and f"{tmp_path / 'none' / 'last.pt'}: no checkpoint there" in nothing.output
    (tmp_path / "config.json").write_text(json.dumps({"train": resolve("tiny").to_dict()}))
    no_checkpoint = runner.invoke(train_main, ["--data", str(toy), "--out", str(tmp_path), "--resume"])
    assert no_checkpoint.exit_code != 0 and "last.pt: no checkpoint there" in no_checkpoint.output
    bad_data = runner.invoke(train_main, ["--data", str(tmp_path), "--config", "tiny", "--out", str(tmp_path)])
    assert bad_data.exit_code != 0 and "manifest.json" in bad_data.output
    assert all(len(r.output.strip().splitlines()) == 1 for r in (unknown, nothing, no_checkpoint, bad_data))


SPLITS = {"train_split": "mini_train", "val_split": "mini_val"}
SPLIT_FLAGS = ["--train-split", "mini_train", "--val-split", "mini_val"]
PAPER_RUN = dataclasses.replace(PRESETS["nuscenes-360"], **SPLITS)
SCRATCH_RUN = dataclasses.replace(PAPER_RUN, pretrained_backbone=False)


@pytest.mark.parametrize(("flags", "saved", "expected", "pretrained"), [
    (["--config", "tiny"], None, PRESETS["tiny"], None),
    (["--config", "tiny", "--pretrained", "w.pth"], None,
     dataclasses.replace(PRESETS["tiny"], pretrained_backbone=True), "w.pth"),
    (["--config", "nuscenes-360", "--pretrained", "w.pth", *SPLIT_FLAGS], None, PAPER_RUN, "w.pth"),
    (["--config", "nuscenes-360", "--from-scratch", "--lr", "1e-4", "--model-preset", "onebev-tiny", "--input-size",
      "32x512", *SPLIT_FLAGS], None,
     dataclasses.replace(SCRATCH_RUN, lr=1e-4, model_preset="onebev-tiny",
                         model=preset_config("onebev-tiny", input_size=(32, 512), reference_points="learned",
                                             drop_path_rate=0.1)), None),  # the run's model options stay
    (["--config", "deepaccident-360", "--from-scratch", "--normalization", "reference", "--betas", "0.8,0.9",
      "--mirror-augment", "yes", "--global-batch", "4", "--keep-best", "false", *SPLIT_FLAGS], None,
     dataclasses.replace(PRESETS["deepaccident-360"], **SPLITS, pretrained_backbone=False, betas=(0.8, 0.9),
                         mirror_augment=True, global_batch=4, keep_best=False,
                         model=preset_config("onebev-deepaccident", normalization="reference")), None),
    # A resumed run keeps its saved configuration and how it started: --config and the backbone flags do nothing.
    (["--resume", "--epochs", "60", "--from-scratch"], PAPER_RUN, dataclasses.replace(PAPER_RUN, epochs=60), None),
    (["--resume", "--config", "tiny", "--pretrained", "w.pth"], SCRATCH_RUN, SCRATCH_RUN, "w.pth"),
    (["--resume", "--model-preset", "onebev-deepaccident"], PAPER_RUN,
     dataclasses.replace(PAPER_RUN, model_preset="onebev-deepaccident", model=preset_config("onebev-deepaccident")),
     None),
])
def test_flags_give_the_run_config_they_always_gave(toy, tmp_path, monkeypatch, flags, saved, expected, pretrained):
    """The TrainConfig (so config.json and the checkpoints, byte for byte) of a command line, training stubbed."""
    runs = []
    monkeypatch.setattr("cli.train.train", lambda data, run_dir, cfg, **options: runs.append((cfg, options)) or {})
    monkeypatch.setattr("cli.train.saved_config", lambda run_dir: saved)
    monkeypatch.chdir(tmp_path)
    result = CliRunner().invoke(train_main, ["--data", str(toy), "--out", "run", *flags])
    assert result.exit_code == 0, result.output
    [(cfg, options)] = runs
    assert json.dumps(cfg.to_dict()) == json.dumps(expected.to_dict()) and cfg == expected
    assert options["resume"] == ("--resume" in flags) and options["pretrained"] == (pretrained and Path(pretrained))


@pytest.mark.parametrize(("flags", "message"), [
    (["--config", "big"], "--config big: unknown preset; choose one of nuscenes-360, deepaccident-360, tiny"),
    (["--config", "tiny", "--epochs", "0", "--lr", "0"], "--epochs 0: must be >= 1"),
    (["--config", "tiny", "--input-size", "64x1022", "--shift-augment", "true"],
     "--shift-augment true: needs an input width divisible by 4, got 1022"),
    (["--config", "tiny", "--input-size", "big"], "--input-size big: cannot read as tuple[int, int]"),
    (["--config", "tiny", "--model-preset", "onebev-huge"],
     "--model-preset onebev-huge: unknown model preset; choose one of " + ", ".join(list_presets())),
    (["--config", "tiny", "--model", "onebev-tiny"],  # the 0.1 flag: gone, click points at its new name
     "No such option '--model'. (Did you mean one of: '--help', '--model-preset'?)"),
])
def test_a_refused_flag_is_named_alone(toy, tmp_path, flags, message):
    result = CliRunner().invoke(train_main, ["--data", str(toy), "--out", str(tmp_path / "run"), *flags])
    assert (result.exit_code, result.output) == (2, f"Error: {message}\n") and not (tmp_path / "run").exists()


def test_summary_command_prints_the_table():
    result = CliRunner().invoke(summary_main, ["onebev-deepaccident"])
    assert result.exit_code == 0, result.output
    assert "view_transform" in result.output and result.output.rstrip().endswith("31,030,225")


def test_paper_presets_refuse_to_start_without_a_backbone_choice(toy, tmp_path):
    runner = CliRunner()
    run = tmp_path / "run"
    splits = ["--train-split", "mini_train", "--val-split", "mini_val"]
    silent = runner.invoke(train_main, ["--data", str(toy), "--config", "nuscenes-360", "--out", str(run), *splits])
    assert silent.exit_code == 2 and len(silent.output.strip().splitlines()) == 1
    assert "--pretrained FILE" in silent.output and "--from-scratch" in silent.output
    assert not run.exists()
    both = runner.invoke(train_main, ["--data", str(toy), "--config", "deepaccident-360", "--out", str(run),
                                      "--pretrained", str(tmp_path / "w.pth"), "--from-scratch", *splits])
    assert both.exit_code == 2 and "--from-scratch: excludes --pretrained" in both.output and not run.exists()
    assert len(both.output.strip().splitlines()) == 1


def test_from_scratch_paper_run_accumulates_to_the_global_batch_and_says_so(toy, tmp_path):
    """The paper preset (global batch 8, 2 per process) on one process: 4 micro-steps per optimiser step."""
    options = ["--model-preset", "onebev-tiny", "--input-size", "32x512", "--epochs", "1", "--eval-every", "0",
               "--num-workers", "0", "--train-split", "mini_train"]
    result = CliRunner().invoke(train_main, ["--data", str(toy), "--config", "nuscenes-360", "--out", str(tmp_path),
                                             "--from-scratch", "--device", "cpu", *options])
    assert result.exit_code == 0, result.output
    assert "global batch 8 = 2 per process x 1 process(es) x 4 accumulation step(s)" in result.output
    record = json.loads((tmp_path / "config.json").read_text())
    assert (record["global_batch"], record["accum_steps"], record["steps_per_epoch"]) == (8, 4, 1)
    assert record["train"]["pretrained_backbone"] is False and record["train"]["global_batch"] == 8
    assert len(losses(tmp_path)) == 1  # 4 frames = 2 micro-steps: one (short) optimiser step


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the error given when no GPU is present")
def test_asking_for_a_missing_gpu_is_an_error(toy, tmp_path):
    result = CliRunner().invoke(train_main, ["--data", str(toy), "--config", "tiny", "--out", str(tmp_path),
                                             "--device", "cuda"])
    assert result.exit_code != 0 and "--device cuda" in result.output


def test_eval_command_reproduces_the_training_evaluation(toy, trained, tmp_path):
    report = tmp_path / "scores.json"
    result = CliRunner().invoke(eval_main, ["--data", str(toy), "--checkpoint", str(trained / "last.pt"),
                                            "--split", "mini_val", "--baseline", "--json", str(report),
                                            "--device", "cpu"])
    assert result.exit_code == 0, result.output
    scores = json.loads(report.read_text())
    logged = json.loads((trained / "metrics.jsonl").read_text().splitlines()[-1])
    assert scores["miou@max"] == pytest.approx(logged["miou@max"], abs=1e-9)
    assert scores["iou@0.5"] == pytest.approx(logged["iou@0.5"], abs=1e-9)
    assert scores["prior"]["miou@max"] == pytest.approx(logged["prior_miou@max"])
    assert scores["frames"] == 2
    assert "prior IoU@max" in result.output and "divider" in result.output


def test_a_v01_checkpoint_still_evaluates_and_predicts(toy, trained, tmp_path):
    """0.1 kept the network config apart (``model_config``, ``model_name``) and the model fields among the training ones."""
    old = write_v01_checkpoint(checkpoint(trained), tmp_path / "v01.pt")
    assert checkpoint_config(checkpoint(tmp_path, "v01.pt")) == checkpoint_config(checkpoint(trained))
    runs = {name: CliRunner().invoke(eval_main, ["--data", str(toy), "--checkpoint", str(path), "--split", "mini_val",
                                                 "--json", str(tmp_path / f"{name}.json"), "--device", "cpu"])
            for name, path in (("old", old), ("new", trained / "last.pt"))}
    assert all(run.exit_code == 0 for run in runs.values()), runs["old"].output
    scores = {name: json.loads((tmp_path / f"{name}.json").read_text()) for name in runs}
    assert scores["old"]["iou@max"] == scores["new"]["iou@max"]
    picture = tmp_path / "bev.png"
    drawn = CliRunner().invoke(predict_main, ["--checkpoint", str(old), "--data", str(toy), "--split", "mini_val",
                                              "--index", "0", "--out", str(picture), "--device", "cpu"])
    assert drawn.exit_code == 0 and picture.exists(), drawn.output


def test_predict_command_draws_prediction_and_truth(toy, trained, tmp_path):
    picture = tmp_path / "bev.png"
    result = CliRunner().invoke(predict_main, ["--checkpoint", str(trained / "best.pt"), "--data", str(toy),
                                               "--split", "mini_val", "--index", "1", "--out", str(picture),
                                               "--device", "cpu"])
    assert result.exit_code == 0, result.output
    height, width = cv2.imread(str(picture)).shape[:2]
    assert (width, height) == prediction_figure_size_px(with_pano=True, with_gt=True)
    outside = CliRunner().invoke(predict_main, ["--checkpoint", str(trained / "best.pt"), "--data", str(toy),
                                                "--split", "mini_val", "--index", "2", "--out", str(picture)])
    assert outside.exit_code != 0 and "--index" in outside.output


def test_predict_command_takes_an_equirectangular_photo(trained, tmp_path):
    photo, picture = tmp_path / "photo.jpg", tmp_path / "bev.png"
    cv2.imwrite(str(photo), np.random.default_rng(0).integers(0, 256, (300, 601, 3), dtype=np.uint8))
    args = ["--checkpoint", str(trained / "best.pt"), "--out", str(picture), "--device", "cpu"]
    result = CliRunner().invoke(predict_main, [*args, "--equirect", str(photo), "--yaw", "-30"])
    assert result.exit_code == 0, result.output
    height, width = cv2.imread(str(picture)).shape[:2]
    assert (width, height) == prediction_figure_size_px(with_pano=True, with_gt=False)
    cv2.imwrite(str(photo), np.zeros((300, 450, 3), np.uint8))
    picture.unlink()
    wrong = CliRunner().invoke(predict_main, [*args, "--equirect", str(photo)])
    message = wrong.output.strip()
    assert wrong.exit_code == 1 and "\n" not in message and str(photo) in message and "2:1" in message
    assert not picture.exists()


def test_torchrun_two_processes_train_and_write_one_checkpoint(toy, tmp_path):
    run = tmp_path / "run"
    command = [sys.executable, "-m", "torch.distributed.run", "--nproc-per-node", "2",
               str(Path(sys.executable).with_name("onebev-train")), "--data", str(toy), "--config", "tiny",
               "--out", str(run), "--device", "cpu", "--input-size", "32x512", "--epochs", "1",
               "--num-workers", "0"]
    done = subprocess.run(command, capture_output=True, text=True, timeout=240)
    assert done.returncode == 0, done.stderr[-3000:]
    assert done.stdout.count("epoch 1: mean loss") == 1  # rank 0 alone reports
    saved = checkpoint(run)
    assert (saved["epoch"], saved["step"]) == (1, 1) and len(saved["rng"]) == 2
    assert json.loads((run / "metrics.jsonl").read_text())["frames"] == 2
    assert sorted(p.name for p in run.glob("*.pt")) == ["best.pt", "last.pt"]


# ---- a full disk, a read-only folder and damaged shards, for real (a small tmpfs; bytes changed in the files)


def toy_flags(**changed: str) -> list[str]:
    """TOY_OPTIONS (with ``changed``) as command-line flags."""
    return [text for name, value in {**TOY_OPTIONS, **changed}.items()
            for text in (f"--{name.replace('_', '-')}", value)]


def test_a_full_disk_stops_training_in_one_line_and_resume_finishes_the_run(toy, trained, tmp_path):
    """The disk holds one checkpoint and a half: epoch 1's fits, epoch 2's temporary file fills the disk."""
    size = (trained / "last.pt").stat().st_size
    with small_file_system(tmp_path / "fs", size * 3 // 2) as fs:
        run = fs / "run"
        command = ["--data", str(toy), "--config", "tiny", "--out", str(run), "--device", "cpu",
                   *toy_flags(epochs="2", keep_best="false")]
        full = CliRunner().invoke(train_main, command)
        assert_fails_naming(full, f"{run}/last.pt: cannot write: No space left on device (ENOSPC)")
        assert "Traceback" not in full.output and temporaries(fs) == []
        assert checkpoint(run)["epoch"] == 1  # the last good checkpoint, whole
        remount(fs, "size=64m")  # space freed
        resumed = CliRunner().invoke(train_main, ["--data", str(toy), "--out", str(run), "--resume", "--device", "cpu"])
        assert resumed.exit_code == 0, resumed.output
        assert checkpoint(run)["epoch"] == 2 and (run / "learning.png").is_file()
        assert losses(run) == pytest.approx(losses(trained)[:4], abs=1e-6)  # as if never interrupted


def test_a_read_only_run_folder_stops_training_in_one_line(toy, trained, tmp_path):
    with small_file_system(tmp_path / "fs", 64 << 20) as fs:
        run = fs / "run"
        shutil.copytree(trained, run)
        remount(fs, "ro")
        fresh = CliRunner().invoke(train_main, ["--data", str(toy), "--config", "tiny", "--out", str(fs / "new"),
                                                "--device", "cpu", *toy_flags()])
        assert_fails_naming(fresh, f"{fs}/new: cannot write: Read-only file system (EROFS)")
        resumed = CliRunner().invoke(train_main, ["--data", str(toy), "--out", str(run), "--resume", "--epochs", "4",
                                                  "--device", "cpu"])
        assert_fails_naming(resumed, f"{run}/config.json: cannot write: Read-only file system (EROFS)")
        assert "Traceback" not in fresh.output + resumed.output
        assert (run / "last.pt").read_bytes() == (trained / "last.pt").read_bytes()


@pytest.mark.parametrize("fault", ["full", "read-only"])
def test_eval_json_that_cannot_be_written_is_one_line(toy, trained, tmp_path, fault):
    with small_file_system(tmp_path / "fs", 64 << 10) as fs:
        if fault == "full":
            with contextlib.suppress(OSError):
                (fs / "filler").write_bytes(bytes(128 << 10))
        else:
            remount(fs, "ro")
        report = fs / "scores.json"
        result = CliRunner().invoke(eval_main, ["--data", str(toy), "--checkpoint", str(trained / "last.pt"),
                                                "--split", "mini_val", "--json", str(report), "--device", "cpu"])
        cause = "No space left on device (ENOSPC)" if fault == "full" else "Read-only file system (EROFS)"
        assert_fails_naming(result, f"{report}: cannot write: {cause}")
        assert "Traceback" not in result.output and not report.exists() and temporaries(fs) == []


DAMAGE = {"flipped": lambda shard: flip_panorama_bytes(shard, frame=1), "truncated": truncate_file}


def damaged_copy(toy: Path, where: Path, split: str, damage: str) -> Path:
    """A copy of the toy shards whose only shard of ``split`` is damaged: frame 1's panorama header inverted
    (it no longer decodes), or the file cut in half (it no longer opens)."""
    shutil.copytree(toy, where)
    DAMAGE[damage](where / split / "shard-00000.h5")
    return where


def assert_names_the_broken_frame(result, data: Path, split: str, damage: str) -> None:
    """One error line naming the shard, the frame, the split and onebev-verify; no traceback."""
    frame = r"frame 1 \(split {split}, frame 1 of" if damage == "flipped" else r"frame \d \(split {split}, frame \d of"
    cause = "panorama: not a readable image" if damage == "flipped" else "not a readable HDF5 file"
    assert_fails_naming(result, f"{data}/{split}/shard-00000.h5: frame ")
    line = next(line for line in result.output.splitlines() if line.startswith("Error:"))
    assert re.search(frame.format(split=split) + r" \d+\): " + cause, line), line
    assert line.endswith(f"; run onebev-verify {data} to check the whole benchmark")
    assert "Traceback" not in result.output and "DataLoader" not in result.output


@pytest.mark.parametrize("workers", [0, 2])
@pytest.mark.parametrize("damage", ["flipped", "truncated"])
def test_a_damaged_training_shard_is_named_and_the_last_checkpoint_stays(toy, trained, tmp_path, damage, workers):
    data, run = damaged_copy(toy, tmp_path / "data", "mini_train", damage), tmp_path / "run"
    shutil.copytree(trained, run)
    kept = {name: (run / name).read_bytes() for name in ("last.pt", "best.pt")}
    result = CliRunner().invoke(train_main, ["--data", str(data), "--out", str(run), "--resume", "--epochs", "4",
                                             "--num-workers", str(workers), "--device", "cpu"])
    assert_names_the_broken_frame(result, data, "mini_train", damage)
    assert {name: (run / name).read_bytes() for name in kept} == kept and temporaries(run) == []


@pytest.mark.parametrize("workers", [0, 2])
@pytest.mark.parametrize("damage", ["flipped", "truncated"])
def test_a_damaged_shard_met_by_eval_is_named(toy, trained, tmp_path, damage, workers):
    data, report = damaged_copy(toy, tmp_path / "data", "mini_val", damage), tmp_path / "scores.json"
    result = CliRunner().invoke(eval_main, ["--data", str(data), "--checkpoint", str(trained / "last.pt"),
                                            "--split", "mini_val", "--num-workers", str(workers), "--json",
                                            str(report), "--device", "cpu"])
    assert_names_the_broken_frame(result, data, "mini_val", damage)
    assert not report.exists()


@pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning")  # TensorBoard's writer thread
def test_tensorboard_on_a_disk_that_fills_up_warns_once_and_stops(tmp_path):
    pytest.importorskip("tensorboard")
    with small_file_system(tmp_path / "fs", 64 << 10) as fs:
        log = open_tensorboard(fs)
        with contextlib.suppress(OSError):
            (fs / "filler").write_bytes(bytes(1 << 20))
        deadline = time.monotonic() + 30
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            step = 0
            while not caught and time.monotonic() < deadline:  # its thread appends each record: a page, then full
                step += 1
                log.add_scalar("train/loss", 1.0, step)
                time.sleep(0.002)
            log.add_scalar("train/loss", 1.0, step + 1)
            log.close()
        off = "TensorBoard logging is off: OSError: [Errno 28] No space left on device"
        assert [str(w.message) for w in caught] == [off]


def test_a_learning_curve_that_does_not_fit_is_one_line(trained, tmp_path):
    with small_file_system(tmp_path / "fs", 1 << 20) as fs:
        run = fs / "run"
        shutil.copytree(trained, run, ignore=shutil.ignore_patterns("*.pt", "tensorboard"))
        with contextlib.suppress(OSError):
            (fs / "filler").write_bytes(bytes(2 << 20))
        with pytest.raises(click.ClickException) as raised:
            draw_learning_curve(run)
        assert raised.value.message == f"{run}/learning.png: cannot write the picture (No space left on device)"
        assert not (run / "learning.png").exists() and temporaries(fs) == []

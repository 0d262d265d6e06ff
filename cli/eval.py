"""``onebev-eval``: the paper's per-class IoU table for a checkpoint on one split of a shard folder."""

from __future__ import annotations

import json
import os
from pathlib import Path

import click

from cli.errors import OneLineCommand, check_split, user_error
from cli.train import BarReporter
from onebev_model.checkpointing import checkpoint_config, load_checkpoint, rebuild_model
from onebev_model.data import ShardDataset
from onebev_model.metrics import format_table
from onebev_model.training import autocast_context, evaluate, pick_device
from stitcher.errors import OneBevError


def _write_json(path: Path, report: dict) -> None:
    temporary = path.with_name(f".{path.name}.tmp")
    temporary.write_text(json.dumps(report, indent=2) + "\n")
    os.replace(temporary, path)


@click.command(cls=OneLineCommand)
@click.option("--data", type=click.Path(path_type=Path, file_okay=False), required=True,
              help="shard folder written by onebev-build")
@click.option("--checkpoint", type=click.Path(path_type=Path, dir_okay=False), required=True,
              help="RUN/best.pt or RUN/last.pt written by onebev-train")
@click.option("--split", default="val", show_default=True)
@click.option("--json", "json_path", type=click.Path(path_type=Path, dir_okay=False), default=None,
              help="also write the scores as JSON")
@click.option("--baseline", is_flag=True,
              help="also score the prior baseline: each class's mean training mask, whatever the image")
@click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default="auto", show_default=True)
@click.option("--batch-size", type=click.IntRange(min=1), default=None, help="default: the training config's")
@click.option("--num-workers", type=click.IntRange(min=0), default=None, help="default: the training config's")
def main(data: Path, checkpoint: Path, split: str, json_path: Path | None, baseline: bool, device: str,
         batch_size: int | None, num_workers: int | None) -> None:
    """Score CHECKPOINT on a split: dataset-level IoU per class at thresholds 0.35..0.65.

    IoU@max takes each class's best threshold (the paper's number), IoU@0.5 a fixed one.
    """
    try:
        check_split(data, split)
        saved = load_checkpoint(checkpoint)
        cfg = checkpoint_config(saved)
        dataset = ShardDataset.from_manifest(data, split, cfg.model.input_size)
        if list(dataset.classes) != list(saved["classes"]):
            raise OneBevError(f"--data: {data} has classes {list(dataset.classes)} but {checkpoint} was trained "
                              f"on {list(saved['classes'])}")
        if baseline and "label_prior" not in saved:
            raise OneBevError(f"--baseline: {checkpoint} holds no label prior (it comes from a training run, "
                              "an imported checkpoint has none)")
        torch_device = pick_device(device)
        model = rebuild_model(saved).to(torch_device)
        scores, prior = evaluate(model, dataset, batch_size=batch_size or cfg.eval_batch_size,
                                 num_workers=cfg.num_workers if num_workers is None else num_workers,
                                 device=torch_device, autocast=autocast_context(cfg, torch_device),
                                 prior=saved["label_prior"] if baseline else None, reporter=BarReporter())
    except OneBevError as error:
        raise user_error(error) from None
    classes = list(dataset.classes)
    report = scores.summary(classes)
    rows = {"OneBEV IoU@max": (report["iou@max"], report["miou@max"]),
            "OneBEV IoU@0.5": (report["iou@0.5"], report["miou@0.5"])}
    extra = {"checkpoint": str(checkpoint), "split": split}
    if prior is not None:
        extra["prior"] = prior.summary(classes)
        rows["prior IoU@max"] = (extra["prior"]["iou@max"], extra["prior"]["miou@max"])
    click.echo(f"{checkpoint} on {data} / {split}: {report['frames']} frames")
    click.echo(format_table(classes, rows))
    if prior is not None:
        click.echo(f"mIoU@max: OneBEV {100 * report['miou@max']:.1f} vs prior baseline "
                   f"{100 * extra['prior']['miou@max']:.1f}")
    if json_path is not None:
        _write_json(json_path, {**report, **extra})

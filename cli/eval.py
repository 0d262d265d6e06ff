"""``onebev-eval``: the paper's per-class IoU table for a checkpoint on one split of a shard folder."""

from __future__ import annotations

from pathlib import Path

import click

from cli.errors import OneLineCommand, check_split, user_error
from cli.progress import ProgressBar
from cli.version import version_option
from onebev_model.inference import evaluate_split, load_trained
from onebev_model.training import pick_device
from stitcher.errors import OneBevError


@click.command(cls=OneLineCommand)
@version_option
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
        trained = load_trained(checkpoint, pick_device(device))
        report = evaluate_split(trained, data, split, baseline=baseline, batch_size=batch_size,
                                num_workers=num_workers, reporter=ProgressBar())
    except OneBevError as error:
        raise user_error(error) from None
    click.echo(f"{checkpoint} on {data} / {split}: {report.scores['frames']} frames")
    click.echo(report.table())
    if report.prior is not None:
        click.echo(f"mIoU@max: OneBEV {100 * report.scores['miou@max']:.1f} vs prior baseline "
                   f"{100 * report.prior['miou@max']:.1f}")
    if json_path is not None:
        try:
            report.write_json(json_path)
        except OneBevError as error:  # a full disk or a read-only folder: the scores above are still shown
            raise user_error(error) from None

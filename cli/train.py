"""``onebev-train``: train OneBEV on a shard folder, alone or under ``torchrun``."""

from __future__ import annotations

import json
from pathlib import Path

import click

from cli.errors import BadFlag, OneLineCommand, check_split, user_error
from cli.progress import ProgressBar
from cli.version import version_option
from onebev_model.training import saved_config, train
from onebev_model.training_config import PRESETS, TrainConfig, apply_overrides, field_help, resolve
from stitcher.errors import OneBevError
from stitcher.reports.preview import learning_chart

_FLAGS = {"preset": "--config", "pretrained": "--pretrained FILE or --from-scratch"}
"""The configuration fields whose flag is not the field's name with dashes."""


def _override_options(command):
    """One ``--field-name TEXT`` flag per override (training field, model preset, flagged model field);
    unset flags keep the preset's value."""
    for name, text in reversed(field_help().items()):
        command = click.option(f"--{name.replace('_', '-')}", name, default=None, metavar="VALUE",
                               help=text)(command)
    return command


def _backbone_override(pretrained: Path | None, from_scratch: bool) -> dict[str, str]:
    """The ``pretrained_backbone`` override ``--pretrained FILE`` (true) or ``--from-scratch`` (false) gives;
    none without either, and both are refused."""
    if pretrained and from_scratch:
        raise BadFlag("--from-scratch: excludes --pretrained (a backbone is either loaded or random)")
    return {"pretrained_backbone": str(not from_scratch)} if pretrained or from_scratch else {}


def _run_config(preset: str | None, run_dir: Path, resume: bool, overrides: dict[str, str],
                backbone: dict[str, str]) -> TrainConfig:
    """The run's configuration: the preset's with the overrides and the backbone choice, or with ``--resume``
    the saved run's with the overrides (how a run started is history: its weights come from its checkpoint)."""
    if resume:
        return apply_overrides(saved_config(run_dir), overrides)
    if preset is None:
        raise BadFlag(f"--config: give a preset ({', '.join(PRESETS)}) or --resume")
    return resolve(preset, {**overrides, **backbone})


@click.command(cls=OneLineCommand, context_settings={"max_content_width": 110})
@version_option
@click.option("--data", type=click.Path(path_type=Path, file_okay=False), required=True,
              help="shard folder written by onebev-build (holds manifest.json)")
@click.option("--config", "preset", default=None, metavar="NAME",
              help=f"training preset: {', '.join(PRESETS)} (not needed with --resume)")
@click.option("--out", "run_dir", type=click.Path(path_type=Path, file_okay=False), required=True,
              help="run folder: config.json, last.pt, best.pt, metrics.jsonl, train_log.csv")
@click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default="auto", show_default=True)
@click.option("--resume", is_flag=True, help="continue exactly where RUN/last.pt stopped")
@click.option("--pretrained", type=click.Path(path_type=Path, dir_okay=False), default=None,
              help="VMamba-T ImageNet checkpoint (vssmtiny_dp01_ckpt_epoch_292.pth) for the backbone "
                   "(the paper presets need it, or --from-scratch)")
@click.option("--from-scratch", is_flag=True, help="start the paper presets from a random backbone instead")
@_override_options
def main(data: Path, preset: str | None, run_dir: Path, device: str, resume: bool, pretrained: Path | None,
         from_scratch: bool, **overrides: str | None) -> None:
    """Train OneBEV on the shards in DATA, writing checkpoints and logs into RUN.

    Multi-GPU: torchrun --nproc-per-node 4 $(which onebev-train) ... (--batch-size is per GPU; the
    paper presets keep a global batch of 8 by accumulating gradients on fewer GPUs).
    """
    backbone = _backbone_override(pretrained, from_scratch)
    given = {name: text for name, text in overrides.items() if text is not None}
    try:
        cfg = _run_config(preset, run_dir, resume, given, backbone)
        check_split(data, cfg.train_split, "--train-split")
        if cfg.eval_every:
            check_split(data, cfg.val_split, "--val-split")
        summary = train(data, run_dir, cfg, device=device, resume=resume, pretrained=pretrained,
                        reporter=ProgressBar())
    except OneBevError as error:
        raise user_error(error, _FLAGS) from None
    if summary:
        click.echo(f"{cfg.val_split} mIoU@max {100 * summary['miou@max']:.1f} after epoch {summary['epoch']} "
                   f"(prior baseline {100 * summary['prior_miou@max']:.1f}); checkpoints in {run_dir}")
        click.echo(f"learning curve: {draw_learning_curve(run_dir)}")


def draw_learning_curve(run_dir: Path) -> Path:
    """RUN/learning.png from the run's evaluations (RUN/metrics.jsonl) and its record (RUN/config.json)."""
    record = json.loads((run_dir / "config.json").read_text())
    evaluations = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines() if line]
    out = run_dir / "learning.png"
    try:
        learning_chart(record["dataset"], record["classes"], evaluations, out,
                       f"{run_dir.name}: {record['train']['val_split']} during training")
    except OneBevError as error:
        raise user_error(error) from None
    return out

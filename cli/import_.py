"""``onebev-import``: use the OneBEV authors' releases here: their datasets as shards, their checkpoints as ours."""

from __future__ import annotations

from pathlib import Path

import click

from cli.build import build_dataset, plan_options, split_names
from cli.errors import OneLineGroup, user_error
from cli.version import version_option
from stitcher.build import BuildOptions, available_cores
from stitcher.errors import OneBevError
from stitcher.sources.release import LAYOUTS, ReleaseSource


@click.group(cls=OneLineGroup)
@version_option
def main() -> None:
    """Import what the OneBEV authors released: NuScenes-360 / DeepAccident-360 folders and trained weights."""


@main.command("dataset")
@click.option("--root", required=True, type=click.Path(path_type=Path),
              help="Release folder: train/, val/, bev/ and the *_infos_<split>_mmengine.pkl files.")
@click.option("--out", required=True, type=click.Path(file_okay=False, path_type=Path),
              help="Output folder: manifest.json and <split>/shard-NNNNN.h5.")
@click.option("--dataset", type=click.Choice(list(LAYOUTS)), default=None,
              help="Which release [default: the one whose info pickles are in --root].")
@click.option("--splits", default=None, metavar="A,B", help="Comma-separated splits [default: every split folder].")
@click.option("--workers", type=click.IntRange(min=1), default=None,
              help="Worker processes [default: the cores this process may use].")
@click.option("--shard-size", type=click.IntRange(min=1), default=256, show_default=True, help="Frames per shard.")
@click.option("--limit", type=click.IntRange(min=1), default=None, help="Only the first N frames of each split.")
@click.option("--skip-bad", is_flag=True,
              help="Skip frames with a truncated panorama or a missing/misshapen label (listed in the manifest).")
@plan_options
def dataset(root: Path, out: Path, dataset: str | None, splits: str | None, workers: int | None, shard_size: int,
            limit: int | None, skip_bad: bool, dry_run: bool, no_space_check: bool) -> None:
    """A release folder -> shards, panorama bytes copied unchanged (resumable like onebev-build)."""
    try:
        source = ReleaseSource(root, dataset)  # the panoramas are already stitched: no rig, no table
        # The copied bytes fix the geometry and the encoding: the release's own, not flags.
        options = BuildOptions(geometry=source.geometry, codec=source.codec, quality=source.quality,
                               shard_size=shard_size, limit=limit, skip_bad=skip_bad,
                               workers=workers or available_cores())
    except OneBevError as error:
        raise user_error(error) from None
    build_dataset(source, out, options, split_names(splits), dry_run=dry_run, space_check=not no_space_check)


@main.command("checkpoint")
@click.argument("source", type=click.Path(path_type=Path, dir_okay=False))
@click.option("--out", "target", required=True, type=click.Path(path_type=Path, dir_okay=False),
              help="Checkpoint to write (DST.pt), for onebev-eval / onebev-predict --checkpoint.")
@click.option("--preset", metavar="MODEL_PRESET", default=None,
              help="Model preset of the weights: onebev-nuscenes or onebev-deepaccident, the authors' two released "
                   "networks [default: the one whose class count the head outputs].")
def checkpoint(source: Path, target: Path, preset: str | None) -> None:
    """An authors' trained checkpoint (SOURCE.pth, mmengine) -> our checkpoint, every tensor mapped and checked.

    No code from the file runs: mmengine/numpy objects are read as inert stand-ins, anything else is refused.
    """
    # torch loads here, not for the dataset command (so --preset is checked by released_network, not a click.Choice)
    from onebev_model.authors_checkpoint import (infer_preset, read_authors_checkpoint, released_network,
                                                 write_checkpoint)

    try:
        chosen = released_network(preset) if preset else None  # a wrong --preset is refused before SOURCE is read
        authors = read_authors_checkpoint(source)
        network = chosen or released_network(infer_preset(authors.state_dict, source))
        classes = LAYOUTS[network.dataset].classes
        report = write_checkpoint(authors, target, training_preset=network.training_preset, dataset=network.dataset,
                                  classes=classes)
    except OneBevError as error:
        raise user_error(error) from None
    meta = ", ".join(f"{k} {v}" for k, v in report.checkpoint.meta.items() if k in ("epoch", "iter"))
    click.echo(f"{source}: {report.tensors} tensors ({report.parameters:,} parameters) of {report.model_preset}"
               + (f", {meta}" if meta else ""))
    if report.checkpoint.unused_entries:
        click.echo(f"not imported: {', '.join(report.checkpoint.unused_entries)}")
    click.echo(f"wrote {target} (normalization reference, {network.dataset}: {len(classes)} classes)")

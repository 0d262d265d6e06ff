"""``onebev-import``: use the OneBEV authors' releases here: their datasets as shards, their checkpoints as ours."""

from __future__ import annotations

import re
from pathlib import Path

import click

from cli.build import build_from_flags, plan_options
from cli.errors import OneLineGroup, user_error
from cli.version import version_option
from stitcher.build import Part
from stitcher.classes import DEEPACCIDENT_CLASSES, NUSCENES_CLASSES
from stitcher.errors import OneBevError
from stitcher.sources.release import LAYOUTS
from stitcher.stitching.camera_subset import CameraSubset
from stitcher.stitching.geometry import Geometry

# The authors' stitcher is the paper geometry, written by cv2.imwrite at its default JPEG quality.
RELEASE_GEOMETRY, RELEASE_CODEC, RELEASE_QUALITY = "paper", "jpeg", 95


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
    def source(_: Geometry, __: CameraSubset):  # the panoramas are already stitched: no rig, no table
        from stitcher.sources.release import ReleaseSource

        return ReleaseSource(root, dataset)

    build_from_flags(source, (), out=out, splits=splits, workers=workers, shard_size=shard_size,
                     geometry=RELEASE_GEOMETRY, cameras=None, codec=RELEASE_CODEC, quality=RELEASE_QUALITY,
                     limit=limit, skip_bad=skip_bad, part=Part(), cache_dir=None, manifest_only=False,
                     dry_run=dry_run, no_space_check=no_space_check)


# Model preset -> (training preset, dataset, classes) of the authors' two trained networks.
CHECKPOINT_PRESETS = {
    "onebev-nuscenes": ("nuscenes-360", "nuscenes-360", NUSCENES_CLASSES),
    "onebev-deepaccident": ("deepaccident-360", "deepaccident-360", DEEPACCIDENT_CLASSES),
}


@main.command("checkpoint")
@click.argument("source", type=click.Path(path_type=Path, dir_okay=False))
@click.option("--out", "target", required=True, type=click.Path(path_type=Path, dir_okay=False),
              help="Checkpoint to write (DST.pt), for onebev-eval / onebev-predict --checkpoint.")
@click.option("--preset", type=click.Choice(list(CHECKPOINT_PRESETS)), default=None,
              help="Network of the weights [default: from the head's class count, 6 or 17].")
def checkpoint(source: Path, target: Path, preset: str | None) -> None:
    """An authors' trained checkpoint (SOURCE.pth, mmengine) -> our checkpoint, every tensor mapped and checked.

    No code from the file runs: mmengine/numpy objects are read as inert stand-ins, anything else is refused.
    """
    from onebev_model.authors_checkpoint import read_authors_checkpoint, write_checkpoint

    try:
        authors = read_authors_checkpoint(source)
        training, dataset, classes = CHECKPOINT_PRESETS[preset or _preset_of(authors.state_dict, source)]
        report = write_checkpoint(authors, target, training_preset=training, dataset=dataset, classes=classes)
    except OneBevError as error:
        raise user_error(error) from None
    meta = ", ".join(f"{k} {v}" for k, v in report.checkpoint.meta.items() if k in ("epoch", "iter"))
    click.echo(f"{source}: {report.tensors} tensors ({report.parameters:,} parameters) of {report.model_preset}"
               + (f", {meta}" if meta else ""))
    if report.checkpoint.unused_entries:
        click.echo(f"not imported: {', '.join(report.checkpoint.unused_entries)}")
    click.echo(f"wrote {target} (normalization reference, {dataset}: {len(classes)} classes)")


def _preset_of(state: dict, source: Path) -> str:
    """The preset whose class count the head's last layer (the classifier, ``head.layer.N``) outputs."""
    layers = [int(m[1]) for key in state if (m := re.fullmatch(r"head\.layer\.(\d+)\.weight", key))]
    classes = state[f"head.layer.{max(layers)}.weight"].shape[0] if layers else None
    by_classes = {len(names): preset for preset, (_, _, names) in CHECKPOINT_PRESETS.items()}
    if classes not in by_classes:
        raise OneBevError(f"{source}: cannot tell the preset from the head (its last layer has {classes} "
                          f"outputs); give --preset ({', '.join(CHECKPOINT_PRESETS)})")
    return by_classes[classes]

"""``onebev-import``: use the OneBEV authors' releases here: their datasets as shards, their checkpoints as ours."""

from __future__ import annotations

from pathlib import Path

import click

from cli.build import _build
from stitcher.build import Part
from stitcher.sources.release import LAYOUTS

# The authors' stitcher is the paper geometry, written by cv2.imwrite at its default JPEG quality.
RELEASE_GEOMETRY, RELEASE_CODEC, RELEASE_QUALITY = "paper", "jpeg", 95


@click.group()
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
def dataset(root: Path, out: Path, dataset: str | None, splits: str | None, workers: int | None, shard_size: int,
            limit: int | None, skip_bad: bool) -> None:
    """A release folder -> shards, panorama bytes copied unchanged (resumable like onebev-build)."""
    def source():
        from stitcher.sources.release import ReleaseSource

        return ReleaseSource(root, dataset)

    _build(source, out=out, splits=splits, workers=workers, shard_size=shard_size, geometry=RELEASE_GEOMETRY,
           codec=RELEASE_CODEC, quality=RELEASE_QUALITY, limit=limit, skip_bad=skip_bad, part=Part(),
           cache_dir=None, manifest_only=False)

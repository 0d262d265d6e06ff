"""``onebev-stitch``: 600x9600 panoramas of a user's own camera rig (rig file + image folders)."""

from __future__ import annotations

from pathlib import Path

import click

from cli.build import QUALITY_HELP
from cli.errors import OneLineCommand, user_error
from cli.progress import ProgressBar
from cli.version import version_option
from stitcher.build import available_cores
from stitcher.errors import OneBevError
from stitcher.formats.codec import CODECS
from stitcher.stitching.geometry import DEFAULT_SPHERE_RADIUS_M, resolve
from stitcher.stitching.rig_file import read_rig
from stitcher.stitching.stitch_folder import SUMMARY_FILE, StitchOptions, stitch_folder


@click.command(cls=OneLineCommand)
@version_option
@click.option("--rig", "rig_path", required=True, type=click.Path(dir_okay=False, path_type=Path),
              help="Rig file (JSON, docs/panorama.md): cameras, lenses, poses and the front camera.")
@click.option("--images", required=True, type=click.Path(file_okay=False, path_type=Path),
              help="Image folder: IMAGES/<camera>/<frame>.jpg or .png.")
@click.option("--out", required=True, type=click.Path(file_okay=False, path_type=Path),
              help="Output folder: OUT/<frame>.jpg (or .png) and OUT/stitch.json.")
@click.option("--sphere-radius", default=None, metavar="METRES",
              help=f"Radius of the sphere the views meet on, metres or inf [default: {DEFAULT_SPHERE_RADIUS_M:g}].")
@click.option("--codec", type=click.Choice(CODECS), default="jpeg", show_default=True, help="Panorama encoding.")
@click.option("--quality", type=click.IntRange(1, 100), default=95, show_default=True,
              help=QUALITY_HELP)
@click.option("--workers", type=click.IntRange(min=1), default=None,
              help="Worker processes [default: the cores this process may use].")
@click.option("--skip-bad", is_flag=True, help="Skip frames missing a camera or with a corrupt image (listed in "
                                                "stitch.json's 'skipped').")
@click.option("--cache-dir", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Lookup-table cache [default: $ONEBEV_CACHE_DIR or ~/.cache/onebev/tables].")
def main(rig_path: Path, images: Path, out: Path, sphere_radius: str | None, codec: str, quality: int,
         workers: int | None, skip_bad: bool, cache_dir: Path | None) -> None:
    """Stitch every frame of IMAGES into a panorama in the calibrated geometry; rerun to resume."""
    try:
        options = StitchOptions(geometry=resolve("calibrated", sphere_radius), codec=codec, quality=quality,
                                workers=workers or available_cores(), cache_dir=cache_dir, skip_bad=skip_bad)
        rig = read_rig(rig_path)
        with ProgressBar(unit="frame") as bar:
            summary = stitch_folder(rig, images, out, options, progress=bar.advance)
    except OneBevError as error:
        raise user_error(error) from None
    click.echo(f"{len(summary['frames'])} panoramas in {out} ({len(summary['skipped'])} frames skipped); "
               f"{100 * summary['seen_fraction']:.2f} % of the panorama seen by the {len(rig)} cameras; "
               f"wrote {out / SUMMARY_FILE}")

"""``onebev-show``: a picture of one frame of a shard set (panorama above its coloured BEV label), or with
``--coverage RIG.json`` the picture of which camera(s) of a rig see each panorama pixel."""

from __future__ import annotations

from pathlib import Path

import click

from cli.errors import BadFlag, OneLineCommand, check_split, user_error
from cli.version import version_option
from stitcher.errors import OneBevError
from stitcher.reports.preview import coverage_figure, preview_frame
from stitcher.stitching.camera_subset import CameraSubset
from stitcher.stitching.geometry import resolve
from stitcher.stitching.lut import get_lookup_table
from stitcher.stitching.rig_file import read_rig


@click.command(cls=OneLineCommand)
@version_option
@click.argument("out_dir", type=click.Path(path_type=Path), required=False)
@click.option("--split", default="val", show_default=True, help="Split of the shard set.")
@click.option("--index", type=click.IntRange(min=0), default=0, show_default=True,
              help="Frame number within the split (0-based, in shard order).")
@click.option("--out", "out_png", type=click.Path(dir_okay=False, path_type=Path), required=True,
              help="PNG file to write.")
@click.option("--coverage", "rig_path", type=click.Path(dir_okay=False, path_type=Path), default=None,
              metavar="RIG.json",
              help="Instead of a frame: which camera(s) of this rig file see each panorama pixel (calibrated "
                   "geometry; no OUT_DIR).")
@click.option("--sphere-radius", default=None, metavar="METRES",
              help="With --coverage: the calibrated sphere radius, metres or inf [default: 50].")
@click.option("--cameras", default=None, metavar="NAME,...", help="With --coverage: only these cameras of the rig.")
@click.option("--cache-dir", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="With --coverage: lookup-table cache [default: $ONEBEV_CACHE_DIR or ~/.cache/onebev/tables].")
def main(out_dir: Path | None, split: str, index: int, out_png: Path, rig_path: Path | None,
         sphere_radius: str | None, cameras: str | None, cache_dir: Path | None) -> None:
    """Preview frame INDEX of a split of the shard set OUT_DIR (the OUT of onebev-build), or draw a rig's
    coverage with --coverage RIG.json."""
    if rig_path is None:
        for flag, value in (("--sphere-radius", sphere_radius), ("--cameras", cameras), ("--cache-dir", cache_dir)):
            if value is not None:
                raise BadFlag(f"{flag} {value}: only with --coverage")
        if out_dir is None:
            raise BadFlag("Missing argument 'OUT_DIR' (or --coverage RIG.json)")
    elif out_dir is not None:
        raise BadFlag(f"--coverage {rig_path}: draws a rig, not the shard set {out_dir} (leave OUT_DIR out)")
    try:
        if rig_path is not None:
            rig = read_rig(rig_path)
            kept = CameraSubset.parse(cameras, rig.names)
            table = get_lookup_table(rig, resolve("calibrated", sphere_radius), cache_dir=cache_dir, cameras=kept,
                                     on_cache_error=lambda error: None)
            coverage_figure(table.seen_by(), rig.names, out_png, title=rig_path.name)
            click.echo(f"{rig_path}: {100 * table.seen_fraction:.2f} % of the panorama seen; written to {out_png}")
            return
        check_split(out_dir, split)
        frame_id = preview_frame(out_dir, split, index, out_png)
    except OneBevError as err:
        raise user_error(err) from None
    click.echo(f"{split} frame {index} ({frame_id}) written to {out_png}")

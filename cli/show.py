"""``onebev-show``: a picture of one frame of a shard set (panorama above its coloured BEV label)."""

from __future__ import annotations

from pathlib import Path

import click

from cli.errors import OneLineCommand, check_split, user_error
from cli.version import version_option
from stitcher.errors import OneBevError
from stitcher.preview import preview_frame


@click.command(cls=OneLineCommand)
@version_option
@click.argument("out_dir", type=click.Path(path_type=Path))
@click.option("--split", default="val", show_default=True, help="Split of the shard set.")
@click.option("--index", type=click.IntRange(min=0), default=0, show_default=True,
              help="Frame number within the split (0-based, in shard order).")
@click.option("--out", "out_png", type=click.Path(dir_okay=False, path_type=Path), required=True,
              help="PNG file to write.")
def main(out_dir: Path, split: str, index: int, out_png: Path) -> None:
    """Preview frame INDEX of a split of the shard set OUT_DIR (the OUT of onebev-build)."""
    try:
        check_split(out_dir, split)
        frame_id = preview_frame(out_dir, split, index, out_png)
    except OneBevError as err:
        raise user_error(err) from None
    click.echo(f"{split} frame {index} ({frame_id}) written to {out_png}")

"""``onebev-synth``: write the built-in procedural dataset in the nuScenes or DeepAccident layout."""

from __future__ import annotations

import json
from collections.abc import Callable, Mapping
from typing import TYPE_CHECKING

import click

from cli.errors import OneLineGroup, user_error
from cli.progress import ProgressBar
from cli.version import version_option
from stitcher.errors import OneBevError

if TYPE_CHECKING:
    import numpy as np


def _image_size(ctx: click.Context, param: click.Parameter, value: str) -> tuple[int, int]:
    """Parse ``WxH`` into (width, height) pixels."""
    try:
        width, height = (int(v) for v in value.lower().split("x"))
    except ValueError:
        raise click.BadParameter(f"{value!r} is not WIDTHxHEIGHT, e.g. 400x225") from None
    if width < 8 or height < 8:
        raise click.BadParameter(f"{value!r}: both sides must be at least 8 pixels")
    return width, height


def _png_path(ctx: click.Context, param: click.Parameter, value: str | None) -> str | None:
    """Refuse a ``--preview`` name that is not ``*.png`` before minutes of synthesis, not after."""
    if value is not None and not value.lower().endswith(".png"):
        raise click.BadParameter(f"{value!r}: the contact sheet is a PNG, name it FILE.png")
    return value


_PREVIEW = click.option("--preview", type=click.Path(dir_okay=False), default=None, callback=_png_path,
                        help="Also write a contact sheet (FILE.png) of the first key frame: six cameras and its map.")


def _run(make: Callable[..., dict], unit: str, preview: str | None, sheet: Callable[[], np.ndarray],
         flags: Mapping[str, str] | None = None, **kwargs) -> None:
    """Synthesise with a progress bar, then write the contact sheet ``sheet()`` to ``preview`` if asked.

    ``flags`` names the flag of each argument of ``make`` whose flag is not the argument's own name.
    """
    from stitcher.synth.contact_sheet import write_contact_sheet

    try:
        with ProgressBar(unit=unit) as bar:
            summary = make(progress=bar.reached, **kwargs)
        if preview is not None:
            write_contact_sheet(preview, sheet())
            summary["preview"] = preview
    except OneBevError as error:
        raise user_error(error, flags) from None
    click.echo(json.dumps(summary, indent=1))


@click.group(cls=OneLineGroup)
@version_option
def main() -> None:
    """Write a small procedurally generated dataset in a real dataset's on-disk format."""


@main.command()
@click.option("--out", required=True, type=click.Path(file_okay=False), help="Data root to write.")
@click.option("--seed", default=0, show_default=True, help="World and token seed (same seed, same bytes).")
@click.option("--version", default="v1.0-mini", show_default=True,
              type=click.Choice(["v1.0-mini", "v1.0-trainval", "v1.0-test"]), help="Table folder and split names.")
@click.option("--scenes", type=click.IntRange(min=1), default=None,
              help="Number of scenes [default: all 10 for mini, 4 train + 2 val for trainval].")
@click.option("--frames-per-scene", default=8, show_default=True, type=click.IntRange(min=1), help="Key frames (2 Hz).")
@click.option("--image-size", default="400x225", show_default=True, callback=_image_size, help="Camera WxH pixels.")
@click.option("--gt-pano", type=click.Path(file_okay=False), default=None,
              help="Folder for the ideal 600x9600 panorama of every key frame (<sample_token>.png).")
@click.option("--synchronous", is_flag=True, help="Render every camera from the lidar's ego pose.")
@_PREVIEW
def nuscenes(out, seed, version, scenes, frames_per_scene, image_size, gt_pano, synchronous, preview) -> None:
    """A nuScenes-format root (13 tables, map expansion, camera JPEGs, lidar); each scene in a district of its own."""
    from stitcher.synth.contact_sheet import nuscenes_contact_sheet
    from stitcher.synth.nuscenes import make_nuscenes

    _run(make_nuscenes, "frame", preview, lambda: nuscenes_contact_sheet(out, version)[0],
         out_dir=out, seed=seed, version=version, scenes=scenes,
         frames_per_scene=frames_per_scene, image_size=image_size, gt_pano_dir=gt_pano, synchronous=synchronous)


@main.command()
@click.option("--out", required=True, type=click.Path(file_okay=False), help="Data root to write.")
@click.option("--seed", default=0, show_default=True, help="World seed (same seed, same bytes).")
@click.option("--train", "n_train", default=2, show_default=True, type=click.IntRange(min=0), help="Train scenarios.")
@click.option("--val", "n_val", default=1, show_default=True, type=click.IntRange(min=0), help="Val scenarios.")
@click.option("--test", "n_test", default=0, show_default=True, type=click.IntRange(min=0),
              help="Test scenarios (writes test.txt when > 0).")
@click.option("--frames-per-scenario", default=6, show_default=True, type=click.IntRange(1, 999), help="Frames, 10 Hz.")
@click.option("--image-size", default="1600x900", show_default=True, callback=_image_size, help="Camera WxH pixels.")
@click.option("--bev-size", default=1200, show_default=True, type=click.IntRange(min=10),
              help="BEV_instance_camera side in pixels (0.1 m each).")
@click.option("--as-shipped", is_flag=True,
              help="Lay the root out as the download is: split_txt_files/, 3-channel BEV, float32 per-frame "
                   "calibration, accident/normal twins of every scenario.")
@_PREVIEW
def deepaccident(out, seed, n_train, n_val, n_test, frames_per_scenario, image_size, bev_size, as_shipped,
                 preview) -> None:
    """A DeepAccident-format root (ego_vehicle cameras, calib, labels, BEV_instance_camera)."""
    from stitcher.synth.contact_sheet import deepaccident_contact_sheet
    from stitcher.synth.deepaccident import make_deepaccident

    counts = {"train": n_train, "val": n_val, **({"test": n_test} if n_test else {})}
    _run(make_deepaccident, "frame", preview, lambda: deepaccident_contact_sheet(out)[0],
         flags={"scenarios_per_split": "--train/--val/--test"}, out_dir=out, seed=seed, scenarios_per_split=counts,
         frames_per_scenario=frames_per_scenario, image_size=image_size, bev_size=bev_size, as_shipped=as_shipped)

"""``onebev-synth``: write the built-in procedural dataset in the nuScenes or DeepAccident layout."""

from __future__ import annotations

import json
from collections.abc import Callable

import click
from tqdm import tqdm

from stitcher.errors import OneBevError


def _image_size(ctx: click.Context, param: click.Parameter, value: str) -> tuple[int, int]:
    """Parse ``WxH`` into (width, height) pixels."""
    try:
        width, height = (int(v) for v in value.lower().split("x"))
    except ValueError:
        raise click.BadParameter(f"{value!r} is not WIDTHxHEIGHT, e.g. 400x225") from None
    if width < 8 or height < 8:
        raise click.BadParameter(f"{value!r}: both sides must be at least 8 pixels")
    return width, height


def _progress_bar(unit: str) -> tuple[Callable[[int, int], None], Callable[[], None]]:
    """A ``progress(done, total)`` callback drawing a tqdm bar (off without a terminal), and its closer."""
    bar: list[tqdm] = []

    def update(done: int, total: int) -> None:
        if not bar:
            bar.append(tqdm(total=total, unit=unit, disable=None))
        bar[0].update(done - bar[0].n)

    return update, lambda: bar and bar[0].close()


def _run(make: Callable[..., dict], unit: str, **kwargs) -> None:
    update, close = _progress_bar(unit)
    try:
        summary = make(progress=update, **kwargs)
    except OneBevError as error:
        raise click.ClickException(str(error)) from None
    finally:
        close()
    click.echo(json.dumps(summary, indent=1))


@click.group()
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
def nuscenes(out, seed, version, scenes, frames_per_scene, image_size, gt_pano, synchronous) -> None:
    """A nuScenes-format root (13 tables, map expansion, camera JPEGs, lidar)."""
    from stitcher.synth.nuscenes import make_nuscenes

    _run(make_nuscenes, "frame", out_dir=out, seed=seed, version=version, scenes=scenes,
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
def deepaccident(out, seed, n_train, n_val, n_test, frames_per_scenario, image_size, bev_size) -> None:
    """A DeepAccident-format root (ego_vehicle cameras, calib, labels, BEV_instance_camera)."""
    from stitcher.synth.deepaccident import make_deepaccident

    counts = {"train": n_train, "val": n_val, **({"test": n_test} if n_test else {})}
    _run(make_deepaccident, "frame", out_dir=out, seed=seed, scenarios_per_split=counts,
         frames_per_scenario=frames_per_scenario, image_size=image_size, bev_size=bev_size)

"""``onebev-predict``: a checkpoint's BEV map for one panorama, as a picture in the dataset palette."""

from __future__ import annotations

from pathlib import Path

import click
import cv2
import numpy as np

from cli.errors import BadFlag, OneLineCommand, check_split, user_error
from cli.version import version_option
from onebev_model.inference import load_trained, predict_image, predict_image_file, predict_stored_frame
from onebev_model.training import pick_device
from stitcher.errors import DataError, OneBevError
from stitcher.reports.preview import prediction_figure
from stitcher.stitching.equirect import equirect_to_panorama


def _load_equirect(path: Path, yaw_deg: float) -> tuple[np.ndarray, str]:
    """A 2:1 equirectangular photo as a panorama of our frame (``stitcher.stitching.equirect``), with a title."""
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise DataError(f"--equirect: {path} is not a readable image")
    try:
        pano = equirect_to_panorama(image, yaw_deg)
    except OneBevError as error:
        raise DataError(f"--equirect: {path}: {error}") from None
    return pano, f"{path.name} (equirectangular, yaw {yaw_deg:g} deg)"


@click.command(cls=OneLineCommand)
@version_option
@click.option("--checkpoint", type=click.Path(path_type=Path, dir_okay=False), required=True,
              help="RUN/best.pt or RUN/last.pt written by onebev-train")
@click.option("--pano", type=click.Path(path_type=Path, dir_okay=False), default=None,
              help="a 360-degree panorama image (600x9600 like the shards', any size is resized)")
@click.option("--equirect", type=click.Path(path_type=Path, dir_okay=False), default=None,
              help="a 2:1 equirectangular 360-degree photo: its band of +-16.7 degrees becomes the panorama")
@click.option("--yaw", "yaw_deg", type=float, default=0.0, show_default=True,
              help="with --equirect: the photo direction (degrees right of its centre) taken as forward")
@click.option("--data", type=click.Path(path_type=Path, file_okay=False), default=None,
              help="shard folder: predict a stored frame and show its ground truth beside")
@click.option("--split", default="val", show_default=True)
@click.option("--index", type=int, default=None, help="frame number within the split")
@click.option("--out", "out_path", type=click.Path(path_type=Path, dir_okay=False), required=True,
              help="PNG to write")
@click.option("--threshold", type=click.FloatRange(0, 1), default=0.5, show_default=True,
              help="class probability from which a cell is drawn as that class")
@click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default="auto", show_default=True)
def main(checkpoint: Path, pano: Path | None, equirect: Path | None, yaw_deg: float, data: Path | None, split: str,
         index: int | None, out_path: Path, threshold: float, device: str) -> None:
    """Predict the BEV semantic map of one panorama with CHECKPOINT and draw it."""
    try:
        if sum(given is not None for given in (pano, equirect, data)) != 1:
            raise BadFlag("give exactly one of --pano FILE, --equirect FILE or --data OUT --index I")
        if data is not None and index is None:
            raise BadFlag("--data: give --index I (and --split S) with it")
        if data is not None:
            check_split(data, split)
        trained = load_trained(checkpoint, pick_device(device))
        if equirect is not None:
            prediction = predict_image(trained, *_load_equirect(equirect, yaw_deg))
        elif pano is not None:
            prediction = predict_image_file(trained, pano)
        else:
            prediction = predict_stored_frame(trained, data, split, index)
        prediction_figure(prediction.image, prediction.probabilities >= threshold, prediction.truth, trained.dataset,
                          list(trained.classes), out_path, title=f"{checkpoint.name}: {prediction.title}",
                          range_m=prediction.range_m)
    except OneBevError as error:
        raise user_error(error) from None
    click.echo(f"wrote {out_path}")

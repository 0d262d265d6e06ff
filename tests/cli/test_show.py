"""``onebev-show``: the preview of a chosen frame, one-line errors, a corrupt panorama named by its shard."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from cli.show import main as show_main
from stitcher.classes import NUSCENES_CLASSES
from stitcher.reports.palette import palette
from stitcher.reports.preview import frame_figure_size_px
from tests.support import corner_label, largest_blob_centre, read_rgb, write_shard_set


@pytest.fixture(scope="module")
def shard_set(tmp_path_factory) -> Path:
    pano = cv2.imencode(".jpg", np.full((600, 9600, 3), 128, np.uint8))[1].tobytes()
    labels = [corner_label(), np.roll(corner_label(), 30, axis=2), np.zeros((6, 200, 200), np.uint8)]
    return write_shard_set(tmp_path_factory.mktemp("show"), {"val": labels}, pano=pano)


def test_show_writes_the_preview_of_the_chosen_frame(shard_set, tmp_path):
    out = tmp_path / "preview.png"
    result = CliRunner().invoke(show_main, [str(shard_set), "--split", "val", "--index", "2", "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert "val-2" in result.output  # frame 2 lives in the second shard (2 frames per shard)
    image = read_rgb(out)
    assert image.shape[1::-1] == frame_figure_size_px(with_pano=True)
    walkway = palette("nuscenes-360")[NUSCENES_CLASSES.index("walkway")]
    # frame 2 is empty: walkway appears only as its small legend swatch
    assert largest_blob_centre(image, walkway)[2] < 40 * 40


@pytest.mark.parametrize("args,needle", [
    (["--index", "3"], "0..2"),
    (["--split", "train"], "train"),
])


def test_show_errors_are_one_line(shard_set, tmp_path, args, needle):
    result = CliRunner().invoke(show_main, [str(shard_set), "--out", str(tmp_path / "x.png"), *args])
    assert result.exit_code != 0
    message = result.output.strip()
    assert message.startswith("Error: ") and "\n" not in message and needle in message
    assert not (tmp_path / "x.png").exists()


def test_show_names_the_shard_of_a_corrupt_panorama(tmp_path):
    out = write_shard_set(tmp_path / "bad", {"val": [corner_label()]}, pano=b"\xff\xd8 not a jpeg")
    result = CliRunner().invoke(show_main, [str(out), "--out", str(tmp_path / "x.png")])
    assert result.exit_code != 0 and "shard-00000.h5" in result.output and "pano" in result.output

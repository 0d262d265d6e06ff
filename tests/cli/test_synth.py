"""``onebev-synth nuscenes|deepaccident``: each writes a tree (with the ideal panoramas and the contact sheet
when asked) and refuses a bad option with a message naming it."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from click.testing import CliRunner
from nuscenes.nuscenes import NuScenes

from cli.synth import main as synth_cli
from stitcher.synth.contact_sheet import deepaccident_contact_sheet, nuscenes_contact_sheet
from stitcher.synth.raster import ASPHALT, GROUND_COLOURS


def test_nuscenes_writes_the_tree_and_the_ideal_panorama(tmp_path):
    out, pano = tmp_path / "root", tmp_path / "pano"
    result = CliRunner().invoke(synth_cli, ["nuscenes", "--out", str(out), "--scenes", "1", "--frames-per-scene", "1",
                                            "--image-size", "64x36", "--gt-pano", str(pano),
                                            "--preview", str(tmp_path / "sheet.png")])
    assert result.exit_code == 0, result.output
    np.testing.assert_array_equal(cv2.imread(str(tmp_path / "sheet.png")), nuscenes_contact_sheet(out, "v1.0-mini")[0])
    tables = sorted(p.stem for p in (out / "v1.0-mini").glob("*.json"))
    assert len(tables) == 13
    (sample,) = NuScenes("v1.0-mini", str(out), verbose=False).sample
    image = cv2.imread(str(pano / f"{sample['token']}.png"))
    assert image.shape == (600, 9600, 3)
    # The upper rows are sky (bluish); the lowest rows straight ahead (the middle columns) see the lane.
    assert image[:20, :, 0].mean() > image[:20, :, 2].mean() + 20
    ahead = np.median(image[-5:, 4600:5000].reshape(-1, 3), axis=0)
    assert np.abs(ahead - GROUND_COLOURS[ASPHALT]).max() < 25


@pytest.mark.parametrize("args, needle", [
    (["--image-size", "0x5"], "--image-size"),
    (["--image-size", "big"], "--image-size"),
    (["--scenes", "11"], "--scenes 11"),
    (["--preview", "sheet.jpg"], "--preview"),
])


def test_nuscenes_rejects_bad_options_with_a_clear_message(tmp_path, args, needle):
    result = CliRunner().invoke(synth_cli, ["nuscenes", "--out", str(tmp_path / "x"), *args])
    assert result.exit_code != 0
    assert needle in result.output


def test_deepaccident_writes_a_tree_and_rejects_bad_options(tmp_path):
    out = tmp_path / "da"
    result = CliRunner().invoke(synth_cli, ["deepaccident", "--out", str(out), "--train", "1", "--val", "0",
                                            "--test", "1", "--frames-per-scenario", "1", "--image-size", "64x36",
                                            "--bev-size", "100", "--preview", str(tmp_path / "sheet.png")])
    assert result.exit_code == 0, result.output
    np.testing.assert_array_equal(cv2.imread(str(tmp_path / "sheet.png")), deepaccident_contact_sheet(out)[0])
    assert len((out / "test.txt").read_text().splitlines()) == 1 and (out / "val.txt").read_text() == ""
    bad = CliRunner().invoke(synth_cli, ["deepaccident", "--out", str(out), "--bev-size", "3"])
    assert bad.exit_code != 0 and "--bev-size" in bad.output

"""``onebev-show --coverage RIG.json``: which camera(s) of a rig see each panorama pixel."""

from __future__ import annotations

import json

import cv2
import numpy as np
from click.testing import CliRunner

from cli.show import main
from stitcher.reports.preview import coverage_image, coverage_size_px
from stitcher.stitching.rig_file import rig_document
from stitcher.synth.rigs import gap5


def test_the_coverage_picture_of_a_rig_with_gaps(tmp_path):
    (tmp_path / "rig.json").write_text(json.dumps(rig_document(gap5(0.25))))
    out = tmp_path / "coverage.png"
    result = CliRunner().invoke(main, ["--coverage", str(tmp_path / "rig.json"), "--out", str(out),
                                       "--sphere-radius", "inf", "--cache-dir", str(tmp_path / "cache")])
    assert result.exit_code == 0, result.output
    assert "83.33 % of the panorama seen" in result.output
    picture = cv2.imread(str(out))
    assert picture.shape[1::-1] == coverage_size_px()
    one = CliRunner().invoke(main, ["--coverage", str(tmp_path / "rig.json"), "--out", str(out), "--cameras", "cam0",
                                    "--sphere-radius", "inf", "--cache-dir", str(tmp_path / "cache")])
    assert "16.67 % of the panorama seen" in one.output


def test_coverage_colours_are_the_cameras_lighter_where_they_overlap_black_where_none():
    seen = np.zeros((2, 1, 4), dtype=bool)
    seen[0, 0, :2] = True
    seen[1, 0, 1:3] = True
    colours = np.array([[200, 0, 0], [0, 100, 0]], dtype=np.uint8)
    image = coverage_image(seen, colours)[0]
    assert image[0].tolist() == [200, 0, 0] and image[2].tolist() == [0, 100, 0] and image[3].tolist() == [0, 0, 0]
    assert (image[1] > (colours.astype(int).sum(axis=0) / 2)).all()  # the mean, lightened


def test_coverage_flags_are_refused_in_one_line_where_they_do_not_apply(tmp_path):
    runner = CliRunner()
    result = runner.invoke(main, [str(tmp_path), "--coverage", "rig.json", "--out", str(tmp_path / "x.png")])
    assert result.exit_code == 2 and "leave OUT_DIR out" in result.output and result.output.count("\n") == 1
    result = runner.invoke(main, [str(tmp_path), "--sphere-radius", "inf", "--out", str(tmp_path / "x.png")])
    assert result.exit_code == 2 and "--sphere-radius inf: only with --coverage" in result.output

"""Palettes, BEV screen orientation and the preview pictures (``onebev-show`` itself: tests/cli/test_show.py)."""

from __future__ import annotations

import matplotlib.style
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from hypothesis.extra import numpy as hnp

from stitcher.classes import CARLA_TAGS, DEEPACCIDENT_CLASSES, NUSCENES_CLASSES, NUSCENES_OBJECT_CLASSES
from stitcher.errors import OneBevError
from stitcher.reports.palette import bev_to_screen, colorize, draw_order, palette
from stitcher.reports.preview import frame_figure, frame_figure_size_px, prediction_figure, prediction_figure_size_px
from tests.support import corner_label, largest_blob_centre, read_rgb

DATASETS = {"nuscenes-360": NUSCENES_CLASSES, "deepaccident-360": DEEPACCIDENT_CLASSES,
            "deepaccident": CARLA_TAGS}
WHITE = (255, 255, 255)


@pytest.mark.parametrize("dataset", DATASETS)
def test_palette_has_one_distinct_colour_per_class(dataset):
    colours = palette(dataset)
    assert colours.shape == (len(DATASETS[dataset]), 3) and colours.dtype == np.uint8
    assert len({tuple(c) for c in colours}) == len(colours)
    assert WHITE not in {tuple(c) for c in colours}  # the background stays distinguishable
    assert sorted(draw_order(dataset)) == list(range(len(colours)))
    colours[0] = 255 - colours[0]  # a copy: callers cannot change the shared palette
    assert tuple(palette(dataset)[0]) != tuple(colours[0])


def test_nuscenes_palette_follows_the_class_list_of_a_map_and_objects_build():
    classes = [*NUSCENES_CLASSES, *NUSCENES_OBJECT_CLASSES]
    colours = palette("nuscenes-360", classes)
    assert colours.shape == (8, 3) and len({tuple(c) for c in colours}) == 8
    np.testing.assert_array_equal(colours[:6], palette("nuscenes-360"))  # map colours unchanged
    order = [classes[c] for c in draw_order("nuscenes-360", classes)]
    assert order[-2:] == ["vehicle", "pedestrian"]  # objects on top of every map class
    assert palette("nuscenes-360", classes[::-1]).tolist() == colours[::-1].tolist()
    masks = np.zeros((8, 1, 1), np.uint8)
    masks[[0, 6], 0, 0] = 1
    assert tuple(colorize(masks, "nuscenes-360", classes)[0, 0]) == tuple(colours[6])
    with pytest.raises(OneBevError, match="'bus'"):
        palette("nuscenes-360", ["drivable_area", "bus"])


def test_unknown_dataset_is_a_clear_error():
    with pytest.raises(OneBevError, match="kitti-360"):
        palette("kitti-360")


def test_thin_nuscenes_classes_are_drawn_over_the_drivable_area():
    order = [NUSCENES_CLASSES[c] for c in draw_order("nuscenes-360")]
    assert order[0] == "drivable_area"
    assert {"divider", "stop_line", "ped_crossing"} == set(order[-3:])
    masks = np.zeros((6, 1, 3), np.uint8)
    masks[:, 0, 0] = 1  # every class on one pixel
    masks[0, 0, 1] = 1
    image = colorize(masks, "nuscenes-360")
    colours = palette("nuscenes-360")
    assert tuple(image[0, 0]) == tuple(colours[draw_order("nuscenes-360")[-1]])
    assert tuple(image[0, 1]) == tuple(colours[0])
    assert tuple(image[0, 2]) == WHITE


@settings(max_examples=40, deadline=None)
@given(masks=hnp.arrays(np.float32, st.tuples(st.just(6), st.integers(1, 6), st.integers(1, 6)),
                        elements=st.floats(0, 1, width=32)),
       background=st.tuples(*[st.integers(0, 255)] * 3))
def test_colorize_paints_the_last_class_drawn_at_or_above_one_half(masks, background):
    image = colorize(masks, "nuscenes-360", background=background)
    colours = palette("nuscenes-360")
    for r, c in np.ndindex(masks.shape[1:]):
        drawn = [k for k in draw_order("nuscenes-360") if masks[k, r, c] >= 0.5]
        expected = tuple(colours[drawn[-1]]) if drawn else background
        assert tuple(image[r, c]) == expected


def test_colorize_rejects_the_wrong_class_count():
    with pytest.raises(OneBevError, match=r"\(6, H, W\)"):
        colorize(np.zeros((17, 4, 4)), "nuscenes-360")


@settings(max_examples=50, deadline=None)
@given(size=st.integers(1, 12), data=st.data())
def test_bev_to_screen_puts_forward_up_and_left_on_the_left(size, data):
    i, j = data.draw(st.integers(0, size - 1)), data.draw(st.integers(0, size - 1))
    bev = np.zeros((2, size, size), np.uint8)
    bev[1, i, j] = 1
    screen = bev_to_screen(bev)
    assert screen.shape == bev.shape
    assert list(zip(*np.nonzero(screen[1]))) == [(size - 1 - j, i)]


@pytest.mark.parametrize("global_style", ["default", "seaborn-v0_8-whitegrid"])  # the devkit's import sets the latter
def test_frame_figure_shows_the_map_forward_up(tmp_path, global_style):
    pano = np.zeros((60, 960, 3), np.uint8)
    pano[:] = (40, 200, 30)  # BGR
    out = tmp_path / "frame.png"
    with matplotlib.style.context(global_style):
        frame_figure(pano, corner_label(), "nuscenes-360", NUSCENES_CLASSES, out, title="t",
                     range_m=(-50, 50, -50, 50))
    image = read_rgb(out)
    assert image.shape[1::-1] == frame_figure_size_px(with_pano=True)
    colours = palette("nuscenes-360")
    wx, wy, w_area = largest_blob_centre(image, colours[NUSCENES_CLASSES.index("walkway")])
    cx, cy, c_area = largest_blob_centre(image, colours[NUSCENES_CLASSES.index("carpark_area")])
    assert wx < cx and wy < cy  # ahead-left is up-left of behind-right on screen
    assert w_area == pytest.approx(c_area, rel=0.05) and w_area > 100 * 100
    px, py, _ = largest_blob_centre(image, np.array([30, 200, 40]))  # the panorama, now RGB
    assert py < wy  # above the map


def test_frame_figure_of_a_map_and_objects_label_draws_the_car_ahead(tmp_path):
    classes = [*NUSCENES_CLASSES, *NUSCENES_OBJECT_CLASSES]
    bev = np.concatenate([corner_label(), np.zeros((2, 200, 200), np.uint8)])
    bev[classes.index("vehicle"), 96:104, 150:170] = 1  # ahead of the ego, on no map class
    out = tmp_path / "frame.png"
    frame_figure(None, bev, "nuscenes-360", classes, out, range_m=(-50, 50, -50, 50))
    image = read_rgb(out)
    colours = palette("nuscenes-360", classes)
    vx, vy, _ = largest_blob_centre(image, colours[classes.index("vehicle")])
    dx, dy, _ = largest_blob_centre(image, colours[0])  # the drivable area around the ego
    assert abs(vx - dx) < 3 and vy < dy  # straight ahead is straight up


@pytest.mark.parametrize("with_pano,with_gt", [(False, True), (True, False)])
def test_prediction_figure_size(tmp_path, with_pano, with_gt):
    rng = np.random.default_rng(0)
    probabilities = rng.random((17, 200, 200)).astype(np.float32)
    gt = (probabilities > 0.8).astype(np.uint8) if with_gt else None
    pano = np.full((600, 9600, 3), 128, np.uint8) if with_pano else None
    out = tmp_path / "pred.png"
    prediction_figure(pano, probabilities, gt, "deepaccident-360", DEEPACCIDENT_CLASSES, out)
    assert read_rgb(out).shape[1::-1] == prediction_figure_size_px(with_pano, with_gt)

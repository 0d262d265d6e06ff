"""``--cameras``: parsing, and lookup tables of a camera subset against the full rig's."""

from __future__ import annotations

import numpy as np
import pytest

from stitcher.classes import DEEPACCIDENT_CAMERAS, NUSCENES_CAMERAS
from stitcher.errors import ConfigError, DataError
from stitcher.stitching import lut
from stitcher.stitching.camera_subset import CameraSubset
from stitcher.stitching.geometry import CalibratedGeometry, PaperGeometry
from stitcher.synth.rig import nuscenes_rig

IMAGE = (160, 90)
PANO = (60, 960)
FIVE = "CAM_BACK,CAM_BACK_LEFT,CAM_FRONT,CAM_FRONT_RIGHT,CAM_BACK_RIGHT"  # CAM_FRONT_LEFT dropped


def test_parse_keeps_the_named_cameras_in_rig_order() -> None:
    subset = CameraSubset.parse("CAM_FRONT, CAM_BACK,CAM_FRONT", NUSCENES_CAMERAS)
    assert subset.kept == (0, 3) and subset.kept_names == ["CAM_BACK", "CAM_FRONT"]
    assert not subset.is_full and subset.content() == {"cameras": ["CAM_BACK", "CAM_FRONT"]}
    assert subset.cache_tag == "-cams03"
    full = CameraSubset.parse(None, DEEPACCIDENT_CAMERAS)
    assert full.is_full and full.content() == {} and full.cache_tag == ""
    assert full.kept_names == list(DEEPACCIDENT_CAMERAS)


def test_an_unknown_camera_is_one_line_listing_the_valid_ones() -> None:
    with pytest.raises(ConfigError, match="^cameras Camera_Front: unknown camera") as error:
        CameraSubset.parse("CAM_FRONT,Camera_Front", NUSCENES_CAMERAS)
    assert ", ".join(NUSCENES_CAMERAS) in str(error.value) and "\n" not in str(error.value)


@pytest.fixture(scope="module")
def rig():
    return nuscenes_rig(IMAGE)


@pytest.fixture(scope="module")
def images(rig) -> list[np.ndarray]:
    rng = np.random.default_rng(3)
    return [rng.integers(0, 256, (cam.height, cam.width, 3), dtype=np.uint8) for cam in rig]


def independent_of(table: lut.LookupTable, images: list[np.ndarray], dropped: int) -> np.ndarray:
    """(H, W) bool: pixels of ``table``'s panorama that do not change whatever camera ``dropped`` shows."""
    rng = np.random.default_rng(4)
    base = table.stitch(images)
    same = np.ones(table.pano_size, bool)
    for other in (np.zeros_like(images[dropped]), rng.integers(0, 256, images[dropped].shape, dtype=np.uint8)):
        changed = table.stitch([other if k == dropped else image for k, image in enumerate(images)])
        same &= (changed == base).all(axis=2)
    return same


@pytest.mark.parametrize("geometry", [PaperGeometry(), CalibratedGeometry()], ids=["paper", "calibrated"])
def test_a_subset_table_reads_only_kept_cameras_and_leaves_the_rest_black(rig, images, geometry) -> None:
    subset = CameraSubset.parse(FIVE, NUSCENES_CAMERAS)
    full = lut.build_lookup_table(rig, geometry, pano_size=PANO)
    table = lut.build_lookup_table(rig, geometry, pano_size=PANO, cameras=subset)
    dropped = NUSCENES_CAMERAS.index("CAM_FRONT_LEFT")
    assert dropped not in set(table.segments[:, 0]) | set(table.border_cameras)
    shown = [None if k == dropped else image for k, image in enumerate(images)]
    pano = table.stitch(shown)  # the dropped camera's image is not needed
    black = table.coverage == 0
    assert (pano[black] == 0).all()
    assert (black & (full.coverage > 0)).sum() > 0.05 * black.size  # what only CAM_FRONT_LEFT saw
    with pytest.raises(DataError, match="CAM_FRONT: image is missing"):
        table.stitch([None if k == NUSCENES_CAMERAS.index("CAM_FRONT") else image for k, image in enumerate(shown)])
    if isinstance(geometry, PaperGeometry):
        # Pixels the full build takes from kept cameras only are the same bits.
        kept_only = independent_of(full, images, dropped) & (full.coverage > 0)
        assert kept_only.mean() > 0.6
        np.testing.assert_array_equal(pano[kept_only], full.stitch(images)[kept_only])


def test_a_subset_has_its_own_cache_file(rig, images, tmp_path) -> None:
    lut.clear_memory_cache()
    subset = CameraSubset.parse(FIVE, NUSCENES_CAMERAS)
    full = lut.get_lookup_table(rig, PaperGeometry(), pano_size=PANO, cache_dir=tmp_path)
    table = lut.get_lookup_table(rig, PaperGeometry(), pano_size=PANO, cache_dir=tmp_path, cameras=subset)
    assert table is not full and len(list(tmp_path.glob("*.npz"))) == 2
    assert [p.name for p in tmp_path.glob("*-cams01345-*.npz")]
    lut.clear_memory_cache()
    again = lut.get_lookup_table(rig, PaperGeometry(), pano_size=PANO, cache_dir=tmp_path, cameras=subset)
    assert np.array_equal(again.coverage, table.coverage)
    lut.clear_memory_cache()

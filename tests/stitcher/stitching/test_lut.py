"""Lookup tables: caching, kernels (against the plain reference stitch), bad input."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from stitcher.classes import NUSCENES_CAMERAS
from stitcher.errors import CalibrationError, DataError
from stitcher.stitching import lut
from stitcher.stitching.camera import Camera, Rig
from stitcher.stitching.camera_subset import CameraSubset
from stitcher.stitching.geometry import CalibratedGeometry, PaperGeometry
from stitcher.stitching.remap import SEG_OFFSET, WEIGHT_ONE, blend_cells
from stitcher.synth.rig import nuscenes_rig
from tests.support import reference_stitch

IMAGE = (160, 90)
PANO = (60, 960)


@pytest.fixture(scope="module")
def rig() -> Rig:
    return nuscenes_rig(IMAGE)


@pytest.fixture(scope="module")
def images(rig) -> list[np.ndarray]:
    rng = np.random.default_rng(7)
    return [rng.integers(0, 256, (cam.height, cam.width, 3), dtype=np.uint8) for cam in rig]


@pytest.fixture(autouse=True)
def empty_memory_cache():
    lut.clear_memory_cache()
    yield
    lut.clear_memory_cache()


GEOMETRIES = [PaperGeometry(), CalibratedGeometry(), CalibratedGeometry(math.inf)]


@pytest.mark.parametrize("pano_size", [PANO, (37, 500)], ids=str)
@pytest.mark.parametrize("geometry", GEOMETRIES, ids=str)
def test_both_kernels_equal_the_reference_stitch_bit_for_bit(rig, images, geometry, pano_size):
    table = lut.build_lookup_table(rig, geometry, pano_size=pano_size)
    expected = reference_stitch(table, images)
    assert np.array_equal(table.stitch(images, kernel="cv2"), expected)
    assert np.array_equal(table.stitch(images, kernel="numba"), expected)


def test_a_camera_subset_equals_the_reference_stitch(rig, images):
    kept = CameraSubset.parse("CAM_FRONT,CAM_FRONT_LEFT,CAM_BACK", NUSCENES_CAMERAS)
    table = lut.build_lookup_table(rig, PaperGeometry(), pano_size=PANO, cameras=kept)
    assert np.array_equal(table.stitch(images), reference_stitch(table, images))


@pytest.mark.parametrize("geometry", GEOMETRIES, ids=str)
def test_direct_segments_own_whole_columns_base_segments_share_none_and_the_rest_is_blended(rig, geometry):
    table = lut.build_lookup_table(rig, geometry, pano_size=PANO)
    height, width = table.pano_size
    blended = np.zeros(width, dtype=bool)
    for start, stop in table.blend_columns:
        blended[start:stop] = True
    direct_owners, base_owners = np.zeros(width, dtype=np.int64), np.zeros(width, dtype=np.int64)
    for placement, (_, row, col, h, w, offset) in zip(table.placement, table.segments):
        if placement == lut.BUFFERED:
            assert blended[col:col + w].all()
            continue
        assert (row, h) == (0, height)
        if placement == lut.DIRECT:
            assert np.all(table.weights[offset:offset + h * w] == lut.WEIGHT_ONE)
        (direct_owners if placement == lut.DIRECT else base_owners)[col:col + w] += 1
    assert np.array_equal(direct_owners, (~blended).astype(np.int64))  # each column: one direct owner or blended
    assert base_owners.max() == 1 and not base_owners[~blended].any()
    assert set(table.placement) == {lut.BUFFERED, lut.BASE, lut.DIRECT}
    assert np.all(np.diff(table.placement) >= 0)  # buffered first: their samples fill the buffer from 0
    assert np.all(np.diff(table.segments[:, SEG_OFFSET]) > 0)



def test_blend_cells_sums_any_overlap_of_segments():
    """Cells of 0 to 4 segments, with and without the one in the panorama, round the plain weighted sum."""
    height, width, columns = 5, 12, np.array([[2, 10]])
    rects = [(0, 2, 5, 7), (1, 4, 3, 5), (2, 3, 3, 3), (0, 2, 5, 6)]  # row, col, rows, cols; the last in the panorama
    offsets = np.cumsum([0] + [h * w for _, _, h, w in rects])
    segments = np.array([(0, *rect, offset) for rect, offset in zip(rects, offsets)], dtype=np.int64)
    in_panorama = np.array([False, False, False, True])
    rng = np.random.default_rng(3)
    weights = rng.integers(0, WEIGHT_ONE + 1, offsets[-1]).astype(np.uint16)
    samples = rng.integers(0, 256, (offsets[-2], 3), dtype=np.uint8)
    out = rng.integers(0, 256, (height, width, 3), dtype=np.uint8)
    total = np.zeros((height, width, 3), dtype=np.int64)
    for (_, row, col, h, w, offset), panorama in zip(segments, in_panorama):
        sample = out[row:row + h, col:col + w] if panorama else samples[offset:offset + h * w].reshape(h, w, 3)
        total[row:row + h, col:col + w] += weights[offset:offset + h * w].reshape(h, w, 1) * sample.astype(np.int64)
    expected = out.copy()
    expected[:, 2:10] = (total[:, 2:10] + WEIGHT_ONE // 2) // WEIGHT_ONE
    cells, members = lut._cells(segments, in_panorama, columns, height)
    assert set(cells[:, 5]) == {0, 1, 2, 3, 4}
    blend_cells(samples, weights, segments, in_panorama, cells, members, out)
    assert np.array_equal(out, expected)

def test_cv2_remap_writes_a_strided_panorama_view_in_place(images):
    """The direct segments rely on it: dst= a column slice of the panorama is filled, not copied."""
    x, y = np.meshgrid(np.linspace(0.0, 159.0, 100, dtype=np.float32), np.linspace(0.0, 89.0, 60, dtype=np.float32))
    pano = np.zeros((60, 960, 3), dtype=np.uint8)
    view = pano[:, 100:200]
    returned = cv2.remap(images[0], x, y, cv2.INTER_LINEAR, dst=view, borderMode=cv2.BORDER_REPLICATE)
    assert returned is view
    assert np.array_equal(pano[:, 100:200], cv2.remap(images[0], x, y, cv2.INTER_LINEAR,
                                                       borderMode=cv2.BORDER_REPLICATE))
    assert not pano[:, :100].any() and not pano[:, 200:].any()


def test_stitch_into_a_reused_buffer_writes_every_pixel(rig, images):
    table = lut.build_lookup_table(rig, PaperGeometry(), pano_size=PANO)
    out = np.full((*PANO, 3), 0xAB, dtype=np.uint8)
    others = [255 - image for image in images]
    assert table.stitch(others, out=out) is out
    assert np.array_equal(table.stitch(images, out=out), table.stitch(images))
    with pytest.raises(ValueError, match="out must be"):
        table.stitch(images, out=np.zeros((*PANO, 4), dtype=np.uint8))


@pytest.mark.parametrize("geometry", [PaperGeometry(), CalibratedGeometry()], ids=str)
def test_weights_are_normalised_where_covered(rig, geometry):
    table = lut.build_lookup_table(rig, geometry, pano_size=PANO)
    height, width = table.pano_size
    total = np.zeros(PANO, dtype=np.int64)
    for cam, row0, col0, h, w, offset in table.segments:
        total[row0:row0 + h, col0:col0 + w] += table.weights[offset:offset + h * w].reshape(h, w)
    fast = total.ravel()
    fast[table.border_pixels] = lut.WEIGHT_ONE  # recomputed from their own entries
    covered = table.coverage.ravel() > 0  # the calibrated geometry leaves the rig's thin gaps uncovered
    assert np.all(fast[covered] == lut.WEIGHT_ONE) and np.all(fast[~covered] == 0)
    assert table.samples < 1.4 * height * width  # segments hold little besides covered pixels


def test_disk_cache_round_trip_and_memory_cache(rig, images, tmp_path):
    first = lut.get_lookup_table(rig, CalibratedGeometry(math.inf), pano_size=PANO, cache_dir=tmp_path)
    assert lut.get_lookup_table(rig, CalibratedGeometry(math.inf), pano_size=PANO,
                                cache_dir=tmp_path) is first
    files = list(tmp_path.iterdir())
    assert len(files) == 1 and files[0].suffix == ".npz"  # no temporary left behind
    lut.clear_memory_cache()
    loaded = lut.get_lookup_table(rig, CalibratedGeometry(math.inf), pano_size=PANO, cache_dir=tmp_path)
    assert loaded is not first
    assert np.array_equal(loaded.stitch(images), first.stitch(images))
    # A different radius, geometry or rig is a different table.
    other = lut.get_lookup_table(rig, CalibratedGeometry(20.0), pano_size=PANO, cache_dir=tmp_path)
    assert not np.array_equal(other.map1, first.map1)
    lut.get_lookup_table(rig, PaperGeometry(), pano_size=PANO, cache_dir=tmp_path)
    assert len(list(tmp_path.iterdir())) == 3


def test_env_variable_sets_the_default_cache_dir(rig, tmp_path, monkeypatch):
    monkeypatch.setenv("ONEBEV_CACHE_DIR", str(tmp_path / "tables"))
    lut.get_lookup_table(rig, PaperGeometry(), pano_size=PANO)
    assert len(list((tmp_path / "tables").glob("paper-*.npz"))) == 1


def test_corrupt_cache_file_is_rebuilt(rig, images, tmp_path):
    table = lut.get_lookup_table(rig, PaperGeometry(), pano_size=PANO, cache_dir=tmp_path)
    (path,) = tmp_path.iterdir()
    path.write_bytes(path.read_bytes()[:1000])  # a truncated file, as a killed writer would leave
    lut.clear_memory_cache()
    rebuilt = lut.get_lookup_table(rig, PaperGeometry(), pano_size=PANO, cache_dir=tmp_path)
    assert np.array_equal(rebuilt.stitch(images), table.stitch(images))
    assert lut.load_table(path) is not None  # replaced by a good file


def test_unwritable_cache_dir_is_named(rig, tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    with pytest.raises(DataError, match="file/paper-.*cannot write"):
        lut.get_lookup_table(rig, PaperGeometry(), pano_size=PANO, cache_dir=blocker)


def test_image_of_the_wrong_size_names_the_camera(rig, images):
    table = lut.build_lookup_table(rig, PaperGeometry(), pano_size=PANO)
    bad = list(images)
    bad[2] = np.zeros((45, 80, 3), dtype=np.uint8)
    with pytest.raises(DataError, match="CAM_FRONT_LEFT.*80x45.*160x90"):
        table.stitch(bad)


def test_missing_image_names_the_camera(rig, images):
    table = lut.build_lookup_table(rig, CalibratedGeometry(), pano_size=PANO)
    with pytest.raises(DataError, match="CAM_BACK_RIGHT: image is missing"):
        table.stitch(images[:5] + [None])
    with pytest.raises(DataError, match="expected 6"):
        table.stitch(images[:5])
    grey = list(images)
    grey[0] = images[0][..., 0]
    with pytest.raises(DataError, match="CAM_BACK: expected an \\(H, W, 3\\) uint8"):
        table.stitch(grey)


@pytest.mark.parametrize("problem", ["nan", "zero focal"])
def test_degenerate_calibration_names_the_camera(rig, problem):
    cam = rig[4]
    K = cam.intrinsics.copy()
    if problem == "nan":
        K[0, 2] = np.nan
    else:
        K[1, 1] = 0.0
    with pytest.raises(CalibrationError, match="CAM_FRONT_RIGHT"):
        Camera(cam.name, cam.width, cam.height, K, cam.rotation, cam.translation, cam.nominal_fov_deg)


def test_camera_looking_nowhere_is_not_a_black_panorama():
    """A rig whose cameras all look straight up sees no panorama pixel: an error, not a black image."""
    base = nuscenes_rig(IMAGE)
    up = np.eye(3)  # camera z (the optical axis) along ego z
    rig = Rig(tuple(Camera(c.name, c.width, c.height, c.intrinsics, up, c.translation, c.nominal_fov_deg)
                    for c in base))
    with pytest.raises(CalibrationError, match="no camera"):
        lut.build_lookup_table(rig, CalibratedGeometry(), pano_size=PANO)


def test_geometry_name_instead_of_object_and_unknown_kernel(rig, images):
    with pytest.raises(TypeError, match="Geometry"):
        lut.get_lookup_table(rig, "paper")
    table = lut.build_lookup_table(rig, PaperGeometry(), pano_size=PANO)
    with pytest.raises(ValueError, match="kernel"):
        table.stitch(images, kernel="gpu")

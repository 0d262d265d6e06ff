"""The geometry registry: parsing the CLI strings, validation, what the fingerprint, manifest and cache
record of a geometry, the refusal of a rig built for another geometry, and both geometries against the ideal
panorama of a synthetic nuScenes frame."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import given, strategies as st

from stitcher.build import BuildOptions
from stitcher.classes import NUSCENES_CAMERAS
from stitcher.errors import CalibrationError, ConfigError
from stitcher.formats.codec import decode_image
from stitcher.sources.deepaccident import DeepAccidentSource
from stitcher.stitching import lut
from stitcher.stitching.camera import Rig
from stitcher.stitching.camera_subset import CameraSubset
from stitcher.stitching.geometry import (DEFAULT_SPHERE_RADIUS_M, GEOMETRY_NAMES, CalibratedGeometry, PaperGeometry,
                                         resolve)
from stitcher.synth.deepaccident import make_deepaccident
from stitcher.synth.far_scene import far_scene
from stitcher.synth.nuscenes import make_nuscenes
from stitcher.synth.rig import nuscenes_rig

SMALL_IMAGE = (400, 225)
SMALL_PANO = (75, 1200)


def test_resolve_gives_each_geometry_with_its_default() -> None:
    assert GEOMETRY_NAMES == ("paper", "calibrated")
    assert resolve("paper") == PaperGeometry()
    assert resolve("calibrated") == CalibratedGeometry(DEFAULT_SPHERE_RADIUS_M)
    assert DEFAULT_SPHERE_RADIUS_M == 50.0


@pytest.mark.parametrize("text, metres", [("inf", math.inf), ("Infinity", math.inf), ("20", 20.0),
                                          ("2.5", 2.5), ("1e3", 1000.0)])
def test_sphere_radius_text_is_parsed(text: str, metres: float) -> None:
    assert resolve("calibrated", text).sphere_radius_m == metres


@pytest.mark.parametrize("text", ["0", "-5", "nan", "-inf", "fifty", "", "50m"])
def test_bad_sphere_radius_is_one_line_naming_the_field(text: str) -> None:
    with pytest.raises(ConfigError, match=r"^sphere_radius ") as error:
        resolve("calibrated", text)
    assert "\n" not in str(error.value) and error.value.field == "sphere_radius"


@pytest.mark.parametrize("value", [0.0, -1.0, math.nan, "20", True])
def test_library_callers_get_the_same_check(value) -> None:
    with pytest.raises(ConfigError, match=r"^sphere_radius "):
        CalibratedGeometry(value)


def test_paper_refuses_a_radius_and_unknown_names_are_refused() -> None:
    with pytest.raises(ConfigError, match=r"^sphere_radius 20: only the calibrated geometry has a sphere radius$"):
        resolve("paper", "20")
    with pytest.raises(ConfigError, match=r"^geometry fisheye: choose from paper, calibrated$"):
        resolve("fisheye")


def test_manifest_entry() -> None:
    assert PaperGeometry().manifest_entry() == {"geometry": "paper", "sphere_radius_m": None}
    assert CalibratedGeometry().manifest_entry() == {"geometry": "calibrated", "sphere_radius_m": 50.0}
    assert CalibratedGeometry(math.inf).manifest_entry() == {"geometry": "calibrated", "sphere_radius_m": "inf"}


@given(radius=st.one_of(st.just(math.inf), st.floats(0.5, 1e4)))
def test_radius_is_part_of_the_fingerprint(radius: float) -> None:
    """Every radius other than the default changes the build fingerprint; equal radii agree."""
    default = BuildOptions(geometry=CalibratedGeometry()).content()
    chosen = BuildOptions(geometry=CalibratedGeometry(radius)).content()
    assert (chosen == default) == (radius == DEFAULT_SPHERE_RADIUS_M)
    assert BuildOptions(geometry=CalibratedGeometry(radius)).content() == chosen
    assert chosen != BuildOptions(geometry=PaperGeometry()).content()


def test_fingerprint_and_cache_names_of_earlier_builds_are_kept() -> None:
    """paper and calibrated at the default radius fingerprint as they did when the geometry was a string,
    so their OUT folders resume, and their cache files are named as before up to the table format."""
    all_six = CameraSubset.parse(None, NUSCENES_CAMERAS)  # --cameras left out
    for geometry in (PaperGeometry(), CalibratedGeometry()):
        assert BuildOptions(geometry=geometry).content()["geometry"] == geometry.name
        assert "sphere_radius_m" not in BuildOptions(geometry=geometry).content()
        assert BuildOptions(geometry=geometry, cameras=all_six).content() == BuildOptions(geometry=geometry).content()
    # The names stay but for the table format at the end: format-1 files (segments with fixed-point maps,
    # blended through one buffer) are not read as the current layout, they are rebuilt.
    assert lut.TABLE_FORMAT >= 2
    version = f"-v{lut.TABLE_FORMAT}.npz"
    key = ("0123456789abcdef", CalibratedGeometry(), (600, 9600), None)  # None: every camera
    assert lut._cache_name(key) == "calibrated-0123456789abcdef-600x9600-r50m" + version
    assert lut._cache_name(("f", PaperGeometry(), (60, 960), None)) == "paper-f-60x960" + version
    assert lut._cache_name(("f", CalibratedGeometry(math.inf), (60, 960), None)) == "calibrated-f-60x960-inf" + version


def test_build_options_take_a_geometry_object_only() -> None:
    with pytest.raises(TypeError, match="Geometry"):
        BuildOptions(geometry="paper")


def test_library_refuses_a_rig_built_for_another_geometry(tmp_path) -> None:
    """DeepAccident builds one rig per geometry; stitching it with the other geometry is refused."""
    make_deepaccident(tmp_path, scenarios_per_split={"train": 1, "val": 0, "test": 0}, frames_per_scenario=1,
                      image_size=(64, 36), bev_size=40)
    for geometry, other in ((PaperGeometry(), CalibratedGeometry()), (CalibratedGeometry(), PaperGeometry())):
        (frame,) = DeepAccidentSource(tmp_path, geometry=geometry).plan(("train",))["train"]
        assert frame.rig.convention == geometry.rig_convention
        with pytest.raises(CalibrationError, match=f"'{geometry.rig_convention}' convention .* '{other.name}'"):
            lut.get_lookup_table(frame.rig, other, pano_size=(30, 480), cache_dir=tmp_path / "cache")
        with pytest.raises(CalibrationError):
            lut.build_lookup_table(frame.rig, other, pano_size=(30, 480))
    untagged = nuscenes_rig((64, 36))
    assert untagged.convention is None
    for geometry in (PaperGeometry(), CalibratedGeometry()):
        geometry.check_rig(untagged)  # true camera poses fit every geometry


def psnr(a: np.ndarray, b: np.ndarray, where: np.ndarray | None = None) -> float:
    """PSNR in dB over the pixels ``where`` is True (all of them by default)."""
    squared = (a.astype(np.float64) - b.astype(np.float64)) ** 2
    return float(10 * np.log10(255.0**2 / np.mean(squared if where is None else squared[where])))


def test_far_scene_stitches_better_at_infinity_than_at_the_default_radius() -> None:
    """A scene at infinity has no parallax: the sphere at inf matches it, the 50 m sphere shows seams."""
    rig = nuscenes_rig(SMALL_IMAGE)
    images, ideal = far_scene(rig, SMALL_PANO)
    at = {radius: psnr(lut.build_lookup_table(rig, CalibratedGeometry(radius), pano_size=SMALL_PANO)
                        .stitch(images), ideal) for radius in (DEFAULT_SPHERE_RADIUS_M, math.inf)}
    assert at[math.inf] >= 30.0
    assert at[math.inf] >= at[DEFAULT_SPHERE_RADIUS_M] + 6.0, at


def test_rig_convention_is_not_in_the_fingerprint() -> None:
    rig = nuscenes_rig((64, 36))
    assert Rig(rig.cameras, convention="paper").fingerprint() == rig.fingerprint()


@pytest.fixture(scope="module")
def synthetic_frame(tmp_path_factory):
    """(six camera images C1..C6, ideal 600x9600 panorama) of one synchronous synthetic key frame."""
    out = tmp_path_factory.mktemp("synth")
    # Seed 0: a typical frame (seed 3's stands among zebra stripes right by the cameras, whose parallax swamps
    # either geometry: +1.9 dB there, +4.6 to +5.7 dB on seeds 0-2, 4 and 5).
    info = make_nuscenes(out / "root", seed=0, scenes=1, frames_per_scene=1, image_size=SMALL_IMAGE,
                         gt_pano_dir=out / "gt", synchronous=True)
    records = json.loads((out / "root" / info["version"] / "sample_data.json").read_text())
    (ideal,) = sorted((out / "gt").glob("*.png"))
    files = {r["filename"].split("/")[1]: r["filename"] for r in records
             if r["sample_token"] == ideal.stem and r["filename"].startswith("samples/CAM_")}
    images = [decode_image(out / "root" / files[channel]) for channel in NUSCENES_CAMERAS]
    return images, decode_image(ideal)


def test_calibrated_beats_paper_on_a_synthetic_frame(synthetic_frame):
    images, ideal = synthetic_frame
    rig = nuscenes_rig(SMALL_IMAGE)
    table = lut.build_lookup_table(rig, CalibratedGeometry())
    seen = table.coverage > 0  # calibrated leaves the rig's thin gaps black: judged where a camera sees
    paper = psnr(lut.build_lookup_table(rig, PaperGeometry()).stitch(images), ideal, seen)
    calibrated = psnr(table.stitch(images), ideal, seen)
    # 400x225 cameras are 4-5x coarser than the panorama, which caps either method near 22 dB.
    assert calibrated >= paper + 2.0

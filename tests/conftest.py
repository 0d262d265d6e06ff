"""Shared test fixtures: the genuine nuScenes frame shipped in ../shared, a private table cache."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
SCENE_0061 = SHARED / "data" / "nuscenes-scene-0061"


@pytest.fixture(scope="session")
def scene_0061() -> Path:
    """The one-frame genuine nuScenes root (v1.0-mini, scene-0061) with the authors' panorama."""
    if not SCENE_0061.is_dir():
        pytest.fail(f"missing test data {SCENE_0061}: the shared/ folder must sit beside the repository")
    return SCENE_0061


@pytest.fixture(scope="session", autouse=True)
def lut_cache(tmp_path_factory) -> Path:
    """One lookup-table cache for the whole run (also seen by CLI subprocesses), never ~/.cache."""
    cache = tmp_path_factory.mktemp("lut-cache")
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("ONEBEV_CACHE_DIR", str(cache))
        yield cache


@pytest.fixture
def broken_root(synth_root, tmp_path) -> Path:
    """A private copy of the test module's synthetic root (its ``synth_root``) that a test may damage."""
    root = tmp_path / "root"
    shutil.copytree(synth_root, root)
    return root

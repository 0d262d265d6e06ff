"""Shared test fixtures: the genuine nuScenes frame shipped in tests/data, a private table cache."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from hypothesis import settings

from tests.support import private_copy

# CI sets HYPOTHESIS_PROFILE=ci (.ci/run): the same examples on every run, so a red CI reproduces exactly.
settings.register_profile("ci", derandomize=True, database=None, print_blob=True)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "default"))

SCENE_0061 = Path(__file__).resolve().parent / "data" / "nuscenes-scene-0061"


@pytest.fixture(scope="session")
def scene_0061() -> Path:
    """The one-frame genuine nuScenes root (v1.0-mini, scene-0061) with the authors' panorama."""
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
    return private_copy(synth_root, tmp_path)

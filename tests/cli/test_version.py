"""``--version`` of every installed command, and the one place the version is written (pyproject.toml)."""

from __future__ import annotations

import importlib.metadata
import re
from pathlib import Path

import pytest
from click.testing import CliRunner

from cli.synth import main as synth_main
from stitcher.formats.shards import make_manifest

PYPROJECT = Path(__file__).resolve().parents[2] / "pyproject.toml"
COMMANDS = sorted((entry for entry in importlib.metadata.distribution("onebev").entry_points
                   if entry.group == "console_scripts"), key=lambda entry: entry.name)


def pyproject_version() -> str:
    """The ``version`` of pyproject's [project] table."""
    project = PYPROJECT.read_text(encoding="utf-8").split("[project]", 1)[1].split("\n[", 1)[0]
    return re.search(r'^version = "([^"]+)"$', project, re.M)[1]


def pyproject_scripts() -> set[str]:
    """The command names of pyproject's [project.scripts] table."""
    table = PYPROJECT.read_text(encoding="utf-8").split("[project.scripts]", 1)[1].split("\n[", 1)[0]
    return set(re.findall(r"^(onebev-[a-z]+) = ", table, re.M))


def test_the_installed_package_is_the_pyproject_version() -> None:
    """A stale install (pyproject changed, ``pip install -e .`` not rerun) fails here."""
    assert importlib.metadata.version("onebev") == pyproject_version()
    assert {entry.name for entry in COMMANDS} == pyproject_scripts()


@pytest.mark.parametrize("entry", COMMANDS, ids=[entry.name for entry in COMMANDS])
def test_every_command_prints_the_package_version(entry) -> None:
    result = CliRunner().invoke(entry.load(), ["--version"])
    assert result.exit_code == 0, result.output
    assert result.output == f"onebev {importlib.metadata.version('onebev')}\n"


def test_a_subcommand_version_flag_still_names_the_dataset_version(tmp_path) -> None:
    result = CliRunner().invoke(synth_main, ["nuscenes", "--out", str(tmp_path), "--version", "v9"])
    assert result.exit_code == 2 and "'--version': 'v9' is not one of" in result.output


def test_manifests_record_the_package_version() -> None:
    manifest = make_manifest(dataset="nuscenes-360", classes=["drivable_area"], splits={}, skipped=[], source={},
                             panorama={"height": 8, "width": 128, "codec": "jpeg", "quality": 95, "geometry": "paper"},
                             bev={"size": [2, 2], "resolution_m": 50.0, "range_m": [-50, 50, -50, 50]})
    assert manifest["tool"] == {"name": "onebev", "version": importlib.metadata.version("onebev")}

"""``--version`` of every command pyproject.toml declares, and the one place the version is written (pyproject)."""

from __future__ import annotations

import importlib
import importlib.metadata
import re
from pathlib import Path

import pytest
from click.testing import CliRunner

from cli.synth import main as synth_main
from stitcher.formats.shards import make_manifest

PYPROJECT = Path(__file__).resolve().parents[2] / "pyproject.toml"


def pyproject_version() -> str:
    """The ``version`` of pyproject's [project] table."""
    project = PYPROJECT.read_text(encoding="utf-8").split("[project]", 1)[1].split("\n[", 1)[0]
    return re.search(r'^version = "([^"]+)"$', project, re.M)[1]


def pyproject_scripts() -> dict[str, str]:
    """The command names of pyproject's [project.scripts] table and their ``module:function``."""
    table = PYPROJECT.read_text(encoding="utf-8").split("[project.scripts]", 1)[1].split("\n[", 1)[0]
    return dict(re.findall(r'^(onebev-[a-z]+) = "([a-z_.]+:[a-z_]+)"$', table, re.M))


def command(target: str):
    """The click command a ``module:function`` entry point names."""
    module, function = target.split(":")
    return getattr(importlib.import_module(module), function)


def test_pyproject_declares_every_command_of_the_cli_package() -> None:
    """Each ``cli`` module with a ``main`` is a declared command, and each declared command is such a ``main``."""
    modules = {path.stem for path in PYPROJECT.with_name("cli").glob("*.py")
               if re.search(r"^def main\(", path.read_text(encoding="utf-8"), re.M)}
    assert {target.split(":")[0] for target in pyproject_scripts().values()} == {f"cli.{m}" for m in modules}
    assert len(pyproject_scripts()) == len(modules)  # one command name per module


@pytest.mark.parametrize("name", sorted(pyproject_scripts()))
def test_every_command_prints_the_package_version(name) -> None:
    result = CliRunner().invoke(command(pyproject_scripts()[name]), ["--version"])
    assert result.exit_code == 0, result.output
    assert result.output == f"onebev {pyproject_version()}\n"


def test_a_subcommand_version_flag_still_names_the_dataset_version(tmp_path) -> None:
    result = CliRunner().invoke(synth_main, ["nuscenes", "--out", str(tmp_path), "--version", "v9"])
    assert result.exit_code == 2 and "'--version': 'v9' is not one of" in result.output


def test_manifests_record_the_package_version() -> None:
    manifest = make_manifest(dataset="nuscenes-360", classes=["drivable_area"], splits={}, skipped=[], source={},
                             panorama={"height": 8, "width": 128, "codec": "jpeg", "quality": 95, "geometry": "paper"},
                             bev={"size": [2, 2], "resolution_m": 50.0, "range_m": [-50, 50, -50, 50]})
    assert manifest["tool"] == {"name": "onebev", "version": importlib.metadata.version("onebev")}

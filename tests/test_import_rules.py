"""The README's import rules, read off every module's source: ``stitcher/`` never imports torch,
``onebev_model/`` imports only the shard formats of ``stitcher`` and neither library prints, exits or
imports the CLI's click."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
MODEL_MAY_IMPORT = {"stitcher.shards", "stitcher.errors", "stitcher.atomic", "stitcher.codec"}
"""What ``onebev_model`` may import from ``stitcher``: the shard format and its writer, decoder and errors."""


def modules(package: str) -> list[Path]:
    return sorted((ROOT / package).rglob("*.py"))


def imported(path: Path) -> set[str]:
    """Every module name an ``import`` or ``from ... import`` statement of the file names (at any depth)."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
    return names


def calls(path: Path) -> set[str]:
    """Names of the plain and attribute calls in the file: ``print``, ``sys.exit``, ..."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Call):
            function = node.func
            if isinstance(function, ast.Name):
                found.add(function.id)
            elif isinstance(function, ast.Attribute) and isinstance(function.value, ast.Name):
                found.add(f"{function.value.id}.{function.attr}")
    return found


def top(name: str) -> str:
    return name.split(".")[0]


@pytest.mark.parametrize("path", modules("stitcher"), ids=lambda p: str(p.relative_to(ROOT)))
def test_stitcher_knows_nothing_of_torch_or_the_cli(path):
    assert not {top(n) for n in imported(path)} & {"torch", "triton", "onebev_model", "cli"}, imported(path)


@pytest.mark.parametrize("path", modules("onebev_model"), ids=lambda p: str(p.relative_to(ROOT)))
def test_the_model_reads_only_the_shard_formats_of_stitcher(path):
    from_stitcher = {n for n in imported(path) if top(n) == "stitcher"}
    assert from_stitcher <= MODEL_MAY_IMPORT, from_stitcher - MODEL_MAY_IMPORT
    assert "cli" not in {top(n) for n in imported(path)}


@pytest.mark.parametrize("path", modules("stitcher") + modules("onebev_model"), ids=lambda p: str(p.relative_to(ROOT)))
def test_libraries_never_print_or_exit(path):
    assert not calls(path) & {"print", "exit", "quit", "sys.exit", "os._exit"}
    assert "click" not in {top(n) for n in imported(path)}


def test_the_rules_can_fail(tmp_path):
    offender = tmp_path / "offender.py"
    offender.write_text("import sys\nfrom stitcher.lut import get_lookup_table\n\ndef f():\n"
                        "    import torch.nn\n    print('x')\n    sys.exit(1)\n")
    assert {"stitcher.lut", "torch.nn"} <= imported(offender)
    assert {"print", "sys.exit"} <= calls(offender)

"""The README's import rules, read off every module's source: ``stitcher/`` never imports torch, its
subpackages import only the layers beneath them, ``onebev_model/`` imports only ``stitcher.formats`` (and
``stitcher.errors``), and neither library prints, exits or imports the CLI's click."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
MODEL_MAY_IMPORT = {"stitcher.formats", "stitcher.errors"}
"""What ``onebev_model`` may import from ``stitcher``: the on-disk contract and the error types."""
BASE = {"stitcher.errors", "stitcher.classes"}
LAYERS = {
    "stitcher.formats": {"stitcher.errors", "stitcher.formats"},
    "stitcher.stitching": BASE | {"stitcher.formats", "stitcher.stitching"},
    "stitcher.sources": BASE | {"stitcher.formats", "stitcher.stitching", "stitcher.sources"},
    "stitcher.reports": BASE | {"stitcher.formats", "stitcher.stitching", "stitcher.sources", "stitcher.reports"},
}
"""What each stitcher subpackage may import from ``stitcher`` (the layers beneath it and itself)."""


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


def package(name: str) -> str:
    """``stitcher.formats.shards`` -> ``stitcher.formats``; top-level modules and other packages stay as named."""
    return ".".join(name.split(".")[:2])


def stitcher_packages(path: Path) -> set[str]:
    return {package(n) for n in imported(path) if top(n) == "stitcher"}


@pytest.mark.parametrize("path", modules("stitcher"), ids=lambda p: str(p.relative_to(ROOT)))
def test_stitcher_knows_nothing_of_torch_or_the_cli(path):
    assert not {top(n) for n in imported(path)} & {"torch", "triton", "onebev_model", "cli"}, imported(path)


@pytest.mark.parametrize("path", modules("onebev_model"), ids=lambda p: str(p.relative_to(ROOT)))
def test_the_model_reads_only_the_shard_formats_of_stitcher(path):
    from_stitcher = stitcher_packages(path)
    assert from_stitcher <= MODEL_MAY_IMPORT, from_stitcher - MODEL_MAY_IMPORT
    assert "cli" not in {top(n) for n in imported(path)}


@pytest.mark.parametrize("path", [p for layer in LAYERS for p in modules(layer.replace(".", "/"))],
                         ids=lambda p: str(p.relative_to(ROOT)))
def test_each_stitcher_layer_imports_only_the_layers_beneath_it(path):
    layer = package(".".join(path.relative_to(ROOT).with_suffix("").parts))
    assert stitcher_packages(path) <= LAYERS[layer], stitcher_packages(path) - LAYERS[layer]


@pytest.mark.parametrize("path", modules("stitcher") + modules("onebev_model"), ids=lambda p: str(p.relative_to(ROOT)))
def test_libraries_never_print_or_exit(path):
    assert not calls(path) & {"print", "exit", "quit", "sys.exit", "os._exit"}
    assert "click" not in {top(n) for n in imported(path)}


def test_the_rules_can_fail(tmp_path):
    offender = tmp_path / "offender.py"
    offender.write_text("import sys\nfrom stitcher.stitching.lut import get_lookup_table\n\ndef f():\n"
                        "    import torch.nn\n    print('x')\n    sys.exit(1)\n")
    assert {"stitcher.stitching.lut", "torch.nn"} <= imported(offender)
    assert stitcher_packages(offender) == {"stitcher.stitching"}
    assert not stitcher_packages(offender) <= LAYERS["stitcher.formats"]
    assert {"print", "sys.exit"} <= calls(offender)

"""Every script ``make bench`` runs resolves its imports (from the libraries and from the other benches) and
has the ``main`` and one-line summary that its ``--help`` prints: a renamed helper in one bench must not stop
``make bench`` half way."""

from __future__ import annotations

import importlib
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[2] / "bench"
SCRIPTS = sorted(BENCH.glob("bench_*.py"))


def test_make_bench_has_scripts_to_run():
    assert len(SCRIPTS) >= 10


@pytest.mark.parametrize("script", SCRIPTS, ids=lambda path: path.stem)
def test_bench_script_imports_and_has_a_main(script, monkeypatch):
    monkeypatch.syspath_prepend(str(BENCH))  # as `python bench/<script>.py` runs it
    module = importlib.import_module(script.stem)
    assert callable(getattr(module, "main", None)), f"{script.name} has no main()"
    assert module.__doc__ and module.__doc__.splitlines()[0].strip(), f"{script.name} has no summary line"

"""Every script under ``bench/`` can be found and run: ``make bench`` runs it (or a make target of its own does,
or the README says how), and it resolves its imports (from the libraries and from the other benches) and has
the ``main`` and one-line summary that its ``--help`` prints: a renamed helper in one bench must not stop
``make bench`` half way."""

from __future__ import annotations

import importlib
import re
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
BENCH = REPO / "bench"
SCRIPTS = sorted(BENCH.glob("bench_*.py"))
LIBRARY = "bench/benchlib.py"  # imported by the benches, never run


MAKEFILE = (REPO / "Makefile").read_text()
BENCH_RECIPE = MAKEFILE.split("\nbench: setup\n", 1)[1].split("\n\n", 1)[0]


def make_bench_runs() -> set[str]:
    """The scripts the Makefile's ``bench`` recipe runs: its loop's glob, less the scripts the loop skips."""
    pattern = re.search(r"for script in (\S+); do", BENCH_RECIPE)[1]
    skipped = set(re.findall(r'\[ "\$\$script" = (\S+) \] && continue', BENCH_RECIPE))
    return {str(path.relative_to(REPO)) for path in REPO.glob(pattern)} - skipped


def test_every_bench_script_is_run_by_make_bench_or_has_its_own_way_in():
    runs = make_bench_runs()
    others = MAKEFILE.replace(BENCH_RECIPE, "") + (REPO / "README.md").read_text()  # other targets, documentation
    for path in sorted(BENCH.glob("*.py")):
        script = str(path.relative_to(REPO))
        if script != LIBRARY:
            assert script in runs or script in others, f"{script}: neither make bench, a make target nor the README"
    assert "bench/bench_learning.py" not in runs  # 25 minutes: `make bench-learning` only


@pytest.mark.parametrize("script", SCRIPTS, ids=lambda path: path.stem)
def test_bench_script_imports_and_has_a_main(script, monkeypatch):
    monkeypatch.syspath_prepend(str(BENCH))  # as `python bench/<script>.py` runs it
    module = importlib.import_module(script.stem)
    assert callable(getattr(module, "main", None)), f"{script.name} has no main()"
    assert module.__doc__ and module.__doc__.splitlines()[0].strip(), f"{script.name} has no summary line"

"""Starts the Triton interpreter worker as soon as its tests are collected.

The worker (`scan_triton_worker.py`) keeps one core busy for about a minute. Started when collection
ends, it runs beside the tests collected before it instead of after them, and the fixture of
`test_triton_scan.py` (`interpreted`) only waits for its results.
"""
from __future__ import annotations

import atexit
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import NamedTuple

import pytest

WORKER = Path(__file__).with_name("scan_triton_worker.py")


class _Run(NamedTuple):
    process: subprocess.Popen
    results: Path
    stderr: Path


_run: _Run | None = None


def pytest_collection_finish(session: pytest.Session) -> None:
    """Start the worker if a test that will run (after -k, -m and the like) needs its results."""
    if not session.config.option.collectonly and any("interpreted" in getattr(item, "fixturenames", ())
                                                     for item in session.items):
        start_worker()


def start_worker() -> _Run:
    """The worker's run, started on the first call."""
    global _run
    if _run is None:
        folder = Path(tempfile.mkdtemp(prefix="onebev-triton-"))
        atexit.register(shutil.rmtree, folder, ignore_errors=True)
        results, stderr = folder / "results.json", folder / "stderr.txt"
        env = {**os.environ, "TRITON_INTERPRET": "1", "OMP_NUM_THREADS": "1"}
        env.pop("ONEBEV_SCAN_BACKEND", None)
        # stderr to a file, not a pipe: nobody reads a pipe until the tests run, and a full one would stall it.
        with open(stderr, "w") as log:
            process = subprocess.Popen([sys.executable, str(WORKER), str(results)], env=env,
                                       stdout=subprocess.DEVNULL, stderr=log)
        atexit.register(process.kill)  # a session that ends before the fixture waits
        _run = _Run(process, results, stderr)
    return _run


@pytest.fixture(scope="session")
def interpreted() -> dict:
    """The worker's results: {case: {"y": rel. error, "du": ..., "<name>_finite": bool, "dtype": str}, ...}."""
    run = start_worker()
    returncode = run.process.wait(timeout=600)
    if returncode != 0:
        pytest.fail(f"{WORKER.name} failed ({returncode}):\n{run.stderr.read_text()[-4000:]}")
    return json.loads(run.results.read_text())["results"]

"""bench/gpu_check.py rehearsed on the CPU (--device cpu --small), as the GPU machine would run it:
from the source tree, with the nuScenes devkit (and the packages only the builds need) unimportable."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

REPO = Path(__file__).resolve().parents[2]
SCRIPT = REPO / "bench" / "gpu_check.py"
# Not on the GPU machine: any import of them (directly or through stitcher) fails the run.
ABSENT = ("nuscenes", "pyquaternion", "shapely")


def run_check(*args: str) -> subprocess.CompletedProcess:
    guard = (f"import runpy, sys\nfor name in {ABSENT!r}: sys.modules[name] = None\n"
             f"sys.argv = [{str(SCRIPT)!r}, *{list(args)!r}]\nrunpy.run_path(sys.argv[0], run_name='__main__')\n")
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1", "NUMBA_NUM_THREADS": "1"}
    env.pop("ONEBEV_SCAN_BACKEND", None)
    return subprocess.run([sys.executable, "-c", guard], cwd=REPO, env=env, capture_output=True, text=True,
                          timeout=600)


def test_small_cpu_rehearsal_runs_every_item_and_writes_the_json(tmp_path):
    run = run_check("--out", str(tmp_path), "--device", "cpu", "--small")
    assert run.returncode == 0, run.stderr[-3000:]
    results = json.loads((tmp_path / "gpu_check.json").read_text())
    scans = results["scan"]
    for shape in ("stage1", "mvt"):
        assert scans[f"{shape}/torch"]["fwd_s"] > 0 and scans[f"{shape}/numba"]["fwd_bwd_s"] > 0
        assert scans[f"{shape}/numba"]["fwd_bwd_speedup_vs_torch"] > 0
    assert all(scans[f"error/{name}"]["max_rel_error"] < 1e-5 for name in ("torch", "numba"))
    assert results["step"]["step_s"] > 0 and results["step"]["loss_first"] > 0
    assert all(results["agreement"][key] < 1e-6 for key in results["agreement"] if key != "input")
    train = results["train"]
    assert (train["iterations"], train["global_batch"], train["accum_steps"]) == (4, 2, 1)
    assert train["samples_per_s"] > 0 and 0 <= train["wait_share"] < 1
    assert results["scan_backend_default"] == "numba" and results["load_average_end"]
    assert "torch chunked time / this" in run.stdout and f"wrote {tmp_path / 'gpu_check.json'}" in run.stdout


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the error given when no GPU is present")
def test_asking_for_a_missing_gpu_is_a_usage_error(tmp_path):
    run = run_check("--out", str(tmp_path))
    assert run.returncode == 2 and "--device cuda" in run.stderr and not (tmp_path / "gpu_check.json").exists()

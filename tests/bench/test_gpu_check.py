"""bench/gpu_check.py rehearsed on the CPU (--device cpu --small), as the GPU machine would run it:
from the source tree, with the nuScenes devkit (and the packages only the builds need) unimportable.
Also: a failing item, a killed run and a spent budget each leave every other result in gpu_check.json."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch

REPO = Path(__file__).resolve().parents[2]
SCRIPT = REPO / "bench" / "gpu_check.py"
# Not on the GPU machine: any import of them (directly or through stitcher) fails the run.
ABSENT = ("nuscenes", "pyquaternion", "shapely")


def run_check(*args: str, plant: str = "") -> subprocess.CompletedProcess:
    """Run the check's main(); ``plant``: code run first with the script imported as module ``gpu_check``."""
    guard = (f"import sys\nfor name in {ABSENT!r}: sys.modules[name] = None\n"
             f"sys.path.insert(0, {str(SCRIPT.parent)!r})\nimport gpu_check\n{plant}\n"
             f"sys.argv = [{str(SCRIPT)!r}, *{list(args)!r}]\ngpu_check.main()\n")
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1", "NUMBA_NUM_THREADS": "1"}
    env.pop("ONEBEV_SCAN_BACKEND", None)
    return subprocess.run([sys.executable, "-c", guard], cwd=REPO, env=env, capture_output=True, text=True,
                          timeout=600)


def test_small_cpu_rehearsal_runs_every_item_and_writes_the_json(tmp_path):
    run = run_check("--out", str(tmp_path), "--device", "cpu", "--small")
    assert run.returncode == 0, run.stderr[-3000:]
    results = json.loads((tmp_path / "gpu_check.json").read_text())
    assert {state["status"] for state in results["items"].values()} == {"ok"} and len(results["items"]) == 9
    scans = results["scan"]
    for shape in ("stage1", "mvt"):
        torch_row, numba_row = scans[f"{shape}/torch"], scans[f"{shape}/numba"]
        assert torch_row["repeats"] == torch_row["planned_repeats"]  # no budget given: nothing cut
        for timing in ("fwd", "fwd_bwd"):  # each ratio is the torch chunked scan's time over this backend's
            assert numba_row[f"{timing}_speedup_vs_torch"] == pytest.approx(torch_row[f"{timing}_s"]
                                                                            / numba_row[f"{timing}_s"])
        # y and all 7 gradients of the timed runs, against the chunked torch scan's
        errors = scans[f"{shape}/numba"]["rel_error_vs_torch"]
        assert len(errors) == 8 and max(errors.values()) == scans[f"{shape}/numba"]["max_rel_error_vs_torch"] < 1e-5
    assert all(scans[f"error/{name}"]["max_rel_error"] < 1e-5 for name in ("torch", "numba"))
    step = results["step"]
    assert step["steps"] >= 1 and step["input"] == [32, 512] and step["loss_first"] > step["loss_last"] > 0
    assert all(results["agreement"][key] < 1e-6 for key in results["agreement"] if key != "input")
    train = results["train"]
    assert (train["iterations"], train["global_batch"], train["accum_steps"], train["cut"]) == (4, 2, 1, "")
    assert train["planned_iterations"] == 4 and 0 <= train["wait_share"] < 1
    assert train["wait_median_s"] <= train["wait_max_s"]
    assert train["tensorboard"] in ("events written", "not installed")
    assert results["scan_backend_default"] == "numba" and len(results["load_average"]) == 2
    assert "torch chunked time / this" in run.stdout and f"wrote {tmp_path / 'gpu_check.json'}" in run.stdout
    assert re.search(r"^\[ +[\d.]+ s\] train: ok in [\d.]+ s$", run.stdout, re.MULTILINE)
    table = (tmp_path / "gpu_check.txt").read_text()
    assert "vs torch chunked, max rel. error of y and every gradient" in table and table in run.stdout


def test_a_failing_item_leaves_the_other_items_results(tmp_path):
    plant = "def boom(check):\n    raise RuntimeError('planted\\nsecond line')\ngpu_check.check_step = boom"
    run = run_check("--out", str(tmp_path), "--device", "cpu", "--small", "--items", "scan/error,step,agreement",
                    plant=plant)
    assert run.returncode == 1, run.stderr[-3000:]
    results = json.loads((tmp_path / "gpu_check.json").read_text())
    items = results["items"]
    assert list(items) == ["scan/error/torch", "scan/error/numba", "step", "agreement"]
    assert items["step"]["status"] == "error" and items["step"]["error"] == "RuntimeError: planted"
    assert "in boom" in items["step"]["traceback"] and "step" not in results
    assert items["agreement"]["status"] == "ok" and results["agreement"]["logits"] < 1e-6
    assert results["scan"]["error/numba"]["max_rel_error"] < 1e-5
    assert "step: ERROR RuntimeError: planted" in run.stdout and "items that failed: step" in run.stdout
    assert re.search(r"^item step +ERROR RuntimeError: planted", (tmp_path / "gpu_check.txt").read_text(), re.MULTILINE)


def test_a_run_killed_in_an_item_keeps_what_came_before(tmp_path):
    plant = "import os\ngpu_check.check_agreement = lambda check: os._exit(9)"
    run = run_check("--out", str(tmp_path), "--device", "cpu", "--small", "--items", "step,agreement", plant=plant)
    assert run.returncode == 9
    results = json.loads((tmp_path / "gpu_check.json").read_text())
    assert results["items"]["step"]["status"] == "ok" and results["step"]["loss_first"] > results["step"]["loss_last"]
    assert results["items"]["agreement"]["status"] == "running"
    assert "agreement: start" in run.stdout


def test_what_does_not_fit_the_budget_is_skipped_and_said(tmp_path):
    run = run_check("--out", str(tmp_path), "--device", "cpu", "--small", "--budget", "0", "--items", "step")
    assert run.returncode == 0, run.stderr[-3000:]
    results = json.loads((tmp_path / "gpu_check.json").read_text())
    assert results["items"]["step"] == {"status": "skipped", "reason": "needs at least 0 s, 0 s of the budget left"}
    assert "step: skipped (needs at least 0 s, 0 s of the budget left)" in run.stdout


def test_an_unknown_item_is_a_usage_error(tmp_path):
    run = run_check("--out", str(tmp_path), "--device", "cpu", "--small", "--items", "stepp")
    assert run.returncode != 0 and "unknown item(s) stepp" in run.stderr


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the error given when no GPU is present")
def test_asking_for_a_missing_gpu_is_a_usage_error(tmp_path):
    run = run_check("--out", str(tmp_path))
    assert run.returncode == 2 and "--device cuda" in run.stderr and not (tmp_path / "gpu_check.json").exists()

"""bench/triton_registers.py: the scans it compiles are the model's, and at the paper presets' launches the
installed triton's kernels, compiled for sm_90 on this CPU, fit their registers."""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from onebev_model import build_model, ss2d
from onebev_model.model_config import preset_config

REPO = Path(__file__).resolve().parents[2]
SCRIPT = REPO / "bench" / "triton_registers.py"


@pytest.fixture(scope="module")
def registers_module():
    spec = importlib.util.spec_from_file_location("triton_registers", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_script_has_a_main_and_a_summary_line(registers_module):
    assert callable(registers_module.main) and registers_module.__doc__.splitlines()[0].strip()


def test_preset_scans_are_the_scans_a_forward_runs(registers_module, monkeypatch):
    called = set()

    def record(u, delta, A, B, C, **kwargs):
        called.add((u.shape[0], u.shape[1], B.shape[1], B.shape[2], u.shape[2]))
        return torch.zeros_like(u)

    monkeypatch.setattr(ss2d, "selective_scan_fn", record)
    model = build_model("onebev-tiny").eval()
    with torch.no_grad():
        model(torch.rand(1, 3, *model.config.input_size))
    assert {tuple(scan[1:]) for scan in registers_module.preset_scans(model.config, batch=1)} == called


def test_paper_scans_are_the_issues_shapes(registers_module):
    scans = {scan.name: scan for scan in registers_module.preset_scans(preset_config("onebev-nuscenes"))}
    assert tuple(scans["stage0"][1:]) == (2, 768, 4, 16, 36_000) and tuple(scans["mvt"][1:]) == (2, 512, 4, 16, 40_000)


@pytest.mark.skipif(importlib.util.find_spec("triton") is None, reason="triton is not installed")
def test_kernels_compiled_for_sm90_spill_nothing_at_the_paper_presets(tmp_path):
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}
    run = subprocess.run([sys.executable, str(SCRIPT), "--json", str(tmp_path / "registers.json")], cwd=REPO,
                         env=env, capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr[-3000:]
    (result,) = json.loads((tmp_path / "registers.json").read_text())
    kernels = {(k["kernel"], k["steps"], k["block_d"]): k for k in result["kernels"]}
    assert set(kernels) == {(kernel, steps, block) for kernel in ("forward", "backward")
                            for steps, block in ((128, 2), (64, 4), (32, 8))}
    for k in kernels.values():
        assert k["registers"] <= 255 and k["spill_stores"] == k["spill_loads"] == 0, k
    assert all(k["atomics"] and all(".relaxed." in op for op in k["atomics"])
               for key, k in kernels.items() if key[0] == "backward")
    assert "no kernel spills at any of these launches" in run.stdout

"""The Triton selective scan: its kernels on CPU under Triton's interpreter, and backend selection.

TRITON_INTERPRET=1 has to be set before triton is imported, so the kernels run in one subprocess
(`scan_triton_worker.py`, started by this folder's conftest) that computes every case's errors
against the float64 sequential reference; the tests here judge those numbers (fixture
`interpreted`). The selection tests run in this process and do not import triton.
"""
from __future__ import annotations

import pytest
import torch

import onebev_model.scan as scan
from onebev_model.scan import scan_backend, selective_scan_fn
from tests.onebev_model.scan.scan_triton_worker import CASES, CHUNKED_CASES, CONTENDED_CASES
from tests.support import make_inputs

FLOAT32_RTOL = 1e-4


def assert_within(errors: dict, rtol: float, names: set[str]) -> None:
    measured = {k for k in errors if k != "dtype" and not k.endswith("_finite")}
    assert measured == names
    for name in names:
        assert errors[f"{name}_finite"], f"{name} has non-finite values"
        assert errors[name] <= rtol, f"{name}: relative error {errors[name]:.3g} > {rtol:g}"


def gradient_names(extras: bool) -> set[str]:
    return {"y", "du", "ddelta", "dA", "dB", "dC"} | ({"dD", "dz", "ddelta_bias"} if extras else set())


@pytest.mark.parametrize("case", CASES, ids=[case.name for case in CASES])
def test_float32_forward_and_gradients_match_float64_reference(interpreted: dict, case) -> None:
    errors = interpreted[case.name]
    assert errors["dtype"] == "float32"
    assert_within(errors, FLOAT32_RTOL, gradient_names(case.extras))


@pytest.mark.parametrize("name", list(CHUNKED_CASES))
def test_default_chunk_matches_reference(interpreted: dict, name: str) -> None:
    assert_within(interpreted[name], FLOAT32_RTOL, gradient_names(True))


@pytest.mark.parametrize("name", list(CONTENDED_CASES))
def test_programs_sharing_a_group_accumulate_its_gradients(interpreted: dict, name: str) -> None:
    """Several programs per B/C group: dB and dC are the sums of their `tl.atomic_add`s (the model's case)."""
    errors = dict(interpreted[name])
    assert errors.pop("programs_per_group") >= 4
    assert_within(errors, FLOAT32_RTOL, gradient_names(True))


def test_kernels_launch_under_the_tensors_device(interpreted: dict) -> None:
    assert interpreted["device_guard"] == {"cuda_guard": "torch.cuda.device", "cuda_index": 1,
                                           "cpu_guard": "nullcontext"}


def test_float64_kernels_are_exact_to_rounding(interpreted: dict) -> None:
    assert interpreted["float64"]["dtype"] == "float64"
    assert_within(interpreted["float64"], 1e-12, gradient_names(True))


def test_large_steps_stay_finite_and_accurate(interpreted: dict) -> None:
    assert_within(interpreted["large_steps"], FLOAT32_RTOL, gradient_names(True))


def test_bfloat16_inputs_return_bfloat16_computed_in_float32(interpreted: dict) -> None:
    assert interpreted["bf16_dtype"] == "bfloat16"
    assert interpreted["bf16_equals_float32_cast"]


def test_tests_scan_agrees_with_the_interpreters_own(interpreted: dict) -> None:
    """The worker's faster interpreter scan changes rounding only (log-depth vs sequential order)."""
    assert interpreted["stock_interpreter_scan"] <= 1e-6


def test_triton_on_cpu_without_interpreter_is_a_clear_error(monkeypatch) -> None:
    monkeypatch.delenv("TRITON_INTERPRET", raising=False)
    inputs = {k: None if v is None else v.detach().float() for k, v in make_inputs(length=8).items()}
    with pytest.raises(ValueError, match="TRITON_INTERPRET=1"):
        selective_scan_fn(**inputs, backend="triton")


def test_cuda_prefers_mamba_then_triton_then_torch(monkeypatch) -> None:
    monkeypatch.delenv("ONEBEV_SCAN_BACKEND", raising=False)
    assert scan._mamba_selective_scan() is None  # not installed here
    assert scan_backend("cuda") == "triton"
    assert scan_backend("cpu") == "numba"
    monkeypatch.setattr(scan, "_mamba_selective_scan", lambda: object())
    assert scan_backend("cuda") == "mamba_ssm"
    monkeypatch.setattr(scan, "_mamba_selective_scan", lambda: None)
    monkeypatch.setattr(scan, "_triton_installed", lambda: False)
    assert scan_backend("cuda") == "torch"
    with pytest.raises(ValueError, match="triton package"):
        selective_scan_fn(**make_inputs(length=8), backend="triton")


def test_environment_variable_forces_a_backend(monkeypatch) -> None:
    inputs = make_inputs(length=30)
    monkeypatch.setenv("ONEBEV_SCAN_BACKEND", "torch")
    assert scan_backend("cpu") == scan_backend("cuda") == "torch"
    forced = selective_scan_fn(**inputs, delta_softplus=True)
    assert torch.equal(forced, selective_scan_fn(**inputs, delta_softplus=True, backend="torch"))
    assert not torch.equal(forced, selective_scan_fn(**inputs, delta_softplus=True, backend="numba"))
    monkeypatch.setenv("ONEBEV_SCAN_BACKEND", "triton")
    monkeypatch.delenv("TRITON_INTERPRET", raising=False)
    with pytest.raises(ValueError, match="TRITON_INTERPRET"):
        selective_scan_fn(**inputs)
    monkeypatch.setenv("ONEBEV_SCAN_BACKEND", "fast")
    with pytest.raises(ValueError, match="ONEBEV_SCAN_BACKEND='fast'"):
        scan_backend("cpu")

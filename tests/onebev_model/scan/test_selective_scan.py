"""The selective scan (numba CPU kernel and torch chunked scan) against the plain sequential recurrence.

Ground truth is `selective_scan_reference` with autograd straight through its step loop, in float64.
"""
from __future__ import annotations

import functools
import math

import pytest
import torch
from hypothesis import given, settings, strategies as st

from onebev_model.scan import scan_backend, selective_scan_fn, selective_scan_reference
from tests.support import ARG_NAMES, make_inputs, scan_and_grads

BACKENDS = ("numba", "torch")


def assert_close_relative(actual: torch.Tensor, expected: torch.Tensor, rtol: float, what: str) -> None:
    """max |actual - expected| <= rtol * max |expected| (scale-free, robust to tiny entries)."""
    scale = expected.abs().max().item() or 1.0
    err = (actual.double() - expected.double()).abs().max().item()
    assert err <= rtol * scale, f"{what}: max error {err:.3g} vs scale {scale:.3g}"


def assert_matches_reference(backend: str, inputs: dict, rtol: float = 1e-10, **kwargs) -> None:
    softplus = kwargs.pop("delta_softplus", False)
    y_ref, g_ref = scan_and_grads(selective_scan_reference, inputs, delta_softplus=softplus)
    y, g = scan_and_grads(selective_scan_fn, inputs, delta_softplus=softplus, backend=backend, **kwargs)
    assert y.dtype == inputs["u"].dtype
    assert_close_relative(y, y_ref, rtol, "y")
    for name, grad in g_ref.items():
        assert_close_relative(g[name], grad, rtol, f"d{name}")


# Per length, one chunk size that divides it and one that does not (or exceeds it).
CHUNKS = {1: (1, 4), 7: (7, 3), 64: (8, 10), 100: (10, 32), 257: (257, 16)}


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("length,chunk", [(n, c) for n, cs in CHUNKS.items() for c in cs])
@pytest.mark.parametrize("full", [True, False], ids=["grouped+D+z+bias+softplus", "plain"])
def test_forward_and_gradients_match_reference(backend: str, length: int, chunk: int, full: bool) -> None:
    inputs = make_inputs(length=length, groups=3 if full else 1, extras=full, softplus=full)
    assert_matches_reference(backend, inputs, chunk_size=chunk, delta_softplus=full)


@pytest.mark.parametrize("backend", BACKENDS)
def test_gradcheck(backend: str) -> None:
    inputs = make_inputs(batch=1, dim=4, groups=2, n_state=3, length=6, softplus=True, seed=3)

    def scan(*tensors: torch.Tensor) -> torch.Tensor:
        return selective_scan_fn(*tensors, delta_softplus=True, chunk_size=4, backend=backend)

    assert torch.autograd.gradcheck(scan, tuple(inputs[k] for k in ARG_NAMES))


@pytest.mark.parametrize("backend", BACKENDS)
def test_float32_inputs_match_float64(backend: str) -> None:
    exact = make_inputs(length=257, dim=8, groups=2, n_state=16, softplus=True)
    single = {k: v.detach().float().requires_grad_() for k, v in exact.items()}
    y64, g64 = scan_and_grads(selective_scan_fn, exact, delta_softplus=True, backend=backend)
    y32, g32 = scan_and_grads(selective_scan_fn, single, delta_softplus=True, backend=backend)
    assert y32.dtype == torch.float32
    assert_close_relative(y32, y64, 1e-5, "y")
    for name in g64:
        assert_close_relative(g32[name], g64[name], 1e-5, f"d{name}")


def test_half_precision_input_returns_its_dtype_computed_in_float32() -> None:
    inputs = make_inputs(length=50, extras=False, dtype=torch.bfloat16)
    y = selective_scan_fn(**inputs)
    as_float = selective_scan_fn(**{k: None if v is None else v.float() for k, v in inputs.items()})
    assert y.dtype == torch.bfloat16
    assert torch.equal(y, as_float.to(torch.bfloat16))


@settings(max_examples=30, deadline=None)
@given(
    batch=st.integers(1, 2),
    groups=st.integers(1, 3),
    per_group=st.integers(1, 3),
    n_state=st.integers(1, 5),
    length=st.integers(1, 40),
    chunk=st.one_of(st.none(), st.integers(1, 45)),
    extras=st.booleans(),
    softplus=st.booleans(),
    seed=st.integers(0, 2**16),
    backend=st.sampled_from(BACKENDS),
)
def test_random_shapes_match_reference(
    batch, groups, per_group, n_state, length, chunk, extras, softplus, seed, backend
) -> None:
    inputs = make_inputs(batch, groups * per_group, groups, n_state, length, extras=extras, softplus=softplus,
                         seed=seed)
    if not softplus:  # the steps stay inside the scan's domain
        bias = 0.0 if inputs["delta_bias"] is None else inputs["delta_bias"][:, None]
        assert (inputs["delta"] + bias).min() >= 0
    assert_matches_reference(backend, inputs, chunk_size=chunk, delta_softplus=softplus)


def test_numba_and_torch_paths_agree_at_model_like_size() -> None:
    inputs = make_inputs(batch=1, dim=16, groups=4, n_state=16, length=3000, softplus=True, dtype=torch.float32)
    y_numba, g_numba = scan_and_grads(selective_scan_fn, inputs, delta_softplus=True, backend="numba")
    y_torch, g_torch = scan_and_grads(selective_scan_fn, inputs, delta_softplus=True, backend="torch")
    assert_close_relative(y_numba, y_torch, 1e-5, "y")
    for name in g_torch:
        assert_close_relative(g_numba[name], g_torch[name], 1e-5, f"d{name}")


@functools.lru_cache(maxsize=None)
def long_scan_reference(dtype: torch.dtype) -> tuple[dict, torch.Tensor, dict]:
    """L = 5000 inputs with large steps and their reference result (computed once per dtype)."""
    # delta up to ~30 with |A| up to ~e^3: exponents far below what exp(+A*cumsum) tricks survive.
    inputs = make_inputs(batch=1, dim=4, groups=2, n_state=16, length=5000, softplus=True, delta_scale=10.0,
                         seed=5)
    inputs = {k: v.detach().to(dtype).requires_grad_() for k, v in inputs.items()}
    return inputs, *scan_and_grads(selective_scan_reference, inputs, delta_softplus=True)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_long_scan_with_large_steps_is_finite_and_exact(backend: str, dtype: torch.dtype) -> None:
    inputs, y_ref, g_ref = long_scan_reference(dtype)
    y, g = scan_and_grads(selective_scan_fn, inputs, delta_softplus=True, backend=backend)
    rtol = 1e-10 if dtype == torch.float64 else 1e-5
    assert torch.isfinite(y).all()
    assert_close_relative(y, y_ref, rtol, "y")
    for name, grad in g_ref.items():
        assert torch.isfinite(g[name]).all(), name
        assert_close_relative(g[name], grad, rtol, f"d{name}")


@pytest.mark.parametrize("backend", BACKENDS)
def test_saved_memory_does_not_hold_every_state(backend: str) -> None:
    """What autograd keeps for backward is O(inputs): far below the batch*dim*L*N states a step loop keeps."""
    batch, dim, n_state, length = 1, 32, 16, 2048
    inputs = make_inputs(batch, dim, 1, n_state, length, softplus=True, dtype=torch.float32)
    saved: list[torch.Tensor] = []

    def pack(t: torch.Tensor) -> torch.Tensor:
        saved.append(t)
        return t

    with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
        selective_scan_fn(**inputs, delta_softplus=True, backend=backend).sum().backward()
    distinct = {t.data_ptr(): t.numel() for t in saved}
    all_states = batch * dim * length * n_state
    assert sum(distinct.values()) < 0.5 * all_states


def test_default_backends_are_reported() -> None:
    assert scan_backend("cpu") == "numba"
    assert scan_backend(torch.device("meta")) == "torch"
    inputs = make_inputs(length=20, softplus=True)
    auto = selective_scan_fn(**inputs, delta_softplus=True)
    assert torch.equal(auto, selective_scan_fn(**inputs, delta_softplus=True, backend="numba"))


def test_default_chunk_matches_explicit_sqrt_chunk() -> None:
    inputs = make_inputs(length=200, extras=False)
    default = selective_scan_fn(**inputs, backend="torch")
    explicit = selective_scan_fn(**inputs, backend="torch", chunk_size=math.isqrt(199) + 1)
    assert torch.equal(default, explicit)


def test_ungrouped_three_dimensional_B_C_mean_one_group() -> None:
    inputs = make_inputs(groups=1, length=30)
    flat = dict(inputs, B=inputs["B"][:, 0], C=inputs["C"][:, 0])
    assert torch.equal(selective_scan_fn(**flat), selective_scan_fn(**inputs))


@pytest.mark.parametrize(
    "change,named",
    [
        ({"delta": torch.zeros(2, 6, 36)}, "delta"),
        ({"B": torch.zeros(2, 2, 5, 37)}, "B"),
        ({"C": torch.zeros(2, 4, 4, 37)}, "C"),
        ({"D": torch.zeros(5)}, "D"),
        ({"delta_bias": torch.zeros(6, 1)}, "delta_bias"),
        ({"z": torch.zeros(2, 6)}, "z"),
        ({"A": torch.zeros(6, 4, dtype=torch.complex64)}, "A"),
        ({"chunk_size": 0}, "chunk_size"),
        ({"backend": "cuda_magic"}, "backend"),
        ({"backend": "mamba_ssm"}, "mamba_ssm"),
    ],
)
def test_bad_arguments_raise_naming_them(change: dict, named: str) -> None:
    inputs = {**{k: None if v is None else v.detach() for k, v in make_inputs().items()}, **change}
    with pytest.raises(ValueError, match=named):
        selective_scan_fn(**inputs)


def test_the_old_import_path_is_a_deprecated_alias(monkeypatch):
    import importlib
    import sys

    import onebev_model.scan

    monkeypatch.delitem(sys.modules, "onebev_model.selective_scan", raising=False)
    with pytest.deprecated_call(match="onebev_model.scan"):
        old = importlib.import_module("onebev_model.selective_scan")
    assert old.scan_backend is onebev_model.scan.scan_backend and old.selective_scan_fn is selective_scan_fn

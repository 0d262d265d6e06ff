"""Runs the Triton scan kernels under Triton's interpreter and writes their errors as JSON.

    TRITON_INTERPRET=1 python tests/onebev_model/scan/scan_triton_worker.py OUT.json

`tests/onebev_model/scan/test_triton_scan.py` starts this in a subprocess, because TRITON_INTERPRET must be
set before triton is imported and must not leak into the rest of the test run. Every case is a float32 scan
(forward and the gradients of <y, w> for a random w) compared with the float64 sequential reference;
the worker only measures, the tests decide. The contended cases give every B/C group several programs, so
that dB and dC are sums of `tl.atomic_add`s, as at the model's shapes (the interpreter runs the programs one
after another: the sums are tested, not the contention).

Speed: the interpreter runs a scan with a custom combine function one element at a time in Python
(~0.3 ms per element: minutes for these cases). `log_depth_scan` replaces that loop by log2(T)
rounds on whole arrays; the kernels are untouched. Case "stock_interpreter_scan" runs one scan with
the interpreter's own loop and records how far the two differ. Importing this module imports
neither torch nor triton.
"""
from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path
from typing import NamedTuple

# (length, groups, D/z/bias, softplus): every awkward length with every option combination.
LENGTHS = (1, 7, 64, 257, 1000)


class Case(NamedTuple):
    length: int
    groups: int
    extras: bool
    softplus: bool

    @property
    def name(self) -> str:
        return (f"L{self.length}-groups{self.groups}-{'D+z+bias' if self.extras else 'plain'}"
                f"-{'softplus' if self.softplus else 'nosoftplus'}")


CASES = [Case(n, g, e, s) for n in LENGTHS for g in (1, 2) for e in (False, True) for s in (False, True)]
# Steps per chunk (rounded by the kernels to a power of two in [16, 128]): L = 64 in 4 whole chunks
# of 16, L = 257 and 1000 in chunks of 128 (3 and 8 chunks, the last one padded); few chunks keep the
# interpreter's per-chunk cost down. One case runs the default chunk (~sqrt(L): 9 chunks of 32).
CHUNK_SIZE = {1: None, 7: None, 64: 16, 257: 128, 1000: 128}
CHUNKED_CASES = {"L257-default-chunk": (257, None)}
DIM, N_STATE, BATCH = 4, 3, 2  # N = 3 pads to 4 inside the kernels: the state mask is exercised


class Contended(NamedTuple):
    """A scan whose B/C groups are each shared by several programs, so dB and dC go through `tl.atomic_add`."""

    dim: int
    groups: int
    length: int
    chunk: int


# N = 16, the model's. T = 32 with blocks of 8 channels (4 programs per group, the last chunk padded), and the
# model's own launch at T = 128 (blocks of 2 channels, 4 programs per group).
CONTENDED_CASES = {"contended-T32-block8": Contended(64, 2, 200, 32),
                   "contended-T128-block2": Contended(32, 4, 300, 128)}
CONTENDED_N_STATE = 16


def log_depth_scan(self, inputs):
    """Drop-in for the interpreter's `ScanOps.generic_scan`: a Hillis-Steele scan on whole arrays.

    log2(T) rounds, round k combining every element with the one 2^k before it (the first 2^k stay),
    instead of one Python call per element: the combine order of a GPU scan, not of a sequential one.
    """
    import numpy as np

    axis = self.axis
    dtypes = [arg.dtype for arg in inputs]
    data = [arg.handle.data for arg in inputs]
    length = data[0].shape[axis]

    def window(start: int, stop: int) -> tuple:
        return (slice(None),) * axis + (slice(start, stop),)

    def tensors(arrays: list) -> list:
        return [self.to_tensor(a, t) for a, t in zip(arrays, dtypes)]

    offset = 1
    while offset < length:
        # Interpreter blocks must keep power-of-two shapes: combine whole arrays, element i with the
        # one `offset` before it (the first `offset` with themselves), and keep the first `offset`.
        earlier = [np.concatenate([a[window(0, offset)], a[window(0, length - offset)]], axis=axis) for a in data]
        combined = self.combine_fn.fn(*tensors(earlier), *tensors(data))
        combined = combined if isinstance(combined, tuple) else (combined,)
        data = [np.concatenate([a[window(0, offset)], c.handle.data[window(offset, length)]], axis=axis)
                for a, c in zip(data, combined)]
        offset *= 2
    return [self.to_tensor(a, t) for a, t in zip(data, dtypes)]


def case_inputs(length: int, groups: int, extras: bool, softplus: bool, seed: int = 0) -> dict:
    """Float64 inputs; without softplus the steps are made non-negative, as a caller's would be."""
    from tests.support import make_inputs

    inputs = make_inputs(BATCH, DIM, groups, N_STATE, length, extras=extras, seed=seed)
    if not softplus:
        for key in ("delta", "delta_bias"):
            if inputs[key] is not None:
                inputs[key] = inputs[key].detach().abs().requires_grad_()
    return inputs


def errors(inputs64: dict, softplus: bool, dtype=None, **kwargs) -> dict[str, float]:
    """Relative max error (max |err| / max |reference|) of y and every gradient, triton in `dtype` vs float64."""
    import torch

    from onebev_model.scan import selective_scan_fn, selective_scan_reference
    from tests.support import scan_and_grads

    inputs32 = {k: None if v is None else v.detach().to(dtype or torch.float32).requires_grad_() for k, v in inputs64.items()}
    y_ref, g_ref = scan_and_grads(selective_scan_reference, inputs64, delta_softplus=softplus)
    y, g = scan_and_grads(selective_scan_fn, inputs32, delta_softplus=softplus, backend="triton", **kwargs)
    result = {"dtype": str(y.dtype).removeprefix("torch.")}
    for name, actual, expected in [("y", y, y_ref), *((f"d{k}", g[k], g_ref[k]) for k in g_ref)]:
        scale = expected.abs().max().item() or 1.0
        result[name] = (actual.double() - expected).abs().max().item() / scale
        result[name + "_finite"] = bool(torch.isfinite(actual).all())
    return result


def contended_cases() -> dict[str, object]:
    """Every contended case's errors, with the programs its launch gives each group (what the tests assert on)."""
    from onebev_model.scan import triton_scan
    from tests.support import make_inputs

    results: dict[str, object] = {}
    for name, case in CONTENDED_CASES.items():
        inputs = make_inputs(BATCH, case.dim, case.groups, CONTENDED_N_STATE, case.length, softplus=True, seed=11)
        launch = triton_scan.launch_config(BATCH, case.dim, case.groups, CONTENDED_N_STATE, case.length, case.chunk)
        results[name] = {**errors(inputs, softplus=True, chunk_size=case.chunk),
                         "programs_per_group": case.dim // case.groups // launch.block_d}
    return results


def device_guard() -> dict[str, object]:
    """What `triton_scan.on_device` enters for a tensor on cuda:1 (built, not entered: no GPU here) and on the CPU."""
    from types import SimpleNamespace

    import torch

    from onebev_model.scan import triton_scan

    cuda = triton_scan.on_device(SimpleNamespace(is_cuda=True, device=torch.device("cuda", 1)))
    cpu = triton_scan.on_device(torch.zeros(1))
    return {"cuda_guard": type(cuda).__module__ + "." + type(cuda).__qualname__, "cuda_index": cuda.idx,
            "cpu_guard": type(cpu).__qualname__}


def special_cases(stock_scan) -> dict[str, object]:
    """float64 exactness, bf16 inputs, large steps, and the interpreter's own scan (`stock_scan`) against ours."""
    import torch
    from triton.runtime import interpreter

    from onebev_model.scan import selective_scan_fn
    from tests.support import make_inputs

    results: dict[str, object] = {}
    exact = make_inputs(BATCH, DIM, 2, N_STATE, 100, seed=3)
    results["float64"] = errors(exact, softplus=True, dtype=torch.float64)

    half = {k: v.detach().to(torch.bfloat16) for k, v in make_inputs(2, 4, 2, 3, 50, extras=False).items()
            if v is not None}
    y_half = selective_scan_fn(**half, delta_softplus=True, backend="triton")
    y_float = selective_scan_fn(**{k: v.float() for k, v in half.items()}, delta_softplus=True, backend="triton")
    results["bf16_dtype"] = str(y_half.dtype).removeprefix("torch.")
    results["bf16_equals_float32_cast"] = bool(torch.equal(y_half, y_float.to(torch.bfloat16)))

    # Steps up to ~30 with |A| up to ~e^3: exponents that any exp(+A * cumsum) formulation overflows.
    results["large_steps"] = errors(make_inputs(1, 4, 2, N_STATE, 500, delta_scale=10.0, seed=5), softplus=True)

    tiny = {k: None if v is None else v.detach().float() for k, v in make_inputs(1, 2, 1, 2, 40, seed=7).items()}
    ours = selective_scan_fn(**tiny, delta_softplus=True, backend="triton")
    patched = interpreter.ScanOps.generic_scan
    interpreter.ScanOps.generic_scan = stock_scan
    try:
        stock = selective_scan_fn(**tiny, delta_softplus=True, backend="triton")
    finally:
        interpreter.ScanOps.generic_scan = patched
    results["stock_interpreter_scan"] = (ours - stock).abs().max().item() / stock.abs().max().item()
    return results


def main(out: Path) -> None:
    if os.environ.get("TRITON_INTERPRET") != "1":
        raise SystemExit("scan_triton_worker: run with TRITON_INTERPRET=1")
    sys.path.insert(0, str(Path(__file__).resolve().parents[3]))  # the repository root, for tests.support
    import torch
    from triton.runtime import interpreter

    torch.set_num_threads(1)
    stock_scan = interpreter.ScanOps.generic_scan
    interpreter.ScanOps.generic_scan = log_depth_scan
    results: dict[str, object] = {}
    seconds: dict[str, float] = {}
    for case in CASES:
        start = time.perf_counter()
        results[case.name] = errors(case_inputs(*case), case.softplus, chunk_size=CHUNK_SIZE[case.length])
        seconds[case.name] = time.perf_counter() - start
    for name, (length, chunk) in CHUNKED_CASES.items():
        start = time.perf_counter()
        results[name] = errors(case_inputs(length, 2, True, True, seed=1), True, chunk_size=chunk)
        seconds[name] = time.perf_counter() - start
    start = time.perf_counter()
    results.update(contended_cases())
    seconds["contended"] = time.perf_counter() - start
    start = time.perf_counter()
    results.update(special_cases(stock_scan))
    results["device_guard"] = device_guard()
    seconds["special"] = time.perf_counter() - start
    tmp = out.with_name(out.name + ".tmp")
    tmp.write_text(json.dumps({"results": results, "seconds": seconds}, indent=1))
    tmp.replace(out)


if __name__ == "__main__":
    main(Path(sys.argv[1]))

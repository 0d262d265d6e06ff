"""Selective scan (the S6 recurrence of Mamba/VMamba) with mamba-ssm's `selective_scan_fn` interface.

Backends, chosen per call from the tensors' device (`scan_backend` says which one a device gets;
`backend=` forces one and fails loudly if it cannot run there):
- ``"numba"`` (CPU default): multithreaded numba kernels, forward and backward (`scan.numba_cpu`).
- ``"mamba_ssm"`` (CUDA default when `mamba_ssm` imports): mamba-ssm's CUDA kernel, same semantics.
- ``"triton"`` (CUDA default without mamba-ssm, when triton is installed): Triton kernels
  (`scan.triton_scan`); on CPU only under Triton's interpreter (TRITON_INTERPRET=1 set before
  triton is imported), which the tests use.
- ``"torch"`` (any other device, e.g. CUDA with neither): two-level chunked scan (`scan.chunked`).
The environment variable ONEBEV_SCAN_BACKEND (one of the names above, or "auto") forces a backend
for every call that does not pass one. numba, triton and torch share one autograd Function whose
backward recomputes the states from chunk-entry states, so memory stays O(inputs + outputs)
whatever L is. All of them compute in float32 (float64 when u is float64, which lets gradcheck run)
and return u's dtype.

Every engine (`scan.numba_cpu`, `scan.chunked`, `scan.triton_scan`) implements the same core
recurrence on already prepared tensors (delta after bias and softplus, everything in one float
dtype), per batch b, channel d, state index n and step t:

    h_t = exp(delta_t * A) * h_{t-1} + delta_t * B_t * u_t,   h_0 = 0
    y_t = sum_n C_t * h_t

as a pair ``forward(u, delta, A, B, C, chunk) -> (y, h_entry)`` and
``backward(gy, u, delta, A, B, C, h_entry, chunk) -> (du, ddelta, dA, dB, dC)``, where ``h_entry``
(batch, dim, n_chunks, N) holds the state entering each chunk of ``chunk`` steps: the only thing
saved between forward and backward besides the inputs, so memory does not grow with the number of
steps. Shapes: u, delta (batch, dim, L); A (dim, N); B, C (batch, groups, N, L).
"""
from __future__ import annotations

import functools
import importlib.util
import math
import os
from typing import Callable, Literal, NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor

from onebev_model.scan import chunked, numba_cpu
from onebev_model.scan.reference import selective_scan_reference

__all__ = ["selective_scan_fn", "selective_scan_reference", "scan_backend", "default_chunk_size"]

Backend = Literal["auto", "numba", "torch", "triton", "mamba_ssm"]
BACKENDS = ("numba", "torch", "triton", "mamba_ssm")
BACKEND_VARIABLE = "ONEBEV_SCAN_BACKEND"


class _Kernels(NamedTuple):
    forward: Callable[..., tuple[Tensor, Tensor]]
    backward: Callable[..., tuple[Tensor, ...]]


_KERNELS = {
    "numba": _Kernels(numba_cpu.forward, numba_cpu.backward),
    "torch": _Kernels(chunked.forward, chunked.backward),
}


@functools.lru_cache(maxsize=1)
def _mamba_selective_scan() -> Callable[..., Tensor] | None:
    """mamba-ssm's CUDA `selective_scan_fn`, or None when it is not installed."""
    try:
        from mamba_ssm.ops.selective_scan_interface import selective_scan_fn as mamba_fn
    except (ImportError, OSError):  # not installed, or its CUDA extension does not load
        return None
    return mamba_fn


def _triton_kernels() -> _Kernels:
    """The Triton engine, imported on first use (importing triton is slow and fixes its interpreter mode)."""
    from onebev_model.scan import triton_scan

    return _Kernels(triton_scan.forward, triton_scan.backward)


def _triton_installed() -> bool:
    return importlib.util.find_spec("triton") is not None


def scan_backend(device: torch.device | str) -> str:
    """Backend `selective_scan_fn(backend="auto")` uses for tensors on `device`.

    ONEBEV_SCAN_BACKEND, when set to a backend name, wins; otherwise CPU gets numba and CUDA gets
    mamba-ssm if it imports, else triton if it is installed, else the chunked torch scan.
    """
    forced = os.environ.get(BACKEND_VARIABLE, "auto")
    if forced not in (*BACKENDS, "auto"):
        raise ValueError(f"{BACKEND_VARIABLE}={forced!r} is not a scan backend (auto, {', '.join(BACKENDS)})")
    if forced != "auto":
        return forced
    device = torch.device(device)
    if device.type == "cpu":
        return "numba"
    if device.type == "cuda" and _mamba_selective_scan() is not None:
        return "mamba_ssm"
    if device.type == "cuda" and _triton_installed():
        return "triton"
    return "torch"


def default_chunk_size(length: int) -> int:
    """Chunk of ~sqrt(L) steps: balances the T in-chunk steps against the L/T carry steps."""
    return max(1, math.isqrt(max(length - 1, 0)) + 1)


class _CoreScan(torch.autograd.Function):
    """y_t = sum_n C_t h_t with h_t = exp(delta_t A) h_{t-1} + delta_t B_t u_t; saves chunk-entry states only."""

    @staticmethod
    def forward(ctx, u, delta, A, B, C, chunk: int, kernels: _Kernels):
        y, h_entry = kernels.forward(u, delta, A, B, C, chunk)
        ctx.save_for_backward(u, delta, A, B, C, h_entry)
        ctx.chunk, ctx.kernels = chunk, kernels
        return y

    @staticmethod
    def backward(ctx, gy):
        grads = ctx.kernels.backward(gy, *ctx.saved_tensors, ctx.chunk)
        return (*grads, None, None)


def selective_scan_fn(
    u: Tensor,
    delta: Tensor,
    A: Tensor,
    B: Tensor,
    C: Tensor,
    D: Tensor | None = None,
    z: Tensor | None = None,
    delta_bias: Tensor | None = None,
    delta_softplus: bool = False,
    *,
    chunk_size: int | None = None,
    backend: Backend = "auto",
) -> Tensor:
    """Selective scan y (batch, dim, L) in u's dtype, differentiable in every tensor argument.

    u, delta, z: (batch, dim, L); A: (dim, N), real (negative in practice, A = -exp(A_logs));
    B, C: (batch, groups, N, L) varying along L, channel d using group d // (dim // groups), or
    (batch, N, L) for one group (mamba-ssm's constant (dim, N) B/C is not supported); D, delta_bias: (dim,).
        delta' = softplus(delta + delta_bias) if delta_softplus else delta + delta_bias
        h_t = exp(delta'_t A) h_{t-1} + delta'_t B_t u_t,  h_0 = 0
        y_t = sum_n C_t h_t + D u_t;  y *= silu(z) if z is given
    chunk_size: steps per chunk of the recomputing backward (default ~sqrt(L)); triton rounds it to a
    power of two in [16, 128]; ignored by mamba_ssm.
    """
    _check_shapes(u, delta, A, B, C, D, z, delta_bias)
    chosen = scan_backend(u.device) if backend == "auto" else backend
    _check_backend(chosen, u.device)
    if chosen == "mamba_ssm":
        return _mamba_selective_scan()(u, delta, A, B, C, D, z, delta_bias, delta_softplus)
    dtype = torch.float64 if u.dtype == torch.float64 else torch.float32
    u_, delta_, A_, B_, C_ = (x.to(dtype) for x in (u, delta, A, B, C))
    if B_.dim() == 3:
        B_, C_ = B_.unsqueeze(1), C_.unsqueeze(1)
    if delta_bias is not None:
        delta_ = delta_ + delta_bias.to(dtype)[:, None]
    if delta_softplus:
        delta_ = F.softplus(delta_)
    chunk = default_chunk_size(u.shape[2]) if chunk_size is None else chunk_size
    if not isinstance(chunk, int) or chunk < 1:
        raise ValueError(f"selective_scan_fn: chunk_size must be a positive int, got {chunk_size!r}")
    kernels = _triton_kernels() if chosen == "triton" else _KERNELS[chosen]
    y = _CoreScan.apply(u_, delta_, A_, B_, C_, chunk, kernels)
    if D is not None:
        y = torch.addcmul(y, D.to(dtype)[:, None], u_)
    if z is not None:
        y = y * F.silu(z.to(dtype))
    return y.to(u.dtype)


def _check_backend(backend: str, device: torch.device) -> None:
    if backend not in BACKENDS:
        raise ValueError(f"selective_scan_fn: unknown backend {backend!r} (auto, {', '.join(BACKENDS)})")
    if backend == "triton":
        _check_triton(device)
    if backend == "numba" and device.type != "cpu":
        raise ValueError(f"selective_scan_fn: backend 'numba' needs CPU tensors, got {device}")
    if backend == "mamba_ssm" and (device.type != "cuda" or _mamba_selective_scan() is None):
        raise ValueError(f"selective_scan_fn: backend 'mamba_ssm' needs mamba_ssm installed and CUDA tensors, got {device}")


def _check_shapes(u, delta, A, B, C, D, z, delta_bias) -> None:
    """Raise ValueError naming the first argument whose shape does not fit u (batch, dim, L)."""
    if u.dim() != 3 or u.shape[2] < 1:
        raise ValueError(f"selective_scan_fn: u must be (batch, dim, L) with L >= 1, got {tuple(u.shape)}")
    batch, dim, length = u.shape
    if A.dim() != 2 or A.shape[0] != dim or A.is_complex():
        raise ValueError(f"selective_scan_fn: A must be real (dim={dim}, N), got {tuple(A.shape)}")
    n_state = A.shape[1]
    expected = {"delta": (delta, (batch, dim, length)), "z": (z, (batch, dim, length)),
                "D": (D, (dim,)), "delta_bias": (delta_bias, (dim,))}
    for name, (tensor, shape) in expected.items():
        if tensor is not None and tuple(tensor.shape) != shape:
            raise ValueError(f"selective_scan_fn: {name} must be {shape}, got {tuple(tensor.shape)}")
    for name, tensor in (("B", B), ("C", C)):
        grouped = tuple(tensor.shape) if tensor.dim() == 4 else (batch, 1, *tensor.shape[1:])
        if (tensor.dim() not in (3, 4) or grouped[0] != batch or grouped[2:] != (n_state, length)
                or dim % grouped[1] != 0):
            raise ValueError(
                f"selective_scan_fn: {name} must be (batch={batch}, groups dividing dim={dim}, N={n_state}, "
                f"L={length}) or (batch, N, L), got {tuple(tensor.shape)}"
            )
    if B.shape != C.shape:
        raise ValueError(f"selective_scan_fn: B and C must have the same shape, got {tuple(B.shape)} and {tuple(C.shape)}")


def _check_triton(device: torch.device) -> None:
    """Triton runs CUDA tensors, and CPU tensors only under its interpreter; anything else is an error."""
    if not _triton_installed():
        raise ValueError("selective_scan_fn: backend 'triton' needs the triton package installed")
    if device.type == "cpu" and os.environ.get("TRITON_INTERPRET") != "1":
        raise ValueError(
            "selective_scan_fn: backend 'triton' on CPU tensors needs Triton's interpreter "
            "(TRITON_INTERPRET=1 set before triton is imported; slow, for tests); use CUDA tensors or backend 'numba'"
        )
    if device.type not in ("cpu", "cuda"):
        raise ValueError(f"selective_scan_fn: backend 'triton' needs CUDA tensors, got {device}")

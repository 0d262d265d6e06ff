"""Numba CPU selective scan: one thread per (batch, channel) row, the N states in a small local array.

Forward is a straight sequential pass over L (about memory-bound; no chunk padding needed, the
chunk size only sets where entry states are saved). Backward walks the chunks in reverse: it
recomputes one chunk's states and decays (T x N per thread) from the saved entry state, then runs
the adjoint recurrence g_t = C_t * gy_t + exp(delta_{t+1} A) * g_{t+1} backwards through it. B and C
are transposed to (batch, groups, L, N) so that the inner loop over N reads contiguous memory.

float32 uses a polynomial exp for non-positive arguments (relative error ~1e-7, i.e. about one ulp,
and written so that LLVM vectorises the loop over N, which math.exp prevents: ~2x faster);
float64 uses math.exp, so float64 results are exact to rounding.
"""
from __future__ import annotations

import math

import numba
import numpy as np
import torch
from numba import njit, prange, types
from numba.extending import overload
from torch import Tensor

_LOG2E = np.float32(1.4426950408889634)
# ln 2 split in a part exact in float32 and the rest (Cody-Waite), so k * ln2 is subtracted exactly.
_LN2_HI = np.float32(0.693145751953125)
_LN2_LO = np.float32(1.428606765330187e-06)
# exp(-87) ~ 1.6e-38 is the smallest result kept normal; below it the factor is clamped there,
# an absolute error of < 2e-38 on a decay that is already negligible.
_EXP_FLOOR = np.float32(-87.0)


def exp_nonpositive(x: float) -> float:
    """exp(x) for x <= 0; compiled per dtype by the overload below (Python fallback for clarity)."""
    return math.exp(x)


@overload(exp_nonpositive, inline="always")
def _exp_nonpositive_impl(x):
    if x != types.float32:
        return lambda x: math.exp(x)

    def exp_f32(x):
        x = max(x, _EXP_FLOOR)
        k = np.floor(x * _LOG2E + np.float32(0.5))
        r = x - k * _LN2_HI - k * _LN2_LO
        # Taylor polynomial of exp on |r| <= ln2 / 2, Horner form, degree 7.
        p = np.float32(1.0 / 5040.0)
        p = p * r + np.float32(1.0 / 720.0)
        p = p * r + np.float32(1.0 / 120.0)
        p = p * r + np.float32(1.0 / 24.0)
        p = p * r + np.float32(1.0 / 6.0)
        p = p * r + np.float32(0.5)
        p = p * r + np.float32(1.0)
        p = p * r + np.float32(1.0)
        two_to_k = np.uint32(np.uint32(np.int32(k) + np.int32(127)) << np.uint32(23))
        return p * two_to_k.view(np.float32)

    return exp_f32


@njit(parallel=True, cache=True)
def _forward_kernel(u, delta, A, B, C, chunk, y, h_entry):
    n_batch, dim, length = u.shape
    groups, n_state = B.shape[1], A.shape[1]
    per_group = dim // groups
    for row in prange(n_batch * dim):
        b, d = row // dim, row % dim
        g = d // per_group
        h = np.zeros(n_state, dtype=u.dtype)
        decay = np.empty(n_state, dtype=u.dtype)
        out = np.empty(n_state, dtype=u.dtype)
        for t in range(length):
            if t % chunk == 0:
                h_entry[b, d, t // chunk, :] = h
            delta_t = delta[b, d, t]
            drive = delta_t * u[b, d, t]
            for n in range(n_state):
                decay[n] = exp_nonpositive(delta_t * A[d, n])
            for n in range(n_state):
                h[n] = decay[n] * h[n] + drive * B[b, g, t, n]
                out[n] = C[b, g, t, n] * h[n]
            acc = 0.0
            for n in range(n_state):
                acc += out[n]
            y[b, d, t] = acc


@njit(parallel=True, cache=True)
def _backward_kernel(gy, u, delta, A, B, C, chunk, h_entry, du, ddelta, dA, dB, dC):
    """dA (batch, dim, N) and dB, dC (parts, batch, groups, L, N) are per-worker partial sums."""
    n_batch, dim, length = u.shape
    groups, n_state = B.shape[1], A.shape[1]
    per_group = dim // groups
    n_parts = dB.shape[0]
    part_size = (per_group + n_parts - 1) // n_parts
    n_chunks = h_entry.shape[2]
    for item in prange(n_batch * groups * n_parts):
        b = item // (groups * n_parts)
        g = (item // n_parts) % groups
        part = item % n_parts
        states = np.empty((chunk + 1, n_state), dtype=u.dtype)
        decays = np.empty((chunk, n_state), dtype=u.dtype)
        adjoint = np.empty(n_state, dtype=u.dtype)
        g_next = np.empty(n_state, dtype=u.dtype)
        dA_row = np.empty(n_state, dtype=np.float64)
        first = g * per_group + part * part_size
        for d in range(first, min(first + part_size, (g + 1) * per_group)):
            g_next[:] = 0.0
            dA_row[:] = 0.0
            for c in range(n_chunks - 1, -1, -1):
                start = c * chunk
                stop = min(length, start + chunk)
                states[0, :] = h_entry[b, d, c, :]
                for t in range(start, stop):
                    i = t - start
                    delta_t = delta[b, d, t]
                    drive = delta_t * u[b, d, t]
                    for n in range(n_state):
                        decays[i, n] = exp_nonpositive(delta_t * A[d, n])
                    for n in range(n_state):
                        states[i + 1, n] = decays[i, n] * states[i, n] + drive * B[b, g, t, n]
                for t in range(stop - 1, start - 1, -1):
                    i = t - start
                    delta_t, u_t, gy_t = delta[b, d, t], u[b, d, t], gy[b, d, t]
                    drive = delta_t * u_t
                    for n in range(n_state):
                        adjoint[n] = C[b, g, t, n] * gy_t + g_next[n]
                        g_next[n] = decays[i, n] * adjoint[n]
                        dB[part, b, g, t, n] += adjoint[n] * drive
                        dC[part, b, g, t, n] += gy_t * states[i + 1, n]
                    through_decay = 0.0
                    g_dot_b = 0.0
                    for n in range(n_state):
                        # g_next[n] = g_t * exp(delta_t A) now: the factor that meets h_{t-1}.
                        gh = g_next[n] * states[i, n]
                        dA_row[n] += gh * delta_t
                        through_decay += gh * A[d, n]
                        g_dot_b += adjoint[n] * B[b, g, t, n]
                    du[b, d, t] = delta_t * g_dot_b
                    ddelta[b, d, t] = through_decay + u_t * g_dot_b
            dA[b, d, :] = dA_row


def _numpy(x: Tensor) -> np.ndarray:
    return x.detach().contiguous().numpy()


def _state_major(x: Tensor) -> np.ndarray:
    """(batch, groups, N, L) tensor -> contiguous (batch, groups, L, N) array."""
    return np.ascontiguousarray(_numpy(x).transpose(0, 1, 3, 2))


def forward(u: Tensor, delta: Tensor, A: Tensor, B: Tensor, C: Tensor, chunk: int) -> tuple[Tensor, Tensor]:
    """Core scan y (batch, dim, L) and chunk-entry states h_entry (batch, dim, n_chunks, N)."""
    u_np = _numpy(u)
    n_batch, dim, length = u_np.shape
    y = np.empty_like(u_np)
    h_entry = np.empty((n_batch, dim, math.ceil(length / chunk), A.shape[1]), dtype=u_np.dtype)
    _forward_kernel(u_np, _numpy(delta), _numpy(A), _state_major(B), _state_major(C), chunk, y, h_entry)
    return torch.from_numpy(y), torch.from_numpy(h_entry)


def backward(
    gy: Tensor, u: Tensor, delta: Tensor, A: Tensor, B: Tensor, C: Tensor, h_entry: Tensor, chunk: int
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """Gradients (du, ddelta, dA, dB, dC) of the core scan given dL/dy = gy (batch, dim, L)."""
    u_np = _numpy(u)
    n_batch, dim, length = u_np.shape
    groups, n_state = B.shape[1], A.shape[1]
    # Channels of one group share B and C, so their dB/dC contributions would race: split each group
    # into a few parts, each with its own partial sum, enough to keep every thread busy.
    n_parts = min(dim // groups, max(1, -(-2 * numba.get_num_threads() // (n_batch * groups))))
    du = np.empty_like(u_np)
    ddelta = np.empty_like(u_np)
    dA = np.empty((n_batch, dim, n_state), dtype=np.float64)
    dB = np.zeros((n_parts, n_batch, groups, length, n_state), dtype=u_np.dtype)
    dC = np.zeros_like(dB)
    _backward_kernel(
        _numpy(gy), u_np, _numpy(delta), _numpy(A), _state_major(B), _state_major(C), chunk,
        _numpy(h_entry), du, ddelta, dA, dB, dC,
    )
    return (
        torch.from_numpy(du),
        torch.from_numpy(ddelta),
        torch.from_numpy(dA.sum(0).astype(u_np.dtype)),
        _sum_parts_to_groups(dB),
        _sum_parts_to_groups(dC),
    )


def _sum_parts_to_groups(parts: np.ndarray) -> Tensor:
    """(parts, batch, groups, L, N) partial sums -> (batch, groups, N, L) tensor."""
    return torch.from_numpy(np.ascontiguousarray(parts.sum(0).transpose(0, 1, 3, 2)))

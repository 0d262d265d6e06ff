"""Triton selective scan (forward and recomputing backward) for CUDA tensors.

One program handles one batch item and a block of channels of one B/C group, and walks the L steps
chunk by chunk, carrying the (channels, N) state between chunks. Inside a chunk of T steps the
recurrence h_t = a_t h_{t-1} + x_t (a_t = exp(delta_t A), x_t = delta_t u_t B_t) is an associative
scan over the T steps (`tl.associative_scan`, log-depth), all channels and states at once; the state
entering the chunk is folded into its first step. The forward saves only the chunk-entry states.

The backward walks the chunks in reverse: it recomputes the chunk's states from its entry state,
then solves the adjoint g_t = C_t gy_t + a_{t+1} g_{t+1} with a reverse associative scan, carrying
a_s g_s (s = the chunk's first step) into the previous chunk. a_t h_{t-1} is taken as h_t - x_t, so
no division by a decay is ever needed (every factor lies in (0, 1] since A <= 0 and delta >= 0).
dB and dC sum over a group's channels, i.e. over programs: each program adds its block's sum with
`tl.atomic_add` (relaxed: nothing reads them before the kernel ends, so no ordering is needed); dA
sums over the batch through a per-batch partial result.

Registers: both kernels run 8 warps a program (16 elements of each block tensor per thread), and the
backward uses up the recomputed states before its adjoint scan, so that they are not live across it.
With Triton's default 4 warps the backward needed more than the 255 registers a thread may hold at the
model's launches and spilled 40-84 bytes per thread to local memory; now it takes at most 240 and
spills nothing (sm_90, Triton 3.6 and 3.9). `bench/triton_registers.py` compiles both kernels for
sm_90 at the paper presets' launches, on a CPU, and prints the counts.

Kernels compute in the tensors' dtype (float32 for every model input; the float64 path exists for
gradcheck). Without CUDA the kernels run only under Triton's interpreter (TRITON_INTERPRET=1 set
before triton is imported), which the tests use.
"""
from __future__ import annotations

import contextlib
import math
from typing import NamedTuple

import torch
import triton
import triton.language as tl
from torch import Tensor

# Largest chunk of steps one scan handles; the requested chunk is rounded up to a power of two
# (Triton block sizes must be) and clamped to [MIN_STEPS, MAX_STEPS].
MIN_STEPS, MAX_STEPS = 16, 128
# Elements of one (channels, N, T) block: bounds the registers a program needs.
_BLOCK_ELEMENTS = 4096
# Warps per program: 16 elements of each block tensor per thread (see the module docstring).
NUM_WARPS = 8


@triton.jit
def _linear_combine(a_first, x_first, a_second, x_second):
    """Compose h -> a_first h + x_first, then h -> a_second h + x_second."""
    return a_first * a_second, x_first * a_second + x_second


@triton.jit
def _program_block(A_ptr, dim, groups, length, n_chunks,
                   N: tl.constexpr, N_PAD: tl.constexpr, BLOCK_D: tl.constexpr, T: tl.constexpr):
    """This program's batch item, channels d, state and step indices, A block and row offsets (both kernels)."""
    batch = tl.program_id(0).to(tl.int64)
    first = tl.program_id(1) * BLOCK_D
    group = first // (dim // groups)
    d = first + tl.arange(0, BLOCK_D)
    n = tl.arange(0, N_PAD)
    t = tl.arange(0, T)
    n_ok = n < N
    A = tl.load(A_ptr + d[:, None] * N + n[None, :], mask=n_ok[None, :], other=0.0)
    rows = (batch * dim + d) * length  # (BLOCK_D,) offsets of the channels' rows in u, delta, y
    state_rows = (batch * groups + group) * N + n  # (N_PAD,) rows of B and C
    entry_rows = (batch * dim + d) * n_chunks  # (BLOCK_D,) rows of the chunk-entry states
    return batch, d, n, t, n_ok, A, rows, state_rows, entry_rows


@triton.jit
def _forward_kernel(
    u_ptr, delta_ptr, A_ptr, B_ptr, C_ptr, y_ptr, h_entry_ptr,
    dim, groups, length, n_chunks,
    N: tl.constexpr, N_PAD: tl.constexpr, BLOCK_D: tl.constexpr, T: tl.constexpr,
):
    batch, d, n, t, n_ok, A, rows, state_rows, entry_rows = _program_block(A_ptr, dim, groups, length, n_chunks,
                                                                            N, N_PAD, BLOCK_D, T)
    h = tl.zeros([BLOCK_D, N_PAD], dtype=h_entry_ptr.dtype.element_ty)
    for c in range(n_chunks):
        steps = c * T + t
        t_ok = steps < length
        tl.store(h_entry_ptr + (entry_rows[:, None] + c) * N + n[None, :], h, mask=n_ok[None, :])
        u = tl.load(u_ptr + rows[:, None] + steps[None, :], mask=t_ok[None, :], other=0.0)
        delta = tl.load(delta_ptr + rows[:, None] + steps[None, :], mask=t_ok[None, :], other=0.0)
        state_mask = n_ok[:, None] & t_ok[None, :]
        B = tl.load(B_ptr + state_rows[:, None] * length + steps[None, :], mask=state_mask, other=0.0)
        C = tl.load(C_ptr + state_rows[:, None] * length + steps[None, :], mask=state_mask, other=0.0)
        a = tl.exp(delta[:, None, :] * A[:, :, None])
        x = (delta * u)[:, None, :] * B[None, :, :]
        x = tl.where(t[None, None, :] == 0, x + a * h[:, :, None], x)
        _, states = tl.associative_scan((a, x), axis=2, combine_fn=_linear_combine)
        y = tl.sum(states * C[None, :, :], axis=1)
        tl.store(y_ptr + rows[:, None] + steps[None, :], y, mask=t_ok[None, :])
        # Padding steps (delta = u = 0) are identities, so the last column is the chunk's end state.
        h = tl.sum(tl.where(t[None, None, :] == T - 1, states, 0.0), axis=2)


@triton.jit
def _backward_kernel(
    gy_ptr, u_ptr, delta_ptr, A_ptr, B_ptr, C_ptr, h_entry_ptr,
    du_ptr, ddelta_ptr, dA_ptr, dB_ptr, dC_ptr,
    dim, groups, length, n_chunks,
    N: tl.constexpr, N_PAD: tl.constexpr, BLOCK_D: tl.constexpr, T: tl.constexpr,
):
    batch, d, n, t, n_ok, A, rows, state_rows, entry_rows = _program_block(A_ptr, dim, groups, length, n_chunks,
                                                                            N, N_PAD, BLOCK_D, T)
    # carry = a_s g_s of the chunk after the current one: the adjoint flowing into its last step.
    carry = tl.zeros([BLOCK_D, N_PAD], dtype=h_entry_ptr.dtype.element_ty)
    dA = tl.zeros([BLOCK_D, N_PAD], dtype=h_entry_ptr.dtype.element_ty)
    for i in range(n_chunks):
        c = n_chunks - 1 - i
        steps = c * T + t
        t_ok = steps < length
        next_ok = (t < T - 1) & (steps + 1 < length)
        h = tl.load(h_entry_ptr + (entry_rows[:, None] + c) * N + n[None, :], mask=n_ok[None, :], other=0.0)
        u = tl.load(u_ptr + rows[:, None] + steps[None, :], mask=t_ok[None, :], other=0.0)
        delta = tl.load(delta_ptr + rows[:, None] + steps[None, :], mask=t_ok[None, :], other=0.0)
        delta_next = tl.load(delta_ptr + rows[:, None] + steps[None, :] + 1, mask=next_ok[None, :], other=0.0)
        gy = tl.load(gy_ptr + rows[:, None] + steps[None, :], mask=t_ok[None, :], other=0.0)
        state_mask = n_ok[:, None] & t_ok[None, :]
        B = tl.load(B_ptr + state_rows[:, None] * length + steps[None, :], mask=state_mask, other=0.0)
        C = tl.load(C_ptr + state_rows[:, None] * length + steps[None, :], mask=state_mask, other=0.0)
        a = tl.exp(delta[:, None, :] * A[:, :, None])
        drive = delta * u
        x = drive[:, None, :] * B[None, :, :]
        first_step = t[None, None, :] == 0
        _, states = tl.associative_scan((a, tl.where(first_step, x + a * h[:, :, None], x)), axis=2,
                                        combine_fn=_linear_combine)
        # The states are used up (dC, a_t h_{t-1}) and of a only the first step kept before the adjoint
        # scan, so neither is live across it: fewer registers (see the module docstring).
        dC = tl.sum(states * gy[:, None, :], axis=0)
        tl.atomic_add(dC_ptr + state_rows[:, None] * length + steps[None, :], dC, mask=state_mask, sem="relaxed")
        decayed_prev = states - x  # a_t h_{t-1}
        a_first = tl.sum(tl.where(first_step, a, 0.0), axis=2)
        a_next = tl.exp(delta_next[:, None, :] * A[:, :, None])
        source = C[None, :, :] * gy[:, None, :]
        source = tl.where(t[None, None, :] == T - 1, source + carry[:, :, None], source)
        _, adjoint = tl.associative_scan((a_next, source), axis=2, combine_fn=_linear_combine, reverse=True)
        carry = a_first * tl.sum(tl.where(first_step, adjoint, 0.0), axis=2)

        g_dot_b = tl.sum(adjoint * B[None, :, :], axis=1)
        through_decay = adjoint * decayed_prev
        tl.store(du_ptr + rows[:, None] + steps[None, :], delta * g_dot_b, mask=t_ok[None, :])
        ddelta = tl.sum(through_decay * A[:, :, None], axis=1) + u * g_dot_b
        tl.store(ddelta_ptr + rows[:, None] + steps[None, :], ddelta, mask=t_ok[None, :])
        dA += tl.sum(through_decay * delta[:, None, :], axis=2)
        dB = tl.sum(adjoint * drive[:, None, :], axis=0)
        tl.atomic_add(dB_ptr + state_rows[:, None] * length + steps[None, :], dB, mask=state_mask, sem="relaxed")
    tl.store(dA_ptr + (batch * dim + d[:, None]) * N + n[None, :], dA, mask=n_ok[None, :])


class Launch(NamedTuple):
    """Block sizes, grid and warps of one scan: T steps per chunk, BLOCK_D channels per program."""

    steps: int
    n_chunks: int
    block_d: int
    n_pad: int
    grid: tuple[int, int]
    num_warps: int


def steps_per_chunk(chunk: int) -> int:
    """Steps per chunk the kernels use for a requested chunk: a power of two in [MIN_STEPS, MAX_STEPS]."""
    return min(MAX_STEPS, max(MIN_STEPS, triton.next_power_of_2(chunk)))


def launch_config(batch: int, dim: int, groups: int, n_state: int, length: int, chunk: int) -> Launch:
    """How both kernels are launched for a scan of u (batch, dim, L) with B (batch, groups, N, L)."""
    per_group = dim // groups
    steps = steps_per_chunk(chunk)
    n_pad = triton.next_power_of_2(n_state)
    # A block never straddles two groups: the largest power of two dividing per_group, within budget.
    block_d = min(per_group & -per_group, max(1, _BLOCK_ELEMENTS // (n_pad * steps)))
    return Launch(steps, math.ceil(length / steps), block_d, n_pad, (batch, dim // block_d), NUM_WARPS)


def _launch(u: Tensor, A: Tensor, B: Tensor, chunk: int) -> Launch:
    return launch_config(*u.shape[:2], B.shape[1], A.shape[1], u.shape[2], chunk)


def on_device(x: Tensor) -> contextlib.AbstractContextManager:
    """x's CUDA device made current for a launch: Triton launches on the current device, not on the tensors'."""
    return torch.cuda.device(x.device) if x.is_cuda else contextlib.nullcontext()


def forward(u: Tensor, delta: Tensor, A: Tensor, B: Tensor, C: Tensor, chunk: int) -> tuple[Tensor, Tensor]:
    """Core scan y (batch, dim, L) and chunk-entry states h_entry (batch, dim, n_chunks, N)."""
    u, delta, A, B, C = (x.contiguous() for x in (u, delta, A, B, C))
    batch, dim, length = u.shape
    launch = _launch(u, A, B, chunk)
    y = torch.empty_like(u)
    h_entry = u.new_empty(batch, dim, launch.n_chunks, A.shape[1])
    with on_device(u):
        _forward_kernel[launch.grid](
            u, delta, A, B, C, y, h_entry, dim, B.shape[1], length, launch.n_chunks,
            N=A.shape[1], N_PAD=launch.n_pad, BLOCK_D=launch.block_d, T=launch.steps, num_warps=launch.num_warps,
        )
    return y, h_entry


def backward(
    gy: Tensor, u: Tensor, delta: Tensor, A: Tensor, B: Tensor, C: Tensor, h_entry: Tensor, chunk: int
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """Gradients (du, ddelta, dA, dB, dC) of the core scan given dL/dy = gy (batch, dim, L)."""
    gy, u, delta, A, B, C = (x.contiguous() for x in (gy, u, delta, A, B, C))
    batch, dim, length = u.shape
    launch = _launch(u, A, B, chunk)
    du, ddelta = torch.empty_like(u), torch.empty_like(u)
    dA = u.new_empty(batch, dim, A.shape[1])
    dB, dC = torch.zeros_like(B), torch.zeros_like(C)
    with on_device(u):
        _backward_kernel[launch.grid](
            gy, u, delta, A, B, C, h_entry, du, ddelta, dA, dB, dC, dim, B.shape[1], length, launch.n_chunks,
            N=A.shape[1], N_PAD=launch.n_pad, BLOCK_D=launch.block_d, T=launch.steps, num_warps=launch.num_warps,
        )
    return du, ddelta, dA.sum(0), dB, dC

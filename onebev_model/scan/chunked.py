"""Device-agnostic two-level chunked selective scan in plain torch (CPU, CUDA, anything).

The L steps are cut into n_chunks chunks of T steps (L zero-padded; delta = u = 0 is an identity
step). A Python loop of T steps advances all chunks at once, a loop of n_chunks steps carries states
across chunks, so a scan costs about 2T + n_chunks small tensor ops instead of L. Stability: every
exponent is A * (a non-negative sum of delta) <= 0, so every factor lies in (0, 1]; nothing is
divided by a cumulative product. The backward recomputes the states chunk group by chunk group from
the saved chunk-entry states and runs the adjoint recurrence
g_t = C_t * gy_t + exp(delta_{t+1} A) * g_{t+1} with the same two-level scheme in reverse.
"""
from __future__ import annotations

import math

import torch
from torch import Tensor

# Floor on the element count of the recomputed-state buffer of one backward chunk group; above it
# the buffer may grow to twice the size of u (still O(inputs), never O(L * N)).
_MIN_RECOMPUTE_ELEMENTS = 2**24


class _Steps:
    """Inputs re-laid out step-major: x[t] is step t of every chunk, contiguous.

    u, delta: (T, batch, groups, dim_per_group, n_chunks); B, C: (T, batch, groups, 1, n_chunks, N);
    A: (groups, dim_per_group, 1, N). Steps past L are padding with delta = u = B = C = 0.
    """

    def __init__(self, u: Tensor, delta: Tensor, A: Tensor, B: Tensor, C: Tensor, chunk: int):
        batch, dim, length = u.shape
        groups, n_state = B.shape[1], B.shape[2]
        self.length, self.chunk = length, chunk
        self.n_chunks = max(1, math.ceil(length / chunk))
        self.pad = self.n_chunks * chunk - length
        self.grouped = (batch, groups, dim // groups)
        self.A = A.view(groups, dim // groups, 1, n_state)
        self.u = self.channels_to_steps(u)
        self.delta = self.channels_to_steps(delta)
        self.B = self.groups_to_steps(B)
        self.C = self.groups_to_steps(C)

    def channels_to_steps(self, x: Tensor) -> Tensor:
        """(batch, dim, L) -> (T, batch, groups, dim_per_group, n_chunks)."""
        x = torch.nn.functional.pad(x, (0, self.pad)).unflatten(-1, (self.n_chunks, self.chunk))
        return x.movedim(-1, 0).reshape(self.chunk, *self.grouped, self.n_chunks).contiguous()

    def steps_to_channels(self, x: Tensor) -> Tensor:
        """Inverse of `channels_to_steps`, padding stripped."""
        batch, groups, per_group = self.grouped
        x = x.reshape(self.chunk, batch, groups * per_group, self.n_chunks).movedim(0, -1)
        return x.reshape(batch, groups * per_group, -1)[..., : self.length]

    def groups_to_steps(self, x: Tensor) -> Tensor:
        """(batch, groups, N, L) -> (T, batch, groups, 1, n_chunks, N)."""
        x = torch.nn.functional.pad(x, (0, self.pad)).unflatten(-1, (self.n_chunks, self.chunk))
        return x.permute(4, 0, 1, 3, 2).unsqueeze(3).contiguous()

    def steps_to_groups(self, x: Tensor) -> Tensor:
        """(T, batch, groups, n_chunks, N) -> (batch, groups, N, L), padding stripped."""
        x = x.permute(1, 2, 4, 3, 0).flatten(-2)
        return x[..., : self.length]

    def decay(self, t: int, chunks: slice = slice(None)) -> Tensor:
        """exp(delta_t A) of step t for the given chunks: (batch, groups, dim_per_group, chunks, N)."""
        return torch.exp(self.delta[t][..., chunks].unsqueeze(-1) * self.A)

    def advance(self, h: Tensor, t: int, chunks: slice = slice(None)) -> Tensor:
        """State after step t, given the state h before it, for the given chunks."""
        drive = (self.delta[t][..., chunks] * self.u[t][..., chunks]).unsqueeze(-1) * self.B[t][..., chunks, :]
        return self.decay(t, chunks) * h + drive

    def chunk_decay(self) -> Tensor:
        """exp(A * sum of delta over each chunk): (batch, groups, dim_per_group, n_chunks, N)."""
        return torch.exp(self.delta.sum(0).unsqueeze(-1) * self.A)


def forward(u: Tensor, delta: Tensor, A: Tensor, B: Tensor, C: Tensor, chunk: int) -> tuple[Tensor, Tensor]:
    """Core scan y (batch, dim, L) and chunk-entry states h_entry (batch, dim, n_chunks, N)."""
    steps = _Steps(u, delta, A, B, C, chunk)
    batch, groups, per_group = steps.grouped
    n_state = A.shape[1]
    h = u.new_zeros(batch, groups, per_group, steps.n_chunks, n_state)
    for t in range(chunk):
        h = steps.advance(h, t)
    # h now holds each chunk's end state as if the chunk had started from zero.
    decay = steps.chunk_decay()
    carried = u.new_zeros(batch, groups, per_group, n_state)
    entries = []
    for c in range(steps.n_chunks):
        entries.append(carried)
        carried = decay[..., c, :] * carried + h[..., c, :]
    h = torch.stack(entries, dim=-2)
    h_entry = h.reshape(batch, groups * per_group, steps.n_chunks, n_state)
    y = u.new_empty(chunk, batch, groups, per_group, steps.n_chunks)
    for t in range(chunk):
        h = steps.advance(h, t)
        y[t] = (h * steps.C[t]).sum(-1)
    return steps.steps_to_channels(y), h_entry


def backward(
    gy: Tensor, u: Tensor, delta: Tensor, A: Tensor, B: Tensor, C: Tensor, h_entry: Tensor, chunk: int
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """Gradients (du, ddelta, dA, dB, dC) of the core scan given dL/dy = gy (batch, dim, L)."""
    steps = _Steps(u, delta, A, B, C, chunk)
    batch, groups, per_group = steps.grouped
    n_state, n_chunks = A.shape[1], steps.n_chunks
    gy_steps = steps.channels_to_steps(gy).unsqueeze(-1)
    # Level 1: adjoint of every chunk started from zero past its end; keep decay * g at its first step.
    local = u.new_zeros(batch, groups, per_group, n_chunks, n_state)
    for t in reversed(range(chunk)):
        local = steps.decay(t) * (steps.C[t] * gy_steps[t] + local)
    # Level 2: exit[c] = what flows into chunk c's last step from all later chunks.
    decay = steps.chunk_decay()
    carried = u.new_zeros(batch, groups, per_group, n_state)
    exits = [carried]
    for c in range(n_chunks - 1, 0, -1):
        carried = local[..., c, :] + decay[..., c, :] * carried
        exits.append(carried)
    exits = torch.stack(exits[::-1], dim=-2)
    h_entry = h_entry.view(batch, groups, per_group, n_chunks, n_state)

    du = torch.empty_like(steps.u)
    ddelta = torch.empty_like(steps.delta)
    dB = u.new_empty(chunk, batch, groups, n_chunks, n_state)
    dC = torch.empty_like(dB)
    dA = torch.zeros_like(steps.A)
    per_chunk = (chunk + 1) * batch * groups * per_group * n_state
    group_size = max(1, max(_MIN_RECOMPUTE_ELEMENTS, 2 * u.numel()) // per_chunk)
    for first in range(0, n_chunks, group_size):
        chunks = slice(first, min(first + group_size, n_chunks))
        states = [h_entry[..., chunks, :]]
        for t in range(chunk):
            states.append(steps.advance(states[-1], t, chunks))
        g_next = exits[..., chunks, :]
        for t in reversed(range(chunk)):
            decay = steps.decay(t, chunks)
            g = steps.C[t][..., chunks, :] * gy_steps[t][..., chunks, :] + g_next
            delta_t, u_t = steps.delta[t][..., chunks], steps.u[t][..., chunks]
            through_decay = g * decay * states[t]
            dA += (through_decay * delta_t.unsqueeze(-1)).sum(dim=(0, 3), keepdim=True)[0]
            g_dot_b = (g * steps.B[t][..., chunks, :]).sum(-1)
            du[t][..., chunks] = delta_t * g_dot_b
            ddelta[t][..., chunks] = (through_decay * steps.A).sum(-1) + u_t * g_dot_b
            dB[t][..., chunks, :] = (g * (delta_t * u_t).unsqueeze(-1)).sum(2)
            dC[t][..., chunks, :] = (states[t + 1] * gy_steps[t][..., chunks, :]).sum(2)
            g_next = decay * g
    return (
        steps.steps_to_channels(du),
        steps.steps_to_channels(ddelta),
        dA.reshape(groups * per_group, n_state),
        steps.steps_to_groups(dB),
        steps.steps_to_groups(dC),
    )

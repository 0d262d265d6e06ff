"""Plain sequential selective scan: the ground truth for tests and the naive baseline for benches.

One Python iteration per step with autograd straight through it, so it stores every state: keep it
to small L when gradients are needed.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor


def selective_scan_reference(
    u: Tensor,
    delta: Tensor,
    A: Tensor,
    B: Tensor,
    C: Tensor,
    D: Tensor | None = None,
    z: Tensor | None = None,
    delta_bias: Tensor | None = None,
    delta_softplus: bool = False,
) -> Tensor:
    """Same arguments and result as `onebev_model.scan.selective_scan_fn`, step by step.

    Deliberately independent of the fast path (it repeats the small bias/softplus/D/z wrapper) so
    that comparing the two also checks that wrapper.
    """
    dtype = torch.float64 if u.dtype == torch.float64 else torch.float32
    u_, delta_, A_, B_, C_ = (x.to(dtype) for x in (u, delta, A, B, C))
    if delta_bias is not None:
        delta_ = delta_ + delta_bias.to(dtype)[:, None]
    if delta_softplus:
        delta_ = F.softplus(delta_)
    if B_.dim() == 3:
        B_, C_ = B_.unsqueeze(1), C_.unsqueeze(1)
    per_group = u.shape[1] // B_.shape[1]
    B_ = B_.repeat_interleave(per_group, dim=1)
    C_ = C_.repeat_interleave(per_group, dim=1)
    h = u_.new_zeros(u.shape[0], u.shape[1], A.shape[1])
    ys = []
    # unbind, not indexing per step: the backward of L index ops would cost O(L^2).
    for delta_t, u_t, B_t, C_t in zip(delta_.unbind(-1), u_.unbind(-1), B_.unbind(-1), C_.unbind(-1)):
        h = torch.exp(delta_t[:, :, None] * A_) * h + (delta_t * u_t)[:, :, None] * B_t
        ys.append((h * C_t).sum(-1))
    y = torch.stack(ys, dim=-1)
    if D is not None:
        y = y + D.to(dtype)[:, None] * u_
    if z is not None:
        y = y * F.silu(z.to(dtype))
    return y.to(u.dtype)

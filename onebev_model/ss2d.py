"""SS2D: VMamba's 2-D selective scan block (cross-scan in 4 directions, selective scan, cross-merge, gating).

Tensors are channel-last (B, H, W, d) at the block boundary. Inside, the image is read as 4 sequences of
L = H*W tokens: k0 row-major, k1 column-major, k2/k3 the same reversed, each scanned by its own parameters.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from onebev_model.precision import autocast_off
from onebev_model.scan import selective_scan_fn

DIRECTIONS = 4


def cross_scan(x: torch.Tensor) -> torch.Tensor:
    """(B, C, H, W) -> (B, 4, C, H*W): row-major, column-major, and both reversed."""
    batch, channels, height, width = x.shape
    # Written in place into one buffer: the scan inputs are the biggest tensors of a block.
    xs = x.new_empty(batch, 4, channels, height * width)
    xs[:, 0] = x.flatten(2)
    xs[:, 1].view(batch, channels, width, height).copy_(x.transpose(2, 3))
    xs[:, 2:] = xs[:, :2].flip(-1)
    return xs


def cross_merge(ys: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """(B, 4, C, H*W) -> (B, H, W, C) channel-last: undo each direction's ordering and sum.

    The adjoint of :func:`cross_scan` (up to the layout), so it maps ``cross_scan(x)`` to ``4 * x``.
    """
    batch, _, channels, _ = ys.shape
    both = ys[:, :2] + ys[:, 2:].flip(-1)
    rows = both[:, 0].view(batch, channels, height, width).permute(0, 2, 3, 1)
    cols = both[:, 1].view(batch, channels, width, height).permute(0, 3, 2, 1)
    # A contiguous first operand makes the sum contiguous channel-last, what LayerNorm and Linear want.
    return rows.contiguous() + cols


def _time_step_bias(channels: int, dt_min: float = 1e-3, dt_max: float = 0.1, dt_floor: float = 1e-4) -> torch.Tensor:
    """softplus^-1 of time steps log-uniform in [dt_min, dt_max] (Mamba's init), so softplus(bias) = dt."""
    dt = torch.exp(torch.rand(channels) * (math.log(dt_max) - math.log(dt_min)) + math.log(dt_min))
    dt = dt.clamp(min=dt_floor)
    return dt + torch.log(-torch.expm1(-dt))


class SS2D(nn.Module):
    """Selective-scan mixing of a (B, H, W, dim) map, VMamba "v2" forward with "v0" initialisation.

    in_proj splits into the scanned branch x and the gate z; x goes through a depthwise conv and SiLU,
    is cross-scanned, and each direction k derives its input-dependent step dt (rank ``rank``), B and C
    (``d_state`` each, shared by all channels of that direction) from the token. The 4 scans are merged,
    layer-normed, gated by SiLU(z) and projected back to ``dim``. The scan runs in fp32 whatever the
    autocast state, as the reference forces.
    """

    def __init__(self, dim: int, inner: int, rank: int, d_state: int, d_conv: int):
        super().__init__()
        self.inner, self.rank, self.d_state = inner, rank, d_state
        k = DIRECTIONS
        self.in_proj = nn.Linear(dim, 2 * inner, bias=False)
        self.conv2d = nn.Conv2d(inner, inner, d_conv, padding=(d_conv - 1) // 2, groups=inner, bias=True)
        # Per-direction projections stacked as plain parameters (the checkpoint's layout), not nn.Linear.
        bound = inner**-0.5  # nn.Linear's default init for the token -> (dt, B, C) projection
        self.x_proj_weight = nn.Parameter(torch.empty(k, rank + 2 * d_state, inner).uniform_(-bound, bound))
        self.dt_projs_weight = nn.Parameter(torch.empty(k, inner, rank).uniform_(-(rank**-0.5), rank**-0.5))
        self.dt_projs_bias = nn.Parameter(_time_step_bias(k * inner).view(k, inner))
        # A = -exp(A_logs) = -(1..N) per channel (S4D-real), stored as logs so A stays negative.
        self.A_logs = nn.Parameter(torch.log(torch.arange(1, d_state + 1, dtype=torch.float32)).repeat(k * inner, 1))
        self.Ds = nn.Parameter(torch.ones(k * inner))
        self.out_norm = nn.LayerNorm(inner)
        self.out_proj = nn.Linear(inner, dim, bias=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        batch, height, width, _ = x.shape
        length = height * width
        # The merged scan output returns to the block's input dtype (fp32 under autocast), as in the reference.
        out_dtype = x.dtype
        x, z = self.in_proj(x).chunk(2, dim=-1)
        x = F.silu(self.conv2d(x.permute(0, 3, 1, 2)))
        y = self._scan(cross_scan(x)).view(batch, DIRECTIONS, self.inner, length)
        y = cross_merge(y, height, width).to(out_dtype)
        return self.out_proj(self.out_norm(y) * F.silu(z))

    def _scan(self, xs: torch.Tensor) -> torch.Tensor:
        """Selective scan of the cross-scanned tokens xs (B, 4, inner, L) -> (B, 4*inner, L).

        Computed and returned in fp32 at least (fp64 stays fp64, for gradient checks).
        """
        batch, _, _, length = xs.shape
        dtype = torch.promote_types(xs.dtype, torch.float32)
        with autocast_off(xs.device):
            u = xs.to(dtype)
            x_dbl = torch.einsum("bkdl,kcd->bkcl", u, self.x_proj_weight.to(dtype))
            dt_low, b_in, c_out = torch.split(x_dbl, [self.rank, self.d_state, self.d_state], dim=2)
            dt = torch.einsum("bkrl,kdr->bkdl", dt_low, self.dt_projs_weight.to(dtype))
            return selective_scan_fn(
                u.reshape(batch, -1, length),
                dt.reshape(batch, -1, length),
                -torch.exp(self.A_logs.to(dtype)),
                b_in.contiguous(),
                c_out.contiguous(),
                D=self.Ds.to(dtype),
                delta_bias=self.dt_projs_bias.to(dtype).view(-1),
                delta_softplus=True,
            )

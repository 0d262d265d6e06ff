"""Building blocks against the laws and conventions of spec sections 1-2 (small tensors, real modules)."""

from __future__ import annotations

import math
from unittest import mock

import torch
import torch.nn.functional as F
from hypothesis import given, settings, strategies as st

import onebev_model.ss2d
from onebev_model.loss import focal_loss
from onebev_model.model_config import ModelConfig
from onebev_model.normalization import InputNormalization
from onebev_model.patch import PatchMerging
from onebev_model.position import sine_position_encoding
from onebev_model.scan.reference import selective_scan_reference
from onebev_model.ss2d import SS2D, cross_merge, cross_scan
from onebev_model.view_transform import MVTSampling, SampleEmbed
from onebev_model.vss import DropPath

MEAN, STD = (0.485, 0.456, 0.406), (0.229, 0.224, 0.225)
sizes = st.integers(min_value=1, max_value=7)


@settings(max_examples=30, deadline=None)
@given(height=sizes, width=sizes, seed=st.integers(0, 2**16))
def test_cross_merge_of_cross_scan_is_four_times_the_input(height, width, seed):
    x = torch.randn(2, 3, height, width, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
    merged = cross_merge(cross_scan(x), height, width)
    torch.testing.assert_close(merged, 4 * x.permute(0, 2, 3, 1))  # merged comes back channel-last


@settings(max_examples=30, deadline=None)
@given(height=sizes, width=sizes, seed=st.integers(0, 2**16))
def test_cross_merge_is_the_adjoint_of_cross_scan(height, width, seed):
    gen = torch.Generator().manual_seed(seed)
    x = torch.randn(1, 2, height, width, generator=gen, dtype=torch.float64)
    y = torch.randn(1, 4, 2, height * width, generator=gen, dtype=torch.float64)
    lhs = (cross_scan(x) * y).sum()
    rhs = (x.permute(0, 2, 3, 1) * cross_merge(y, height, width)).sum()
    torch.testing.assert_close(lhs, rhs)


def test_cross_scan_orders():
    x = torch.arange(6.0).view(1, 1, 2, 3)  # value = row-major index h*3 + w
    xs = cross_scan(x)[0, :, 0]
    assert xs[0].tolist() == [0, 1, 2, 3, 4, 5]
    assert xs[1].tolist() == [0, 3, 1, 4, 2, 5]  # column-major: index w*H + h
    assert xs[2].tolist() == [5, 4, 3, 2, 1, 0]
    assert xs[3].tolist() == [5, 2, 4, 1, 3, 0]


def _single_direction_ss2d(direction: int) -> SS2D:
    """An SS2D (1x1 'depthwise conv', no skip term) in which only scan ``direction`` contributes."""
    torch.manual_seed(direction)
    block = SS2D(dim=4, inner=4, rank=2, d_state=3, d_conv=1).double()
    with torch.no_grad():
        block.Ds.zero_()
        c_rows = block.x_proj_weight[:, block.rank + block.d_state:]
        for k in range(4):
            if k != direction:
                c_rows[k].zero_()  # C_k = 0: direction k adds nothing
    return block


def test_each_direction_is_causal_in_its_own_order():
    height, width = 3, 4
    row_major = torch.arange(height * width).view(height, width)
    orders = [row_major, row_major.T.reshape(-1).argsort().view(height, width)]  # position of each cell in k0/k1
    for direction in range(4):
        block = _single_direction_ss2d(direction)
        x = torch.randn(1, height, width, 4, dtype=torch.float64)
        poked = x.clone()
        poked[0, 1, 2] += 1.0
        changed = (block(poked) - block(x)).abs().amax(-1)[0] > 1e-12
        order = orders[direction % 2]
        t0 = order[1, 2]
        after = order >= t0 if direction < 2 else order <= t0  # k2/k3 run the same orders backwards
        assert changed.any()
        assert not (changed & ~after).any(), f"direction {direction} reads a token out of its scan order"


def test_ss2d_matches_the_spec_direction_by_direction():
    """Spec 2.2 written out per direction with explicit token orders and the sequential reference scan."""
    torch.manual_seed(0)
    height, width, dim, inner, rank, n_state = 3, 4, 4, 6, 2, 3
    block = SS2D(dim, inner, rank, n_state, d_conv=3).double()
    with torch.no_grad():
        for parameter in block.parameters():  # away from the init, so that swapped roles would show
            parameter.add_(0.3 * torch.randn_like(parameter))
    x = torch.randn(2, height, width, dim, dtype=torch.float64)
    branch, gate = block.in_proj(x).split(inner, dim=-1)
    tokens = F.silu(block.conv2d(branch.permute(0, 3, 1, 2))).flatten(2)  # (B, inner, L) row-major
    row_major = torch.arange(height * width)
    col_major = row_major.view(height, width).T.reshape(-1)
    merged = torch.zeros_like(tokens)
    for k, order in enumerate([row_major, col_major, row_major.flip(0), col_major.flip(0)]):
        u = tokens[:, :, order]
        projected = torch.einsum("cd,bdl->bcl", block.x_proj_weight[k], u)
        dt_low, b_in, c_out = projected.split([rank, n_state, n_state], dim=1)
        dt = torch.einsum("dr,brl->bdl", block.dt_projs_weight[k], dt_low)
        channels = slice(k * inner, (k + 1) * inner)
        merged[:, :, order] += selective_scan_reference(
            u, dt, -torch.exp(block.A_logs[channels]), b_in, c_out, D=block.Ds[channels],
            delta_bias=block.dt_projs_bias[k], delta_softplus=True)
    y = merged.view(2, inner, height, width).permute(0, 2, 3, 1)
    expected = block.out_proj(block.out_norm(y) * F.silu(gate))
    torch.testing.assert_close(block(x), expected)


def test_scan_and_sampling_locations_stay_fp32_under_bf16_autocast():
    block = SS2D(dim=8, inner=8, rank=1, d_state=4, d_conv=3)
    seen = []
    real_scan = onebev_model.ss2d.selective_scan_fn

    def recording_scan(u, delta, A, B, C, **kwargs):
        seen.extend(t.dtype for t in (u, delta, A, B, C))
        return real_scan(u, delta, A, B, C, **kwargs)

    x = torch.randn(1, 4, 5, 8)
    expected = block(x)
    with mock.patch.object(onebev_model.ss2d, "selective_scan_fn", recording_scan), \
            torch.autocast("cpu", dtype=torch.bfloat16):
        mixed = block(x)
        _, grid = MVTSampling(8, 2)(torch.randn(1, 3, 8), torch.randn(1, 8, 4, 6), torch.randn(3, 8))
    assert set(seen) == {torch.float32}
    assert grid.dtype == torch.float32
    torch.testing.assert_close(mixed.float(), expected, atol=0.05, rtol=0.05)


def test_ss2d_keeps_channel_last_shape_and_trains_every_parameter():
    block = SS2D(dim=8, inner=16, rank=1, d_state=4, d_conv=3)
    x = torch.randn(2, 3, 5, 8)
    out = block(x)
    assert out.shape == x.shape
    out.square().sum().backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in block.parameters())


def test_patch_merging_pads_odd_sizes_and_orders_subgrids():
    dim = 2
    merge = PatchMerging(dim)
    captured = {}
    merge.norm.register_forward_hook(lambda m, i, o: captured.setdefault("cat", i[0]))
    x = torch.zeros(1, 3, 5, dim)
    x[0, 1, 0] = 1.0  # odd row, even col -> second sub-grid
    x[0, 0, 1] = 2.0  # even row, odd col -> third sub-grid
    out = merge(x)
    assert out.shape == (1, 2, 3, 2 * dim)
    cell = captured["cat"][0, 0, 0]
    assert cell.tolist() == [0, 0, 1, 1, 2, 2, 0, 0]
    assert captured["cat"][0, 1, 2].abs().sum() == 0  # the padded bottom-right corner reads zeros


def test_sine_encoding_formula_and_channel_order():
    rows, cols, channels = 4, 6, 16
    pos = sine_position_encoding(rows, cols, channels).view(rows, cols, channels)
    r, c = 2, 5
    y = (r + 1) / rows * 2 * math.pi
    x = (c + 1) / cols * 2 * math.pi
    half = channels // 2
    for pair in range(half // 2):
        freq = 10000 ** (2 * pair / half)
        torch.testing.assert_close(pos[r, c, 2 * pair], torch.tensor(math.sin(y / freq)), atol=1e-5, rtol=0)
        torch.testing.assert_close(pos[r, c, 2 * pair + 1], torch.tensor(math.cos(y / freq)), atol=1e-5, rtol=0)
        torch.testing.assert_close(pos[r, c, half + 2 * pair], torch.tensor(math.sin(x / freq)), atol=1e-5, rtol=0)
    assert torch.equal(pos[:, 0, :half], pos[:, 3, :half])  # y half constant along a row


HEIGHT, WIDTH = 6, 10


def _ramp_sampling(offsets_px: torch.Tensor, refs: torch.Tensor) -> tuple[MVTSampling, torch.Tensor]:
    """Sampling with identity value projection, query-independent refs (P, 2) and offsets (P, P, 2) in
    pixels, over a map whose channels are the x pixel, the y pixel, x + y and 1."""
    p, dim = refs.shape[0], 4
    sampling = MVTSampling(dim, p)
    with torch.no_grad():
        sampling.value_proj.weight.copy_(torch.eye(dim))
        sampling.value_proj.bias.zero_()
        sampling.sampling_points.weight.zero_()
        sampling.sampling_points.bias.copy_(torch.logit(refs).flatten())
        sampling.sampling_offsets.weight.zero_()
        sampling.sampling_offsets.bias.copy_(offsets_px.flatten())
    xs = torch.arange(WIDTH, dtype=torch.float32).expand(HEIGHT, WIDTH)
    ys = torch.arange(HEIGHT, dtype=torch.float32)[:, None].expand(HEIGHT, WIDTH)
    value = torch.stack([xs, ys, xs + ys, torch.ones_like(xs)])[None]
    return sampling, value


def _sample(sampling: MVTSampling, value: torch.Tensor, queries: int) -> torch.Tensor:
    """The reference's samples (B, C, Q, P*P): grid_sample of the value map at the sampling grid."""
    projected, grid = sampling(torch.randn(1, queries, 4), value, torch.randn(queries, 4))
    return F.grid_sample(projected, grid, mode="bilinear", padding_mode="zeros", align_corners=False)


def test_sample_i_j_is_reference_point_j_moved_by_offset_i_j_in_pixels():
    p = 3
    refs = torch.tensor([[0.3, 0.5], [0.45, 0.4], [0.6, 0.55]])  # (x, y) fractions of width / height
    offsets = torch.arange(p * p * 2, dtype=torch.float32).view(p, p, 2) * 0.1 - 0.8
    sampling, value = _ramp_sampling(offsets, refs)
    samples = _sample(sampling, value, queries=2)[0]  # (C, Q, P*P)
    # Pixel centres (align_corners=False): pixel = fraction * size - 0.5.
    expected_x = (refs[None, :, 0] * WIDTH - 0.5 + offsets[..., 0]).flatten()  # index i*P + j
    expected_y = (refs[None, :, 1] * HEIGHT - 0.5 + offsets[..., 1]).flatten()
    torch.testing.assert_close(samples[0], expected_x.expand(2, -1), atol=1e-4, rtol=0)
    torch.testing.assert_close(samples[1], expected_y.expand(2, -1), atol=1e-4, rtol=0)


def test_sampling_outside_the_map_reads_zeros():
    sampling, value = _ramp_sampling(torch.full((2, 2, 2), -50.0), torch.full((2, 2), 0.5))
    assert _sample(sampling, value, queries=2).abs().max() == 0


def test_sample_embed_equals_conv_over_the_tiled_sample_image_with_its_gradients():
    rows, cols, p, dim, channels = 3, 4, 5, 6, 6
    embed = SampleEmbed(dim, p)
    value = torch.randn(2, channels, 7, 9, requires_grad=True)
    grid = (torch.rand(2, rows * cols, p * p, 2) * 2.4 - 1.2).requires_grad_()  # some samples fall outside the map
    samples = F.grid_sample(value, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
    # The reference's image: row = bev_row*P + i, col = bev_col*P + j, sample index i*P + j.
    image = samples.view(2, dim, rows, cols, p, p).permute(0, 1, 2, 4, 3, 5).reshape(2, dim, rows * p, cols * p)
    expected = embed.norm(F.conv2d(image, embed.proj.weight, embed.proj.bias, stride=p).permute(0, 2, 3, 1))
    got = embed(value, grid, rows, cols)
    torch.testing.assert_close(got, expected, atol=1e-5, rtol=1e-5)
    weights = torch.randn_like(got)  # a loss that weighs every output differently
    inputs = (value, grid, embed.proj.weight, embed.proj.bias)
    for mine, reference in zip(torch.autograd.grad((got * weights).sum(), inputs),
                               torch.autograd.grad((expected * weights).sum(), inputs)):
        torch.testing.assert_close(mine, reference, atol=1e-4, rtol=1e-4)


def test_normalisations():
    images = torch.tensor(MEAN).view(1, 3, 1, 1) * 255 + torch.zeros(1, 3, 2, 2)
    imagenet = InputNormalization("imagenet", MEAN, STD)
    torch.testing.assert_close(imagenet(images), torch.zeros_like(images))
    torch.testing.assert_close(imagenet(images + 255 * torch.tensor(STD).view(1, 3, 1, 1)), torch.ones_like(images))
    reference = InputNormalization("reference", MEAN, STD)
    # The authors' quirk: 255 * imagenet + 254 * mean/std per channel (spec 5.1), ~538/517/458 at mean.
    expected = 254 * torch.tensor(MEAN) / torch.tensor(STD)
    torch.testing.assert_close(reference(images)[0, :, 0, 0], expected)


def test_model_config_default_normalisation_is_imagenet():
    assert ModelConfig().normalization == "imagenet"


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**16), scale=st.floats(0.1, 8.0))
def test_focal_loss_is_bounded_by_cross_entropy(seed, scale):
    gen = torch.Generator().manual_seed(seed)
    logits = torch.randn(2, 3, 5, 5, generator=gen) * scale
    targets = (torch.rand(2, 3, 5, 5, generator=gen) > 0.5).float()
    ce = F.binary_cross_entropy_with_logits(logits, targets, reduction="none").mean(dim=(0, 2, 3)).sum()
    focal = focal_loss(logits, targets)
    assert 0 <= focal <= ce
    # gamma 0 is plain BCE: the sum over classes of the class means.
    torch.testing.assert_close(focal_loss(logits, targets, gamma=0.0), ce)


def test_focal_loss_down_weights_easy_pixels():
    targets = torch.ones(1, 1, 2, 2)
    easy, hard = torch.full_like(targets, 3.0), torch.full_like(targets, -3.0)
    ce_easy = F.binary_cross_entropy_with_logits(easy, targets)
    assert focal_loss(easy, targets) < 0.01 * ce_easy  # (1 - 0.95)^2 = 0.0023
    assert focal_loss(hard, targets) > 0.9 * F.binary_cross_entropy_with_logits(hard, targets)


def test_focal_loss_runs_in_fp32_and_checks_shapes():
    logits = torch.randn(1, 2, 3, 3, dtype=torch.bfloat16)
    assert focal_loss(logits, torch.zeros(1, 2, 3, 3)).dtype == torch.float32
    try:
        focal_loss(logits, torch.zeros(1, 3, 3, 3))
    except ValueError as error:
        assert "(1, 2, 3, 3)" in str(error)
    else:
        raise AssertionError("shape mismatch accepted")


def test_drop_path_keeps_expectation_and_is_off_in_eval():
    drop = DropPath(0.25)
    x = torch.ones(4000, 3)
    out = drop(x)
    kept = out[:, 0] > 0
    assert torch.all(out[kept] == 1 / 0.75) and torch.all(out[~kept] == 0)
    assert abs(kept.float().mean().item() - 0.75) < 0.05
    drop.eval()
    assert torch.equal(drop(x), x)

"""CPU benchmark of the OneBEV model: full-size forward, small-preset training step, fused MVT sampling.

    .venv/bin/python bench/bench_model.py [--quick]

Prints a table: forward wall time per component and peak RSS of ``onebev-nuscenes`` at 180x3200
(batch 1, no grad); steady-state time of an ``onebev-tiny`` AdamW step at (2, 3, 64, 1024); and the
fused sample-embedding of the view transformation against the reference's formulation (grid_sample of
all samples, tiled image, PxP stride-P convolution) measured in the same process. Timings on a shared
machine are noisy: the load average is printed with them.
"""

from __future__ import annotations

import argparse
import resource
import statistics
import time
from collections.abc import Callable

import numba
import torch
import torch.nn.functional as F
from benchlib import load_average

from onebev_model import build_model
from onebev_model.view_transform import SampleEmbed


def peak_rss_gb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20  # Linux: KiB


def timed(fn: Callable[[], object], repeats: int) -> list[float]:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return times


def full_forward(repeats: int) -> list[tuple[str, str]]:
    """onebev-nuscenes at the training size; component times from hooks on the model's children."""
    torch.manual_seed(0)
    model = build_model("onebev-nuscenes").eval()
    images = torch.rand(1, 3, 180, 3200) * 255
    spans: dict[str, float] = {}
    for name, child in model.named_children():
        child.register_forward_pre_hook(lambda m, a, name=name: spans.__setitem__(name, -time.perf_counter()))
        child.register_forward_hook(lambda m, a, o, name=name: spans.__setitem__(name, spans[name] + time.perf_counter()))
    rss_before = peak_rss_gb()
    cpu_start = time.process_time()
    with torch.no_grad():
        totals = timed(lambda: model(images), repeats)
    cpu_per_run = (time.process_time() - cpu_start) / repeats
    best, whole = min(totals), statistics.fmean(totals)
    parts = ", ".join(f"{name} {spans[name]:.1f}" for name in ("backbone", "neck", "view_transform", "head"))
    return [
        ("nuscenes forward 180x3200 bs1 (s)", f"best {best:.1f}, whole-run mean {whole:.1f}"
         + (f" (runs: {', '.join(f'{t:.1f}' for t in totals)})" if repeats > 1 else "")),
        ("  CPU time per run, all threads (s)", f"{cpu_per_run:.1f}"),
        ("  last run per component (s)", parts),
        ("  peak RSS (GB): before / after", f"{rss_before:.2f} / {peak_rss_gb():.2f}"),
    ]


def tiny_training_step(steps: int) -> list[tuple[str, str]]:
    torch.manual_seed(0)
    model = build_model("onebev-tiny").train()
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-3)
    images = torch.rand(2, 3, 64, 1024) * 255
    targets = (torch.rand(2, 6, 200, 200) > 0.5).float()

    def step() -> None:
        loss = model.loss(model(images), targets)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()

    first = timed(step, 1)  # first-touch allocations: in the whole-run mean, not the steady figures
    times = timed(step, steps)
    whole = statistics.fmean(first + times)
    return [("tiny train step bs2 64x1024 (s)", f"steady median {statistics.median(times):.2f}, min {min(times):.2f}; "
                                                f"whole-run mean {whole:.2f}"),
            ("  peak RSS so far (GB)", f"{peak_rss_gb():.2f}")]


def sample_embed_ratio(repeats: int) -> list[tuple[str, str]]:
    """One MVT layer's sampling + embedding at 200x200, P = 5, C = 128 on a 23x400 map (forward)."""
    torch.manual_seed(0)
    rows = cols = 200
    p, dim = 5, 128
    embed = SampleEmbed(dim, p)
    value = torch.randn(1, dim, 23, 400)
    grid = torch.rand(1, rows * cols, p * p, 2) * 2 - 1

    def reference() -> torch.Tensor:
        samples = F.grid_sample(value, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
        image = samples.view(1, dim, rows, cols, p, p).permute(0, 1, 2, 4, 3, 5).reshape(1, dim, rows * p, cols * p)
        return F.conv2d(image, embed.proj.weight, embed.proj.bias, stride=p)

    with torch.no_grad():
        fused = min(timed(lambda: embed(value, grid, rows, cols), repeats))
        tiled = min(timed(reference, repeats))
    return [("MVT sample+embed fused / reference (s)", f"{fused:.2f} / {tiled:.2f} = {fused / tiled:.2f}x")]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="one full-size forward, few repeats elsewhere")
    args = parser.parse_args()
    repeats = 1 if args.quick else 2
    print(load_average("start"))
    rows = [("torch / numba threads", f"{torch.get_num_threads()} / {numba.get_num_threads()}")]
    rows += full_forward(repeats)
    rows += tiny_training_step(3 if args.quick else 10)
    rows += sample_embed_ratio(2 if args.quick else 5)
    width = max(len(name) for name, _ in rows)
    for name, value in rows:
        print(f"{name:<{width}}  {value}")
    print(load_average("end"))


if __name__ == "__main__":
    main()

"""Device check of the OneBEV model: a bf16-autocast training step and agreement with the CPU fp32 forward.

    .venv/bin/python bench/gpu_step.py                       # CUDA, onebev-nuscenes, 180x3200, batch 2
    .venv/bin/python bench/gpu_step.py --device cpu --small  # exercise the script on CPU (onebev-tiny)

Prints the selective-scan backend, steady-state step time (forward + backward + AdamW with grad-norm
clipping at 35, bf16 autocast; the scan and the sampling locations stay fp32 inside the model), peak
device memory, and the largest logit difference between the device forward (fp32, then autocast) and
the CPU fp32 forward of the same weights on the same image. ``--json FILE`` also writes the numbers.
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import json
import statistics
import time
from pathlib import Path

import torch
from benchlib import load_average

from onebev_model import build_model
from onebev_model.scan import scan_backend


def synchronize(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def autocast(device: torch.device, enabled: bool) -> contextlib.AbstractContextManager[None]:
    return torch.autocast(device.type, dtype=torch.bfloat16) if enabled else contextlib.nullcontext()


def agreement(model: torch.nn.Module, device: torch.device, images: torch.Tensor) -> dict[str, float]:
    """Max |logit difference| of the device forward (fp32 and bf16 autocast) vs the CPU fp32 forward."""
    reference_model = copy.deepcopy(model).cpu().eval()
    model.eval()
    with torch.no_grad():
        reference = reference_model(images)
        scale = reference.abs().max().item()
        result = {"logit_max_abs": scale}
        for label, amp in (("fp32", False), ("bf16_autocast", True)):
            with autocast(device, amp):
                logits = model(images.to(device)).float().cpu()
            result[f"{label}_max_abs_diff"] = (logits - reference).abs().max().item()
            result[f"{label}_max_rel_diff"] = result[f"{label}_max_abs_diff"] / scale
    return result


def training_steps(model: torch.nn.Module, device: torch.device, batch: int, size: tuple[int, int], steps: int,
                   amp: bool) -> dict[str, float]:
    model.train()
    optimizer = torch.optim.AdamW(model.parameters(), lr=5e-4, weight_decay=0.01)
    generator = torch.Generator().manual_seed(1)
    images = (torch.rand(batch, 3, *size, generator=generator) * 255).to(device)
    rows, cols = model.config.logits_size
    targets = (torch.rand(batch, model.config.num_classes, rows, cols, generator=generator) > 0.8).float().to(device)
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    times, losses = [], []
    for _ in range(steps + 1):  # the first step pays for allocation and kernel selection
        synchronize(device)
        start = time.perf_counter()
        with autocast(device, amp):
            loss = model.loss(model(images), targets)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), max_norm=35.0)
        optimizer.step()
        synchronize(device)
        times.append(time.perf_counter() - start)
        losses.append(loss.item())
    result = {"step_s_median": statistics.median(times[1:]), "step_s_whole_mean": statistics.fmean(times),
              "step_s_first": times[0],
              "loss_first": losses[0], "loss_last": losses[-1]}
    if device.type == "cuda":
        result["peak_memory_gib"] = torch.cuda.max_memory_allocated(device) / 2**30
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cuda", help="torch device (default cuda)")
    parser.add_argument("--small", action="store_true", help="onebev-tiny at 64x1024 instead of the paper model")
    parser.add_argument("--batch", type=int, default=2)
    parser.add_argument("--steps", type=int, default=5, help="timed steps after one warm-up step")
    parser.add_argument("--no-amp", action="store_true", help="train in fp32 instead of bf16 autocast")
    parser.add_argument("--json", type=Path, help="also write the results to this JSON file")
    args = parser.parse_args()

    print(load_average("start"))
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        parser.error("--device cuda: no CUDA device visible (use --device cpu --small to exercise the script)")
    preset, size = ("onebev-tiny", (64, 1024)) if args.small else ("onebev-nuscenes", (180, 3200))
    torch.manual_seed(0)
    model = build_model(preset).to(device)
    images = torch.rand(1, 3, *size, generator=torch.Generator().manual_seed(0)) * 255

    results: dict[str, object] = {"device": str(torch.cuda.get_device_name(device) if device.type == "cuda"
                                                 else device), "preset": preset, "input": list(size),
                                  "batch": args.batch, "scan_backend": scan_backend(device), "amp": not args.no_amp}
    results["agreement"] = agreement(model, device, images)
    results["training"] = training_steps(model, device, args.batch, size, args.steps, amp=not args.no_amp)
    rows = [(f"{key}.{sub}", f"{number:.4g}") for key, value in results.items() if isinstance(value, dict)
            for sub, number in value.items()]
    rows = [(key, str(value)) for key, value in results.items() if not isinstance(value, dict)] + rows
    width = max(len(name) for name, _ in rows)
    for name, value in rows:
        print(f"{name:<{width}}  {value}")
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))
    print(load_average("end"))


if __name__ == "__main__":
    main()

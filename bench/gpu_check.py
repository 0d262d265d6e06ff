"""One prepared GPU check of the training path: scan kernels, a full-model step, CPU agreement, a short run.

    PYTHONPATH=. python bench/gpu_check.py --out DIR                   # CUDA at the paper's shapes (<= 8 min, H100)
    PYTHONPATH=. python bench/gpu_check.py --out DIR --device cpu --small   # every item, tiny, on the CPU

Writes DIR/gpu_check.json and prints a table. Runs from the repository alone on a machine with torch,
triton, numpy, h5py and OpenCV; it never imports the nuScenes devkit (item 4 writes its shard set
directly in the shard format instead of building one).

1. scan: the selective scan alone at the model's two largest shapes (backbone first stage: batch 2 x
   4 directions x 192 channels, L = 36,000; MVT: 4 x 128 channels, L = 40,000; d_state 16), forward
   and forward+backward, per backend (triton, chunked torch, mamba-ssm where it imports; numba and
   torch on the CPU), median seconds and the ratio to the chunked torch scan in the same process;
   plus each backend's max relative error (output and gradients) against the float64 sequential
   reference on a short sequence.
2. step: ``onebev-nuscenes`` at 180x3200, batch 2, bf16 autocast: forward + backward + AdamW step
   with clipping at 35, median of 20 after warm-up, and the peak device memory.
3. agreement: the same weights on the CPU (fp32) and on the device (fp32, TF32 off), on a small
   input: max relative difference of the logits and of a few parameters' gradients.
4. train: 30 iterations of the training loop (``onebev_model.training.train``, what ``onebev-train``
   runs) with the ``nuscenes-360`` preset from scratch on a procedural shard set of 600x9600 JPEG
   panoramas: samples/s, and the time each iteration waited for the data loader.

Targets (issue 14, one H100): triton forward+backward >= 20x the chunked torch scan at L = 36,000; one
step <= 0.5 s; peak memory <= 40 GB. The table marks each; the check itself never fails on them.
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import dataclasses
import functools
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import Any

import torch

from onebev_model import build_model
from onebev_model.model import OneBEV
from onebev_model.scan import scan_backend, selective_scan_fn, selective_scan_reference
from onebev_model.training import train
from onebev_model.training_config import resolve
from stitcher.atomic import write_text_atomic
from stitcher.classes import NUSCENES_CLASSES
from stitcher.procedural_shards import write_procedural_shards

TARGETS = {"scan_speedup": 20.0, "step_s": 0.5, "peak_memory_gb": 40.0}


class Sizes:
    """Everything that differs between the real check and the ``--small`` CPU rehearsal."""

    def __init__(self, small: bool):
        self.small = small
        # (name, batch, dim = 4 directions x channels, L); groups = 4 (one B/C per direction)
        self.scans = ([("stage1", 1, 4 * 8, 600), ("mvt", 1, 4 * 8, 700)] if small else
                      [("stage1", 2, 4 * 192, 36_000), ("mvt", 2, 4 * 128, 40_000)])
        self.check_length = 40 if small else 300
        self.scan_repeats = 2 if small else 5
        self.model = "onebev-tiny" if small else "onebev-nuscenes"
        self.step_input = (32, 512) if small else (180, 3200)
        self.steps = 1 if small else 20
        self.agreement_input = (32, 512) if small else (64, 1024)
        self.train_preset = "tiny" if small else "nuscenes-360"
        self.train_overrides = {"input_size": "32x512"} if small else {}
        self.iterations = 4 if small else 30
        self.pano_size = (60, 960) if small else (600, 9600)


def synchronize(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def timed(work: Callable[[], object], device: torch.device, repeats: int, warm_up: bool = True) -> float:
    """Median seconds of ``work()`` over ``repeats`` calls, after one warm-up call (compilation, allocation)."""
    if warm_up:
        work()
    times = []
    for _ in range(repeats):
        synchronize(device)
        start = time.perf_counter()
        work()
        synchronize(device)
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def scan_inputs(batch: int, dim: int, length: int, device: torch.device, dtype=torch.float32) -> dict[str, torch.Tensor]:
    """VMamba-like inputs: A = -(1..16) per row (v0 init), steps softplus(dt - 4) ~ 0.02, grouped B/C, D."""
    gen = torch.Generator().manual_seed(0)
    tensors = {
        "u": torch.randn(batch, dim, length, generator=gen),
        "delta": torch.randn(batch, dim, length, generator=gen) * 0.5,
        "A": -torch.arange(1, 17, dtype=torch.float32).repeat(dim, 1),
        "B": torch.randn(batch, 4, 16, length, generator=gen),
        "C": torch.randn(batch, 4, 16, length, generator=gen),
        "D": torch.ones(dim),
        "delta_bias": torch.full((dim,), -4.0),
    }
    return {k: v.to(device, dtype).requires_grad_() for k, v in tensors.items()}


def scan_backends(device: torch.device) -> list[str]:
    """The backends worth timing on ``device``; chunked torch first (the baseline)."""
    if device.type == "cpu":
        return ["torch", "numba"]
    names = ["torch", "triton"]
    if scan_backend(device) == "mamba_ssm":
        names.append("mamba_ssm")
    return names


def scan_error(backend: str, device: torch.device, length: int) -> float:
    """Max relative error (output and every gradient) of ``backend`` in fp32 vs the float64 reference."""
    exact = scan_inputs(1, 16, length, device, torch.float64)
    single = {k: v.detach().float().requires_grad_() for k, v in exact.items()}

    def outputs(scan: Callable[..., torch.Tensor], inputs: dict[str, torch.Tensor]) -> list[torch.Tensor]:
        y = scan(**inputs, delta_softplus=True)
        return [y, *torch.autograd.grad(y, list(inputs.values()), torch.ones_like(y))]

    want = outputs(selective_scan_reference, exact)
    got = outputs(functools.partial(selective_scan_fn, backend=backend), single)
    return max(((g.double() - w).abs().max() / w.abs().max()).item() for g, w in zip(got, want))


def check_scan(sizes: Sizes, device: torch.device) -> dict[str, Any]:
    results: dict[str, Any] = {}
    for name, batch, dim, length in sizes.scans:
        inputs = scan_inputs(batch, dim, length, device)
        for backend in scan_backends(device):
            def forward() -> None:
                with torch.no_grad():
                    selective_scan_fn(**inputs, delta_softplus=True, backend=backend)

            def forward_backward() -> None:
                y = selective_scan_fn(**inputs, delta_softplus=True, backend=backend)
                torch.autograd.grad(y, list(inputs.values()), torch.ones_like(y))

            row = {"shape": [batch, dim, length],
                   "fwd_s": timed(forward, device, sizes.scan_repeats),
                   "fwd_bwd_s": timed(forward_backward, device, max(1, sizes.scan_repeats - 2))}
            baseline = results.get(f"{name}/torch")
            if baseline:
                row["fwd_speedup_vs_torch"] = baseline["fwd_s"] / row["fwd_s"]
                row["fwd_bwd_speedup_vs_torch"] = baseline["fwd_bwd_s"] / row["fwd_bwd_s"]
            results[f"{name}/{backend}"] = row
    for backend in scan_backends(device):
        results[f"error/{backend}"] = {"length": sizes.check_length,
                                       "max_rel_error": scan_error(backend, device, sizes.check_length)}
    return results


def autocast(device: torch.device, enabled: bool) -> contextlib.AbstractContextManager[None]:
    return torch.autocast(device.type, dtype=torch.bfloat16) if enabled and device.type == "cuda" \
        else contextlib.nullcontext()


def random_batch(model: OneBEV, batch: int, size: tuple[int, int], device: torch.device):
    generator = torch.Generator().manual_seed(1)
    images = torch.rand(batch, 3, *size, generator=generator) * 255
    rows, cols = model.config.logits_size
    targets = (torch.rand(batch, model.config.num_classes, rows, cols, generator=generator) > 0.8).float()
    return images.to(device), targets.to(device)


def check_step(sizes: Sizes, device: torch.device) -> dict[str, Any]:
    """Median training step (forward, loss, backward, clip at 35, AdamW) and peak memory."""
    torch.manual_seed(0)
    model = build_model(sizes.model, input_size=sizes.step_input).to(device).train()
    optimizer = torch.optim.AdamW(model.parameters(), lr=5e-4, weight_decay=0.01)
    images, targets = random_batch(model, 2, sizes.step_input, device)
    losses = []

    def step() -> None:
        with autocast(device, True):
            logits = model(images)
        loss = model.loss(logits.float(), targets)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 35.0)
        optimizer.step()
        losses.append(loss.item())

    synchronize(device)
    start = time.perf_counter()
    step()  # the first step pays for kernel compilation and allocation
    first = time.perf_counter() - start
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    result = {"model": sizes.model, "input": list(sizes.step_input), "batch": 2,
              "amp": "bf16" if device.type == "cuda" else "off (CPU)",
              "first_step_s": first, "step_s": timed(step, device, sizes.steps, warm_up=False), "steps": sizes.steps,
              "loss_first": losses[0], "loss_last": losses[-1]}
    if device.type == "cuda":
        result["peak_memory_gb"] = torch.cuda.max_memory_allocated(device) / 1e9
    return result


def check_agreement(sizes: Sizes, device: torch.device) -> dict[str, Any]:
    """Same weights, same input: CPU fp32 vs ``device`` fp32 (TF32 off), logits and selected gradients.

    In eval mode, so that stochastic depth draws nothing and both sides compute the same function."""
    torch.manual_seed(0)
    model = build_model(sizes.model, input_size=sizes.agreement_input).eval()
    images, targets = random_batch(model, 1, sizes.agreement_input, torch.device("cpu"))
    names = [name for name, _ in model.named_parameters()]
    chosen = [names[0], next(n for n in names if n.endswith("A_logs")), "view_transform.bev_embedding.weight",
              [n for n in names if n.startswith("head.") and n.endswith("weight")][-1]]
    results: dict[str, Any] = {}
    outputs = {}
    tf32 = torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32
    torch.backends.cuda.matmul.allow_tf32 = torch.backends.cudnn.allow_tf32 = False
    try:
        for where, net in (("cpu", model), ("device", copy.deepcopy(model).to(device))):
            at = next(net.parameters()).device
            logits = net(images.to(at))
            net.loss(logits, targets.to(at)).backward()
            params = dict(net.named_parameters())
            outputs[where] = [logits.detach().cpu()] + [params[name].grad.cpu() for name in chosen]
    finally:
        torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32 = tf32
    for label, got, want in zip(["logits", *(f"grad {name}" for name in chosen)], outputs["device"], outputs["cpu"]):
        scale = want.abs().max().item() or 1.0
        results[label] = (got - want).abs().max().item() / scale
    results["input"] = list(sizes.agreement_input)
    return results


class WaitRecorder:
    """A training reporter that records, per iteration, the time spent waiting for the next batch."""

    def __init__(self) -> None:
        self.waits: list[float] = []
        self.arrivals: list[float] = []
        self.lines: list[str] = []

    def progress(self, items: Iterable, total: int, description: str) -> Iterator:
        iterator = iter(items)
        while True:
            start = time.perf_counter()
            try:
                batch = next(iterator)
            except StopIteration:
                return
            self.arrivals.append(time.perf_counter())
            self.waits.append(self.arrivals[-1] - start)
            yield batch

    def step(self, values: dict[str, float]) -> None:
        pass

    def info(self, text: str) -> None:
        self.lines.append(text)


def check_training(sizes: Sizes, device: torch.device, workdir: Path) -> dict[str, Any]:
    """``sizes.iterations`` micro-steps of the real loop on procedural shards; samples/s and data waits."""
    # From scratch: the ImageNet checkpoint cannot be downloaded there, and the weights do not change the speed.
    cfg = resolve(sizes.train_preset, {"epochs": "1", "eval_every": "0", **sizes.train_overrides})
    cfg = dataclasses.replace(cfg, pretrained_backbone=False)
    frames = sizes.iterations * cfg.batch_size
    start = time.perf_counter()
    data = write_procedural_shards(workdir / "shards", {cfg.train_split: frames}, dataset="nuscenes-360",
                                   classes=NUSCENES_CLASSES, pano_size=sizes.pano_size)
    written = time.perf_counter() - start
    recorder = WaitRecorder()
    run_dir = workdir / "run"
    train(data, run_dir, cfg, device=device.type, reporter=recorder)
    record = json.loads((run_dir / "config.json").read_text())
    # Iteration k's time runs from batch k's arrival to batch k+1's; the first few pay for warm-up.
    skip = min(3, len(recorder.arrivals) // 2)
    span = recorder.arrivals[-1] - recorder.arrivals[skip]
    waits = recorder.waits[skip + 1:]
    return {
        "preset": sizes.train_preset, "iterations": len(recorder.waits), "num_workers": cfg.num_workers,
        "pano_size": list(sizes.pano_size), "input": list(cfg.model.input_size),
        "global_batch": record["global_batch"], "accum_steps": record["accum_steps"],
        "samples_per_s": cfg.batch_size * (len(recorder.arrivals) - 1 - skip) / span,
        "wait_median_s": statistics.median(waits), "wait_max_s": max(waits), "wait_share": sum(waits) / span,
        "first_wait_s": recorder.waits[0], "shards_written_s": written,
    }


def table(results: dict[str, Any]) -> list[tuple[str, str, str]]:
    """(measure, value, target) rows of the table."""
    rows = []
    for key, row in results["scan"].items():
        if key.startswith("error/"):
            rows.append((f"scan {key[6:]} max rel. error vs float64 (L={row['length']})",
                         f"{row['max_rel_error']:.2e}", ""))
            continue
        value = f"fwd {row['fwd_s']:.4f} s, fwd+bwd {row['fwd_bwd_s']:.4f} s"
        target = ""
        if "fwd_bwd_speedup_vs_torch" in row:
            value += (f"; torch chunked time / this: {row['fwd_speedup_vs_torch']:.1f}x fwd, "
                      f"{row['fwd_bwd_speedup_vs_torch']:.1f}x fwd+bwd")
            if key == "stage1/triton" and not results["small"]:
                target = _mark(row["fwd_bwd_speedup_vs_torch"] >= TARGETS["scan_speedup"], ">= 20x fwd+bwd")
        rows.append((f"scan {key} {'x'.join(map(str, row['shape']))}", value, target))
    step = results["step"]
    rows.append((f"step {step['model']} {step['input'][0]}x{step['input'][1]} batch 2 amp {step['amp']} "
                 f"(median of {step['steps']})", f"{step['step_s']:.3f} s (first {step['first_step_s']:.1f} s)",
                 "" if results["small"] else _mark(step["step_s"] <= TARGETS["step_s"], "<= 0.5 s")))
    if "peak_memory_gb" in step:
        rows.append(("step peak device memory", f"{step['peak_memory_gb']:.1f} GB",
                     _mark(step["peak_memory_gb"] <= TARGETS["peak_memory_gb"], "<= 40 GB")))
    for key, value in results["agreement"].items():
        if key != "input":
            rows.append((f"cpu vs device fp32, {key} (max rel. diff)", f"{value:.2e}", ""))
    run = results["train"]
    rows.append((f"train {run['preset']}, {run['iterations']} iterations, global batch {run['global_batch']} "
                 f"({run['accum_steps']} accumulation step(s))", f"{run['samples_per_s']:.2f} samples/s", ""))
    rows.append((f"train data wait per iteration ({run['num_workers']} workers)",
                 f"median {run['wait_median_s']:.3f} s, max {run['wait_max_s']:.3f} s, "
                 f"{100 * run['wait_share']:.0f}% of the time", "keeps up" if run["wait_share"] < 0.05 else ""))
    return rows


def _mark(met: bool, target: str) -> str:
    return f"{target}: {'met' if met else 'NOT met'}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True, help="folder for gpu_check.json")
    parser.add_argument("--device", default="cuda", help="torch device (default cuda)")
    parser.add_argument("--small", action="store_true", help="tiny shapes: rehearse every item in seconds")
    args = parser.parse_args()
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        parser.error("--device cuda: no CUDA device is visible (--device cpu --small rehearses the check)")
    sizes = Sizes(args.small)
    load_start = os.getloadavg()
    started = time.perf_counter()
    results: dict[str, Any] = {
        "device": torch.cuda.get_device_name(device) if device.type == "cuda" else platform.processor() or "cpu",
        "torch": torch.__version__, "python": platform.python_version(), "small": args.small,
        "scan_backend_default": scan_backend(device), "load_average_start": load_start,
    }
    with contextlib.suppress(ImportError):
        import triton

        results["triton"] = triton.__version__
    seconds = {}
    for name, check in (("scan", check_scan), ("step", check_step), ("agreement", check_agreement)):
        begin = time.perf_counter()
        results[name] = check(sizes, device)
        seconds[name] = time.perf_counter() - begin
    with tempfile.TemporaryDirectory() as workdir:
        begin = time.perf_counter()
        results["train"] = check_training(sizes, device, Path(workdir))
        seconds["train"] = time.perf_counter() - begin
    results["seconds"] = {**seconds, "total": time.perf_counter() - started}
    results["load_average_end"] = os.getloadavg()

    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / "gpu_check.json"
    write_text_atomic(path, json.dumps(results, indent=2) + "\n")

    rows = table(results)
    widths = [max(len(row[i]) for row in rows) for i in range(2)]
    print(f"gpu check on {results['device']} (torch {results['torch']}, triton {results.get('triton', '-')}, "
          f"default scan backend {results['scan_backend_default']}); load average {load_start[0]:.2f} -> "
          f"{results['load_average_end'][0]:.2f}; {results['seconds']['total']:.0f} s")
    for measure, value, target in rows:
        print(f"{measure:<{widths[0]}}  {value:<{widths[1]}}  {target}")
    print(f"wrote {path}")
    sys.stdout.flush()


if __name__ == "__main__":
    main()

"""One prepared GPU check of the training path: scan kernels, a full-model step, CPU agreement, a short run.

    PYTHONPATH=. python bench/gpu_check.py --out DIR                   # CUDA at the paper's shapes (<= 8 min, H100)
    PYTHONPATH=. python bench/gpu_check.py --out DIR --device cpu --small   # every item, tiny, on the CPU
    PYTHONPATH=. python bench/gpu_check.py --out DIR --items scan/mvt,step  # only some items

Runs from the repository alone on a machine with torch, triton, numpy, h5py and OpenCV; it never imports
the nuScenes devkit (item train writes its shard set directly in the shard format instead of building one).

Cannot lose what it measured: every item runs on its own (an exception, out-of-memory included, is recorded
with the item and the next item runs), and DIR/gpu_check.json and the table DIR/gpu_check.txt are rewritten
before and after every item (an item killed half way stays "running" there). Progress goes to stdout as it
happens, with the elapsed time. ``--budget MIN`` (default 8) bounds the wall time: repeats stop where an
item's share of it ends, the training run stops at the budget, and an item that would not fit in what is
left is skipped, saying so. Exit status 1 when an item failed, else 0; targets never fail the check.

Items, in order:

1. ``scan/<shape>/<backend>``: the selective scan alone at the model's two largest shapes (backbone first
   stage: batch 2 x 4 directions x 192 channels, L = 36,000; MVT: 4 x 128 channels, L = 40,000; d_state 16),
   forward and forward+backward, per backend (chunked torch first, triton, mamba-ssm where it imports;
   numba and torch on the CPU): median seconds and the ratio to the chunked torch scan. The output and
   every gradient of the timed runs are kept and compared with the chunked torch scan's: max relative
   error (fp32 inputs), target <= 1e-3.
2. ``scan/error/<backend>``: each backend's max relative error (output and gradients) against the float64
   sequential reference on a short sequence.
3. ``step``: ``onebev-nuscenes`` at 180x3200, batch 2, bf16 autocast: forward + backward + AdamW step with
   clipping at 35, median of up to 20 after warm-up; the peak memory allocated and reserved (what the
   allocator holds: what must fit on the card).
4. ``agreement``: the same weights on the CPU (fp32) and on the device (fp32, TF32 off), on a small input:
   max relative difference of the logits and of a few parameters' gradients.
5. ``train``: up to 30 iterations of the training loop (``onebev_model.training.train``, what
   ``onebev-train`` runs) with the ``nuscenes-360`` preset from scratch on a procedural shard set of
   600x9600 JPEG panoramas: samples/s, the time each iteration waited for the data loader, and whether the
   TensorBoard writer worked.

Targets (issue 14, one H100): triton forward+backward >= 20x the chunked torch scan at L = 36,000, triton
within 1e-3 of it; one step <= 0.5 s; peak reserved memory <= 40 GB. The table marks each.
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import dataclasses
import functools
import gc
import importlib.util
import json
import math
import os
import platform
import statistics
import sys
import tempfile
import time
import traceback
import warnings
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch

from onebev_model import build_model
from onebev_model.model import OneBEV
from onebev_model.scan import scan_backend, selective_scan_fn, selective_scan_reference
from onebev_model.training import train
from onebev_model.training_config import resolve
from stitcher.classes import NUSCENES_CLASSES
from stitcher.formats.atomic import write_text_atomic
from stitcher.synth.procedural_shards import QUALITY, photo_like_panorama, write_procedural_shards

TARGETS = {"scan_speedup": 20.0, "scan_rel_error": 1e-3, "step_s": 0.5, "reserved_memory_gb": 40.0}
DEFAULT_BUDGET_MIN = 8.0
# Training iterations the wait statistics skip (warm-up) and the fewest worth running at all.
TRAIN_WARM_UP, TRAIN_MIN_ITERATIONS = 3, 8
# Allowance for the training run's loader start and final checkpoint, on top of its estimated steps.
TRAIN_OVERHEAD_S = 15.0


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


class Budget:
    """The wall-clock budget of the whole check, and the share of it the running item may use for repeats."""

    def __init__(self, seconds: float):
        self.seconds = seconds
        self.start = time.perf_counter()
        self.deadline = self.start + seconds
        self.item_deadline = self.deadline

    def elapsed(self) -> float:
        return time.perf_counter() - self.start

    def left(self) -> float:
        return self.deadline - time.perf_counter()

    def begin_item(self, share: float) -> None:
        """The next item may repeat work until ``share`` of the whole budget has passed (or the budget ends)."""
        self.item_deadline = min(self.deadline, time.perf_counter() + share * self.seconds)

    def item_allows(self, seconds: float) -> bool:
        """Whether work of ``seconds`` still ends within the running item's share."""
        return time.perf_counter() + seconds <= self.item_deadline


@dataclasses.dataclass
class Check:
    """State the items share: what to run where, the budget, the results so far, and tensors one group keeps."""

    sizes: Sizes
    device: torch.device
    budget: Budget
    results: dict[str, Any]
    workdir: Path
    kept: dict[str, Any] = dataclasses.field(default_factory=dict)

    def say(self, text: str) -> None:
        """One progress line, with the elapsed time, out at once (the run may be cut off any moment)."""
        print(f"[{self.budget.elapsed():7.1f} s] {text}", flush=True)


def synchronize(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


@dataclasses.dataclass
class Timing:
    """What `timed` measured: the median, how many timed calls it took, and the last call's result."""

    median_s: float
    repeats: int
    last: Any


def timed(work: Callable[[], Any], check: Check, repeats: int, warm_up: bool = True) -> Timing:
    """Median seconds of ``work()`` over up to ``repeats`` calls, after one warm-up call (compilation, allocation).

    At least one timed call; further ones only while the slowest so far still fits in the item's share."""
    device = check.device
    if warm_up:
        work()
    times: list[float] = []
    last = None
    while len(times) < repeats and (not times or check.budget.item_allows(max(times))):
        synchronize(device)
        start = time.perf_counter()
        last = work()
        synchronize(device)
        times.append(time.perf_counter() - start)
    return Timing(statistics.median(times), len(times), last)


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


def relative_errors(got: dict[str, torch.Tensor], want: dict[str, torch.Tensor]) -> dict[str, float]:
    """max |got - want| / max |want| per tensor (computed in float64)."""
    errors = {}
    for name, expected in want.items():
        scale = expected.double().abs().max().item() or 1.0
        errors[name] = (got[name].double() - expected.double()).abs().max().item() / scale
    return errors


def scan_outputs(scan: Callable[..., torch.Tensor], inputs: dict[str, torch.Tensor],
                 weight: torch.Tensor) -> dict[str, torch.Tensor]:
    """y and the gradient of <y, weight> with respect to every input, of one scan."""
    y = scan(**inputs, delta_softplus=True)
    grads = torch.autograd.grad(y, list(inputs.values()), weight)
    return {"y": y.detach(), **{f"d{name}": grad for name, grad in zip(inputs, grads)}}


def check_scan_shape(check: Check, shape: tuple[str, int, int, int], backend: str) -> dict[str, Any]:
    """Time one backend at one shape; compare its outputs with the chunked torch scan's (kept by its item)."""
    _, batch, dim, length = shape
    inputs = scan_inputs(batch, dim, length, check.device)
    weight = torch.randn(batch, dim, length, generator=torch.Generator().manual_seed(1)).to(check.device)
    scan = functools.partial(selective_scan_fn, backend=backend)

    def forward() -> None:
        with torch.no_grad():
            scan(**inputs, delta_softplus=True)

    planned = [check.sizes.scan_repeats, max(1, check.sizes.scan_repeats - 2)]
    fwd = timed(forward, check, planned[0])
    fwd_bwd = timed(lambda: scan_outputs(scan, inputs, weight), check, planned[1])
    row: dict[str, Any] = {"shape": [batch, dim, length], "fwd_s": fwd.median_s, "fwd_bwd_s": fwd_bwd.median_s,
                           "repeats": [fwd.repeats, fwd_bwd.repeats], "planned_repeats": planned}
    if backend == "torch":
        check.kept["torch"] = fwd_bwd.last
        check.kept["timing"] = row
    elif "torch" in check.kept:
        baseline = check.kept["timing"]
        row["fwd_speedup_vs_torch"] = baseline["fwd_s"] / row["fwd_s"]
        row["fwd_bwd_speedup_vs_torch"] = baseline["fwd_bwd_s"] / row["fwd_bwd_s"]
        errors = relative_errors(fwd_bwd.last, check.kept["torch"])
        row["rel_error_vs_torch"] = errors
        row["max_rel_error_vs_torch"] = max(errors.values())
    return row


def check_scan_error(check: Check, backend: str) -> dict[str, Any]:
    """Max relative error (output and every gradient) of ``backend`` in fp32 vs the float64 reference."""
    length = check.sizes.check_length
    exact = scan_inputs(1, 16, length, check.device, torch.float64)
    single = {k: v.detach().float().requires_grad_() for k, v in exact.items()}
    weight = torch.randn(1, 16, length, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    want = scan_outputs(selective_scan_reference, exact, weight.to(check.device))
    got = scan_outputs(functools.partial(selective_scan_fn, backend=backend), single, weight.float().to(check.device))
    return {"length": length, "max_rel_error": max(relative_errors(got, want).values())}


def autocast(device: torch.device, enabled: bool) -> contextlib.AbstractContextManager[None]:
    return torch.autocast(device.type, dtype=torch.bfloat16) if enabled and device.type == "cuda" \
        else contextlib.nullcontext()


def random_batch(model: OneBEV, batch: int, size: tuple[int, int], device: torch.device):
    generator = torch.Generator().manual_seed(1)
    images = torch.rand(batch, 3, *size, generator=generator) * 255
    rows, cols = model.config.logits_size
    targets = (torch.rand(batch, model.config.num_classes, rows, cols, generator=generator) > 0.8).float()
    return images.to(device), targets.to(device)


def check_step(check: Check) -> dict[str, Any]:
    """Median training step (forward, loss, backward, clip at 35, AdamW) and peak memory, allocated and reserved."""
    sizes, device = check.sizes, check.device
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
    timing = timed(step, check, sizes.steps, warm_up=False)
    result = {"model": sizes.model, "input": list(sizes.step_input), "batch": 2,
              "amp": "bf16" if device.type == "cuda" else "off (CPU)",
              "first_step_s": first, "step_s": timing.median_s, "steps": timing.repeats,
              "loss_first": losses[0], "loss_last": losses[-1]}
    if device.type == "cuda":
        result["peak_allocated_gb"] = torch.cuda.max_memory_allocated(device) / 1e9
        result["peak_reserved_gb"] = torch.cuda.max_memory_reserved(device) / 1e9
    return result


def check_agreement(check: Check) -> dict[str, Any]:
    """Same weights, same input: CPU fp32 vs the device fp32 (TF32 off), logits and selected gradients.

    In eval mode, so that stochastic depth draws nothing and both sides compute the same function."""
    sizes = check.sizes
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
        for where, net in (("cpu", model), ("device", copy.deepcopy(model).to(check.device))):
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
    """A training reporter that records, per iteration, the time spent waiting for the next batch.

    It ends the epoch (yields no more batches) once ``deadline`` (perf_counter seconds) has passed."""

    def __init__(self, deadline: float) -> None:
        self.deadline = deadline
        self.stopped_at_deadline = False
        self.waits: list[float] = []
        self.arrivals: list[float] = []
        self.lines: list[str] = []

    def progress(self, items: Iterable, total: int, description: str) -> Iterator:
        iterator = iter(items)
        while True:
            if time.perf_counter() > self.deadline:
                self.stopped_at_deadline = True
                return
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


def frame_seconds(pano_size: tuple[int, int]) -> float:
    """Seconds to make and JPEG-encode one procedural panorama here (the shard set's cost per frame)."""
    start = time.perf_counter()
    cv2.imencode(".jpg", photo_like_panorama(np.random.default_rng(0), *pano_size),
                 [cv2.IMWRITE_JPEG_QUALITY, QUALITY])
    return time.perf_counter() - start


def train_iterations(check: Check, batch_size: int) -> tuple[int, str]:
    """How many training iterations fit in the budget left, and why fewer than planned (or "")."""
    planned = check.sizes.iterations
    step = check.results.get("step")
    if check.sizes.small or not step:
        return planned, ""
    per_iteration = step["step_s"] + batch_size * frame_seconds(check.sizes.pano_size)
    fits = math.floor((check.budget.left() - TRAIN_OVERHEAD_S - step["first_step_s"]) / per_iteration)
    if fits >= planned:
        return planned, ""
    return max(fits, 0), (f"{max(fits, 0)} of {planned} iterations fit in the {check.budget.left():.0f} s left "
                          f"(estimated from the step item: {per_iteration:.2f} s an iteration, "
                          f"{step['first_step_s']:.1f} s the first, {TRAIN_OVERHEAD_S:.0f} s loader and checkpoint)")


def tensorboard_state(run_dir: Path, caught: list[warnings.WarningMessage]) -> str:
    """What became of the TensorBoard writer ``train`` opens: events written, not installed, or its warning."""
    if importlib.util.find_spec("tensorboard") is None:
        return "not installed"
    if any((run_dir / "tensorboard").glob("events.out.tfevents.*")):
        return "events written"
    messages = [str(w.message) for w in caught if "TensorBoard" in str(w.message)]
    return messages[0] if messages else "no events file"


def check_training(check: Check) -> dict[str, Any]:
    """Up to ``sizes.iterations`` micro-steps of the real loop on procedural shards; samples/s and data waits."""
    sizes = check.sizes
    # From scratch: the ImageNet checkpoint cannot be downloaded there, and the weights do not change the speed.
    cfg = resolve(sizes.train_preset, {"epochs": "1", "eval_every": "0", **sizes.train_overrides})
    cfg = dataclasses.replace(cfg, pretrained_backbone=False)
    iterations, cut = train_iterations(check, cfg.batch_size)
    if iterations < TRAIN_MIN_ITERATIONS and cut:
        raise SkipItem(cut)
    if cut:
        check.say(f"train: {cut}")
    start = time.perf_counter()
    data = write_procedural_shards(check.workdir / "shards", {cfg.train_split: iterations * cfg.batch_size},
                                   dataset="nuscenes-360", classes=NUSCENES_CLASSES, pano_size=sizes.pano_size)
    written = time.perf_counter() - start
    recorder = WaitRecorder(check.budget.deadline)
    run_dir = check.workdir / "run"
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        train(data, run_dir, cfg, device=check.device.type, reporter=recorder)
    record = json.loads((run_dir / "config.json").read_text())
    # Iteration k's time runs from batch k's arrival to batch k+1's; the first few pay for warm-up.
    skip = min(TRAIN_WARM_UP, len(recorder.arrivals) // 2)
    span = recorder.arrivals[-1] - recorder.arrivals[skip]
    waits = recorder.waits[skip + 1:]
    return {
        "preset": sizes.train_preset, "iterations": len(recorder.waits), "planned_iterations": sizes.iterations,
        "cut": cut or ("stopped at the budget" if recorder.stopped_at_deadline else ""),
        "num_workers": cfg.num_workers, "pano_size": list(sizes.pano_size), "input": list(cfg.model.input_size),
        "global_batch": record["global_batch"], "accum_steps": record["accum_steps"],
        "samples_per_s": cfg.batch_size * (len(recorder.arrivals) - 1 - skip) / span,
        "wait_median_s": statistics.median(waits), "wait_max_s": max(waits), "wait_share": sum(waits) / span,
        "first_wait_s": recorder.waits[0], "shards_written_s": written,
        "tensorboard": tensorboard_state(run_dir, caught),
    }


class SkipItem(Exception):
    """Raised by an item that finds it cannot fit in the budget left; the message says why."""


@dataclasses.dataclass(frozen=True)
class Item:
    """One measurement: ``run(check)`` returns its result, stored at ``results[section][key]`` (or ``[section]``).

    ``share``: the fraction of the whole budget its repeats may use. ``needs_s``: the least time worth starting it
    with (an allowance for the full sizes, not a measurement). Items of one ``group`` share ``check.kept``."""

    name: str
    section: str
    key: str | None
    run: Callable[[Check], dict[str, Any]]
    share: float
    needs_s: float
    group: str


def items(sizes: Sizes, device: torch.device) -> list[Item]:
    """Every item of the check, in the order they run."""
    backends = scan_backends(device)
    per_scan = 0.4 / (len(sizes.scans) * len(backends))
    small = sizes.small
    found = [Item(f"scan/{shape[0]}/{backend}", "scan", f"{shape[0]}/{backend}",
                  functools.partial(check_scan_shape, shape=shape, backend=backend), per_scan, 0 if small else 10,
                  f"scan/{shape[0]}")
             for shape in sizes.scans for backend in backends]
    found += [Item(f"scan/error/{backend}", "scan", f"error/{backend}",
                   functools.partial(check_scan_error, backend=backend), 0.02, 0 if small else 5, "scan/error")
              for backend in backends]
    found += [Item("step", "step", None, check_step, 0.2, 0 if small else 45, "step"),
              Item("agreement", "agreement", None, check_agreement, 0.05, 0 if small else 20, "agreement"),
              Item("train", "train", None, check_training, 1.0, 0 if small else 30, "train")]
    return found


def selected(all_items: list[Item], names: str | None) -> list[Item]:
    """The items ``--items`` names: comma-separated names or prefixes of them ("scan" = every scan item)."""
    if not names:
        return all_items
    wanted = [name.strip().strip("/") for name in names.split(",") if name.strip()]
    chosen = [item for item in all_items if any(item.name == w or item.name.startswith(w + "/") for w in wanted)]
    unknown = [w for w in wanted if not any(item.name == w or item.name.startswith(w + "/") for item in all_items)]
    if unknown:
        raise SystemExit(f"gpu_check: unknown item(s) {', '.join(unknown)}; the items: "
                         f"{', '.join(item.name for item in all_items)}")
    return chosen


def free_memory(device: torch.device) -> None:
    """Drop what a finished or failed item left behind, so that the next one (and its memory peak) starts clean."""
    gc.collect()
    if device.type == "cuda":
        torch.cuda.empty_cache()


def run_item(check: Check, item: Item, write: Callable[[], None]) -> None:
    """Run one item under its own try/except, recording its result or its error, then write everything."""
    status = check.results["items"]
    left = check.budget.left()
    if left < item.needs_s:
        status[item.name] = {"status": "skipped",
                             "reason": f"needs at least {item.needs_s:.0f} s, {max(left, 0):.0f} s of the budget left"}
        check.say(f"{item.name}: skipped ({status[item.name]['reason']})")
        write()
        return
    status[item.name] = {"status": "running", "started_s": check.budget.elapsed()}
    write()
    check.say(f"{item.name}: start")
    check.budget.begin_item(item.share)
    begin = time.perf_counter()
    try:
        result = item.run(check)
    except SkipItem as skip:
        status[item.name] = {"status": "skipped", "reason": str(skip)}
        check.say(f"{item.name}: skipped ({skip})")
    except Exception as error:  # every failure, out-of-memory included, is this item's alone
        lines = traceback.format_exception(type(error), error, error.__traceback__)
        first_line = next(iter(str(error).strip().splitlines()), "")
        status[item.name] = {"status": "error", "seconds": time.perf_counter() - begin,
                             "error": f"{type(error).__name__}: {first_line}",
                             "traceback": "".join(lines)[-4000:]}
        check.say(f"{item.name}: ERROR {status[item.name]['error']}")
    else:
        if item.key is None:
            check.results[item.section] = result
        else:
            check.results.setdefault(item.section, {})[item.key] = result
        status[item.name] = {"status": "ok", "seconds": time.perf_counter() - begin}
        check.say(f"{item.name}: ok in {status[item.name]['seconds']:.1f} s")
    free_memory(check.device)
    write()


def table(results: dict[str, Any]) -> list[tuple[str, str, str]]:
    """(measure, value, target) rows of the table, from whatever results there are so far."""
    rows = []
    full = not results["small"]
    for key, row in results.get("scan", {}).items():
        if key.startswith("error/"):
            rows.append((f"scan {key[6:]} max rel. error vs float64 (L={row['length']})",
                         f"{row['max_rel_error']:.2e}", ""))
            continue
        value = f"fwd {row['fwd_s']:.4f} s, fwd+bwd {row['fwd_bwd_s']:.4f} s"
        if row["repeats"] != row["planned_repeats"]:
            value += f" (median of {row['repeats'][0]} and {row['repeats'][1]} runs: the budget)"
        target = ""
        if "fwd_bwd_speedup_vs_torch" in row:
            value += (f"; torch chunked time / this: {row['fwd_speedup_vs_torch']:.1f}x fwd, "
                      f"{row['fwd_bwd_speedup_vs_torch']:.1f}x fwd+bwd")
            if key == "stage1/triton" and full:
                target = _mark(row["fwd_bwd_speedup_vs_torch"] >= TARGETS["scan_speedup"], ">= 20x fwd+bwd")
        rows.append((f"scan {key} {'x'.join(map(str, row['shape']))}", value, target))
        if "max_rel_error_vs_torch" in row:
            worst = max(row["rel_error_vs_torch"], key=row["rel_error_vs_torch"].get)
            rows.append((f"scan {key} vs torch chunked, max rel. error of y and every gradient",
                         f"{row['max_rel_error_vs_torch']:.2e} (worst {worst})",
                         _mark(row["max_rel_error_vs_torch"] <= TARGETS["scan_rel_error"], "<= 1e-3")))
    if "step" in results:
        step = results["step"]
        rows.append((f"step {step['model']} {step['input'][0]}x{step['input'][1]} batch 2 amp {step['amp']} "
                     f"(median of {step['steps']})", f"{step['step_s']:.3f} s (first {step['first_step_s']:.1f} s)",
                     _mark(step["step_s"] <= TARGETS["step_s"], "<= 0.5 s") if full else ""))
        if "peak_reserved_gb" in step:
            rows.append(("step peak device memory, allocated / reserved",
                         f"{step['peak_allocated_gb']:.1f} GB / {step['peak_reserved_gb']:.1f} GB",
                         _mark(step["peak_reserved_gb"] <= TARGETS["reserved_memory_gb"], "<= 40 GB reserved")))
    for key, value in results.get("agreement", {}).items():
        if key != "input":
            rows.append((f"cpu vs device fp32, {key} (max rel. diff)", f"{value:.2e}", ""))
    if "train" in results:
        run = results["train"]
        rows.append((f"train {run['preset']}, {run['iterations']} iterations, global batch {run['global_batch']} "
                     f"({run['accum_steps']} accumulation step(s))", f"{run['samples_per_s']:.2f} samples/s",
                     run["cut"]))
        rows.append((f"train data wait per iteration ({run['num_workers']} workers)",
                     f"median {run['wait_median_s']:.3f} s, max {run['wait_max_s']:.3f} s, "
                     f"{100 * run['wait_share']:.0f}% of the time", "keeps up" if run["wait_share"] < 0.05 else ""))
        rows.append(("train TensorBoard writer", run["tensorboard"], ""))
    for name, state in results["items"].items():
        if state["status"] == "error":
            rows.append((f"item {name}", f"ERROR {state['error']}", "see gpu_check.json"))
        elif state["status"] in ("skipped", "running"):
            rows.append((f"item {name}", state["status"], state.get("reason", "")))
    return rows


def _mark(met: bool, target: str) -> str:
    return f"{target}: {'met' if met else 'NOT met'}"


def render(results: dict[str, Any]) -> str:
    """The header line and the aligned table."""
    rows = table(results)
    widths = [max((len(row[i]) for row in rows), default=0) for i in range(2)]
    load = results["load_average"]
    lines = [f"gpu check on {results['device']} (torch {results['torch']}, triton {results.get('triton', '-')}, "
             f"default scan backend {results['scan_backend_default']}); load average {load[0]:.2f} -> "
             f"{load[1]:.2f}; {results['elapsed_s']:.0f} s of a {results['budget_s']:.0f} s budget"]
    lines += [f"{measure:<{widths[0]}}  {value:<{widths[1]}}  {target}".rstrip() for measure, value, target in rows]
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True, help="folder for gpu_check.json and gpu_check.txt")
    parser.add_argument("--device", default="cuda", help="torch device (default cuda)")
    parser.add_argument("--small", action="store_true", help="tiny shapes: rehearse every item in seconds")
    parser.add_argument("--budget", type=float, default=DEFAULT_BUDGET_MIN, metavar="MIN",
                        help=f"wall-clock budget in minutes (default {DEFAULT_BUDGET_MIN:g}): what would not fit is "
                             "skipped or cut short, and the table says so")
    parser.add_argument("--items", help="comma-separated items (or prefixes, e.g. scan,step) to run; default all")
    args = parser.parse_args()
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        parser.error("--device cuda: no CUDA device is visible (--device cpu --small rehearses the check)")
    sizes = Sizes(args.small)
    chosen = selected(items(sizes, device), args.items)
    budget = Budget(60 * args.budget)
    load_start = os.getloadavg()[0]
    results: dict[str, Any] = {
        "device": torch.cuda.get_device_name(device) if device.type == "cuda" else platform.processor() or "cpu",
        "torch": torch.__version__, "python": platform.python_version(), "small": args.small,
        "scan_backend_default": scan_backend(device), "budget_s": budget.seconds, "elapsed_s": 0.0,
        "load_average": [load_start, load_start], "items": {},
    }
    with contextlib.suppress(ImportError):
        import triton

        results["triton"] = triton.__version__
    args.out.mkdir(parents=True, exist_ok=True)
    json_path, table_path = args.out / "gpu_check.json", args.out / "gpu_check.txt"

    def write() -> None:
        results["elapsed_s"] = budget.elapsed()
        results["load_average"][1] = os.getloadavg()[0]
        write_text_atomic(json_path, json.dumps(results, indent=2) + "\n")
        write_text_atomic(table_path, render(results))

    with tempfile.TemporaryDirectory() as workdir:
        check = Check(sizes, device, budget, results, Path(workdir))
        check.say(f"gpu check: {len(chosen)} items, budget {budget.seconds:.0f} s; writing {json_path} and "
                  f"{table_path} after every item")
        group = None
        for item in chosen:
            if item.group != group:  # what the last group kept goes before the next item measures memory
                check.kept.clear()
                free_memory(device)
                group = item.group
            run_item(check, item, write)
        check.kept.clear()
    write()
    print(render(results), end="")
    print(f"wrote {json_path}", flush=True)
    failed = [name for name, state in results["items"].items() if state["status"] == "error"]
    if failed:
        print(f"items that failed: {', '.join(failed)} (errors in {json_path})", flush=True)
        sys.exit(1)


if __name__ == "__main__":
    main()

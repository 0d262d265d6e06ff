"""Selective-scan speed and memory: naive step loop vs torch chunked scan vs numba kernel (CPU).

Shapes as in the VMamba-T backbone (batch 1, float32, N = 16, groups = K = 4, softplus with bias, D):
stage 0 is dim = 4*192 = 768 at L = 36,000. Every case runs in a fresh subprocess; its memory is the
peak RSS increment over the RSS after the inputs are built (/proc/self/clear_refs resets the peak).
The naive loop (`selective_scan_reference`) is timed on a prefix of L and extrapolated linearly
(its cost per step is constant); rows marked '*' are extrapolated, memory included.
The last rows time the 23 scan calls of one OneBEV forward at 180x3200 (spec model.md section 0).

    .venv/bin/python bench/bench_scan.py            # L = 9,000 / 36,000 / 40,000, all cases
    .venv/bin/python bench/bench_scan.py --quick    # L = 36,000, torch chunked forward only
"""
from __future__ import annotations

import argparse
import functools
import json
import subprocess
import sys
import time
from pathlib import Path

import torch
from benchlib import load_average

from onebev_model.scan import selective_scan_fn, selective_scan_reference

N_STATE, GROUPS = 16, 4
NAIVE_PREFIX = {"fwd": 2000, "fwd+bwd": 500}
# (L, dim = K * d_inner, calls per forward) of every SS2D in OneBEV at 180x3200, BEV 200x200.
MODEL_SCANS = {
    "stage0": (36_000, 4 * 192, 2),
    "stage1": (9_200, 4 * 384, 2),
    "stage2": (2_400, 4 * 768, 9),
    "stage3": (600, 4 * 1536, 2),
    "MVT": (40_000, 4 * 128, 8),
}


def _status_kib(field: str) -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1])
    raise RuntimeError(f"/proc/self/status has no {field}")


def make_inputs(length: int, dim: int, grad: bool) -> dict[str, torch.Tensor]:
    """VMamba-like float32 inputs: A = -(1..N) per row (v0 init), delta ~ softplus(dt + bias) small."""
    gen = torch.Generator().manual_seed(0)
    tensors = {
        "u": torch.randn(1, dim, length, generator=gen),
        "delta": torch.randn(1, dim, length, generator=gen) * 0.5,
        "A": -torch.arange(1, N_STATE + 1, dtype=torch.float32).repeat(dim, 1),
        "B": torch.randn(1, GROUPS, N_STATE, length, generator=gen),
        "C": torch.randn(1, GROUPS, N_STATE, length, generator=gen),
        "D": torch.ones(dim),
        "delta_bias": torch.full((dim,), -4.0),
    }
    return {k: v.requires_grad_(grad) for k, v in tensors.items()}


def run_case(length: int, dim: int, backend: str, mode: str) -> dict[str, float]:
    """Time one scan (forward, or forward + backward) and its peak RSS increment, in this process."""
    steps = min(length, NAIVE_PREFIX[mode]) if backend == "naive" else length
    inputs = make_inputs(steps, dim, grad=mode != "fwd")
    scan = selective_scan_reference if backend == "naive" else functools.partial(selective_scan_fn, backend=backend)
    with torch.no_grad():  # load the compiled numba kernels (and warm the allocator) before measuring
        scan(**make_inputs(64, dim, grad=False), delta_softplus=True)
    Path("/proc/self/clear_refs").write_text("5")
    rss_before = _status_kib("VmRSS")
    start = time.perf_counter()
    if mode == "fwd":
        with torch.no_grad():
            y = scan(**inputs, delta_softplus=True)
    else:
        y = scan(**inputs, delta_softplus=True)
        y.backward(torch.ones_like(y))
    seconds = time.perf_counter() - start
    peak_mib = (_status_kib("VmHWM") - rss_before) / 1024
    scale = length / steps
    return {"seconds": seconds * scale, "peak_mib": peak_mib * scale, "extrapolated": scale > 1}


def in_subprocess(length: int, dim: int, backend: str, mode: str) -> dict[str, float]:
    """``run_case`` in a fresh process; ``whole_s`` adds that process's whole wall time (start-up, inputs)."""
    spec = json.dumps([length, dim, backend, mode])
    start = time.perf_counter()
    done = subprocess.run([sys.executable, __file__, "--case", spec], capture_output=True, text=True, check=True)
    return {**json.loads(done.stdout.strip().splitlines()[-1]), "whole_s": time.perf_counter() - start}


def io_mib(length: int, dim: int) -> float:
    """Size of u, delta, B, C and y in float32, MiB: the floor any scan's memory is compared with."""
    return (3 * dim + 2 * GROUPS * N_STATE) * length * 4 / 2**20


def scan_table(lengths: list[int], cases: list[tuple[str, str]]) -> None:
    dim = MODEL_SCANS["stage0"][1]
    print(f"dim {dim}, groups {GROUPS}, N {N_STATE}, batch 1, float32, {torch.get_num_threads()} threads")
    print("time s: the scan alone (steady); whole s: its whole process (start-up, kernel load, inputs, the scan)")
    print(f"{'L':>7} {'backend':>8} {'mode':>8} {'time s':>9} {'whole s':>8} {'peak MiB':>9} {'in+out MiB':>10}"
          f" {'vs naive':>9}")
    for length in lengths:
        naive = {mode: in_subprocess(length, dim, "naive", mode) for mode in NAIVE_PREFIX}
        for backend, mode in [("naive", m) for m in NAIVE_PREFIX] + cases:
            result = naive[mode] if backend == "naive" else in_subprocess(length, dim, backend, mode)
            mark = "*" if result["extrapolated"] else " "
            ratio = naive[mode]["seconds"] / result["seconds"]
            whole = "-" if result["extrapolated"] else f"{result['whole_s']:.2f}"  # a prefix ran, not L
            print(f"{length:>7} {backend:>8} {mode:>8} {result['seconds']:>8.2f}{mark} {whole:>8}"
                  f" {result['peak_mib']:>8.0f}{mark} {io_mib(length, dim):>10.0f} {ratio:>8.1f}x")


def model_table(backend: str) -> None:
    """Scan time of one full OneBEV forward (no grad), each distinct shape timed once."""
    print(f"\nscans of one OneBEV forward at 180x3200, batch 1, backend {backend}, no grad")
    print(f"{'scan':>7} {'L':>7} {'dim':>5} {'calls':>5} {'s/call':>8} {'total s':>8}")
    total = 0.0
    for name, (length, dim, calls) in MODEL_SCANS.items():
        seconds = in_subprocess(length, dim, backend, "fwd")["seconds"]
        total += calls * seconds
        print(f"{name:>7} {length:>7} {dim:>5} {calls:>5} {seconds:>8.3f} {calls * seconds:>8.2f}")
    calls = sum(c for _, _, c in MODEL_SCANS.values())
    print(f"{'all':>7} {'':>7} {'':>5} {calls:>5} {'':>8} {total:>8.2f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="L = 36,000 only, no torch-chunked backward")
    parser.add_argument("--case", help=argparse.SUPPRESS)  # internal: one measurement, JSON in and out
    args = parser.parse_args()
    if args.case:
        print(json.dumps(run_case(*json.loads(args.case))))
        return
    print(load_average("start"))
    torch_cases = [("torch", "fwd")] if args.quick else [("torch", "fwd"), ("torch", "fwd+bwd")]
    cases = [("numba", "fwd"), ("numba", "fwd+bwd"), *torch_cases]
    scan_table([36_000] if args.quick else [9_000, 36_000, 40_000], cases)
    model_table("numba")
    print(load_average("end"))


if __name__ == "__main__":
    main()

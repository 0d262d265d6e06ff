"""Registers and spills of the Triton scan kernels compiled for sm_90 (H100) at the paper presets' launches.

    PYTHONPATH=. python bench/triton_registers.py                          # the installed triton
    PYTHONPATH=. python bench/triton_registers.py --triton /work/triton36  # and the triton installed there

Needs no GPU: ``triton.compile(ASTSource(...), target=GPUTarget("cuda", 90, 32))`` compiles a kernel for a
target without a device, and the ptxas shipped in triton's wheel reports each kernel's registers per thread
and spill stores (its ``-v`` log, which triton prints when ``knobs.nvidia.dump_ptxas_log`` is set). Every
distinct launch of the forward and backward kernels is compiled as the JIT would specialise it on the GPU
(the same argument types, divisibility-by-16 hints and constants, from triton's own specialisation
function; tensors are 16-byte aligned, as torch allocates them) with the block sizes and warps that
``onebev_model.scan.triton_scan.launch_config`` picks for the scans one forward of the model runs
(``preset_scans``). A thread has at most 255 registers; past that the kernel spills to local memory.

Each triton runs in a subprocess of this script (``--worker``), its folder first on sys.path, so that two
triton versions never meet in one process, and with a fresh cache folder, so that ptxas runs every time.
Install the GPU machine's triton apart with ``pip install --target DIR triton==3.6.0``. Not named
``bench_*``: ``make bench`` does not run it.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import math
import os
import re
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any, NamedTuple

from onebev_model.model_config import ModelConfig, preset_config
from onebev_model.scan import default_chunk_size
from onebev_model.ss2d import DIRECTIONS

REPO = Path(__file__).resolve().parents[1]
PAPER_PRESETS = ("onebev-nuscenes", "onebev-deepaccident")
BATCH = 2  # per GPU in the paper's schedule; it changes the grid only, not what is compiled
TARGET = ("cuda", 90, 32)  # sm_90 (H100), warps of 32 threads
MAX_REGISTERS = 255


class Scan(NamedTuple):
    """One selective scan of a forward: u (batch, dim, L), B/C (batch, groups, N, L)."""

    name: str
    batch: int
    dim: int
    groups: int
    n_state: int
    length: int


def preset_scans(config: ModelConfig, batch: int = BATCH) -> list[Scan]:
    """Every scan one forward of ``config`` at its ``input_size`` runs, one per backbone stage and one for the MVT.

    Mirrors the model: the patch embedding gives floor(H/p) x floor(W/p) tokens and every patch merging
    ceil-halves them; an SS2D block scans 4 directions x int(ratio * width) channels with one B/C group per
    direction, the MVT over the BEV grid. A test checks this against the scans a forward actually calls.
    """
    height, width = (size // config.patch_size for size in config.input_size)
    scans = []
    for stage, dim in enumerate(config.stage_dims):
        inner = int(config.ssm_ratio * dim)
        scans.append(Scan(f"stage{stage}", batch, DIRECTIONS * inner, DIRECTIONS, config.d_state, height * width))
        height, width = math.ceil(height / 2), math.ceil(width / 2)
    rows, cols = config.bev_size
    inner = int(config.mvt_ssm_ratio * config.embed_dims)
    scans.append(Scan("mvt", batch, DIRECTIONS * inner, DIRECTIONS, config.d_state, rows * cols))
    return scans


# ---- the worker: runs with one triton, compiles, prints JSON ----


class Specialisation(NamedTuple):
    """What ``ASTSource`` takes besides the kernel: argument types, constants, per-argument hints."""

    signature: dict[str, str]
    constexprs: dict[str, Any]
    attrs: dict[tuple[int], list]

    def key(self) -> str:
        """Equal for two launches that compile to the same code."""
        return json.dumps([self.signature, self.constexprs, sorted((k[0], v) for k, v in self.attrs.items())])


def _kernel_arguments(kernel: Any, scan: Scan, launch: Any) -> dict[str, Any]:
    """The arguments ``triton_scan`` passes ``kernel`` for ``scan``; each tensor stands in as a 1-element fp32 one."""
    import torch

    values = {"dim": scan.dim, "groups": scan.groups, "length": scan.length, "n_chunks": launch.n_chunks,
              "N": scan.n_state, "N_PAD": launch.n_pad, "BLOCK_D": launch.block_d, "T": launch.steps}
    return {name: torch.empty(1) if name.endswith("_ptr") else values[name] for name in kernel.arg_names}


def _specialise(kernel: Any, arguments: dict[str, Any]) -> Specialisation:
    """The kernel's specialisation for ``arguments``, as the JIT derives it at a launch."""
    from triton._C.libtriton import native_specialize_impl
    from triton.backends.nvidia.compiler import CUDABackend

    signature, constexprs, attrs = {}, {}, {}
    for index, (name, param) in enumerate(zip(kernel.arg_names, kernel.params)):
        value = arguments[name]
        if param.is_constexpr:
            kind, spec = "constexpr", value
        else:
            kind, spec = native_specialize_impl(CUDABackend, value, False, True, True)[:2]
        signature[name] = kind
        if kind == "constexpr":
            constexprs[name] = spec
        elif spec:
            attrs[(index,)] = CUDABackend.parse_attr(spec)
    return Specialisation(signature, constexprs, attrs)


def _compile(kernel: Any, spec: Specialisation, num_warps: int) -> dict[str, Any]:
    """Compile for sm_90; registers and spill bytes from ptxas's log, atomic instructions from the PTX."""
    import triton
    from triton import knobs
    from triton.backends.compiler import GPUTarget
    from triton.compiler import ASTSource

    knobs.nvidia.dump_ptxas_log = True
    log = io.StringIO()
    with contextlib.redirect_stdout(log):  # triton prints the ptxas log
        compiled = triton.compile(ASTSource(kernel, spec.signature, constexprs=spec.constexprs, attrs=spec.attrs),
                                  target=GPUTarget(*TARGET), options={"num_warps": num_warps})
    text = log.getvalue()
    registers = re.search(r"Used (\d+) registers", text)
    spills = re.search(r"(\d+) bytes spill stores, (\d+) bytes spill loads", text)
    if registers is None or spills is None:
        raise RuntimeError(f"no ptxas report for {kernel.__name__}; its log:\n{text}")
    atomics = sorted(set(re.findall(r"\b(?:atom|red)\.[\w.]+", compiled.asm["ptx"])))
    return {"registers": int(registers.group(1)), "spill_stores": int(spills.group(1)),
            "spill_loads": int(spills.group(2)), "atomics": atomics}


def worker(presets: list[str], expected_folder: str | None) -> dict[str, Any]:
    """Compile both kernels at every distinct launch of ``presets``' scans with the triton this process imports."""
    import triton

    if expected_folder and not Path(triton.__file__).resolve().is_relative_to(Path(expected_folder).resolve()):
        raise SystemExit(f"triton_registers: triton came from {triton.__file__}, not from {expected_folder}")
    from onebev_model.scan import triton_scan

    compiles: dict[tuple[str, int, str], dict[str, Any]] = {}
    for preset in presets:
        for scan in preset_scans(preset_config(preset)):
            launch = triton_scan.launch_config(scan.batch, scan.dim, scan.groups, scan.n_state, scan.length,
                                               default_chunk_size(scan.length))
            for kernel in (triton_scan._forward_kernel, triton_scan._backward_kernel):
                spec = _specialise(kernel, _kernel_arguments(kernel, scan, launch))
                key = (kernel.__name__, launch.num_warps, spec.key())
                if key not in compiles:
                    compiles[key] = {"kernel": kernel.__name__.strip("_").removesuffix("_kernel"),
                                     "steps": launch.steps, "block_d": launch.block_d, "num_warps": launch.num_warps,
                                     "n_state": scan.n_state, "scans": [], **_compile(kernel, spec, launch.num_warps)}
                compiles[key]["scans"].append(f"{preset}:{scan.name}")
    return {"triton": triton.__version__, "path": str(Path(triton.__file__).parent), "target": list(TARGET),
            "presets": presets, "kernels": list(compiles.values())}


# ---- the parent: one worker per triton, then the table ----


def run_worker(presets: list[str], folder: str | None) -> dict[str, Any]:
    """The worker's result with the installed triton (``folder`` None) or with the one in ``folder``."""
    env = {key: value for key, value in os.environ.items() if key != "TRITON_INTERPRET"}  # compile, not interpret
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [folder, str(REPO), env.get("PYTHONPATH")]))
    with tempfile.TemporaryDirectory(prefix="triton-registers-") as cache:
        env["TRITON_CACHE_DIR"] = cache
        command = [sys.executable, str(Path(__file__).resolve()), "--worker"]
        command += [option for preset in presets for option in ("--preset", preset)]
        command += ["--triton", folder] if folder else []
        run = subprocess.run(command, env=env, capture_output=True, text=True, timeout=900)
    if run.returncode != 0:
        raise SystemExit(f"triton_registers: the worker for {folder or 'the installed triton'} failed "
                         f"({run.returncode}):\n{run.stderr[-4000:]}")
    return json.loads(run.stdout)


def scan_names(labels: list[str], presets: list[str]) -> str:
    """"stage0, mvt" for scans every preset runs at this launch, "stage0 (onebev-tiny)" for the others."""
    owners: dict[str, list[str]] = {}
    for label in labels:
        preset, name = label.split(":")
        owners.setdefault(name, []).append(preset)
    return ", ".join(name if sorted(owners[name]) == sorted(presets) else f"{name} ({', '.join(owners[name])})"
                     for name in owners)


def table(results: list[dict[str, Any]]) -> list[list[str]]:
    """Rows (header first): triton, kernel, launch, registers, spill stores/loads, atomics, scans."""
    rows = [["triton", "kernel", "T x BLOCK_D, warps", "registers", "spill st/ld (bytes)", "atomics", "scans"]]
    for result in results:
        for k in result["kernels"]:
            rows.append([result["triton"], k["kernel"], f"{k['steps']} x {k['block_d']}, {k['num_warps']}",
                         f"{k['registers']}/{MAX_REGISTERS}", f"{k['spill_stores']}/{k['spill_loads']}",
                         " ".join(k["atomics"]) or "-", scan_names(k["scans"], result["presets"])])
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--triton", action="append", default=[], metavar="DIR",
                        help="also compile with the triton installed in DIR (pip install --target DIR triton==X)")
    parser.add_argument("--preset", action="append", choices=("onebev-nuscenes", "onebev-deepaccident", "onebev-tiny"),
                        help="model preset whose launches are compiled (default: the two paper presets)")
    parser.add_argument("--json", type=Path, help="also write the results to this file")
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    presets = args.preset or list(PAPER_PRESETS)
    if args.worker:
        print(json.dumps(worker(presets, args.triton[0] if args.triton else None)))
        return
    results = [run_worker(presets, None), *(run_worker(presets, folder) for folder in args.triton)]
    rows = table(results)
    widths = [max(len(row[i]) for row in rows) for i in range(len(rows[0]))]
    print(f"Triton scan kernels compiled for sm_{TARGET[1]} at the scans of {', '.join(presets)} "
          f"(batch {BATCH}, input and BEV sizes of the presets)")
    for row in rows:
        print("  ".join(cell.ljust(width) for cell, width in zip(row, widths)).rstrip())
    spilling = [f"{r['triton']} {k['kernel']} {k['steps']}x{k['block_d']}" for r in results for k in r["kernels"]
                if k["spill_stores"] or k["spill_loads"]]
    print(f"spills: {', '.join(spilling)}" if spilling else "no kernel spills at any of these launches")
    if args.json:
        args.json.write_text(json.dumps(results, indent=2) + "\n")


if __name__ == "__main__":
    main()

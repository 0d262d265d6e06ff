"""The OneBEV training loop: one function, readable top to bottom.

``train`` runs single-process (CPU or one GPU) or under ``torchrun`` (DistributedDataParallel,
detected from the ``RANK``/``WORLD_SIZE`` environment; gloo on CPU, nccl on CUDA). Only rank 0
reports, writes logs and checkpoints; evaluation is split over the ranks and its counts summed,
which gives exactly the single-process numbers. Checkpoints are written at the end of every epoch
with everything needed to continue bit-exactly on CPU: weights, optimiser, LR schedule, grad scaler,
counters and every process's RNG state (data order and augmentations are seeded per epoch).
Every file is written whole or not at all (checkpoints and config.json atomically, log rows appended or cut
back): a write the file system refuses (full, read-only) is a one-line WriteError naming the file, and the
previous epoch's RUN/last.pt stays as it was, ready for ``--resume``.
"""

from __future__ import annotations

import csv
import importlib.util
import json
import math
import os
import platform
import warnings
from collections.abc import Iterable, Iterator
from contextlib import nullcontext
from dataclasses import dataclass
from datetime import timedelta
from pathlib import Path
from typing import Any, Protocol, TypeVar

import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DataLoader, DistributedSampler, Subset

from onebev_model import OneBEV, load_pretrained_backbone
from onebev_model.checkpointing import (capture_rng, checkpoint_config, copy_atomic, load_checkpoint, restore_rng,
                                        save_atomic)
from onebev_model.data import ShardDataset, shard_loader, worker_error_message
from onebev_model.metrics import SplitScores, ring_masks
from onebev_model.training_config import TrainConfig
from stitcher.errors import DataError, OneBevError
from stitcher.formats.atomic import append_text, make_folder, write_text_atomic
from stitcher.formats.shards import read_manifest

T = TypeVar("T")


class TrainingDiverged(OneBevError):
    """The loss became NaN or infinite; the run stopped before touching the last checkpoint."""


class Reporter(Protocol):
    """Where the loop reports progress (the CLI draws bars; tests stay silent)."""

    def progress(self, items: Iterable[T], total: int, description: str) -> Iterable[T]:
        """Wrap an iterable in a progress display."""

    def step(self, values: dict[str, float]) -> None:
        """Latest training values (loss, lr) for the current progress display."""

    def info(self, text: str) -> None:
        """One line for the user."""


class SilentReporter:
    """A :class:`Reporter` that shows nothing."""

    def progress(self, items: Iterable[T], total: int, description: str) -> Iterable[T]:
        return items

    def step(self, values: dict[str, float]) -> None:
        pass

    def info(self, text: str) -> None:
        pass


@dataclass(frozen=True)
class Runtime:
    """Where this process runs: its rank in the job and its device."""

    rank: int
    world_size: int
    device: torch.device

    @property
    def is_master(self) -> bool:
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1


def pick_device(choice: str, local_rank: int = 0) -> torch.device:
    """``auto`` (CUDA when available), ``cpu`` or ``cuda``; asking for a missing GPU is an error."""
    if choice not in ("auto", "cpu", "cuda"):
        raise OneBevError(f"--device: expected auto, cpu or cuda, got {choice!r}")
    if choice == "cuda" and not torch.cuda.is_available():
        raise OneBevError("--device cuda: no CUDA device is visible to PyTorch")
    use_cuda = choice == "cuda" or (choice == "auto" and torch.cuda.is_available())
    return torch.device("cuda", local_rank) if use_cuda else torch.device("cpu")


def start_runtime(device_choice: str) -> Runtime:
    """Join the torchrun job when launched by it, else run alone."""
    world_size = int(os.environ.get("WORLD_SIZE", "1"))
    if world_size == 1 or "RANK" not in os.environ:
        return Runtime(0, 1, pick_device(device_choice))
    device = pick_device(device_choice, int(os.environ.get("LOCAL_RANK", "0")))
    if device.type == "cuda":
        torch.cuda.set_device(device)
    # Rank 0 alone writes checkpoints while the others wait at a barrier: allow it time.
    dist.init_process_group("nccl" if device.type == "cuda" else "gloo", timeout=timedelta(hours=2))
    return Runtime(dist.get_rank(), dist.get_world_size(), device)


def autocast_context(cfg: TrainConfig, device: torch.device):
    """bf16/fp16 autocast on CUDA as configured; fp32 (no autocast) on the CPU."""
    if device.type != "cuda" or cfg.amp == "off":
        return nullcontext()
    return torch.autocast("cuda", dtype=torch.bfloat16 if cfg.amp == "bf16" else torch.float16)


class WarmupCosine:
    """LR factor per optimiser step: linear from ``factor`` to 1 over the warm-up, then cosine to 0.

    A callable object (not a lambda) so that ``LambdaLR.state_dict`` saves and restores it.
    """

    def __init__(self, warmup_steps: int, cosine_steps: int, factor: float):
        self.warmup_steps = warmup_steps
        self.cosine_steps = cosine_steps
        self.factor = factor

    def __call__(self, step: int) -> float:
        if step < self.warmup_steps:
            return self.factor + (1.0 - self.factor) * step / self.warmup_steps
        if self.cosine_steps == 0:
            return 1.0
        progress = min((step - self.warmup_steps) / self.cosine_steps, 1.0)
        return 0.5 * (1.0 + math.cos(math.pi * progress))


def batches(loader: DataLoader) -> Iterator[dict[str, torch.Tensor]]:
    """Iterate a loader, restoring the one-line message of a DataError raised in a worker."""
    try:
        yield from loader
    except DataError as error:
        raise DataError(worker_error_message(error)) from None


def all_reduce(tensor: torch.Tensor, runtime: Runtime) -> torch.Tensor:
    """Sum over the ranks (identity when alone)."""
    if runtime.distributed:
        dist.all_reduce(tensor)
    return tensor


@torch.no_grad()
def evaluate(
    model: torch.nn.Module,
    dataset: ShardDataset,
    *,
    batch_size: int,
    num_workers: int,
    device: torch.device,
    autocast=None,
    prior: torch.Tensor | None = None,
    runtime: Runtime | None = None,
    reporter: Reporter | None = None,
) -> tuple[SplitScores, SplitScores | None]:
    """Score ``model`` on ``dataset`` with the paper's metric, over the whole grid and by distance ring when
    the dataset knows its metric range; with ``prior`` (C, X, Y), score the constant prediction "each class's
    mean training mask" on the same frames as a baseline.

    Under a distributed ``runtime`` each rank scores every world_size-th frame and the counts are
    summed, so every rank returns the full-split result.
    """
    runtime = runtime or Runtime(0, 1, device)
    reporter = reporter or SilentReporter()
    if runtime.distributed:
        # BatchNorm running statistics drift apart across ranks; score rank 0's (the checkpointed) ones.
        for buffer in model.buffers():
            dist.broadcast(buffer, src=0)
    frames = Subset(dataset, range(runtime.rank, len(dataset), runtime.world_size))
    loader = shard_loader(frames, batch_size=batch_size, num_workers=num_workers, pin_memory=device.type == "cuda")
    num_classes = len(dataset.classes)
    rings = None if dataset.range_m is None else ring_masks(dataset.bev_size, dataset.range_m)
    scores, baseline = SplitScores(num_classes, rings), SplitScores(num_classes, rings)
    was_training = model.training
    model.eval()
    for batch in reporter.progress(batches(loader), len(loader), "eval"):
        targets = batch["bev"].to(device, non_blocking=True)
        with autocast or nullcontext():
            logits = model(batch["image"].to(device, non_blocking=True))
        scores.update(torch.sigmoid(logits.float()), targets)
        if prior is not None:
            baseline.update(prior.to(device).expand_as(targets), targets)
    model.train(was_training)
    if runtime.distributed:
        scores, baseline = _summed_over_ranks(scores, runtime), _summed_over_ranks(baseline, runtime)
    return scores, (baseline if prior is not None else None)


def _summed_over_ranks(metric: SplitScores, runtime: Runtime) -> SplitScores:
    total = metric.empty_like()
    counts = all_reduce(metric.counts().to(runtime.device), runtime).cpu()
    frames = all_reduce(torch.tensor(metric.frames, device=runtime.device), runtime)
    total.add_counts(counts, int(frames))
    return total


def keep_log_rows(path: Path, keep, *, jsonl: bool) -> None:
    """Drop log rows written after the checkpoint a run resumes from (they will be redone)."""
    if not path.exists():
        return
    lines = path.read_text().splitlines(keepends=True)
    if jsonl:
        kept = [line for line in lines if keep(json.loads(line))]
    else:
        header, rows = lines[:1], lines[1:]
        kept = header + [line for line, row in zip(rows, csv.DictReader(lines)) if keep(row)]
    write_text_atomic(path, "".join(kept))


def _tensorboard_off(error: Exception, stacklevel: int) -> None:
    """The one-line warning that TensorBoard logging stopped, and why."""
    first_line = next(iter(str(error).strip().splitlines()), "")
    warnings.warn(f"TensorBoard logging is off: {type(error).__name__}: {first_line}", stacklevel=stacklevel + 1)


class TensorBoardLog:
    """A TensorBoard writer whose failures once open (a full disk, a folder turned read-only) warn once and end
    its logging, never the run: training's own logs and checkpoints meet such a disk and report it.

    TensorBoard's writer thread may still print the failure's traceback itself (it writes asynchronously).
    """

    def __init__(self, writer: Any):
        self._writer = writer

    def add_scalar(self, tag: str, value: float, step: int) -> None:
        """Log one scalar (nothing once logging is off)."""
        if self._writer is not None:
            try:
                self._writer.add_scalar(tag, value, step)
            except Exception as error:  # whatever the writer raises: see the class docstring
                self._writer = None
                _tensorboard_off(error, stacklevel=2)

    def close(self) -> None:
        """Flush and close the event file."""
        if self._writer is not None:
            writer, self._writer = self._writer, None
            try:
                writer.close()
            except Exception as error:  # as in add_scalar
                _tensorboard_off(error, stacklevel=2)


def open_tensorboard(run_dir: Path) -> TensorBoardLog | None:
    """A TensorBoard log under RUN/tensorboard when the package is installed, else None.

    TensorBoard is optional logging: an installed one that cannot open (a mismatched protobuf, an unwritable
    folder, ...) gives a one-line warning and None, and one that fails later warns and stops
    (:class:`TensorBoardLog`), never a failed training run.
    """
    if importlib.util.find_spec("tensorboard") is None:
        return None
    try:
        from torch.utils.tensorboard import SummaryWriter

        return TensorBoardLog(SummaryWriter(str(run_dir / "tensorboard")))
    except Exception as error:  # anything at all: see the docstring
        _tensorboard_off(error, stacklevel=2)
        return None


def saved_config(run_dir: str | Path) -> TrainConfig:
    """The resolved configuration of the run in ``run_dir``, read from ``RUN/last.pt``, for ``--resume``."""
    return checkpoint_config(load_checkpoint(Path(run_dir) / "last.pt", "--resume"))


def train(
    data_dir: str | Path,
    run_dir: str | Path,
    cfg: TrainConfig,
    *,
    device: str = "auto",
    resume: bool = False,
    pretrained: str | Path | None = None,
    reporter: Reporter | None = None,
) -> dict[str, Any]:
    """Train on the shard folder ``data_dir``, writing into ``run_dir``; returns the last evaluation
    summary on rank 0 (``{}`` if none ran, and on other ranks). ``resume`` continues from
    ``run_dir/last.pt``; ``pretrained`` loads the VMamba-T ImageNet weights into a fresh backbone, and a
    fresh run of a configuration with ``pretrained_backbone`` refuses to start without it."""
    if cfg.pretrained_backbone and pretrained is None and not resume:
        raise OneBevError("--pretrained FILE or --from-scratch needed: this preset starts from the ImageNet VMamba-T "
                          "backbone (vssmtiny_dp01_ckpt_epoch_292.pth) as the paper's runs did, never a random one")
    runtime = start_runtime(device)
    try:
        return _train(Path(data_dir), Path(run_dir), cfg, runtime, resume, pretrained, reporter)
    finally:
        if runtime.distributed:
            dist.destroy_process_group()


def _train(data_dir: Path, run_dir: Path, cfg: TrainConfig, runtime: Runtime, resume: bool,
           pretrained: str | Path | None, reporter: Reporter | None) -> dict[str, Any]:
    master = runtime.is_master
    reporter = reporter if (reporter and master) else SilentReporter()
    device = runtime.device
    last_path, best_path = run_dir / "last.pt", run_dir / "best.pt"
    checkpoint = load_checkpoint(last_path, "--resume") if resume else None
    torch.manual_seed(cfg.seed + runtime.rank)

    # ---- data: the manifest fixes classes and label size; HDF5 files open in the workers
    manifest = read_manifest(data_dir)
    classes = list(manifest["classes"])
    cfg = cfg.for_classes(len(classes)).for_grid(manifest["bev"]["range_m"])
    input_size = cfg.model.input_size
    augment = {"shift_augment": cfg.shift_augment, "mirror_augment": cfg.mirror_augment, "seed": cfg.seed}
    train_set = ShardDataset.from_manifest(data_dir, cfg.train_split, input_size, **augment)
    val_set = ShardDataset.from_manifest(data_dir, cfg.val_split, input_size) if cfg.eval_every else None
    sampler = DistributedSampler(train_set, num_replicas=runtime.world_size, rank=runtime.rank,
                                 shuffle=True, seed=cfg.seed)
    loader = shard_loader(train_set, batch_size=cfg.batch_size, sampler=sampler, num_workers=cfg.num_workers,
                          pin_memory=device.type == "cuda")
    if len(loader) == 0:
        raise DataError(f"{data_dir}: split {cfg.train_split!r} has no frames")
    accum_steps = cfg.accumulation(runtime.world_size)
    global_batch = cfg.batch_size * runtime.world_size * accum_steps
    steps_per_epoch = math.ceil(len(loader) / accum_steps)

    # ---- model, optimiser, schedule, scaler
    model = OneBEV(cfg.model)
    label_size = tuple(manifest["bev"]["size"])
    if tuple(cfg.model.logits_size) != label_size:
        raise OneBevError(f"model {cfg.model_preset} predicts {cfg.model.logits_size} cells but the labels in "
                          f"{data_dir} are {label_size}")
    if pretrained and not resume:
        load_pretrained_backbone(model, pretrained)
    model.to(device)
    optimizer = torch.optim.AdamW(model.parameters(), lr=cfg.lr, betas=cfg.betas, weight_decay=cfg.weight_decay)
    schedule = WarmupCosine(round(cfg.warmup_epochs * steps_per_epoch), round(cfg.cosine_epochs * steps_per_epoch),
                            cfg.warmup_factor)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, schedule)
    scaler = torch.amp.GradScaler(device.type, enabled=device.type == "cuda" and cfg.amp == "fp16")
    autocast = autocast_context(cfg, device)

    epoch, step, best_miou = 0, 0, -1.0
    if checkpoint is None:
        prior = torch.from_numpy(train_set.mean_mask())
    else:
        model.load_state_dict(checkpoint["model"])
        optimizer.load_state_dict(checkpoint["optimizer"])
        scheduler.load_state_dict(checkpoint["scheduler"])
        scaler.load_state_dict(checkpoint["scaler"])
        epoch, step, best_miou = checkpoint["epoch"], checkpoint["step"], checkpoint["best_miou"]
        prior = checkpoint["label_prior"]
        rng = checkpoint["rng"]
        restore_rng(rng[runtime.rank] if len(rng) == runtime.world_size else rng[0])
        reporter.info(f"resuming {last_path} after epoch {epoch} (step {step})"
                      + (f"; --pretrained {pretrained} is not loaded over its weights" if pretrained else ""))
    raw_model = model
    if runtime.distributed:
        # Every trainable parameter gets a gradient (the unused stage-0 outnorm is frozen, spec 1.1), so DDP
        # needs no search for unused ones (an extra graph walk each step).
        model = DistributedDataParallel(model, device_ids=[device.index] if device.type == "cuda" else None)

    # ---- logs: config.json once, CSV of losses, metrics.jsonl per evaluation
    loss_log, metrics_log = run_dir / "train_log.csv", run_dir / "metrics.jsonl"
    tensorboard = None
    if master:
        make_folder(run_dir)
        config_record = {
            "train": cfg.to_dict(), "data": str(data_dir), "dataset": manifest["dataset"], "classes": classes,
            "world_size": runtime.world_size, "device": str(device), "steps_per_epoch": steps_per_epoch,
            "global_batch": global_batch, "accum_steps": accum_steps,
            "torch": torch.__version__, "python": platform.python_version(),
        }
        write_text_atomic(run_dir / "config.json", json.dumps(config_record, indent=2) + "\n")
        if checkpoint is not None:
            keep_log_rows(loss_log, lambda row: int(row["step"]) <= step, jsonl=False)
            keep_log_rows(metrics_log, lambda row: row["epoch"] <= epoch, jsonl=True)
        if not loss_log.exists():
            write_text_atomic(loss_log, "epoch,step,loss,lr\n")
        tensorboard = open_tensorboard(run_dir)

    preset_batch = "" if cfg.global_batch in (None, global_batch) else f" (not the configured {cfg.global_batch})"
    reporter.info(f"global batch {global_batch}{preset_batch} = {cfg.batch_size} per process x {runtime.world_size} "
                  f"process(es) x {accum_steps} accumulation step(s); {steps_per_epoch} optimiser steps per epoch")
    summary: dict[str, Any] = {}
    while epoch < cfg.epochs:
        # ---- one epoch of training
        sampler.set_epoch(epoch)
        train_set.set_epoch(epoch)
        model.train()
        optimizer.zero_grad(set_to_none=True)
        group_loss, rows, epoch_losses = 0.0, [], []
        bar = reporter.progress(batches(loader), len(loader), f"epoch {epoch + 1}/{cfg.epochs}")
        for micro, batch in enumerate(bar):
            group_start = micro - micro % accum_steps
            group_size = min(accum_steps, len(loader) - group_start)
            last_micro = micro + 1 == group_start + group_size
            images = batch["image"].to(device, non_blocking=True)
            targets = batch["bev"].to(device, non_blocking=True)
            sync = nullcontext() if last_micro or not runtime.distributed else model.no_sync()
            with sync:
                with autocast:
                    logits = model(images)
                loss = raw_model.loss(logits.float(), targets)  # fp32 focal loss (spec 1.5)
                scaler.scale(loss / group_size).backward()
            loss_value = float(all_reduce(loss.detach().clone(), runtime)) / runtime.world_size
            if not math.isfinite(loss_value):
                kept = f"{last_path} (after epoch {epoch}) is intact" if last_path.exists() else "no checkpoint yet"
                raise TrainingDiverged(f"loss became {loss_value} at epoch {epoch + 1}, step {step + 1}: "
                                       f"training stopped; {kept}")
            group_loss += loss_value / group_size
            if not last_micro:
                continue
            # ---- optimiser step: unscale (fp16), clip at 35, step, schedule per step
            scaler.unscale_(optimizer)
            if cfg.grad_clip:
                torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
            scaler.step(optimizer)
            scaler.update()
            optimizer.zero_grad(set_to_none=True)
            lr = optimizer.param_groups[0]["lr"]
            scheduler.step()
            step += 1
            reporter.step({"loss": group_loss, "lr": lr})
            rows.append(f"{epoch + 1},{step},{group_loss:.9g},{lr:.9g}\n")
            epoch_losses.append(group_loss)
            if tensorboard is not None:
                tensorboard.add_scalar("train/loss", group_loss, step)
                tensorboard.add_scalar("train/lr", lr, step)
            group_loss = 0.0
        epoch += 1
        if master:
            append_text(loss_log, "".join(rows))

        # ---- evaluation (all ranks share the frames), rank 0 logs it
        evaluated = val_set is not None and (epoch % cfg.eval_every == 0 or epoch == cfg.epochs)
        if evaluated:
            scores, baseline = evaluate(raw_model, val_set, batch_size=cfg.eval_batch_size,
                                        num_workers=cfg.num_workers, device=device, autocast=autocast,
                                        prior=prior, runtime=runtime, reporter=reporter)
            prior_scores = baseline.summary(classes)
            summary = {"epoch": epoch, "step": step, **scores.summary(classes),
                       "prior_miou@max": prior_scores["miou@max"], "prior_iou@max": prior_scores["iou@max"]}
            reporter.info(f"epoch {epoch}: mean loss {sum(epoch_losses) / len(epoch_losses):.4f}, "
                          f"val mIoU@max {100 * summary['miou@max']:.1f} (prior {100 * summary['prior_miou@max']:.1f})")
            if master:
                append_text(metrics_log, json.dumps(summary) + "\n")
                if tensorboard is not None:
                    tensorboard.add_scalar("val/miou@max", summary["miou@max"], step)

        # ---- checkpoint: gather every rank's RNG state, rank 0 writes, the others wait
        improved = evaluated and cfg.keep_best and summary["miou@max"] > best_miou
        if improved:
            best_miou = summary["miou@max"]
        rng_states = [capture_rng()]
        if runtime.distributed:
            rng_states = [None] * runtime.world_size
            dist.all_gather_object(rng_states, capture_rng())
        if master:
            state = {
                "model": raw_model.state_dict(), "train_config": cfg.to_dict(),
                "optimizer": optimizer.state_dict(), "scheduler": scheduler.state_dict(),
                "scaler": scaler.state_dict(), "epoch": epoch, "step": step, "rng": rng_states,
                "best_miou": best_miou, "classes": classes, "dataset": manifest["dataset"], "label_prior": prior,
            }
            # best.pt first: when a write fails, best.pt is never older than the best_miou last.pt records
            if improved:
                save_atomic(state, best_path)
                copy_atomic(best_path, last_path)
            else:
                save_atomic(state, last_path)
        if runtime.distributed:
            dist.barrier()
    if tensorboard is not None:
        tensorboard.close()
    return summary if master else {}

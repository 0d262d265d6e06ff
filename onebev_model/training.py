"""The OneBEV training loop: short functions, read top to bottom from :func:`train`.

``train`` runs single-process (CPU or one GPU) or under ``torchrun`` (DistributedDataParallel,
detected from the ``RANK``/``WORLD_SIZE`` environment; gloo on CPU, nccl on CUDA). Only rank 0
reports, writes logs and checkpoints; evaluation is split over the ranks and its counts summed,
which gives exactly the single-process numbers. Checkpoints are written at the end of every epoch
with everything needed to continue bit-exactly on CPU: weights, optimiser, LR schedule, grad scaler,
counters and every process's RNG state (data order and augmentations are seeded per epoch), as one
:class:`~onebev_model.checkpointing.Checkpoint`.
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
from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass
from datetime import timedelta
from pathlib import Path
from typing import Any, Protocol, TypeVar

import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DataLoader, DistributedSampler, Subset

from onebev_model import OneBEV, load_pretrained_backbone
from onebev_model.checkpointing import Checkpoint, capture_rng, copy_atomic, restore_rng
from onebev_model.data import ShardDataset, shard_loader, worker_error_message
from onebev_model.metrics import SplitScores, ring_masks
from onebev_model.training_config import TrainConfig
from stitcher.errors import ConfigError, DataError, OneBevError
from stitcher.formats.atomic import append_text, make_folder, write_text_atomic
from stitcher.formats.shards import read_manifest

T = TypeVar("T")
LAST, BEST = "last.pt", "best.pt"
"""RUN/last.pt (written every epoch, what ``--resume`` continues from) and RUN/best.pt (best val mIoU@max)."""
LOSS_LOG, METRICS_LOG = "train_log.csv", "metrics.jsonl"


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
        raise ConfigError("device", choice, "expected auto, cpu or cuda")
    if choice == "cuda" and not torch.cuda.is_available():
        raise ConfigError("device", choice, "no CUDA device is visible to PyTorch")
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


def _resumable_checkpoint(path: Path) -> Checkpoint:
    """The checkpoint a resumed run continues from; one without training state (an imported one) is refused."""
    checkpoint = Checkpoint.load(path)
    if not checkpoint.resumable:
        raise OneBevError(f"{path}: holds no optimiser state to continue from (an imported checkpoint has none); "
                          "start a new run in another folder")
    return checkpoint


def saved_config(run_dir: str | Path) -> TrainConfig:
    """The resolved configuration of the run in ``run_dir``, read from ``RUN/last.pt``, for ``--resume``."""
    return _resumable_checkpoint(Path(run_dir) / LAST).train_config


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
        raise ConfigError("pretrained", None, "needed: this preset starts from the ImageNet VMamba-T backbone "
                          "(vssmtiny_dp01_ckpt_epoch_292.pth) as the paper's runs did, never a random one")
    runtime = start_runtime(device)
    try:
        return _train(Path(data_dir), Path(run_dir), cfg, runtime, resume, pretrained, reporter)
    finally:
        if runtime.distributed:
            dist.destroy_process_group()


@dataclass(frozen=True)
class _Data:
    """The shard folder as training reads it (HDF5 files open in the workers), and the batch arithmetic."""

    folder: Path
    classes: list[str]
    dataset: str
    label_size: tuple[int, int]
    train_set: ShardDataset
    val_set: ShardDataset | None
    sampler: DistributedSampler
    loader: DataLoader
    accum_steps: int
    """Micro-batches per optimiser step."""
    global_batch: int
    steps_per_epoch: int


@dataclass(frozen=True)
class _Optimisation:
    """The network and what steps it: AdamW, the per-step LR schedule and the grad scaler."""

    model: OneBEV
    optimizer: torch.optim.Optimizer
    scheduler: torch.optim.lr_scheduler.LambdaLR
    scaler: torch.amp.GradScaler


@dataclass
class _Progress:
    """Where a run stands; ``prior`` (each class's mean training mask) is checkpointed with it."""

    prior: torch.Tensor
    epoch: int = 0
    """Epochs completed."""
    step: int = 0
    """Optimiser steps completed."""
    best_miou: float = -1.0


@dataclass
class _Run:
    """A run in progress: its configuration, process, data, network, where it stands and where it writes."""

    cfg: TrainConfig
    runtime: Runtime
    data: _Data
    parts: _Optimisation
    network: torch.nn.Module
    """What the steps call: the network, wrapped in DistributedDataParallel under torchrun."""
    autocast: AbstractContextManager[Any]
    progress: _Progress
    folder: Path
    reporter: Reporter
    tensorboard: TensorBoardLog | None = None


def _train(data_dir: Path, run_dir: Path, cfg: TrainConfig, runtime: Runtime, resume: bool,
           pretrained: str | Path | None, reporter: Reporter | None) -> dict[str, Any]:
    """:func:`train` in a started runtime: set up, restore or start, then the epochs."""
    reporter = reporter if (reporter and runtime.is_master) else SilentReporter()
    checkpoint = _resumable_checkpoint(run_dir / LAST) if resume else None
    torch.manual_seed(cfg.seed + runtime.rank)
    manifest = read_manifest(data_dir)  # it fixes the classes and the label size
    cfg = cfg.for_classes(len(manifest["classes"])).for_grid(manifest["bev"]["range_m"])
    data = _open_data(data_dir, manifest, cfg, runtime)
    parts = _build(cfg, data, runtime.device, None if resume else pretrained)
    if checkpoint is None:
        progress = _Progress(prior=torch.from_numpy(data.train_set.mean_mask()))
    else:
        progress = _restore(parts, checkpoint, runtime)
        reporter.info(f"resuming {run_dir / LAST} after epoch {progress.epoch} (step {progress.step})"
                      + (f"; the backbone {pretrained} is not loaded over its weights" if pretrained else ""))
    run = _Run(cfg=cfg, runtime=runtime, data=data, parts=parts, network=_distributed(parts.model, runtime),
               autocast=autocast_context(cfg, runtime.device), progress=progress, folder=run_dir, reporter=reporter)
    if runtime.is_master:
        run.tensorboard = _open_logs(run, resumed=checkpoint is not None)
    preset_batch = "" if cfg.global_batch in (None, data.global_batch) else f" (not the configured {cfg.global_batch})"
    reporter.info(f"global batch {data.global_batch}{preset_batch} = {cfg.batch_size} per process x "
                  f"{runtime.world_size} process(es) x {data.accum_steps} accumulation step(s); "
                  f"{data.steps_per_epoch} optimiser steps per epoch")
    summary = _epochs(run)
    if run.tensorboard is not None:
        run.tensorboard.close()
    return summary if runtime.is_master else {}


def _open_data(folder: Path, manifest: dict[str, Any], cfg: TrainConfig, runtime: Runtime) -> _Data:
    """The training split (augmented, sampled per rank), the validation split when evaluated, and the batches."""
    input_size = cfg.model.input_size
    augment = {"shift_augment": cfg.shift_augment, "mirror_augment": cfg.mirror_augment, "seed": cfg.seed}
    train_set = ShardDataset.from_manifest(folder, cfg.train_split, input_size, **augment)
    val_set = ShardDataset.from_manifest(folder, cfg.val_split, input_size) if cfg.eval_every else None
    sampler = DistributedSampler(train_set, num_replicas=runtime.world_size, rank=runtime.rank,
                                 shuffle=True, seed=cfg.seed)
    loader = shard_loader(train_set, batch_size=cfg.batch_size, sampler=sampler, num_workers=cfg.num_workers,
                          pin_memory=runtime.device.type == "cuda")
    if len(loader) == 0:
        raise DataError(f"{folder}: split {cfg.train_split!r} has no frames")
    accum_steps = cfg.accumulation(runtime.world_size)
    return _Data(folder=folder, classes=list(manifest["classes"]), dataset=manifest["dataset"],
                 label_size=tuple(manifest["bev"]["size"]), train_set=train_set, val_set=val_set, sampler=sampler,
                 loader=loader, accum_steps=accum_steps, global_batch=cfg.batch_size * runtime.world_size * accum_steps,
                 steps_per_epoch=math.ceil(len(loader) / accum_steps))


def _build(cfg: TrainConfig, data: _Data, device: torch.device, pretrained: str | Path | None) -> _Optimisation:
    """A fresh network on ``device`` (its backbone from ``pretrained`` when given), AdamW, the warm-up + cosine
    schedule over the run's optimiser steps and the grad scaler (enabled for fp16 on CUDA only)."""
    model = OneBEV(cfg.model)
    if tuple(cfg.model.logits_size) != data.label_size:
        raise OneBevError(f"model {cfg.model_preset} predicts {cfg.model.logits_size} cells but the labels in "
                          f"{data.folder} are {data.label_size}")
    if pretrained:
        load_pretrained_backbone(model, pretrained)
    model.to(device)
    optimizer = torch.optim.AdamW(model.parameters(), lr=cfg.lr, betas=cfg.betas, weight_decay=cfg.weight_decay)
    steps = data.steps_per_epoch
    schedule = WarmupCosine(round(cfg.warmup_epochs * steps), round(cfg.cosine_epochs * steps), cfg.warmup_factor)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, schedule)
    scaler = torch.amp.GradScaler(device.type, enabled=device.type == "cuda" and cfg.amp == "fp16")
    return _Optimisation(model=model, optimizer=optimizer, scheduler=scheduler, scaler=scaler)


def _restore(parts: _Optimisation, checkpoint: Checkpoint, runtime: Runtime) -> _Progress:
    """Continue where ``checkpoint`` stopped: weights, optimiser, schedule, scaler, counters and this rank's RNG
    (every rank takes the first one when the number of processes changed)."""
    parts.model.load_state_dict(checkpoint.model)
    parts.optimizer.load_state_dict(checkpoint.optimizer)
    parts.scheduler.load_state_dict(checkpoint.scheduler)
    parts.scaler.load_state_dict(checkpoint.scaler)
    rng = checkpoint.rng
    restore_rng(rng[runtime.rank] if len(rng) == runtime.world_size else rng[0])
    return _Progress(prior=checkpoint.label_prior, epoch=checkpoint.epoch, step=checkpoint.step,
                     best_miou=checkpoint.best_miou)


def _distributed(model: OneBEV, runtime: Runtime) -> torch.nn.Module:
    """``model`` under DistributedDataParallel when the job has several processes, else itself."""
    if not runtime.distributed:
        return model
    # Every trainable parameter gets a gradient (the unused stage-0 outnorm is frozen, spec 1.1), so DDP
    # needs no search for unused ones (an extra graph walk each step).
    device = runtime.device
    return DistributedDataParallel(model, device_ids=[device.index] if device.type == "cuda" else None)


def _open_logs(run: _Run, *, resumed: bool) -> TensorBoardLog | None:
    """Rank 0's logs: RUN/config.json (the run as it runs), the loss CSV and metrics.jsonl (cut back to the
    checkpoint a resumed run starts from), and TensorBoard when it is installed."""
    folder, data, progress = run.folder, run.data, run.progress
    make_folder(folder)
    record = {
        "train": run.cfg.to_dict(), "data": str(data.folder), "dataset": data.dataset, "classes": data.classes,
        "world_size": run.runtime.world_size, "device": str(run.runtime.device),
        "steps_per_epoch": data.steps_per_epoch, "global_batch": data.global_batch, "accum_steps": data.accum_steps,
        "torch": torch.__version__, "python": platform.python_version(),
    }
    write_text_atomic(folder / "config.json", json.dumps(record, indent=2) + "\n")
    if resumed:
        keep_log_rows(folder / LOSS_LOG, lambda row: int(row["step"]) <= progress.step, jsonl=False)
        keep_log_rows(folder / METRICS_LOG, lambda row: row["epoch"] <= progress.epoch, jsonl=True)
    if not (folder / LOSS_LOG).exists():
        write_text_atomic(folder / LOSS_LOG, "epoch,step,loss,lr\n")
    return open_tensorboard(folder)


def _epochs(run: _Run) -> dict[str, Any]:
    """Train, evaluate when due and checkpoint, epoch after epoch up to ``epochs``; returns the last evaluation."""
    summary: dict[str, Any] = {}
    while run.progress.epoch < run.cfg.epochs:
        losses = _train_epoch(run)
        scores = _evaluate_epoch(run, losses)
        improved = scores is not None and run.cfg.keep_best and scores["miou@max"] > run.progress.best_miou
        if improved:
            run.progress.best_miou = scores["miou@max"]
        _save(run, improved=improved)
        if scores is not None:
            summary = scores
    return summary


def _train_epoch(run: _Run) -> list[float]:
    """One epoch of optimiser steps, each over ``accum_steps`` micro-batches (the last step over what is left);
    rank 0 appends their rows to RUN/train_log.csv at its end. Returns the steps' losses."""
    data, progress = run.data, run.progress
    data.sampler.set_epoch(progress.epoch)
    data.train_set.set_epoch(progress.epoch)
    run.network.train()
    run.parts.optimizer.zero_grad(set_to_none=True)
    group_loss, rows, losses = 0.0, [], []
    micro_batches = len(data.loader)
    bar = run.reporter.progress(batches(data.loader), micro_batches, f"epoch {progress.epoch + 1}/{run.cfg.epochs}")
    for micro, batch in enumerate(bar):
        group_start = micro - micro % data.accum_steps
        group_size = min(data.accum_steps, micro_batches - group_start)
        last_micro = micro + 1 == group_start + group_size
        group_loss += _micro_step(run, batch, group_size, last_micro=last_micro) / group_size
        if last_micro:
            lr = _optimiser_step(run.parts, run.cfg.grad_clip)
            progress.step += 1
            rows.append(_log_step(run, group_loss, lr))
            losses.append(group_loss)
            group_loss = 0.0
    progress.epoch += 1
    if run.runtime.is_master:
        append_text(run.folder / LOSS_LOG, "".join(rows))
    return losses


def _micro_step(run: _Run, batch: dict[str, torch.Tensor], group_size: int, *, last_micro: bool) -> float:
    """Forward and backward of one micro-batch, its gradient a ``1 / group_size`` share of the step's (the ranks
    sync on the group's last); returns its loss averaged over the ranks. A NaN or infinite loss stops the run."""
    runtime, parts = run.runtime, run.parts
    images = batch["image"].to(runtime.device, non_blocking=True)
    targets = batch["bev"].to(runtime.device, non_blocking=True)
    sync = nullcontext() if last_micro or not runtime.distributed else run.network.no_sync()
    with sync:
        with run.autocast:
            logits = run.network(images)
        loss = parts.model.loss(logits.float(), targets)  # fp32 focal loss (spec 1.5)
        parts.scaler.scale(loss / group_size).backward()
    value = float(all_reduce(loss.detach().clone(), runtime)) / runtime.world_size
    if not math.isfinite(value):
        last, epoch = run.folder / LAST, run.progress.epoch
        kept = f"{last} (after epoch {epoch}) is intact" if last.exists() else "no checkpoint yet"
        raise TrainingDiverged(f"loss became {value} at epoch {epoch + 1}, step {run.progress.step + 1}: "
                               f"training stopped; {kept}")
    return value


def _optimiser_step(parts: _Optimisation, grad_clip: float) -> float:
    """Unscale (fp16), clip the gradient norm at ``grad_clip`` (0: no clipping), step, then advance the schedule
    (per optimiser step); returns the learning rate the step used."""
    parts.scaler.unscale_(parts.optimizer)
    if grad_clip:
        torch.nn.utils.clip_grad_norm_(parts.model.parameters(), grad_clip)
    parts.scaler.step(parts.optimizer)
    parts.scaler.update()
    parts.optimizer.zero_grad(set_to_none=True)
    lr = parts.optimizer.param_groups[0]["lr"]
    parts.scheduler.step()
    return lr


def _log_step(run: _Run, loss: float, lr: float) -> str:
    """Show one optimiser step (progress display, TensorBoard); returns its RUN/train_log.csv row."""
    step = run.progress.step
    run.reporter.step({"loss": loss, "lr": lr})
    if run.tensorboard is not None:
        run.tensorboard.add_scalar("train/loss", loss, step)
        run.tensorboard.add_scalar("train/lr", lr, step)
    return f"{run.progress.epoch + 1},{step},{loss:.9g},{lr:.9g}\n"


def _evaluate_epoch(run: _Run, losses: list[float]) -> dict[str, Any] | None:
    """The validation summary when the epoch just done is due one (every ``eval_every``, and the last), else
    None; all ranks share the frames, rank 0 appends it to RUN/metrics.jsonl."""
    cfg, data, epoch, step = run.cfg, run.data, run.progress.epoch, run.progress.step
    if data.val_set is None or not (epoch % cfg.eval_every == 0 or epoch == cfg.epochs):
        return None
    scores, baseline = evaluate(run.parts.model, data.val_set, batch_size=cfg.eval_batch_size,
                                num_workers=cfg.num_workers, device=run.runtime.device, autocast=run.autocast,
                                prior=run.progress.prior, runtime=run.runtime, reporter=run.reporter)
    prior_scores = baseline.summary(data.classes)
    summary = {"epoch": epoch, "step": step, **scores.summary(data.classes),
               "prior_miou@max": prior_scores["miou@max"], "prior_iou@max": prior_scores["iou@max"]}
    run.reporter.info(f"epoch {epoch}: mean loss {sum(losses) / len(losses):.4f}, "
                      f"val mIoU@max {100 * summary['miou@max']:.1f} (prior {100 * summary['prior_miou@max']:.1f})")
    if run.runtime.is_master:
        append_text(run.folder / METRICS_LOG, json.dumps(summary) + "\n")
        if run.tensorboard is not None:
            run.tensorboard.add_scalar("val/miou@max", summary["miou@max"], step)
    return summary


def _save(run: _Run, *, improved: bool) -> None:
    """Checkpoint the epoch: every rank's RNG state gathered, rank 0 writes RUN/last.pt (RUN/best.pt first and
    copied when the validation mIoU improved), the others wait."""
    rng = _rng_states(run.runtime)
    if run.runtime.is_master:
        parts, progress = run.parts, run.progress
        checkpoint = Checkpoint(
            model=parts.model.state_dict(), train_config=run.cfg, optimizer=parts.optimizer.state_dict(),
            scheduler=parts.scheduler.state_dict(), scaler=parts.scaler.state_dict(), epoch=progress.epoch,
            step=progress.step, rng=rng, best_miou=progress.best_miou, classes=run.data.classes,
            dataset=run.data.dataset, label_prior=progress.prior)
        last, best = run.folder / LAST, run.folder / BEST
        # best.pt first: when a write fails, best.pt is never older than the best_miou last.pt records
        if improved:
            checkpoint.save(best)
            copy_atomic(best, last)
        else:
            checkpoint.save(last)
    if run.runtime.distributed:
        dist.barrier()


def _rng_states(runtime: Runtime) -> list[dict[str, Any]]:
    """Every rank's generator states (:func:`capture_rng`), in rank order."""
    if not runtime.distributed:
        return [capture_rng()]
    states: list[Any] = [None] * runtime.world_size
    dist.all_gather_object(states, capture_rng())
    return states

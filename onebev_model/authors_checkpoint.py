"""The OneBEV authors' trained checkpoints (mmengine files) converted, strictly, into our checkpoint format.

Their file is a ``torch.save``d dict: ``meta`` (objects of mmengine and numpy classes), ``state_dict``
(keys named after their modules under ``backbone.``, ``neck.``, ``view_trans.`` and ``head.``), and
possibly ``optimizer``, ``message_hub`` and ``param_schedulers``. It is read with
:mod:`onebev_model.safe_torch_load`: mmengine/numpy objects become inert stand-ins, any other global
is refused before anything of the file runs. Every key of their state dict must map onto one of ours
with the same shape and every one of ours must be covered; otherwise nothing is written and the error
lists the keys by name. The network is the same computation as theirs, so the weights are used as they
are, with the input normalisation they were trained with (``reference``). :data:`RELEASED_NETWORKS` says what
each released network is (its training preset and data set); :func:`infer_preset` tells which one a file holds.

Name correspondence (theirs -> ours), from their module definitions (VMamba ``Backbone_VSSM``,
``NeckOneBEV``, ``ProcessorOneBEV`` with ``MambaViewTransformation``, ``HeadOneBEV``):
``patch_embed.0/.2`` -> ``patch_embed.proj/.norm``; ``blocks.j.op`` -> ``blocks.j.ss2d``; ``outnormI`` ->
``out_norms.I``; ``neck.linear_cK`` -> ``neck.proj`` of backbone level K-1; ``neck.linear_fuse`` ->
``neck.fuse``; ``view_trans.mvt.layers.L.vssm.layers.0.blocks`` -> ``view_transform.layers.L.vssm.blocks``;
``head.layer.N`` (conv, BN, ReLU triples, then the classifier) -> ``head.B.0/1`` and the last ``head.B``.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from os import PathLike
from pathlib import Path
from typing import Any

import torch

from onebev_model import ModelConfig, OneBEV
from onebev_model.checkpointing import Checkpoint
from onebev_model.model_config import preset_config
from onebev_model.safe_torch_load import ForbiddenGlobal, restricted_torch_load
from onebev_model.training_config import resolve
from stitcher.errors import ConfigError, OneBevError
from stitcher.formats.shards import file_sha256

# Packages whose objects an mmengine checkpoint keeps beside the weights; none of them runs here.
INERT_PACKAGES = ("mmengine", "mmcv", "mmseg", "mmdet", "numpy", "onebev")
NORMALIZATION = "reference"  # the authors' preprocessor: (x - mean) / std on 0..255 pixels
STATE_ENTRY = "state_dict"
_META_FIELDS = ("epoch", "iter", "seed", "mmengine_version", "experiment_name", "time")
_LISTED_KEYS = 12


class AuthorsCheckpointError(OneBevError, ValueError):
    """The file cannot be read safely or does not fit the model; the message names the file and the keys."""


@dataclass(frozen=True)
class ReleasedNetwork:
    """A network the authors trained and released: the training preset whose network it is and the data set it
    learnt (whose classes, in the head's channel order, the data set's release layout lists)."""

    training_preset: str
    dataset: str


RELEASED_NETWORKS: dict[str, ReleasedNetwork] = {
    "onebev-nuscenes": ReleasedNetwork(training_preset="nuscenes-360", dataset="nuscenes-360"),
    "onebev-deepaccident": ReleasedNetwork(training_preset="deepaccident-360", dataset="deepaccident-360"),
}
"""The authors' released networks by model preset (:mod:`onebev_model.model_config`)."""

_CLASSIFIER_WEIGHT = re.compile(r"head\.layer\.(\d+)\.weight")


def released_network(model_preset: str) -> ReleasedNetwork:
    """The released network of ``model_preset``; any other preset is refused."""
    if model_preset not in RELEASED_NETWORKS:
        raise ConfigError("preset", model_preset, f"the authors released no such network; choose "
                                                  f"{', '.join(RELEASED_NETWORKS)}")
    return RELEASED_NETWORKS[model_preset]


def infer_preset(state_dict: Mapping[str, torch.Tensor], source: str | PathLike[str]) -> str:
    """The model preset of the released network whose class count the authors' head outputs (its last layer
    ``head.layer.N`` is the classifier).

    Raises:
        AuthorsCheckpointError: naming ``source`` when no released network has that many classes.
    """
    layers = [int(match[1]) for key in state_dict if (match := _CLASSIFIER_WEIGHT.fullmatch(key))]
    outputs = state_dict[f"head.layer.{max(layers)}.weight"].shape[0] if layers else None
    by_classes = {preset_config(name).num_classes: name for name in RELEASED_NETWORKS}
    if outputs not in by_classes:
        raise AuthorsCheckpointError(f"{source}: cannot tell the preset from the head (its last layer has {outputs} "
                                     f"outputs); name the preset ({', '.join(RELEASED_NETWORKS)})")
    return by_classes[outputs]


Rename = Callable[[re.Match[str]], str | None]


def _rules(config: ModelConfig) -> list[tuple[re.Pattern[str], Rename]]:
    """(pattern, our key for a match or None) for each family of the authors' keys."""
    levels = sorted(config.neck_levels)
    classifier = len(config.head_channels) * 3  # head.layer index of the 1x1 classifier
    blocks = r"layers\.(\d+)\.blocks\.(\d+)"
    mvt = r"view_trans\.mvt\.layers\.(\d+)\.vssm"

    def neck(match: re.Match[str]) -> str | None:
        level = int(match[1]) - 1  # linear_c2 reads backbone level 1 (stride 8)
        return f"neck.proj.{levels.index(level)}.{match[2]}" if level in levels else None

    def head(match: re.Match[str]) -> str | None:
        index = int(match[1])
        if index == classifier:
            return f"head.{len(config.head_channels)}.{match[2]}"
        block, position = divmod(index, 3)
        return f"head.{block}.{position}.{match[2]}" if index < classifier and position < 2 else None

    table: list[tuple[str, str | Rename]] = [
        (r"backbone\.patch_embed\.0\.(.+)", r"backbone.patch_embed.proj.\1"),
        (r"backbone\.patch_embed\.2\.(.+)", r"backbone.patch_embed.norm.\1"),
        (rf"backbone\.{blocks}\.op\.(.+)", r"backbone.layers.\1.blocks.\2.ss2d.\3"),
        (rf"backbone\.{blocks}\.norm\.(.+)", r"backbone.layers.\1.blocks.\2.norm.\3"),
        (r"backbone\.layers\.(\d+)\.downsample\.(.+)", r"backbone.layers.\1.downsample.\2"),
        (r"backbone\.outnorm(\d+)\.(.+)", r"backbone.out_norms.\1.\2"),
        (r"neck\.linear_c(\d+)\.(.+)", neck),
        (r"neck\.linear_fuse\.(.+)", r"neck.fuse.\1"),
        (r"view_trans\.bev_embedding\.(.+)", r"view_transform.bev_embedding.\1"),
        (r"view_trans\.mvt\.layers\.(\d+)\.sampling\.(.+)", r"view_transform.layers.\1.sampling.\2"),
        (rf"{mvt}\.patch_embed\.0\.(.+)", r"view_transform.layers.\1.vssm.patch_embed.proj.\2"),
        (rf"{mvt}\.patch_embed\.2\.(.+)", r"view_transform.layers.\1.vssm.patch_embed.norm.\2"),
        (rf"{mvt}\.layers\.0\.blocks\.(\d+)\.op\.(.+)", r"view_transform.layers.\1.vssm.blocks.\2.ss2d.\3"),
        (rf"{mvt}\.layers\.0\.blocks\.(\d+)\.norm\.(.+)", r"view_transform.layers.\1.vssm.blocks.\2.norm.\3"),
        (r"head\.layer\.(\d+)\.(.+)", head),
    ]
    return [(re.compile(pattern), rename if callable(rename) else (lambda m, r=rename: m.expand(r)))
            for pattern, rename in table]


def our_key(key: str, rules: list[tuple[re.Pattern[str], Rename]]) -> str | None:
    """Our name of one of the authors' state-dict keys, or None if it has none."""
    for pattern, rename in rules:
        match = pattern.fullmatch(key)
        if match:
            return rename(match)
    return None


def _listing(label: str, keys: Sequence[str]) -> str:
    shown = ", ".join(keys[:_LISTED_KEYS])
    more = f" (+{len(keys) - _LISTED_KEYS} more)" if len(keys) > _LISTED_KEYS else ""
    return f"{len(keys)} {label}: {shown}{more}"


def _parameter_names(config: ModelConfig) -> set[str]:
    with torch.device("meta"):
        return {name for name, _ in OneBEV(config).named_parameters()}


def convert_state_dict(theirs: dict[str, torch.Tensor], config: ModelConfig, name: str) -> dict[str, torch.Tensor]:
    """Their state dict under our names, checked one to one against ``config``'s network.

    Raises:
        AuthorsCheckpointError: naming ``name`` (the file) and listing unknown keys, missing keys and
            shape mismatches, in one line.
    """
    with torch.device("meta"):  # shapes only: no memory, no initialisation cost
        target = {key: tensor.shape for key, tensor in OneBEV(config).state_dict().items()}
    rules = _rules(config)
    mapped = {key: our_key(key, rules) for key in theirs}
    unknown = sorted(key for key, ours in mapped.items() if ours not in target)
    covered = {ours for ours in mapped.values() if ours in target}
    missing = sorted(key for key in target if key not in covered)
    mismatched = sorted(f"{key} {tuple(theirs[key].shape)} != {tuple(target[ours])}" for key, ours in mapped.items()
                        if ours in target and theirs[key].shape != target[ours])
    problems = [_listing(label, keys) for label, keys in
                (("unknown keys", unknown), ("missing keys", missing), ("shape mismatches", mismatched)) if keys]
    if problems:
        raise AuthorsCheckpointError(f"{name}: does not fit the model: {'; '.join(problems)}")
    return {mapped[key]: tensor.detach().clone() for key, tensor in theirs.items()}


@dataclass(frozen=True)
class AuthorsCheckpoint:
    """What an authors' file holds: the state dict, plain facts from ``meta``, and what was not used."""

    path: Path
    state_dict: dict[str, torch.Tensor]
    meta: dict[str, Any]
    unused_entries: tuple[str, ...]
    stand_ins: tuple[str, ...]
    sha256: str


def read_authors_checkpoint(path: str | PathLike[str]) -> AuthorsCheckpoint:
    """Read an authors' mmengine checkpoint without running any of its code.

    Raises:
        AuthorsCheckpointError: naming the file: missing, not a torch file, a pickle that names a global
            that could run code (refused before it is imported), or no ``state_dict`` of tensors.
    """
    path = Path(path)
    if not path.is_file():
        raise AuthorsCheckpointError(f"{path}: no such checkpoint file")
    try:
        content, stand_ins = restricted_torch_load(path, INERT_PACKAGES)
    except ForbiddenGlobal as error:
        raise AuthorsCheckpointError(f"{path}: refused, the pickle {error}; nothing of it was run") from None
    except Exception as error:  # noqa: BLE001 - a damaged or foreign file fails with almost any exception type
        reason = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
        raise AuthorsCheckpointError(f"{path}: not a readable torch checkpoint ({reason})") from None
    state = content.get(STATE_ENTRY) if isinstance(content, dict) else None
    if not isinstance(state, dict) or not state or not all(isinstance(v, torch.Tensor) for v in state.values()):
        found = ", ".join(map(str, content)) if isinstance(content, dict) else type(content).__name__
        raise AuthorsCheckpointError(f"{path}: holds no '{STATE_ENTRY}' of tensors (found: {found or 'nothing'})")
    meta = content.get("meta")
    facts = {k: meta[k] for k in _META_FIELDS if isinstance(meta, dict) and isinstance(meta.get(k), (int, str))}
    return AuthorsCheckpoint(path=path, state_dict=state, meta=facts, stand_ins=stand_ins, sha256=file_sha256(path),
                             unused_entries=tuple(str(k) for k in content if k not in (STATE_ENTRY, "meta")))


@dataclass(frozen=True)
class ImportReport:
    """What :func:`write_checkpoint` wrote."""

    tensors: int
    parameters: int
    model_preset: str
    checkpoint: AuthorsCheckpoint


def write_checkpoint(authors: AuthorsCheckpoint, target: str | PathLike[str], *, training_preset: str,
                     dataset: str, classes: Sequence[str]) -> ImportReport:
    """Convert an authors' checkpoint into an onebev checkpoint at ``target`` (onebev-eval / onebev-predict read it).

    Args:
        authors: as read by :func:`read_authors_checkpoint`.
        training_preset: the training preset whose network the weights are for (``nuscenes-360``, ...);
            the checkpoint records it with ``normalization = reference`` and ``len(classes)`` classes.
        dataset: the dataset name recorded (``nuscenes-360`` or ``deepaccident-360``).
        classes: the class names, in the order of the head's output channels.

    Raises:
        AuthorsCheckpointError: see :func:`convert_state_dict`; ``target`` is then not written.
    """
    train_config = resolve(training_preset, {"normalization": NORMALIZATION}).for_classes(len(classes))
    state = convert_state_dict(authors.state_dict, train_config.model, str(authors.path))
    provenance = {"file": str(authors.path), "sha256": authors.sha256, "meta": authors.meta,
                  "unused_entries": list(authors.unused_entries)}
    Checkpoint(model=state, train_config=train_config, classes=classes, dataset=dataset,
               imported_from=provenance).save(target)
    names = _parameter_names(train_config.model)  # one meta-device build, not one per tensor
    parameters = sum(t.numel() for k, t in state.items() if k in names)
    return ImportReport(tensors=len(state), parameters=parameters, model_preset=train_config.model_preset,
                        checkpoint=authors)

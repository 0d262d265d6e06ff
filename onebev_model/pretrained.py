"""Load ImageNet-pretrained VMamba-T weights (``vssmtiny_dp01_ckpt_epoch_292.pth``) into the backbone.

The file is a Swin-style training dict (``model``, ``optimizer``, ..., ``config``) whose ``config`` is a
pickled yacs ``CfgNode``, which torch's weights-only loader refuses. It is read with a restricted
unpickler instead (``onebev_model.safe_torch_load``): tensor rebuilding and plain containers resolve
normally, every other global the file names (``CfgNode`` included) becomes an inert stand-in, so neither
yacs nor code from the file runs. Matching is strict: every backbone tensor must come from the file except the output norms, which
the classifier checkpoint cannot have; the classifier's final norm and head are dropped; anything else
fails, listing the keys.
"""

from __future__ import annotations

import pickle
import re
from dataclasses import dataclass
from os import PathLike

import torch

from onebev_model.model import OneBEV
from onebev_model.safe_torch_load import restricted_torch_load
from stitcher.errors import OneBevError

# Old (VMamba v0 code) and new (current VMamba / OneBEV) names -> ours; first match wins.
_RENAMES: tuple[tuple[re.Pattern[str], str], ...] = tuple(
    (re.compile(pattern), replacement)
    for pattern, replacement in (
        (r"^patch_embed\.0\.", "patch_embed.proj."),
        (r"^patch_embed\.2\.", "patch_embed.norm."),
        (r"^(layers\.\d+\.blocks\.\d+)\.ln_1\.", r"\1.norm."),
        (r"^(layers\.\d+\.blocks\.\d+)\.(?:self_attention|op)\.", r"\1.ss2d."),
        (r"^outnorm(\d+)\.", r"out_norms.\1."),
    )
)
# The ImageNet classifier's final norm and head (old and new names): not part of a dense backbone.
_IGNORED = re.compile(r"^(?:norm|head|classifier)\.")
# Output norms exist only in the dense backbone; they keep their (1, 0) initialisation.
_NOT_IN_CLASSIFIER = re.compile(r"^out_norms\.")
_LISTED_KEYS = 8


class CheckpointError(OneBevError, ValueError):
    """A checkpoint file cannot be read or does not fit the model; the message names the file and keys."""


@dataclass(frozen=True)
class BackboneLoadReport:
    """What :func:`load_pretrained_backbone` did: tensors loaded, left at init, and dropped from the file."""

    loaded: int
    kept_initialised: tuple[str, ...]
    ignored: tuple[str, ...]


def read_checkpoint_state(path: str | PathLike[str]) -> dict[str, torch.Tensor]:
    """The state dict inside ``path``: its ``model`` entry, or the file itself if it is a bare state dict."""
    try:
        content, _ = restricted_torch_load(path, inert_packages=None)
    except OSError as error:
        raise CheckpointError(f"{path}: cannot read checkpoint ({error.strerror or error})") from error
    except (pickle.UnpicklingError, RuntimeError, EOFError, ValueError, TypeError, AttributeError, KeyError) as error:
        reason = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
        raise CheckpointError(f"{path}: not a loadable torch checkpoint ({reason})") from error
    state = content.get("model", content) if isinstance(content, dict) else None
    if not isinstance(state, dict) or not state or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise CheckpointError(f"{path}: holds no state dict (expected a dict of tensors, or one under 'model')")
    return state


def _rename(key: str) -> str:
    for pattern, replacement in _RENAMES:
        renamed, count = pattern.subn(replacement, key)
        if count:
            return renamed
    return key


def _listing(label: str, keys: list[str]) -> str:
    shown = ", ".join(keys[:_LISTED_KEYS])
    more = f" (+{len(keys) - _LISTED_KEYS} more)" if len(keys) > _LISTED_KEYS else ""
    return f"{len(keys)} {label}: {shown}{more}"


def load_pretrained_backbone(model: OneBEV, path: str | PathLike[str]) -> BackboneLoadReport:
    """Copy a VMamba classifier checkpoint into ``model.backbone``; raise :class:`CheckpointError` on any misfit.

    Accepts the v0 key names (``patch_embed.proj/norm``, ``ln_1``, ``self_attention``) and the current
    ones (``patch_embed.0/2``, ``norm``, ``op``). Unexpected keys, missing keys (other than the output
    norms) and shape mismatches all fail, with the offending keys in the message; nothing is changed then.
    """
    source = read_checkpoint_state(path)
    target = model.backbone.state_dict()
    ignored = sorted(k for k in source if _IGNORED.match(k))
    renamed = {_rename(k): k for k in source if not _IGNORED.match(k)}
    if len(renamed) != len(source) - len(ignored):
        twice = sorted(k for k in source if not _IGNORED.match(k) and renamed[_rename(k)] != k)
        raise CheckpointError(f"{path}: {_listing('keys present under both old and new names', twice)}")
    unexpected = sorted(original for ours, original in renamed.items() if ours not in target)
    mismatched = sorted(
        f"{original} {tuple(source[original].shape)} != {tuple(target[ours].shape)}"
        for ours, original in renamed.items()
        if ours in target and source[original].shape != target[ours].shape
    )
    absent = [k for k in target if k not in renamed]
    missing = sorted(k for k in absent if not _NOT_IN_CLASSIFIER.match(k))
    problems = [_listing(label, keys) for label, keys in
                (("unexpected keys", unexpected), ("missing keys", missing), ("shape mismatches", mismatched)) if keys]
    if problems:
        raise CheckpointError(f"{path}: does not fit the VMamba backbone: {'; '.join(problems)}")
    # strict=False only for the output norms checked above; everything else was matched one to one.
    model.backbone.load_state_dict({ours: source[original] for ours, original in renamed.items()}, strict=False)
    return BackboneLoadReport(loaded=len(renamed), kept_initialised=tuple(sorted(absent)), ignored=tuple(ignored))

"""Training configuration: one dataclass, three presets, overrides parsed from command-line text.

The paper presets reproduce the authors' released schedules (spec/model.md section 1.7): AdamW,
linear warm-up from 0.1x then cosine to 0, per optimiser step, 50 epochs, batch 2 per GPU, input
180x3200. ``tiny`` is sized for the CPU demo and the tests.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from dataclasses import dataclass, field

from stitcher.errors import OneBevError

AMP_MODES = ("bf16", "fp16", "off")


def _help(text: str) -> dict[str, str]:
    return {"help": text}


@dataclass(frozen=True)
class TrainConfig:
    """Every choice of a training run; written to ``RUN/config.json`` and into each checkpoint."""

    model: str = field(metadata=_help("model preset passed to build_model"))
    input_size: tuple[int, int] = field(metadata=_help("network input H x W in pixels, e.g. 180x3200"))
    epochs: int = field(metadata=_help("training epochs"))
    lr: float = field(metadata=_help("peak AdamW learning rate"))
    warmup_epochs: float = field(metadata=_help("linear warm-up length in epochs"))
    cosine_epochs: float = field(metadata=_help("cosine decay length in epochs, after the warm-up"))
    batch_size: int = field(default=2, metadata=_help("training frames per process and micro-step"))
    eval_batch_size: int = field(default=1, metadata=_help("frames per evaluation forward"))
    accum_steps: int = field(default=1, metadata=_help("micro-steps accumulated per optimiser step"))
    warmup_factor: float = field(default=0.1, metadata=_help("learning-rate factor at step 0"))
    betas: tuple[float, float] = field(default=(0.9, 0.999), metadata=_help("AdamW betas, e.g. 0.9,0.999"))
    weight_decay: float = field(default=0.01, metadata=_help("AdamW weight decay, on all parameters"))
    grad_clip: float = field(default=35.0, metadata=_help("max L2 norm of the gradient (0 = off)"))
    amp: str = field(default="bf16", metadata=_help("CUDA mixed precision: bf16, fp16 (with a scaler) or off"))
    num_workers: int = field(default=4, metadata=_help("DataLoader worker processes per process"))
    seed: int = field(default=0, metadata=_help("seed of weights, data order and augmentations"))
    shift_augment: bool = field(
        default=False, metadata=_help("random circular panorama shift by k x 90 deg, BEV rotated to match")
    )
    mirror_augment: bool = field(default=False, metadata=_help("random panorama mirror, BEV flipped to match"))
    train_split: str = field(default="train", metadata=_help("split trained on"))
    val_split: str = field(default="val", metadata=_help("split evaluated after each epoch"))
    eval_every: int = field(default=1, metadata=_help("evaluate and keep best.pt every N epochs (0 = never)"))
    normalization: str | None = field(
        default=None, metadata=_help("model input normalisation, imagenet or reference (default: the model preset's)")
    )
    drop_path_rate: float | None = field(
        default=None, metadata=_help("backbone stochastic depth rate (default: the model preset's)")
    )

    def model_overrides(self) -> dict[str, typing.Any]:
        """Model config fields this training config sets (``build_model(cfg.model, **overrides)``)."""
        chosen = {"input_size": self.input_size, "normalization": self.normalization,
                  "drop_path_rate": self.drop_path_rate}
        return {name: value for name, value in chosen.items() if value is not None}

    def __post_init__(self) -> None:
        problems = []
        if self.epochs < 1 or self.batch_size < 1 or self.eval_batch_size < 1 or self.accum_steps < 1:
            problems.append("epochs, batch-size, eval-batch-size and accum-steps must be >= 1")
        if min(self.input_size) < 1:
            problems.append(f"input-size {self.input_size} must be positive")
        if self.shift_augment and self.input_size[1] % 4:
            problems.append(f"shift-augment needs an input width divisible by 4, got {self.input_size[1]}")
        if self.lr <= 0 or self.warmup_epochs < 0 or self.cosine_epochs < 0 or not 0 < self.warmup_factor <= 1:
            problems.append("lr > 0, warmup-epochs >= 0, cosine-epochs >= 0 and 0 < warmup-factor <= 1 required")
        if self.amp not in AMP_MODES:
            problems.append(f"amp must be one of {', '.join(AMP_MODES)}, got {self.amp!r}")
        if self.num_workers < 0 or self.eval_every < 0 or self.grad_clip < 0:
            problems.append("num-workers, eval-every and grad-clip must be >= 0")
        if problems:
            raise OneBevError("invalid training config: " + "; ".join(problems))

    def to_dict(self) -> dict[str, typing.Any]:
        """JSON-able view (tuples become lists)."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, values: dict[str, typing.Any]) -> TrainConfig:
        """Inverse of :meth:`to_dict` (as read back from a checkpoint or config.json)."""
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in values.items()})


PRESETS: dict[str, TrainConfig] = {
    # spec/model.md 1.7: warm-up over epochs [0, 22), cosine over [22, 50).
    "nuscenes-360": TrainConfig(
        model="onebev-nuscenes", input_size=(180, 3200), epochs=50, lr=5e-4, warmup_epochs=22, cosine_epochs=28,
    ),
    "deepaccident-360": TrainConfig(
        model="onebev-deepaccident", input_size=(180, 3200), epochs=50, lr=8e-4, warmup_epochs=2, cosine_epochs=48,
    ),
    # Sized so that the demo's synthetic nuScenes-360 set (onebev-synth --frames-per-scene 24, v1.0-mini
    # splits, 192 + 48 frames) is learnt in a few minutes on 2 CPU cores. Mirroring doubles the few
    # layouts; measured on that set it beats no augmentation and also shifting by 90 degrees.
    "tiny": TrainConfig(
        model="onebev-tiny", input_size=(64, 1024), epochs=12, lr=5e-3, warmup_epochs=0.25, cosine_epochs=11.75,
        batch_size=2, eval_batch_size=4, num_workers=1, amp="off", train_split="mini_train", val_split="mini_val",
        eval_every=3, drop_path_rate=0.0, mirror_augment=True,
    ),
}


def field_help() -> dict[str, str]:
    """Help text of every field, for the command-line flags."""
    return {f.name: f.metadata["help"] for f in dataclasses.fields(TrainConfig)}


def parse_value(name: str, text: str) -> typing.Any:
    """Parse one field's command-line text (``180x3200``, ``0.9,0.999``, ``true``) to its type."""
    hints = typing.get_type_hints(TrainConfig)
    if name not in hints:
        raise OneBevError(f"unknown training config field {name!r}")
    kind = hints[name]
    optional = [arg for arg in typing.get_args(kind) if arg is not type(None)]
    if typing.get_origin(kind) is types.UnionType and len(optional) == 1:
        kind = optional[0]  # "X | None": the flag gives an X
    try:
        if kind == tuple[int, int]:
            height, width = text.lower().split("x")
            return int(height), int(width)
        if kind == tuple[float, float]:
            first, second = text.split(",")
            return float(first), float(second)
        if kind is bool:
            if text.lower() not in ("true", "false", "1", "0", "yes", "no"):
                raise ValueError(text)
            return text.lower() in ("true", "1", "yes")
        return kind(text)
    except ValueError:
        raise OneBevError(f"--{name.replace('_', '-')}: cannot read {text!r} as {kind}") from None


def apply_overrides(cfg: TrainConfig, overrides: dict[str, str] | None) -> TrainConfig:
    """``cfg`` with some fields replaced by parsed command-line text (field name -> text)."""
    parsed = {name: parse_value(name, text) for name, text in (overrides or {}).items()}
    return dataclasses.replace(cfg, **parsed)


def resolve(preset: str, overrides: dict[str, str] | None = None) -> TrainConfig:
    """The named preset with ``overrides`` applied."""
    if preset not in PRESETS:
        raise OneBevError(f"--config: unknown preset {preset!r}; choose one of {', '.join(PRESETS)}")
    return apply_overrides(PRESETS[preset], overrides)

"""Training configuration: one dataclass that holds the model's, three presets, overrides from command-line text.

A :class:`TrainConfig` is the whole resolved choice of a run: the training schedule and the complete
:class:`~onebev_model.model_config.ModelConfig` of the network (input size, normalisation, stochastic depth
and classes included), so that one object is written to ``RUN/config.json`` and into every checkpoint, and
eval, predict and resume read it back from there. Command-line overrides are applied by one function,
:func:`apply_overrides`, to the training fields and to the few model fields that have a flag.

The paper presets reproduce the authors' released schedules (spec/model.md section 1.7): AdamW,
linear warm-up from 0.1x then cosine to 0, per optimiser step, 50 epochs, input 180x3200, and their
batch: 4 GPUs x 2 = a global batch of 8 frames per optimiser step. A preset states the global batch
and the per-process batch; the gradient accumulation follows from the number of processes
(:meth:`TrainConfig.accumulation`: 4 micro-steps on one GPU, 1 on four) unless ``accum_steps`` is
set. They also start from the ImageNet VMamba-T backbone, as the paper's runs did, so a run needs
that checkpoint or an explicit choice of a random backbone (``pretrained_backbone``). ``tiny`` is
sized for the CPU demo and the tests.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from dataclasses import dataclass, field

from onebev_model.model_config import ModelConfig, preset_config
from stitcher.errors import OneBevError

AMP_MODES = ("bf16", "fp16", "off")

MODEL_OPTIONS: dict[str, str] = {
    "input_size": "network input H x W in pixels, e.g. 180x3200",
    "normalization": "model input normalisation, imagenet or reference",
    "drop_path_rate": "backbone stochastic depth rate",
    "reference_points": "where the view transformation's reference points start: learned or pillars",
}
"""The :class:`ModelConfig` fields that have a command-line flag (``--input-size``, ...), with its help."""

_RENAMED_FLAGS = {"model_preset": "model"}
"""TrainConfig field -> flag name where they differ (``--model`` is the 0.1 flag)."""


def _help(text: str) -> dict[str, str]:
    return {"help": text}


@dataclass(frozen=True)
class TrainConfig:
    """Every choice of a training run, the network's included; written to ``RUN/config.json`` and each checkpoint."""

    model_preset: str = field(metadata=_help("model preset the network starts from (flag --model)"))
    model: ModelConfig = field()
    """The network; its :data:`MODEL_OPTIONS` fields have flags, ``num_classes`` follows the data set."""
    epochs: int = field(metadata=_help("training epochs"))
    lr: float = field(metadata=_help("peak AdamW learning rate"))
    warmup_epochs: float = field(metadata=_help("linear warm-up length in epochs"))
    cosine_epochs: float = field(metadata=_help("cosine decay length in epochs, after the warm-up"))
    batch_size: int = field(default=2, metadata=_help("training frames per process and micro-step"))
    global_batch: int | None = field(
        default=None, metadata=_help("frames per optimiser step over all processes; sets the accumulation")
    )
    eval_batch_size: int = field(default=1, metadata=_help("frames per evaluation forward"))
    accum_steps: int | None = field(
        default=None, metadata=_help("micro-steps per optimiser step (default: global-batch / (batch-size x GPUs))")
    )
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
    eval_every: int = field(default=1, metadata=_help("score the val split every N epochs (0 = never)"))
    keep_best: bool = field(
        default=True, metadata=_help("keep RUN/best.pt by val mIoU (false: val is only scored, a held-out curve)")
    )
    pretrained_backbone: bool = False
    """The run starts from ImageNet VMamba-T weights: training then needs ``--pretrained FILE``
    (``--from-scratch`` sets this False, and the record says so)."""

    def __post_init__(self) -> None:
        problems = []
        optional = [count for count in (self.accum_steps, self.global_batch) if count is not None]
        if min(self.epochs, self.batch_size, self.eval_batch_size, *optional) < 1:
            problems.append("epochs, batch-size, global-batch, eval-batch-size and accum-steps must be >= 1")
        if not isinstance(self.model, ModelConfig):
            problems.append(f"model must be a ModelConfig, got {type(self.model).__name__}")
        elif self.shift_augment and self.model.input_size[1] % 4:
            problems.append(f"shift-augment needs an input width divisible by 4, got {self.model.input_size[1]}")
        if self.lr <= 0 or self.warmup_epochs < 0 or self.cosine_epochs < 0 or not 0 < self.warmup_factor <= 1:
            problems.append("lr > 0, warmup-epochs >= 0, cosine-epochs >= 0 and 0 < warmup-factor <= 1 required")
        if self.amp not in AMP_MODES:
            problems.append(f"amp must be one of {', '.join(AMP_MODES)}, got {self.amp!r}")
        if self.num_workers < 0 or self.eval_every < 0 or self.grad_clip < 0:
            problems.append("num-workers, eval-every and grad-clip must be >= 0")
        if problems:
            raise OneBevError("invalid training config: " + "; ".join(problems))

    def to_dict(self) -> dict[str, typing.Any]:
        """JSON-able view (tuples become lists once through JSON); ``model`` is the model config's dict."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, values: dict[str, typing.Any], legacy_model: dict[str, typing.Any] | None = None) -> TrainConfig:
        """Inverse of :meth:`to_dict` (as read back from a checkpoint or config.json).

        A version 0.1 record (``model`` a preset name, the model's ``input_size``, ``normalization`` and
        ``drop_path_rate`` beside the training fields) is read too; its network is ``legacy_model``, the
        model config stored next to it, or else rebuilt from the preset as 0.1 training did.
        """
        values = dict(values)
        if isinstance(values.get("model"), str):
            values = _upgrade_v01(values, legacy_model)
        model = ModelConfig(**values.pop("model"))
        return cls(model=model, **{k: tuple(v) if isinstance(v, list) else v for k, v in values.items()})

    def accumulation(self, world_size: int) -> int:
        """Micro-steps per optimiser step with ``world_size`` processes: ``accum_steps`` when set, else
        ``global_batch / (batch_size x world_size)`` (1 without a global batch)."""
        if self.accum_steps is not None:
            return self.accum_steps
        if self.global_batch is None:
            return 1
        per_micro_step = self.batch_size * world_size
        if self.global_batch % per_micro_step:
            raise OneBevError(f"--global-batch {self.global_batch} is not a multiple of --batch-size {self.batch_size} "
                              f"x {world_size} process(es); change one of them or set --accum-steps")
        return self.global_batch // per_micro_step

    def for_classes(self, num_classes: int) -> TrainConfig:
        """This run with a network predicting ``num_classes`` classes (the data set decides them)."""
        return dataclasses.replace(self, model=dataclasses.replace(self.model, num_classes=num_classes))

    def for_grid(self, range_m: typing.Sequence[float]) -> TrainConfig:
        """This run with the pillar geometry on the data set's BEV grid (``[xmin, xmax, ymin, ymax]`` metres,
        centred on the ego and square, as both benchmarks' are); learned reference points need no grid."""
        xmin, xmax, ymin, ymax = (float(v) for v in range_m)
        if self.model.reference_points != "pillars":
            return self
        if not xmax == -xmin == ymax == -ymin > 0:
            raise OneBevError(f"reference-points pillars needs a square BEV grid centred on the ego, the data's "
                              f"range is {list(range_m)} m")
        return dataclasses.replace(self, model=dataclasses.replace(self.model, bev_range_m=xmax))


def _upgrade_v01(values: dict[str, typing.Any], model: dict[str, typing.Any] | None) -> dict[str, typing.Any]:
    """A version 0.1 training record in the current layout (see :meth:`TrainConfig.from_dict`)."""
    chosen = {name: values.pop(name, None) for name in MODEL_OPTIONS}  # 0.1 had the first three
    name = values.pop("model")
    if model is None:
        model = dataclasses.asdict(preset_config(name, **{k: v for k, v in chosen.items() if v is not None}))
    return {**values, "model_preset": name, "model": model}


def _preset(model_preset: str, model: dict[str, typing.Any] | None = None, **training: typing.Any) -> TrainConfig:
    """A training preset on the model preset ``model_preset`` with some of its fields replaced."""
    return TrainConfig(model_preset=model_preset, model=preset_config(model_preset, **(model or {})), **training)


_PAPER = {"epochs": 50, "batch_size": 2, "global_batch": 8, "pretrained_backbone": True}
"""What both paper presets share: 4 GPUs x 2 frames per optimiser step, from the ImageNet backbone."""

PRESETS: dict[str, TrainConfig] = {
    # spec/model.md 1.7: warm-up over epochs [0, 22), cosine over [22, 50); input 180x3200 (the model presets').
    "nuscenes-360": _preset("onebev-nuscenes", lr=5e-4, warmup_epochs=22, cosine_epochs=28, **_PAPER),
    "deepaccident-360": _preset("onebev-deepaccident", lr=8e-4, warmup_epochs=2, cosine_epochs=48, **_PAPER),
    # Sized so that the demo's synthetic nuScenes-360 set (onebev-synth --frames-per-scene 24, v1.0-mini
    # splits, 192 + 48 frames) is learnt in a few minutes on 2 CPU cores. Mirroring doubles the few
    # layouts; measured on that set it beats no augmentation and also shifting by 90 degrees.
    "tiny": _preset(
        "onebev-tiny", {"drop_path_rate": 0.0}, epochs=12, lr=5e-3, warmup_epochs=0.25, cosine_epochs=11.75,
        batch_size=2, eval_batch_size=4, num_workers=1, amp="off", train_split="mini_train", val_split="mini_val",
        eval_every=3, mirror_augment=True,
    ),
}


def _flag_fields() -> dict[str, dataclasses.Field]:
    """Flag name (underscores for dashes) -> the TrainConfig field it sets, for every field with help text."""
    return {_RENAMED_FLAGS.get(f.name, f.name): f for f in dataclasses.fields(TrainConfig) if "help" in f.metadata}


def field_help() -> dict[str, str]:
    """Help text of every override: the training fields, ``model`` (the model preset) and :data:`MODEL_OPTIONS`."""
    helps = {flag: f.metadata["help"] for flag, f in _flag_fields().items()}
    return {**helps, **{name: f"{text} (default: the model preset's)" for name, text in MODEL_OPTIONS.items()}}


def parse_value(name: str, text: str) -> typing.Any:
    """Parse one override's command-line text (``180x3200``, ``0.9,0.999``, ``true``) to its field's type."""
    if name in MODEL_OPTIONS:
        kind = typing.get_type_hints(ModelConfig)[name]
    elif name in _flag_fields():
        kind = typing.get_type_hints(TrainConfig)[_flag_fields()[name].name]
    else:
        raise OneBevError(f"unknown training config field {name!r}")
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
    """``cfg`` with some choices replaced by parsed command-line text (flag name -> text): training fields,
    the model preset (``model``: the network restarts from that preset, keeping this run's values of the
    :data:`MODEL_OPTIONS` fields) and the :data:`MODEL_OPTIONS` fields of the network."""
    parsed = {name: parse_value(name, text) for name, text in (overrides or {}).items()}
    model_fields = {name: parsed.pop(name) for name in MODEL_OPTIONS if name in parsed}
    training = {_flag_fields()[name].name: value for name, value in parsed.items()}
    preset = training.pop("model_preset", cfg.model_preset)
    try:
        model = cfg.model
        if preset != cfg.model_preset:
            model = preset_config(preset, **{name: getattr(cfg.model, name) for name in MODEL_OPTIONS})
        model = dataclasses.replace(model, **model_fields)
    except ValueError as error:  # the model config's own checks, or an unknown model preset
        raise OneBevError(f"invalid training config: {error}") from None
    return dataclasses.replace(cfg, model_preset=preset, model=model, **training)


def resolve(preset: str, overrides: dict[str, str] | None = None) -> TrainConfig:
    """The named preset with ``overrides`` applied."""
    if preset not in PRESETS:
        raise OneBevError(f"--config: unknown preset {preset!r}; choose one of {', '.join(PRESETS)}")
    return apply_overrides(PRESETS[preset], overrides)

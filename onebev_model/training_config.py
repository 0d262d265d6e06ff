"""Training configuration: one dataclass that holds the model's, three presets, overrides from command-line text.

A :class:`TrainConfig` is the whole resolved choice of a run: the training schedule and the complete
:class:`~onebev_model.model_config.ModelConfig` of the network (input size, normalisation, stochastic depth
and classes included), so that one object is written to ``RUN/config.json`` and into every checkpoint, and
eval, predict and resume read it back from there. Overrides (field name -> command-line text) are parsed and
applied by one function, :func:`apply_overrides`, to the training fields and to the few model fields in
:data:`MODEL_OPTIONS`; :func:`resolve` looks a preset up and applies them. Every refused value is a
:class:`~stitcher.errors.ConfigError` naming its field.

The paper presets reproduce the authors' released schedules (their mmengine configs): AdamW,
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
from collections.abc import Mapping
from dataclasses import dataclass, field

from onebev_model.model_config import ModelConfig, preset_config, require
from stitcher.errors import ConfigError

AMP_MODES = ("bf16", "fp16", "off")

MODEL_OPTIONS: dict[str, str] = {
    "input_size": "network input H x W in pixels, e.g. 180x3200",
    "normalization": "model input normalisation, imagenet or reference",
    "drop_path_rate": "backbone stochastic depth rate",
    "reference_points": "where the view transformation's reference points start: learned or pillars",
}
"""The :class:`ModelConfig` fields an override can set (each has a command-line flag), with their help."""

_AT_LEAST: dict[str, int] = {"epochs": 1, "batch_size": 1, "global_batch": 1, "eval_batch_size": 1, "accum_steps": 1,
                             "warmup_epochs": 0, "cosine_epochs": 0, "grad_clip": 0, "num_workers": 0, "eval_every": 0}
"""The smallest value each numeric :class:`TrainConfig` field accepts."""
_UNSET_ALLOWED = ("global_batch", "accum_steps")
"""The fields of :data:`_AT_LEAST` that may also be None (unset)."""


def _help(text: str) -> dict[str, str]:
    return {"help": text}


@dataclass(frozen=True)
class TrainConfig:
    """Every choice of a training run, the network's included; written to ``RUN/config.json`` and each checkpoint."""

    model_preset: str = field(metadata=_help("model preset the network starts from"))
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
    """The run starts from ImageNet VMamba-T weights, so training needs that file; False: a random backbone.
    An override like the others, without a flag of its own (the CLI's ``--pretrained FILE`` sets it true,
    ``--from-scratch`` false)."""

    def __post_init__(self) -> None:
        """Refuse the first field whose value cannot run (a :class:`ConfigError` naming it)."""
        if not isinstance(self.model, ModelConfig):
            raise ConfigError("model", type(self.model).__name__, "must be a ModelConfig")
        for name, least in _AT_LEAST.items():
            value = getattr(self, name)
            require(self, name, (value is None and name in _UNSET_ALLOWED) or value >= least, f"must be >= {least}")
        require(self, "lr", self.lr > 0, "must be > 0")
        require(self, "warmup_factor", 0 < self.warmup_factor <= 1, "must lie in (0, 1]")
        require(self, "amp", self.amp in AMP_MODES, f"must be one of {', '.join(AMP_MODES)}")
        require(self, "shift_augment", not self.shift_augment or self.model.input_size[1] % 4 == 0,
                f"needs an input width divisible by 4, got {self.model.input_size[1]}")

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
            raise ConfigError("global_batch", self.global_batch, f"not a multiple of batch_size {self.batch_size} x "
                              f"{world_size} process(es); change one of them or set accum_steps")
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
            raise ConfigError("reference_points", self.model.reference_points,
                              f"needs a square BEV grid centred on the ego, the data's range is {list(range_m)} m")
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
    # The authors' configs: warm-up over epochs [0, 22), cosine over [22, 50); input 180x3200 (the model presets').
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


def field_help() -> dict[str, str]:
    """Help text of every override with a flag of its own name: the training fields that have help text
    (``model_preset`` included; the CLI sets ``pretrained_backbone`` by two flags of its own) and
    :data:`MODEL_OPTIONS`."""
    helps = {f.name: f.metadata["help"] for f in dataclasses.fields(TrainConfig) if "help" in f.metadata}
    return {**helps, **{name: f"{text} (default: the model preset's)" for name, text in MODEL_OPTIONS.items()}}


def parse_value(name: str, text: str) -> typing.Any:
    """Parse the command-line text (``180x3200``, ``0.9,0.999``, ``true``) of an override of the field ``name``
    (a :class:`TrainConfig` field but ``model``, or one of :data:`MODEL_OPTIONS`) to the field's type."""
    hints = typing.get_type_hints(ModelConfig if name in MODEL_OPTIONS else TrainConfig)
    if name == "model" or name not in hints:
        raise ConfigError(name, text, "not a training field or one of the model options")
    kind = hints[name]
    optional = [arg for arg in typing.get_args(kind) if arg is not type(None)]
    if typing.get_origin(kind) is types.UnionType and len(optional) == 1:
        kind = optional[0]  # "X | None": the text gives an X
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
        raise ConfigError(name, text, f"cannot read as {kind.__name__ if isinstance(kind, type) else kind}") from None


def apply_overrides(cfg: TrainConfig, overrides: Mapping[str, str] | None) -> TrainConfig:
    """``cfg`` with some fields replaced by parsed command-line text (field name -> text): training fields,
    the model preset (``model_preset``: the network restarts from that preset, keeping this run's values of the
    :data:`MODEL_OPTIONS` fields) and the :data:`MODEL_OPTIONS` fields of the network.

    Each value is parsed once and checked once, by the config its field belongs to; the first refused one
    raises a :class:`ConfigError` naming its field, with the text as given.
    """
    texts = dict(overrides or {})
    try:
        return _replaced(cfg, {name: parse_value(name, text) for name, text in texts.items()})
    except ConfigError as error:
        if error.field in texts:
            raise ConfigError(error.field, texts[error.field], error.reason) from None
        raise


def _replaced(cfg: TrainConfig, values: dict[str, typing.Any]) -> TrainConfig:
    """``cfg`` with the parsed override ``values``, the network built once (see :func:`apply_overrides`)."""
    model_fields = {name: values.pop(name) for name in MODEL_OPTIONS if name in values}
    preset = values.get("model_preset", cfg.model_preset)
    if preset == cfg.model_preset:
        model = dataclasses.replace(cfg.model, **model_fields)
    else:
        kept = {name: getattr(cfg.model, name) for name in MODEL_OPTIONS}
        model = preset_config(preset, **{**kept, **model_fields})
    return dataclasses.replace(cfg, model=model, **values)


def resolve(preset: str, overrides: Mapping[str, str] | None = None) -> TrainConfig:
    """The training preset named ``preset`` (a :class:`ConfigError` on ``preset`` if there is none) with
    ``overrides`` applied by :func:`apply_overrides`."""
    if preset not in PRESETS:
        raise ConfigError("preset", preset, f"unknown preset; choose one of {', '.join(PRESETS)}")
    return apply_overrides(PRESETS[preset], overrides)

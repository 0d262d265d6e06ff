"""Model configuration: one typed dataclass and the named presets built from it.

Every architectural choice of OneBEV is a field here, so that ``dataclasses.asdict(config)`` (JSON-safe) is
all a checkpoint needs to rebuild the same network. Defaults are the authors' nuScenes-360 configuration
(VMamba-T backbone, 4 Mamba View Transformation layers, 200x200 BEV grid), as the authors' released configs build them.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

from stitcher.errors import ConfigError

NORMALIZATIONS = ("imagenet", "reference")
REFERENCE_POINTS = ("learned", "pillars")


def require(config: object, field: str, ok: bool, reason: str) -> None:
    """Refuse ``config``'s value of ``field`` unless ``ok``: a :class:`ConfigError` naming the field and value."""
    if not ok:
        raise ConfigError(field, getattr(config, field), reason)


def _pair(value: int | tuple[int, int] | list[int], field: str) -> tuple[int, int]:
    """Accept ``n`` or ``(h, w)`` (a JSON list too) and return ``(h, w)``; reject anything else by name."""
    pair = (value, value) if isinstance(value, int) else tuple(value)
    if len(pair) != 2 or not all(isinstance(v, int) and v > 0 for v in pair):
        raise ConfigError(field, value, "must be a positive int or a pair of them")
    return pair  # type: ignore[return-value]


@dataclass(frozen=True)
class ModelConfig:
    """Settings of one OneBEV network (images in, BEV logits out).

    Sizes are in pixels (image), cells (BEV grid) or channels; the BEV grid is row-major, rows first. A value
    that cannot describe a network raises :class:`~stitcher.errors.ConfigError` naming its field.
    """

    num_classes: int = 6
    """Map classes predicted per BEV cell (multi-label, one sigmoid each): 6 nuScenes-360, 17 DeepAccident-360."""
    input_size: tuple[int, int] = (180, 3200)
    """(H, W) of the panorama the data pipeline feeds in; the network itself accepts any size."""
    normalization: str = "imagenet"
    """``imagenet``: (x/255 - mean)/std, what the pretrained backbone expects. ``reference``: (x - mean)/std on
    0..255 pixels with mean/std in 0..1 units, the authors' scale quirk (spec 5.1), for exact reproduction."""
    pixel_mean: tuple[float, float, float] = (0.485, 0.456, 0.406)
    """Per-channel RGB mean in 0..1 units."""
    pixel_std: tuple[float, float, float] = (0.229, 0.224, 0.225)
    """Per-channel RGB standard deviation in 0..1 units."""

    patch_size: int = 4
    """Stride and kernel of the backbone's patch embedding convolution (pixels)."""
    backbone_dim: int = 96
    """Channels of backbone stage 0; stage i has ``backbone_dim * 2**i``."""
    depths: tuple[int, ...] = (2, 2, 9, 2)
    """VSS blocks per backbone stage; every stage but the last ends in a 2x patch merging."""
    d_state: int = 16
    """State size N of every selective scan."""
    dt_rank: int | None = None
    """Rank of the low-rank time-step projection; ``None`` = ceil(dim / 16) per block (VMamba's "auto")."""
    ssm_ratio: float = 2.0
    """Backbone SS2D inner width = ``ssm_ratio * dim``."""
    d_conv: int = 3
    """Kernel of the depthwise convolution in front of every SS2D scan."""
    drop_path_rate: float = 0.1
    """Backbone stochastic depth, linearly increasing from 0 over all blocks (VMamba's default; spec 5.5)."""

    embed_dims: int = 128
    """Channels of the neck output, the BEV queries and the view transformation."""
    neck_hidden: int = 256
    """Channels each backbone level is projected to before the neck's fusing 1x1 convolution."""
    neck_levels: tuple[int, ...] = (1, 2, 3)
    """Backbone stages the neck fuses; the output has the resolution of the first one."""

    bev_size: tuple[int, int] = (200, 200)
    """(rows, cols) of the BEV query grid the view transformation produces."""
    output_size: tuple[int, int] | None = None
    """(rows, cols) of the returned logits; ``None`` = ``bev_size``, otherwise bilinear upsampling."""
    sampling_locations: int = 5
    """P: reference points per BEV query, each with P offsets, so P*P image samples per query."""
    reference_points: str = "learned"
    """Where the MVT's reference points start: ``learned`` from the position encoding alone (the authors'),
    ``pillars`` at each cell's vertical pillar projected into the panorama, then corrected by learning
    (:mod:`onebev_model.pillar_anchors`)."""
    bev_range_m: float = 50.0
    """Half the BEV grid's side in metres (the ``pillars`` geometry): 50 nuScenes-360, 48 DeepAccident-360;
    training sets it from the data's manifest."""
    camera_height_m: float = 1.55
    """Height of the panorama's centre above the ground in metres (the ``pillars`` geometry)."""
    mvt_layers: int = 4
    """Number of Mamba View Transformation layers (sampling + VSSM each)."""
    mvt_depth: int = 2
    """VSS blocks in each MVT layer's VSSM."""
    mvt_ssm_ratio: float = 1.0
    """MVT SS2D inner width = ``mvt_ssm_ratio * embed_dims``."""
    mvt_drop_path_rate: float = 0.2
    """Stochastic depth inside each MVT VSSM, linear from 0 over its blocks."""

    head_channels: tuple[int, ...] = (128, 64, 48, 48)
    """Output channels of the head's conv-BN-ReLU layers (first 7x7, then 3x3) before the 1x1 classifier."""

    def __post_init__(self) -> None:
        set_ = object.__setattr__  # frozen: normalise JSON lists to tuples once, here
        set_(self, "input_size", _pair(self.input_size, "input_size"))
        set_(self, "bev_size", _pair(self.bev_size, "bev_size"))
        if self.output_size is not None:
            set_(self, "output_size", _pair(self.output_size, "output_size"))
        for name in ("pixel_mean", "pixel_std", "depths", "neck_levels", "head_channels"):
            set_(self, name, tuple(getattr(self, name)))
        self._validate()

    def _validate(self) -> None:
        """Refuse the first field whose value cannot describe a network (a :class:`ConfigError` naming it)."""
        require(self, "normalization", self.normalization in NORMALIZATIONS,
                f"must be one of {', '.join(NORMALIZATIONS)}")
        for name in ("pixel_mean", "pixel_std"):
            require(self, name, len(getattr(self, name)) == 3, "needs 3 values, one per RGB channel")
        require(self, "pixel_std", min(self.pixel_std) > 0, "every value must be positive")
        positive = ("num_classes", "patch_size", "backbone_dim", "d_state", "ssm_ratio", "d_conv", "embed_dims",
                    "neck_hidden", "sampling_locations", "bev_range_m", "camera_height_m", "mvt_layers", "mvt_depth",
                    "mvt_ssm_ratio")
        for name in positive:
            require(self, name, getattr(self, name) > 0, "must be positive")
        require(self, "dt_rank", self.dt_rank is None or self.dt_rank > 0, "must be positive or None")
        for name in ("drop_path_rate", "mvt_drop_path_rate"):
            require(self, name, 0 <= getattr(self, name) < 1, "must lie in [0, 1)")
        for name in ("depths", "head_channels"):
            require(self, name, bool(getattr(self, name)) and min(getattr(self, name)) > 0, "must be positive ints")
        stages = range(len(self.depths))
        require(self, "neck_levels", bool(self.neck_levels) and all(i in stages for i in self.neck_levels),
                f"must index the {len(self.depths)} backbone stages")
        # The sine encoding splits channels into (y, x) halves of interleaved (sin, cos) pairs.
        require(self, "embed_dims", self.embed_dims % 4 == 0, "must be a multiple of 4")
        require(self, "reference_points", self.reference_points in REFERENCE_POINTS,
                f"must be one of {', '.join(REFERENCE_POINTS)}")

    @property
    def stage_dims(self) -> tuple[int, ...]:
        """Channels of each backbone stage (doubling per stage)."""
        return tuple(self.backbone_dim * 2**i for i in range(len(self.depths)))

    @property
    def logits_size(self) -> tuple[int, int]:
        """(rows, cols) of the logits ``model(images)`` returns."""
        return self.output_size or self.bev_size

    def rank_for(self, dim: int) -> int:
        """Low-rank time-step projection size of an SS2D block of width ``dim``."""
        return self.dt_rank or math.ceil(dim / 16)


_PRESETS: dict[str, dict[str, Any]] = {
    "onebev-nuscenes": {},
    "onebev-deepaccident": {"num_classes": 17},
    # Narrow and shallow, with a 50x50 grid upsampled to the dataset's 200x200 labels: trains on 2 CPU cores.
    "onebev-tiny": {
        "input_size": (64, 1024),
        "backbone_dim": 16,
        "depths": (1, 1, 2, 1),
        "d_state": 8,
        "ssm_ratio": 1.0,
        "embed_dims": 32,
        "neck_hidden": 48,
        "bev_size": (50, 50),
        "output_size": (200, 200),
        "mvt_layers": 1,
        "mvt_depth": 1,
        "head_channels": (32, 32),
        # A small network on little data cannot discover the view geometry alone (issue 25's reference runs
        # learnt the average layout): its reference points start on the cells' pillars.
        "reference_points": "pillars",
    },
}


def list_presets() -> tuple[str, ...]:
    """Names accepted by :func:`preset_config` and ``build_model``."""
    return tuple(_PRESETS)


def preset_config(name: str, **overrides: Any) -> ModelConfig:
    """The preset ``name`` with some fields replaced; an unknown preset (a :class:`ConfigError` on
    ``model_preset``) or field (a ``TypeError``, as for any unknown keyword) raises naming it."""
    if name not in _PRESETS:
        raise ConfigError("model_preset", name, f"unknown model preset; choose one of {', '.join(_PRESETS)}")
    fields = {f.name for f in dataclasses.fields(ModelConfig)}
    unknown = sorted(set(overrides) - fields)
    if unknown:
        raise TypeError(f"unknown model config field(s) {', '.join(unknown)} for preset {name!r}")
    return ModelConfig(**{**_PRESETS[name], **overrides})

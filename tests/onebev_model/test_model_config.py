"""Presets, config round trip, parameter counts (spec section 3) and end-to-end shapes at the training size."""

from __future__ import annotations

import dataclasses
import json
from unittest import mock

import pytest
import torch

import onebev_model.ss2d
from onebev_model import ModelConfig, OneBEV, build_model, list_presets
from onebev_model.summary import count_parameters, format_table, parameter_table
from stitcher.errors import ConfigError

# Spec section 3, counted on the authors' architecture.
NUSCENES_SPLIT = {"backbone": 22_125_792, "neck": 443_264, "view_transform": 7_534_832, "head": 925_798}
NUSCENES_TOTAL = 31_029_686
DEEPACCIDENT_TOTAL = 31_030_225


def _on_meta(name: str, **overrides) -> OneBEV:
    with torch.device("meta"):  # shapes only: no memory, no init cost
        return build_model(name, **overrides)


def _shape_only_scan(u: torch.Tensor, *args, **kwargs) -> torch.Tensor:
    """Stands in for the selective scan on the meta device, where no kernel can run: same output shape."""
    return torch.empty_like(u)


def test_presets_are_listed():
    assert set(list_presets()) == {"onebev-nuscenes", "onebev-deepaccident", "onebev-tiny"}


def test_nuscenes_parameter_split_matches_reference():
    model = _on_meta("onebev-nuscenes")
    split = {name: count_parameters(getattr(model, name)) for name in NUSCENES_SPLIT}
    assert split == NUSCENES_SPLIT
    assert count_parameters(model) == NUSCENES_TOTAL


def test_deepaccident_differs_only_in_the_classifier():
    model = _on_meta("onebev-deepaccident")
    assert model.config.num_classes == 17
    assert count_parameters(model) == DEEPACCIDENT_TOTAL


def test_mvt_layer_split_matches_reference():
    layer = _on_meta("onebev-nuscenes").view_transform.layers[0]
    assert count_parameters(layer.sampling) == 24_252
    assert count_parameters(layer.vssm) == 579_456
    assert count_parameters(layer.vssm.patch_embed.proj) == 409_728


def test_summary_table_subcomponents_add_up():
    rows = parameter_table(_on_meta("onebev-nuscenes"))
    assert rows[-1] == ("total", NUSCENES_TOTAL)
    groups: dict[str, list[int]] = {}
    for name, count in rows[:-1]:
        if name.startswith("  "):
            groups[current].append(count)
        else:
            current = name
            groups[current] = []
            assert count == NUSCENES_SPLIT[name]
    assert {name: sum(parts) for name, parts in groups.items()} == NUSCENES_SPLIT
    assert "31,029,686" in format_table(rows)


@pytest.mark.parametrize("name", ["onebev-nuscenes", "onebev-tiny"])
def test_config_round_trips_through_json(name):
    model = _on_meta(name)
    stored = json.loads(json.dumps(dataclasses.asdict(model.config)))
    rebuilt = _on_meta(name, **stored)
    assert rebuilt.config == model.config
    with torch.device("meta"):
        again = OneBEV(ModelConfig(**stored))
    assert {k: v.shape for k, v in again.state_dict().items()} == {k: v.shape for k, v in model.state_dict().items()}


def test_unknown_field_and_preset_are_named():
    with pytest.raises(TypeError, match="bev_sise"):
        build_model("onebev-tiny", bev_sise=50)
    with pytest.raises(ConfigError, match="^model_preset onebev-huge: unknown model preset; choose one of onebev-"):
        build_model("onebev-huge")


@pytest.mark.parametrize(("field", "value"), [
    ("normalization", "bgr"), ("neck_levels", (1, 4)), ("input_size", (0, 512)), ("output_size", (1, 2, 3)),
    ("pixel_mean", (0.5, 0.5)), ("pixel_std", (0.2, 0.0, 0.2)), ("bev_range_m", 0.0), ("camera_height_m", -1.0),
    ("embed_dims", 30), ("dt_rank", 0), ("mvt_ssm_ratio", 0.0), ("drop_path_rate", 1.0), ("mvt_drop_path_rate", -0.1),
    ("depths", ()), ("head_channels", (32, 0)), ("reference_points", "grid"), ("num_classes", 0),
])
def test_a_refused_value_is_a_config_error_naming_its_field(field, value):
    with pytest.raises(ConfigError) as raised:
        ModelConfig(**{field: value})
    assert isinstance(raised.value, ValueError) and raised.value.field == field
    assert str(raised.value).startswith(f"{field} ") and "--" not in raised.value.reason


def test_int_bev_size_means_square_grid():
    assert ModelConfig(bev_size=50).bev_size == (50, 50)


@pytest.mark.parametrize(
    ("name", "size", "expected"),
    [
        # Spec section 0: stage grids 45x800 -> 23x400 -> 12x200 -> 6x100 (odd sizes padded by the merging).
        ("onebev-nuscenes", (180, 3200), {"neck": (1, 128, 23, 400), "view_transform": (1, 128, 200, 200),
                                          "logits": (1, 6, 200, 200)}),
        ("onebev-deepaccident", (180, 3200), {"logits": (1, 17, 200, 200)}),
        ("onebev-tiny", (64, 1024), {"neck": (1, 32, 8, 128), "view_transform": (1, 32, 50, 50),
                                     "logits": (1, 6, 200, 200)}),
    ],
)
def test_shapes_end_to_end(name, size, expected):
    model = _on_meta(name)
    seen: dict[str, tuple[int, ...]] = {}
    for part in ("neck", "view_transform"):
        getattr(model, part).register_forward_hook(lambda m, i, o, part=part: seen.__setitem__(part, tuple(o.shape)))
    with mock.patch.object(onebev_model.ss2d, "selective_scan_fn", _shape_only_scan):
        seen["logits"] = tuple(model(torch.empty(1, 3, *size, device="meta")).shape)
    assert {k: seen[k] for k in expected} == expected


def test_backbone_levels_at_training_size():
    model = _on_meta("onebev-nuscenes")
    with mock.patch.object(onebev_model.ss2d, "selective_scan_fn", _shape_only_scan):
        levels = model.backbone(torch.empty(2, 3, 180, 3200, device="meta"))
    assert [tuple(x.shape) for x in levels] == [(2, 192, 23, 400), (2, 384, 12, 200), (2, 768, 6, 100)]


def test_rejects_wrong_image_layout():
    model = build_model("onebev-tiny")
    with pytest.raises(ValueError, match="float images"):
        model(torch.zeros(1, 64, 1024, 3))

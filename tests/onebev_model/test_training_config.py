"""The run configuration: one object holding the network's config, overrides routed to one place, 0.1 records."""

from __future__ import annotations

import dataclasses
import json

import pytest
from hypothesis import given, settings, strategies as st

from onebev_model.model_config import preset_config
from onebev_model.training_config import MODEL_OPTIONS, PRESETS, TrainConfig, apply_overrides, field_help, resolve
from stitcher.errors import ConfigError

# RUN/config.json "train" of a 0.1 run (`tiny` with the test suite's toy options), as 0.1 wrote it.
V01_TRAIN = {"model": "onebev-tiny", "input_size": [32, 512], "epochs": 3, "lr": 0.005, "warmup_epochs": 0.0,
             "cosine_epochs": 6.0, "batch_size": 2, "eval_batch_size": 4, "accum_steps": 1, "warmup_factor": 0.1,
             "betas": [0.9, 0.999], "weight_decay": 0.01, "grad_clip": 35.0, "amp": "off", "num_workers": 0,
             "seed": 0, "shift_augment": False, "mirror_augment": True, "train_split": "mini_train",
             "val_split": "mini_val", "eval_every": 1, "normalization": None, "drop_path_rate": 0.5}
V01_OPTIONS = {"input_size": "32x512", "epochs": "3", "num_workers": "0", "warmup_epochs": "0",
               "cosine_epochs": "6", "drop_path_rate": "0.5", "eval_every": "1", "accum_steps": "1"}


def test_presets_hold_their_model_presets_config():
    for name, cfg in PRESETS.items():
        assert cfg.model == preset_config(cfg.model_preset, **({"drop_path_rate": 0.0} if name == "tiny" else {}))
    assert PRESETS["deepaccident-360"].model.num_classes == 17


def test_model_flags_set_the_network_and_training_flags_the_rest():
    cfg = resolve("nuscenes-360", {"input_size": "90x1600", "normalization": "reference", "drop_path_rate": "0.3",
                                   "lr": "1e-4"})
    assert (cfg.model.input_size, cfg.model.normalization, cfg.model.drop_path_rate) == ((90, 1600), "reference", 0.3)
    assert cfg.lr == 1e-4 and cfg.model_preset == "onebev-nuscenes"
    untouched = {f.name for f in dataclasses.fields(cfg.model)} - set(MODEL_OPTIONS)
    assert all(getattr(cfg.model, name) == getattr(PRESETS["nuscenes-360"].model, name) for name in untouched)
    assert set(MODEL_OPTIONS) < set(field_help()) and "model_preset" in field_help()
    assert not {"model", "pretrained_backbone"} & set(field_help())  # the network as a whole; two flags of its own


def test_another_model_preset_keeps_the_runs_model_options():
    cfg = resolve("tiny", {"model_preset": "onebev-deepaccident", "input_size": "32x512"})
    assert cfg.model_preset == "onebev-deepaccident"
    assert cfg.model == preset_config("onebev-deepaccident", input_size=(32, 512), drop_path_rate=0.0,
                                      reference_points="pillars")  # tiny's, a model option


@pytest.mark.parametrize(("overrides", "refused"), [
    ({"normalization": "bgr"}, "normalization bgr: must be one of imagenet, reference"),
    ({"drop_path_rate": "1.5"}, "drop_path_rate 1.5: must lie in [0, 1)"),
    ({"input_size": "0x512", "lr": "1e-4"}, "input_size 0x512: must be a positive int or a pair of them"),
    ({"input_size": "big"}, "input_size big: cannot read as tuple[int, int]"),
    ({"model_preset": "onebev-huge"},
     "model_preset onebev-huge: unknown model preset; choose one of onebev-nuscenes, onebev-deepaccident, onebev-tiny"),
    ({"input_size": "64x1022", "shift_augment": "yes"},
     "shift_augment yes: needs an input width divisible by 4, got 1022"),
    ({"epochs": "0", "lr": "0"}, "epochs 0: must be >= 1"),  # the first refused field, alone
    ({"lr": "0"}, "lr 0: must be > 0"),
    ({"accum_steps": "0"}, "accum_steps 0: must be >= 1"),
    ({"cosine_epochs": "-1"}, "cosine_epochs -1: must be >= 0"),
    ({"warmup_factor": "0"}, "warmup_factor 0: must lie in (0, 1]"),
    ({"amp": "fp8"}, "amp fp8: must be one of bf16, fp16, off"),
    ({"num_workers": "-1"}, "num_workers -1: must be >= 0"),
    ({"keep_best": "maybe"}, "keep_best maybe: cannot read as bool"),
    ({"epochs": "1.5"}, "epochs 1.5: cannot read as int"),
    ({"model": "onebev-tiny"}, "model onebev-tiny: not a training field or one of the model options"),
])
def test_a_refused_override_names_its_field_and_the_text_given(overrides, refused):
    with pytest.raises(ConfigError) as raised:
        resolve("tiny", overrides)
    assert str(raised.value) == refused and raised.value.field in overrides
    assert "--" not in raised.value.reason


def test_an_unknown_preset_is_refused_naming_the_preset_field():
    with pytest.raises(ConfigError) as raised:
        resolve("imagenet")
    assert (raised.value.field, raised.value.value) == ("preset", "imagenet")
    assert raised.value.reason == "unknown preset; choose one of nuscenes-360, deepaccident-360, tiny"


def test_the_backbone_start_is_an_override_like_the_others():
    assert resolve("nuscenes-360", {"pretrained_backbone": "False"}) == dataclasses.replace(
        PRESETS["nuscenes-360"], pretrained_backbone=False)
    assert resolve("tiny", {"pretrained_backbone": "True"}).pretrained_backbone is True


@settings(max_examples=25, deadline=None)
@given(lr=st.floats(1e-6, 1.0), epochs=st.integers(1, 100), height=st.integers(1, 400), mirror=st.booleans(),
       preset=st.sampled_from(sorted(PRESETS)))
def test_round_trip_through_json(lr, epochs, height, mirror, preset):
    cfg = resolve(preset, {"lr": repr(lr), "epochs": str(epochs), "input_size": f"{height}x256",
                           "mirror_augment": str(mirror)})
    assert TrainConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg


def test_a_v01_record_reads_as_the_same_run():
    assert TrainConfig.from_dict(V01_TRAIN) == resolve("tiny", V01_OPTIONS)
    stored = dataclasses.asdict(preset_config("onebev-tiny", input_size=(32, 512), drop_path_rate=0.5,
                                              num_classes=17))
    from_checkpoint = TrainConfig.from_dict(V01_TRAIN, legacy_model=json.loads(json.dumps(stored)))
    assert from_checkpoint == resolve("tiny", V01_OPTIONS).for_classes(17)


def test_overrides_apply_to_a_read_back_run():
    cfg = apply_overrides(TrainConfig.from_dict(V01_TRAIN), {"epochs": "5", "input_size": "64x1024"})
    assert cfg.epochs == 5 and cfg.model.input_size == (64, 1024) and cfg.model.drop_path_rate == 0.5


def test_paper_presets_keep_the_global_batch_of_8_whatever_the_gpu_count():
    for name in ("nuscenes-360", "deepaccident-360"):
        cfg = PRESETS[name]
        assert (cfg.global_batch, cfg.batch_size, cfg.accum_steps, cfg.pretrained_backbone) == (8, 2, None, True)
        assert [cfg.accumulation(gpus) for gpus in (1, 2, 4)] == [4, 2, 1]
        with pytest.raises(ConfigError, match=r"^global_batch 8: not a multiple of batch_size 2 x 3 process\(es\)"):
            cfg.accumulation(3)
    assert resolve("nuscenes-360", {"accum_steps": "3"}).accumulation(4) == 3  # an explicit choice wins
    assert resolve("nuscenes-360", {"batch_size": "1"}).accumulation(1) == 8
    assert PRESETS["tiny"].global_batch is None and PRESETS["tiny"].accumulation(2) == 1
    with pytest.raises(ConfigError, match="^global_batch 0: must be >= 1"):
        resolve("tiny", {"global_batch": "0"})


@settings(max_examples=40, deadline=None)
@given(batch=st.integers(1, 8), world=st.integers(1, 8), accum=st.integers(1, 8))
def test_accumulation_recovers_the_global_batch(batch, world, accum):
    cfg = resolve("tiny", {"batch_size": str(batch), "global_batch": str(batch * world * accum)})
    assert cfg.accumulation(world) == accum


def test_the_pillar_geometry_follows_the_data_grid():
    cfg = resolve("tiny")
    assert cfg.for_grid([-48.0, 48.0, -48.0, 48.0]).model.bev_range_m == 48.0
    learned = resolve("tiny", {"reference_points": "learned"})
    assert learned.for_grid([-30, 40, 0, 10]) == learned  # no geometry to follow
    with pytest.raises(ConfigError, match="^reference_points pillars: needs a square BEV grid centred"):
        cfg.for_grid([-30, 40, 0, 10])

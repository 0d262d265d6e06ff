"""The run configuration: one object holding the network's config, overrides routed to one place, 0.1 records."""

from __future__ import annotations

import dataclasses
import json

import pytest
from hypothesis import given, settings, strategies as st

from onebev_model.model_config import preset_config
from onebev_model.training_config import MODEL_OPTIONS, PRESETS, TrainConfig, apply_overrides, field_help, resolve
from stitcher.errors import OneBevError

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
    assert set(MODEL_OPTIONS) < set(field_help()) and "model" in field_help() and "model_preset" not in field_help()


def test_another_model_preset_keeps_the_runs_model_options():
    cfg = resolve("tiny", {"model": "onebev-deepaccident", "input_size": "32x512"})
    assert cfg.model_preset == "onebev-deepaccident"
    assert cfg.model == preset_config("onebev-deepaccident", input_size=(32, 512), drop_path_rate=0.0,
                                      reference_points="pillars")  # tiny's, a model option


def test_bad_model_values_are_refused_when_resolved():
    with pytest.raises(OneBevError, match="normalization"):
        resolve("tiny", {"normalization": "bgr"})
    with pytest.raises(OneBevError, match="drop path"):
        resolve("tiny", {"drop_path_rate": "1.5"})
    with pytest.raises(OneBevError, match="input_size"):
        resolve("tiny", {"input_size": "0x512"})
    with pytest.raises(OneBevError, match="onebev-huge"):
        resolve("tiny", {"model": "onebev-huge"})
    with pytest.raises(OneBevError, match="shift-augment"):
        resolve("tiny", {"input_size": "64x1022", "shift_augment": "true"})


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
        with pytest.raises(OneBevError, match="--global-batch 8 is not a multiple of --batch-size 2 x 3"):
            cfg.accumulation(3)
    assert resolve("nuscenes-360", {"accum_steps": "3"}).accumulation(4) == 3  # an explicit choice wins
    assert resolve("nuscenes-360", {"batch_size": "1"}).accumulation(1) == 8
    assert PRESETS["tiny"].global_batch is None and PRESETS["tiny"].accumulation(2) == 1
    with pytest.raises(OneBevError, match="global-batch"):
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
    with pytest.raises(OneBevError, match="square BEV grid centred"):
        cfg.for_grid([-30, 40, 0, 10])

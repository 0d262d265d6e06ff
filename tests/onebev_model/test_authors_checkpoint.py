"""The authors' mmengine checkpoints converted into ours, built here from our own networks
(:func:`tests.support.save_authors_checkpoint`); the ``onebev-import checkpoint`` runs are in
tests/cli/test_import_checkpoint.py."""

from __future__ import annotations

import pytest
import torch

from onebev_model import build_model, list_presets
from onebev_model.authors_checkpoint import (RELEASED_NETWORKS, AuthorsCheckpointError, convert_state_dict,
                                             infer_preset, read_authors_checkpoint, released_network, write_checkpoint)
from onebev_model.checkpointing import Checkpoint
from onebev_model.model_config import preset_config
from onebev_model.training_config import PRESETS
from stitcher.classes import NUSCENES_CLASSES
from stitcher.errors import ConfigError
from stitcher.sources.release import LAYOUTS
from tests.support import authors_state, save_authors_checkpoint, tiny_network


@pytest.fixture(scope="module")
def tiny() -> torch.nn.Module:
    return tiny_network()


def test_round_trip_gives_back_every_tensor(tiny, tmp_path):
    source = save_authors_checkpoint(tmp_path / "authors.pth", authors_state(tiny))
    target = tmp_path / "imported.pt"
    report = write_checkpoint(read_authors_checkpoint(source), target, training_preset="tiny",
                              dataset="nuscenes-360", classes=NUSCENES_CLASSES)
    assert report.tensors == len(tiny.state_dict())
    assert report.checkpoint.meta == {"epoch": 50, "iter": 703250, "mmengine_version": "0.10.3"}
    assert set(report.checkpoint.unused_entries) == {"message_hub", "optimizer", "param_schedulers"}
    assert "mmengine.logging.history_buffer.HistoryBuffer" in report.checkpoint.stand_ins
    # torch's weights-only loader: nothing foreign was carried over; the keys docs/checkpoint.md gives an import
    assert list(torch.load(target, weights_only=True)) == ["model", "train_config", "classes", "dataset",
                                                           "imported_from"]
    saved = Checkpoint.load(target)
    assert saved.train_config.model.normalization == "reference" and not saved.resumable
    assert saved.classes == NUSCENES_CLASSES and saved.dataset == "nuscenes-360"
    assert saved.imported_from["file"] == str(source) and saved.label_prior is None
    rebuilt = saved.network().state_dict()
    original = tiny.state_dict()
    assert rebuilt.keys() == original.keys()
    for key, tensor in original.items():
        assert torch.equal(rebuilt[key], tensor), key


def test_full_size_network_maps_one_to_one_and_strictly():
    with torch.device("meta"):
        model = build_model("onebev-nuscenes", normalization="reference")
    theirs = authors_state(model)
    assert len(convert_state_dict(theirs, model.config, "x.pth")) == len(theirs) == 395
    key = "view_trans.mvt.layers.2.vssm.layers.0.blocks.1.op.A_logs"
    damaged = {k: v for k, v in theirs.items() if k != key}
    damaged["head.layer.13.weight"] = torch.empty(3, device="meta")
    damaged["neck.linear_c3.weight"] = torch.empty(256, 385, device="meta")
    with pytest.raises(AuthorsCheckpointError) as error:
        convert_state_dict(damaged, model.config, "x.pth")
    message = str(error.value)
    assert "\n" not in message and message.startswith("x.pth: ")
    assert "1 unknown keys: head.layer.13.weight" in message
    assert "1 missing keys: view_transform.layers.2.vssm.blocks.1.ss2d.A_logs" in message
    assert "neck.linear_c3.weight (256, 385) != (256, 384)" in message


def test_the_released_networks_are_model_presets_of_their_training_presets_and_data():
    assert set(RELEASED_NETWORKS) <= set(list_presets())
    for model_preset, network in RELEASED_NETWORKS.items():
        assert PRESETS[network.training_preset].model_preset == model_preset
        assert preset_config(model_preset).num_classes == len(LAYOUTS[network.dataset].classes)
    with pytest.raises(ConfigError, match="^preset onebev-tiny: .*onebev-nuscenes, onebev-deepaccident$"):
        released_network("onebev-tiny")


@pytest.mark.parametrize("model_preset", sorted(RELEASED_NETWORKS))
def test_the_preset_is_told_by_the_head(model_preset):
    with torch.device("meta"):
        state = authors_state(build_model(model_preset))
    assert infer_preset(state, "x.pth") == model_preset


def test_a_head_of_no_released_network_asks_for_the_preset():
    with torch.device("meta"):
        state = authors_state(build_model("onebev-tiny", num_classes=3))
    with pytest.raises(AuthorsCheckpointError, match=r"^x\.pth: .* has 3 outputs\); name the preset \(onebev-nuscenes"):
        infer_preset(state, "x.pth")
    with pytest.raises(AuthorsCheckpointError, match="has None outputs"):
        infer_preset({"backbone.w": torch.zeros(1)}, "x.pth")

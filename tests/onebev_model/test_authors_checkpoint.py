"""``onebev-import checkpoint``: the authors' mmengine checkpoints, built here from our own networks.

The authors'-format files are made with an inverse key map written below from the authors' module
names (``SegOneBEV``: ``Backbone_VSSM`` with ``patch_embed.0/2``, ``layers.i.blocks.j.norm/op``,
``outnormI``; ``NeckOneBEV`` with ``linear_c2..4`` and ``linear_fuse``; ``ProcessorOneBEV`` with
``bev_embedding`` and ``mvt.layers.L.{sampling,vssm}``, each MVT VSSM one stage ``layers.0``;
``HeadOneBEV.layer``, an ``nn.Sequential`` of conv-BN-ReLU triples and the classifier), not with the
importer's map, and beside the weights they hold mmengine objects whose package is not installed.
"""

from __future__ import annotations

import os
import pickle
import sys
import types
from collections import OrderedDict
from pathlib import Path

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from cli.eval import main as eval_main
from cli.import_ import main
from cli.predict import main as predict_main
from onebev_model import build_model
from onebev_model.authors_checkpoint import (AuthorsCheckpointError, convert_state_dict, read_authors_checkpoint,
                                             write_checkpoint)
from onebev_model.checkpointing import checkpoint_config, load_checkpoint, rebuild_model
from stitcher.classes import NUSCENES_CLASSES
from tests.support import write_toy_shards


def authors_name(key: str, head_blocks: int) -> str:
    """Our state-dict key -> the authors' (module names of their SegOneBEV, neck levels c2, c3, c4)."""
    component, rest = key.split(".", 1)
    if component == "backbone":
        rest = rest.replace("patch_embed.proj.", "patch_embed.0.").replace("patch_embed.norm.", "patch_embed.2.")
        rest = rest.replace(".ss2d.", ".op.")
        if rest.startswith("out_norms."):
            _, level, tail = rest.split(".", 2)
            rest = f"outnorm{level}.{tail}"
        return f"backbone.{rest}"
    if component == "neck":
        parts = rest.split(".")
        return f"neck.linear_fuse.{parts[1]}" if parts[0] == "fuse" else f"neck.linear_c{int(parts[1]) + 2}.{parts[2]}"
    if component == "view_transform":
        if rest.startswith("bev_embedding."):
            return f"view_trans.{rest}"
        _, layer, tail = rest.split(".", 2)
        for ours, theirs in (("vssm.patch_embed.proj.", "vssm.patch_embed.0."),
                             ("vssm.patch_embed.norm.", "vssm.patch_embed.2."),
                             ("vssm.blocks.", "vssm.layers.0.blocks."), (".ss2d.", ".op.")):
            tail = tail.replace(ours, theirs)
        return f"view_trans.mvt.layers.{layer}.{tail}"
    assert component == "head", key
    parts = rest.split(".")
    block = int(parts[0])
    if block == head_blocks:  # the 1x1 classifier after the conv-BN-ReLU triples
        return f"head.layer.{3 * block}.{parts[1]}"
    return f"head.layer.{3 * block + int(parts[1])}.{parts[2]}"


def authors_state(model: torch.nn.Module) -> OrderedDict:
    blocks = len(model.config.head_channels)
    return OrderedDict((authors_name(key, blocks), tensor) for key, tensor in model.state_dict().items())


def save_authors_checkpoint(path: Path, state: dict, **extra) -> Path:
    """An mmengine-style checkpoint; its meta and message hub hold objects of (fake) mmengine classes."""
    with pytest.MonkeyPatch.context() as patch:
        modules = {name: types.ModuleType(name) for name in
                   ("mmengine", "mmengine.logging", "mmengine.logging.history_buffer", "mmengine.config",
                    "mmengine.config.config")}
        for name, module in modules.items():
            patch.setitem(sys.modules, name, module)

        class HistoryBuffer:
            def __init__(self):
                self._log_history, self._count_history, self.max_length = np.arange(3.0), np.ones(3), 10

        class ConfigDict(dict):
            pass

        for cls, module in ((HistoryBuffer, "mmengine.logging.history_buffer"), (ConfigDict, "mmengine.config.config")):
            cls.__module__, cls.__qualname__ = module, cls.__name__
            setattr(modules[module], cls.__name__, cls)
        content = {
            "meta": {"epoch": 50, "iter": 703250, "mmengine_version": "0.10.3", "seed": np.int64(1234),
                     "dataset_meta": ConfigDict(classes=list(NUSCENES_CLASSES))},
            "state_dict": state,
            "message_hub": {"log_scalars": {"train/loss": HistoryBuffer()}, "runtime_info": {"epoch": 50}},
            "optimizer": {"state": {}, "param_groups": [{"lr": 5e-4, "params": [0, 1]}]},
            "param_schedulers": [{"base_lrs": [5e-4], "last_step": 703250}],
            **extra,
        }
        torch.save(content, path)
    return path


@pytest.fixture(scope="module")
def tiny() -> torch.nn.Module:
    torch.manual_seed(0)
    model = build_model("onebev-tiny")
    for name, buffer in model.named_buffers():  # BN statistics as trained ones: not their init values
        if buffer.is_floating_point():
            buffer.uniform_(0.5, 1.5)
    return model


def test_round_trip_gives_back_every_tensor_and_evaluates(tiny, tmp_path):
    source = save_authors_checkpoint(tmp_path / "authors.pth", authors_state(tiny))
    target = tmp_path / "imported.pt"
    report = write_checkpoint(read_authors_checkpoint(source), target, training_preset="tiny",
                              dataset="nuscenes-360", classes=NUSCENES_CLASSES)
    assert report.tensors == len(tiny.state_dict())
    assert report.checkpoint.meta == {"epoch": 50, "iter": 703250, "mmengine_version": "0.10.3"}
    assert set(report.checkpoint.unused_entries) == {"message_hub", "optimizer", "param_schedulers"}
    assert "mmengine.logging.history_buffer.HistoryBuffer" in report.checkpoint.stand_ins
    saved = load_checkpoint(target)  # torch's weights-only loader: nothing foreign was carried over
    assert checkpoint_config(saved).model.normalization == "reference"
    assert saved["classes"] == list(NUSCENES_CLASSES) and saved["dataset"] == "nuscenes-360"
    rebuilt = rebuild_model(saved).state_dict()
    original = tiny.state_dict()
    assert rebuilt.keys() == original.keys()
    for key, tensor in original.items():
        assert torch.equal(rebuilt[key], tensor), key
    data = write_toy_shards(tmp_path / "shards", {"val": 1}, pano_size=(64, 1024))
    scored = CliRunner().invoke(eval_main, ["--data", str(data), "--checkpoint", str(target), "--split", "val",
                                            "--device", "cpu"], catch_exceptions=False)
    assert scored.exit_code == 0, scored.output
    assert "1 frames" in scored.output
    no_prior = CliRunner().invoke(eval_main, ["--data", str(data), "--checkpoint", str(target), "--split", "val",
                                              "--baseline"])
    assert no_prior.exit_code != 0 and "--baseline" in no_prior.output and "label prior" in no_prior.output
    picture = tmp_path / "bev.png"
    drawn = CliRunner().invoke(predict_main, ["--checkpoint", str(target), "--data", str(data), "--split", "val",
                                              "--index", "0", "--out", str(picture), "--device", "cpu"],
                               catch_exceptions=False)
    assert drawn.exit_code == 0 and picture.stat().st_size > 0, drawn.output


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


def test_command_imports_a_full_size_checkpoint(tmp_path):
    with torch.device("meta"):
        shapes = build_model("onebev-nuscenes").state_dict()
    generator = torch.Generator().manual_seed(1)
    weights = {key: torch.rand(t.shape, generator=generator).to(t.dtype) for key, t in shapes.items()}
    source = save_authors_checkpoint(tmp_path / "onebev_nusc.pth",
                                     OrderedDict((authors_name(k, 4), t) for k, t in weights.items()))
    target = tmp_path / "onebev_nusc.pt"
    result = CliRunner().invoke(main, ["checkpoint", str(source), "--out", str(target)], catch_exceptions=False)
    assert result.exit_code == 0, result.output
    assert "395 tensors (31,029,686 parameters) of onebev-nuscenes, epoch 50" in result.output
    saved = load_checkpoint(target)
    config = checkpoint_config(saved)
    assert config.model_preset == "onebev-nuscenes" and config.model.normalization == "reference"
    assert saved["model"].keys() == weights.keys()
    for key, tensor in weights.items():
        assert torch.equal(saved["model"][key], tensor), key


class RunsCommand:
    """Unpickling this with a plain unpickler runs a shell command that creates ``marker``."""

    def __init__(self, marker: Path, function=os.system):
        self.marker, self.function = marker, function

    def __reduce__(self):
        if self.function is exec:
            return (exec, (f"open({str(self.marker)!r}, 'w').close()",))
        return (os.system, (f"touch '{self.marker}'",))


@pytest.mark.parametrize("function,protocol", [(os.system, 2), (exec, 4)])
def test_a_pickle_that_would_run_code_is_refused_before_it_runs(tiny, tmp_path, function, protocol):
    marker = tmp_path / "ran"
    source = tmp_path / "hostile.pth"
    torch.save({"meta": RunsCommand(marker, function), "state_dict": authors_state(tiny)}, source,
               pickle_protocol=protocol)
    torch.load(source, weights_only=False)  # the payload is real: a plain load runs it
    assert marker.exists()
    marker.unlink()
    target = tmp_path / "out.pt"
    result = CliRunner().invoke(main, ["checkpoint", str(source), "--out", str(target),
                                       "--preset", "onebev-nuscenes"])
    assert result.exit_code != 0 and not marker.exists() and not target.exists()
    assert "hostile.pth: refused" in result.output and ("system" in result.output or "exec" in result.output)
    legacy = tmp_path / "legacy.pth"  # a bare pickle, read by torch's legacy path
    legacy.write_bytes(pickle.dumps({"state_dict": RunsCommand(marker, function)}, protocol=protocol))
    result = CliRunner().invoke(main, ["checkpoint", str(legacy), "--out", str(target)])
    assert result.exit_code != 0 and not marker.exists() and "legacy.pth: refused" in result.output


def test_bad_checkpoints_fail_in_one_line_naming_the_file(tiny, tmp_path):
    target = tmp_path / "out.pt"
    garbage = tmp_path / "garbage.pth"
    garbage.write_bytes(b"not a checkpoint")
    no_state = tmp_path / "no-state.pth"
    torch.save({"meta": {}, "model": {"w": torch.zeros(1)}}, no_state)
    tiny_weights = save_authors_checkpoint(tmp_path / "tiny.pth", authors_state(tiny))
    cases = {garbage: "not a readable torch checkpoint", no_state: "holds no 'state_dict' of tensors",
             tmp_path / "missing.pth": "no such checkpoint file", tiny_weights: "does not fit the model"}
    for source, reason in cases.items():
        result = CliRunner().invoke(main, ["checkpoint", str(source), "--out", str(target),
                                           "--preset", "onebev-nuscenes"])
        assert result.exit_code != 0 and not target.exists()
        lines = result.output.strip().splitlines()
        assert len(lines) == 1 and source.name in lines[0] and reason in lines[0], result.output

"""``onebev-import checkpoint`` on the authors' mmengine checkpoints built here from our own networks
(:func:`tests.support.save_authors_checkpoint`), and what the other commands do with the imported file."""

from __future__ import annotations

import os
import pickle
from collections import OrderedDict
from pathlib import Path

import pytest
import torch
from click.testing import CliRunner

from cli.eval import main as eval_main
from cli.import_ import main
from cli.predict import main as predict_main
from cli.train import main as train_main
from onebev_model import build_model
from onebev_model.authors_checkpoint import RELEASED_NETWORKS, read_authors_checkpoint, write_checkpoint
from onebev_model.checkpointing import Checkpoint
from stitcher.classes import NUSCENES_CLASSES
from tests.support import authors_name, authors_state, save_authors_checkpoint, tiny_network, write_toy_shards


@pytest.fixture(scope="module")
def tiny() -> torch.nn.Module:
    return tiny_network()


@pytest.fixture(scope="module")
def imported(tiny, tmp_path_factory) -> Path:
    """The tiny network's weights imported from an authors' file into ``RUN/last.pt`` (as in a run folder)."""
    folder = tmp_path_factory.mktemp("imported")
    source = save_authors_checkpoint(folder / "authors.pth", authors_state(tiny))
    write_checkpoint(read_authors_checkpoint(source), folder / "run" / "last.pt", training_preset="tiny",
                     dataset="nuscenes-360", classes=NUSCENES_CLASSES)
    return folder / "run" / "last.pt"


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
    assert f"wrote {target} (normalization reference, nuscenes-360: 6 classes)" in result.output
    saved = Checkpoint.load(target)
    config = saved.train_config
    assert config.model_preset == "onebev-nuscenes" and config.model.normalization == "reference"
    assert saved.classes == NUSCENES_CLASSES and saved.dataset == "nuscenes-360"
    assert saved.model.keys() == weights.keys()
    for key, tensor in weights.items():
        assert torch.equal(saved.model[key], tensor), key


def test_an_imported_checkpoint_evaluates_and_predicts(imported, tmp_path):
    data = write_toy_shards(tmp_path / "shards", {"val": 1}, pano_size=(64, 1024))
    scored = CliRunner().invoke(eval_main, ["--data", str(data), "--checkpoint", str(imported), "--split", "val",
                                            "--device", "cpu"], catch_exceptions=False)
    assert scored.exit_code == 0, scored.output
    assert "1 frames" in scored.output
    no_prior = CliRunner().invoke(eval_main, ["--data", str(data), "--checkpoint", str(imported), "--split", "val",
                                              "--baseline"])
    assert no_prior.exit_code != 0 and "--baseline" in no_prior.output and "label prior" in no_prior.output
    picture = tmp_path / "bev.png"
    drawn = CliRunner().invoke(predict_main, ["--checkpoint", str(imported), "--data", str(data), "--split", "val",
                                              "--index", "0", "--out", str(picture), "--device", "cpu"],
                               catch_exceptions=False)
    assert drawn.exit_code == 0 and picture.stat().st_size > 0, drawn.output


def test_an_imported_checkpoint_cannot_be_resumed(imported, tmp_path):
    data = write_toy_shards(tmp_path / "shards", {"train": 2})
    before = imported.read_bytes()
    result = CliRunner().invoke(train_main, ["--data", str(data), "--out", str(imported.parent), "--resume",
                                             "--device", "cpu"])
    assert result.exit_code == 1, result.output
    assert result.output.strip() == (f"Error: {imported}: holds no optimiser state to continue from (an "
                                     "imported checkpoint has none); start a new run in another folder")
    assert imported.read_bytes() == before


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
    three_class_network = build_model("onebev-tiny", num_classes=3)
    three_classes = save_authors_checkpoint(tmp_path / "three.pth", authors_state(three_class_network))
    unknown = CliRunner().invoke(main, ["checkpoint", str(three_classes), "--out", str(target)])
    assert unknown.exit_code == 1 and not target.exists()
    assert unknown.output.strip() == (f"Error: {three_classes}: cannot tell the preset from the head (its last layer "
                                      "has 3 outputs); name the preset (onebev-nuscenes, onebev-deepaccident)")


def test_a_preset_the_authors_did_not_release_is_a_bad_flag(tmp_path):
    source = tmp_path / "never-read.pth"  # refused before the file is looked at
    result = CliRunner().invoke(main, ["checkpoint", str(source), "--out", str(tmp_path / "out.pt"),
                                       "--preset", "onebev-tiny"])
    assert result.exit_code == 2 and list(tmp_path.iterdir()) == []
    assert result.output.strip() == ("Error: --preset onebev-tiny: the authors released no such network; choose "
                                     "onebev-nuscenes, onebev-deepaccident")


def test_the_help_names_every_released_network():
    help_text = CliRunner().invoke(main, ["checkpoint", "--help"], terminal_width=1000).output
    assert all(name in help_text for name in RELEASED_NETWORKS)

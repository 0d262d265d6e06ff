"""Pretrained VMamba-T loading on synthetic files with the real key names and shapes (spec section 4)."""

from __future__ import annotations

import math
import sys
import types
from pathlib import Path

import pytest
import torch

from onebev_model import build_model, load_pretrained_backbone
from onebev_model.pretrained import CheckpointError

DIMS, DEPTHS, N_STATE = (96, 192, 384, 768), (2, 2, 9, 2), 16


def vmamba_tiny_v0_shapes() -> dict[str, tuple[int, ...]]:
    """The classifier checkpoint's keys in VMamba's v0 naming, written from the spec's list (not from our model)."""
    shapes: dict[str, tuple[int, ...]] = {
        "patch_embed.proj.weight": (96, 3, 4, 4), "patch_embed.proj.bias": (96,),
        "patch_embed.norm.weight": (96,), "patch_embed.norm.bias": (96,),
    }
    for i, (d, depth) in enumerate(zip(DIMS, DEPTHS)):
        di, rank = 2 * d, math.ceil(d / 16)
        for j in range(depth):
            block = f"layers.{i}.blocks.{j}"
            ssm = f"{block}.self_attention"
            shapes |= {
                f"{block}.ln_1.weight": (d,), f"{block}.ln_1.bias": (d,),
                f"{ssm}.in_proj.weight": (2 * di, d), f"{ssm}.conv2d.weight": (di, 1, 3, 3), f"{ssm}.conv2d.bias": (di,),
                f"{ssm}.x_proj_weight": (4, rank + 2 * N_STATE, di), f"{ssm}.dt_projs_weight": (4, di, rank),
                f"{ssm}.dt_projs_bias": (4, di), f"{ssm}.A_logs": (4 * di, N_STATE), f"{ssm}.Ds": (4 * di,),
                f"{ssm}.out_norm.weight": (di,), f"{ssm}.out_norm.bias": (di,), f"{ssm}.out_proj.weight": (d, di),
            }
        if i < 3:
            shapes |= {f"layers.{i}.downsample.norm.weight": (4 * d,), f"layers.{i}.downsample.norm.bias": (4 * d,),
                       f"layers.{i}.downsample.reduction.weight": (2 * d, 4 * d)}
    return shapes | {"norm.weight": (768,), "norm.bias": (768,), "head.weight": (1000, 768), "head.bias": (1000,)}


def to_new_names(key: str) -> str:
    """The same key in the current VMamba code's naming."""
    for old, new in ((".ln_1.", ".norm."), (".self_attention.", ".op."), ("patch_embed.proj.", "patch_embed.0."),
                     ("patch_embed.norm.", "patch_embed.2.")):
        key = key.replace(old, new)
    if key.startswith(("norm.", "head.")):
        key = "classifier." + key
    return key


def synthetic_state(rename=lambda k: k) -> dict[str, torch.Tensor]:
    """Every tensor filled with its own key number, so a value tells where it came from."""
    return {rename(k): torch.full(shape, float(n)) for n, (k, shape) in enumerate(vmamba_tiny_v0_shapes().items())}


class _FakeCfgNode(dict):
    """Pickles like yacs' CfgNode: a dict subclass with bookkeeping attributes in its __dict__."""

    __module__, __qualname__ = "yacs.config", "CfgNode"

    def __init__(self, items: dict):
        super().__init__(items)
        self.__dict__.update({"__immutable__": True, "__deprecated_keys__": set(), "__new_allowed__": False})


def save_swin_style(path: Path, state: dict[str, torch.Tensor], monkeypatch: pytest.MonkeyPatch) -> Path:
    """Write the training dict VMamba's trainer saves, with a CfgNode from a throw-away ``yacs.config``."""
    fake_yacs = types.ModuleType("yacs.config")
    fake_yacs.CfgNode = _FakeCfgNode
    with monkeypatch.context() as patch:
        patch.setitem(sys.modules, "yacs", types.ModuleType("yacs"))
        patch.setitem(sys.modules, "yacs.config", fake_yacs)
        config = _FakeCfgNode({"MODEL": _FakeCfgNode({"TYPE": "vssm", "DROP_PATH_RATE": 0.1}), "TAG": "tiny"})
        torch.save({"model": state, "optimizer": {"state": {}, "param_groups": [{"lr": 1e-3}]}, "lr_scheduler": {},
                    "max_accuracy": 82.2, "scaler": {"scale": 65536.0}, "epoch": 292, "config": config}, path)
    assert "yacs.config" not in sys.modules  # loading must not need it
    return path


@pytest.fixture(scope="module")
def model():
    # The real VMamba-T backbone; a tiny BEV side keeps the rest cheap.
    return build_model("onebev-nuscenes", bev_size=4, mvt_layers=1)


@pytest.mark.parametrize("rename", [lambda k: k, to_new_names], ids=["v0-names", "new-names"])
def test_loads_every_backbone_tensor(model, tmp_path, monkeypatch, rename):
    path = save_swin_style(tmp_path / "vssmtiny_dp01_ckpt_epoch_292.pth", synthetic_state(rename), monkeypatch)
    report = load_pretrained_backbone(model, path)
    source_numbers = {k: n for n, k in enumerate(vmamba_tiny_v0_shapes())}
    weights = model.backbone.state_dict()
    assert weights["layers.2.blocks.8.ss2d.A_logs"].unique().item() == source_numbers[
        "layers.2.blocks.8.self_attention.A_logs"]
    assert weights["layers.0.blocks.1.norm.weight"].unique().item() == source_numbers["layers.0.blocks.1.ln_1.weight"]
    assert weights["patch_embed.norm.bias"].unique().item() == source_numbers["patch_embed.norm.bias"]
    assert weights["layers.1.downsample.reduction.weight"].unique().item() == source_numbers[
        "layers.1.downsample.reduction.weight"]
    assert report.loaded == len(source_numbers) - 4
    assert sorted(report.ignored) == sorted(rename(k) for k in ("norm.weight", "norm.bias", "head.weight", "head.bias"))
    assert report.kept_initialised == tuple(f"out_norms.{i}.{p}" for i in range(4) for p in ("bias", "weight"))
    assert torch.equal(weights["out_norms.3.weight"], torch.ones(768))


@pytest.mark.parametrize(
    ("edit", "named"),
    [
        (lambda s: s.pop("layers.2.blocks.4.self_attention.Ds"), "layers.2.blocks.4.ss2d.Ds"),
        (lambda s: s.__setitem__("layers.3.downsample.norm.weight", torch.zeros(3072)), "layers.3.downsample.norm"),
        (lambda s: s.__setitem__("layers.0.blocks.0.self_attention.A_logs", torch.zeros(768, 8)), "(768, 8)"),
    ],
    ids=["missing", "unexpected", "wrong-shape"],
)
def test_rejects_a_wrong_layout_naming_file_and_keys(model, tmp_path, monkeypatch, edit, named):
    state = synthetic_state()
    edit(state)
    path = save_swin_style(tmp_path / "bad.pth", state, monkeypatch)
    before = model.backbone.patch_embed.proj.weight.clone()
    with pytest.raises(CheckpointError) as error:
        load_pretrained_backbone(model, path)
    message = str(error.value)
    assert str(path) in message and named in message and "\n" not in message
    assert torch.equal(model.backbone.patch_embed.proj.weight, before)  # nothing half-loaded


def test_rejects_a_checkpoint_for_another_architecture(tmp_path):
    path = tmp_path / "bare.pth"
    torch.save(synthetic_state(), path)  # a bare state dict is accepted as a container...
    with pytest.raises(CheckpointError, match="shape mismatches"):  # ...but VMamba-T does not fit the tiny backbone
        load_pretrained_backbone(build_model("onebev-tiny"), path)


class Payload:
    """Unpickling this runs a command, unless the loader refuses to call what the file names."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (Path.touch, (self.marker,))


def test_never_runs_code_from_the_file(model, tmp_path):
    hostile = tmp_path / "hostile.pth"
    marker = tmp_path / "pwned"
    torch.save({"model": synthetic_state(), "config": Payload(marker)}, hostile)
    load_pretrained_backbone(model, hostile)
    assert not marker.exists()


def test_unreadable_files_fail_with_the_file_name(model, tmp_path):
    with pytest.raises(CheckpointError, match="missing.pth"):
        load_pretrained_backbone(model, tmp_path / "missing.pth")
    garbage = tmp_path / "garbage.pth"
    garbage.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="garbage.pth"):
        load_pretrained_backbone(model, garbage)
    empty = tmp_path / "no-tensors.pth"
    torch.save({"model": {"epoch": 3}}, empty)
    with pytest.raises(CheckpointError, match="no-tensors.pth: holds no state dict"):
        load_pretrained_backbone(model, empty)

"""Training behaviour of the small preset: a real forward/backward/AdamW loop on a fixed (2, 3, 64, 1024) batch,
and the overfit check: ``train`` on two real frames of the synthetic world must map what the panoramas show."""

from __future__ import annotations

import resource
from pathlib import Path

import cv2
import h5py
import numba
import numpy as np
import pytest
import torch

from onebev_model import build_model
from onebev_model.authors_checkpoint import read_authors_checkpoint, write_checkpoint
from onebev_model.checkpointing import Checkpoint
from onebev_model.metrics import BevIoU
from onebev_model.training import saved_config, train
from onebev_model.training_config import resolve
from stitcher.build import BuildOptions, prepare_build, run_build
from stitcher.classes import NUSCENES_CLASSES
from stitcher.errors import OneBevError
from stitcher.sources.nuscenes import NuScenesSource
from stitcher.sources.nuscenes_objects import ObjectLabels
from stitcher.synth.nuscenes import make_nuscenes
from tests.support import authors_state, save_authors_checkpoint, shrunk_copy, tiny_network, write_toy_shards

BATCH_SHAPE = (2, 3, 64, 1024)


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    """These tensors are small: two threads gain little, and on a busy machine their barriers cost 5-10x."""
    torch_threads, numba_threads = torch.get_num_threads(), numba.get_num_threads()
    torch.set_num_threads(1)
    numba.set_num_threads(1)
    yield
    torch.set_num_threads(torch_threads)
    numba.set_num_threads(numba_threads)


@pytest.fixture(scope="module")
def batch() -> tuple[torch.Tensor, torch.Tensor]:
    gen = torch.Generator().manual_seed(0)
    images = torch.rand(BATCH_SHAPE, generator=gen) * 255
    # A label that depends on the image (bright left half -> class 0 on the left BEV half), plus fixed blobs.
    targets = torch.zeros(2, 6, 200, 200)
    targets[:, 0, :, :100] = 1
    targets[:, 1, 50:120, 30:90] = 1
    return images, targets


def _peak_rss_bytes() -> int:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024  # Linux reports KiB


def test_training_steps_reduce_the_loss_in_bounded_memory(batch):
    torch.manual_seed(0)
    images, targets = batch
    model = build_model("onebev-tiny")
    model.train()
    optimizer = torch.optim.AdamW(model.parameters(), lr=2e-3)
    rss_before = _peak_rss_bytes()
    losses = []
    for _ in range(5):
        logits = model(images)
        assert logits.shape == targets.shape
        loss = model.loss(logits, targets)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
    # No autograd graph through the scan's time loop: the whole loop stays far below the GBs that costs.
    assert _peak_rss_bytes() - rss_before < 1.5 * 2**30
    assert losses[-1] < 0.8 * losses[0], losses


def test_every_trainable_parameter_gets_a_gradient(batch):
    """DDP without find_unused_parameters needs this; the unused level-0 output norm is frozen instead."""
    torch.manual_seed(0)
    images, targets = batch
    model = build_model("onebev-tiny")
    model.loss(model(images[:1]), targets[:1]).backward()
    no_grad = [n for n, p in model.named_parameters() if p.requires_grad and p.grad is None]
    assert no_grad == []
    frozen = [n for n, p in model.named_parameters() if not p.requires_grad]
    assert frozen == ["backbone.out_norms.0.weight", "backbone.out_norms.0.bias"]


def test_eval_forward_is_deterministic_and_batch_independent(batch):
    torch.manual_seed(0)
    images, _ = batch
    model = build_model("onebev-tiny").eval()
    with torch.no_grad():
        both = model(images)
        second = model(images[1:])
    torch.testing.assert_close(both[1:], second, atol=1e-4, rtol=1e-4)
    assert not torch.allclose(both[0], both[1])  # the prediction depends on the image


def test_tensorboard_writer_logs_what_training_adds(tmp_path):
    """The writer `train` opens when tensorboard is installed: its scalars read back from the event file."""
    pytest.importorskip("tensorboard")
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    from onebev_model.training import open_tensorboard

    writer = open_tensorboard(tmp_path)
    for step, loss in enumerate([0.5, 0.25], start=1):
        writer.add_scalar("train/loss", loss, step)
    writer.close()
    events = EventAccumulator(str(tmp_path / "tensorboard"))
    events.Reload()
    assert [(e.step, e.value) for e in events.Scalars("train/loss")] == [(1, 0.5), (2, 0.25)]


def test_tensorboard_that_cannot_open_is_a_one_line_warning(tmp_path, monkeypatch):
    pytest.importorskip("tensorboard")
    import torch.utils.tensorboard

    from onebev_model.training import open_tensorboard

    def broken(log_dir: str):
        raise TypeError("Descriptors cannot be created directly.\nIf this call came from a _pb2.py file ...")

    monkeypatch.setattr(torch.utils.tensorboard, "SummaryWriter", broken)
    with pytest.warns(UserWarning) as warned:
        assert open_tensorboard(tmp_path) is None
    assert [str(w.message) for w in warned] == [
        "TensorBoard logging is off: TypeError: Descriptors cannot be created directly."]


def test_an_imported_checkpoint_is_not_resumed(tmp_path):
    """Imported weights come without optimiser, schedule or counters: ``--resume`` has nothing to continue."""
    source = save_authors_checkpoint(tmp_path / "authors.pth", authors_state(tiny_network()))
    last = tmp_path / "run" / "last.pt"
    write_checkpoint(read_authors_checkpoint(source), last, training_preset="tiny", dataset="nuscenes-360",
                     classes=NUSCENES_CLASSES)
    toy = write_toy_shards(tmp_path / "toy", {"train": 2})
    refusal = (f"{last}: holds no optimiser state to continue from (an imported checkpoint has none); "
               "start a new run in another folder")
    with pytest.raises(OneBevError) as from_the_cli:  # onebev-train --resume reads the run's config first
        saved_config(last.parent)
    with pytest.raises(OneBevError) as from_train:
        train(toy, last.parent, Checkpoint.load(last).train_config, device="cpu", resume=True)
    assert str(from_the_cli.value) == str(from_train.value) == refusal
    assert sorted(p.name for p in last.parent.iterdir()) == ["last.pt"]


OVERFIT_INPUT = (48, 768)
AREA_CLASSES = ("drivable_area", "ped_crossing", "walkway", "carpark_area")
OVERFIT_RUN = {
    # 2 frames x 8 copies, batch 2: 8 steps an epoch, 480 in all; the mirror augmentation doubles the views, so
    # a network that ignores its image, or labels that do not follow the mirror, cannot fit them.
    "epochs": "60", "warmup_epochs": "1", "cosine_epochs": "59", "lr": "5e-3", "batch_size": "2",
    "mirror_augment": "true", "input_size": f"{OVERFIT_INPUT[0]}x{OVERFIT_INPUT[1]}", "num_workers": "0",
    "train_split": "train", "val_split": "val", "eval_every": "0",
}


@pytest.fixture(scope="module")
def two_frames(tmp_path_factory) -> Path:
    """The first key frames of two scenes of the synthetic world (two locations), with their vehicles and
    pedestrians, built by the real builder and shrunk to the network input: 8 copies in ``train``, 1 in
    ``val`` (the same frames, scored unaugmented)."""
    work = tmp_path_factory.mktemp("overfit")
    make_nuscenes(work / "root", version="v1.0-mini", scenes=3, frames_per_scene=1, image_size=(400, 225))
    source = NuScenesSource(work / "root", "v1.0-mini", objects=ObjectLabels())
    assert run_build(prepare_build(source, work / "built", options=BuildOptions(workers=1),
                                   splits=["mini_train"])).manifest_written
    return shrunk_copy(work / "built", "mini_train", work / "small", OVERFIT_INPUT, {"train": 8, "val": 1})


def oracle_views(data_dir: Path, split: str) -> tuple[torch.Tensor, torch.Tensor]:
    """Every frame of ``split`` and its mirror image, read without the training pipeline: (2N, 3, H, W) float RGB
    on the 0..255 scale and (2N, C, X, Y) labels. h5py reads the shard, OpenCV decodes the panorama, and the
    mirror follows the documented frame (docs/panorama.md): column k looks at azimuth (k - W/2 - 0.5) / W * 360
    degrees, so azimuth -theta is column W + 1 - k (mod W), and the label's x (axis i) changes sign."""
    images, labels = [], []
    with h5py.File(data_dir / split / "shard-00000.h5", "r") as h5:
        for pano, bev in zip(h5["pano"], h5["bev"]):
            rgb = cv2.imdecode(np.frombuffer(pano.tobytes(), np.uint8), cv2.IMREAD_COLOR)[:, :, ::-1]
            width = rgb.shape[1]
            mirrored = rgb[:, (width + 1 - np.arange(width)) % width]
            images += [rgb, mirrored]
            labels += [bev, bev[:, ::-1, :]]
    return (torch.from_numpy(np.stack(images).transpose(0, 3, 1, 2).copy()).float(),
            torch.from_numpy(np.stack(labels).copy()).float())


@pytest.mark.slow
def test_overfit_two_frames_maps_what_they_show(two_frames, tmp_path):
    """Two frames, 480 steps (about a minute on 2 quiet cores): on both frames and their mirror images, read and
    mirrored independently of the training pipeline, every area class present is mapped at IoU >= 0.85 and
    vehicles far above the prior. It fails on a broken loss, labels misaligned with the panorama or the mirror,
    a wrong class order and a view transformation that ignores its input (each planted once, see the closing
    note of issue 25); dividers, stop lines and walkers are thinner than the tiny grid's 2 m cells."""
    torch.manual_seed(0)
    train(two_frames, tmp_path / "run", resolve("tiny", OVERFIT_RUN), device="cpu")
    saved = Checkpoint.load(tmp_path / "run" / "last.pt")
    classes = list(saved.classes)
    images, truth = oracle_views(two_frames, "val")
    model, prior = BevIoU(len(classes)), BevIoU(len(classes))
    network = saved.network()
    with torch.no_grad():
        model.update(torch.sigmoid(network(images)), truth)
    prior.update(saved.label_prior.expand_as(truth), truth)
    scores, baseline = model.summary(classes), prior.summary(classes)
    present = [c for c in AREA_CLASSES if truth[:, classes.index(c)].any()]
    assert len(present) >= 3, present
    assert {c: round(scores["iou@max"][c], 3) for c in present if scores["iou@max"][c] < 0.85} == {}
    assert scores["iou@max"]["vehicle"] >= baseline["iou@max"]["vehicle"] + 0.15, (scores, baseline)

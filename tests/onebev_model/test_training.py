"""Training behaviour of the small preset: a real forward/backward/AdamW loop on a fixed (2, 3, 64, 1024) batch."""

from __future__ import annotations

import resource

import numba
import pytest
import torch

from onebev_model import build_model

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

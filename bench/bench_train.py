"""Training throughput: data loading per worker at 180x3200 and one ``tiny`` optimiser step.

Data loading reads real-format shards (600x9600 JPEG q95 panoramas, 6x200x200 labels) written here
with the real ShardWriter, and times what one DataLoader worker does per sample: read + JPEG decode +
bilinear resize to 180x3200 + RGB tensor + label. The bare JPEG decode is measured in the same
process as the baseline. The training step is forward + focal loss + backward + AdamW at the tiny
preset's input (64x1024), batch 2, fp32 on the CPU.

Run: ``.venv/bin/python bench/bench_train.py [--quick]``.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import torch
from benchlib import load_average

from onebev_model import OneBEV
from onebev_model.data import ShardDataset, collate
from onebev_model.training_config import PRESETS
from stitcher.classes import NUSCENES_CLASSES
from stitcher.formats.shards import ShardReader, ShardWriter
from stitcher.stitching.panorama import PANO_HEIGHT, PANO_WIDTH
from stitcher.synth.procedural_shards import photo_like_panorama

PAPER_INPUT = PRESETS["nuscenes-360"].model.input_size


def write_shard(path: Path, frames: int) -> None:
    rng = np.random.default_rng(0)
    with ShardWriter(path, dataset="nuscenes-360", split="train", classes=NUSCENES_CLASSES) as writer:
        for k in range(frames):
            jpeg = cv2.imencode(".jpg", photo_like_panorama(rng, PANO_HEIGHT, PANO_WIDTH),
                                [cv2.IMWRITE_JPEG_QUALITY, 95])[1].tobytes()
            bev = (rng.random((len(NUSCENES_CLASSES), 200, 200)) < 0.2).astype(np.uint8)
            writer.append(pano=jpeg, bev=bev, frame_id=f"f{k}", scene="s", timestamp=k)
        writer.commit()


def per_second(work: Callable[[int], object], count: int, repeats: int) -> tuple[float, float]:
    """Rates of calling ``work(i)`` for i in range(count): best of ``repeats`` (steady), and over all of them."""
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        for i in range(count):
            work(i)
        times.append(time.perf_counter() - start)
    return count / min(times), count * repeats / sum(times)


def bench_loading(frames: int, repeats: int) -> list[tuple[str, str]]:
    cv2.setNumThreads(1)  # as in a DataLoader worker (onebev_model.data.worker_init)
    with tempfile.TemporaryDirectory() as folder:
        shard = Path(folder) / "shard-00000.h5"
        write_shard(shard, frames)
        reader = ShardReader(shard)
        encoded = [np.frombuffer(reader.pano_bytes(i), dtype=np.uint8) for i in range(frames)]
        dataset = ShardDataset([(shard, frames)], NUSCENES_CLASSES, PAPER_INPUT)
        decode = per_second(lambda i: cv2.imdecode(encoded[i], cv2.IMREAD_COLOR), frames, repeats)
        sample = per_second(lambda i: dataset[i], frames, repeats)
        megabytes = statistics.mean(len(e) for e in encoded) / 1e6
    size = f"{PAPER_INPUT[0]}x{PAPER_INPUT[1]}"
    return [
        (f"JPEG decode 600x9600 only (baseline, {megabytes:.1f} MB/frame)",
         f"{decode[0]:.1f} /s steady, {decode[1]:.1f} /s whole run"),
        (f"sample: read + decode + resize to {size} + labels",
         f"{sample[0]:.1f} /s steady ({sample[0] / decode[0]:.2f}x baseline), {sample[1]:.1f} /s whole run"),
    ]


def bench_step(steps: int) -> list[tuple[str, str]]:
    cfg = PRESETS["tiny"]
    torch.manual_seed(0)
    model = OneBEV(cfg.model).train()
    optimizer = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    batch = collate([{
        "image": torch.randint(0, 256, (3, *cfg.model.input_size), dtype=torch.uint8),
        "bev": (torch.rand(len(NUSCENES_CLASSES), 200, 200) < 0.2).to(torch.uint8), "index": i,
    } for i in range(2)])
    times = []
    for _ in range(steps + 1):  # the first step pays one-off allocation
        start = time.perf_counter()
        loss = model.loss(model(batch["image"]), batch["bev"])
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)
        times.append(time.perf_counter() - start)
    step, whole = statistics.median(times[1:]), statistics.fmean(times)
    size = f"{cfg.model.input_size[0]}x{cfg.model.input_size[1]}"
    return [(f"tiny train step, batch 2, {size}, {torch.get_num_threads()} threads (median of {steps})",
             f"{step:.2f} s ({2 / step:.2f} samples/s) steady; whole run, first step included: {2 / whole:.2f} "
             f"samples/s")]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer frames and steps")
    args = parser.parse_args()
    frames, repeats, steps = (6, 1, 2) if args.quick else (24, 3, 5)
    print(load_average("start"))
    rows = bench_loading(frames, repeats) + bench_step(steps)
    width = max(len(name) for name, _ in rows)
    print(f"{'measure':<{width}}  result")
    for name, value in rows:
        print(f"{name:<{width}}  {value}")
    print(load_average("end"))


if __name__ == "__main__":
    main()

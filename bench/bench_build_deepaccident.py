"""Whole-build speed of ``onebev-build deepaccident`` on synthetic 1600x900 frames, against two stitch floors.

Same measurements as ``bench_build.py`` (its ``run``: floor, stages, builds), on the DeepAccident source, plus
the two per-frame costs this source adds: planning (a calib pickle per frame) and the BEV label
(a 1200x1200 npz), the label timed against the reference order of work (one-hot of 17 tags, then
a 17-channel resize) in the same process.

    .venv/bin/python bench/bench_build_deepaccident.py [--quick]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
from bench_build import run
from benchlib import load_average

from stitcher.classes import DEEPACCIDENT_TAGS
from stitcher.sources.deepaccident import DeepAccidentSource, bev_labels
from stitcher.sources.deepaccident_layout import read_bev_image
from stitcher.synth.deepaccident import make_deepaccident


def reference_labels(data: np.ndarray) -> np.ndarray:
    """The reference order of work: crop, rotate, one-hot all 17 tags, resize the 17 channels."""
    start, end = np.int32(np.linspace(data.shape[0] * 0.1, data.shape[0] * 0.9, 2))
    data = cv2.rotate(data[start:end, start:end], cv2.ROTATE_90_CLOCKWISE)
    onehot = (data[:, :, 2][:, :, None] == np.array(DEEPACCIDENT_TAGS)).astype(np.uint8)
    return cv2.resize(onehot, (200, 200), interpolation=cv2.INTER_NEAREST).transpose(2, 0, 1)


def mean_ms(function, items, repeats: int = 3) -> float:
    start = time.perf_counter()
    for _ in range(repeats):
        for item in items:
            function(item)
    return (time.perf_counter() - start) / (repeats * len(items)) * 1000.0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="2 scenarios x 4 frames instead of 4 x 6")
    args = parser.parse_args()
    scenarios, per_scenario = (2, 4) if args.quick else (4, 6)
    print(load_average("start"))
    with tempfile.TemporaryDirectory(prefix="bench-build-da-") as tmp:
        root = Path(tmp) / "root"
        make_deepaccident(root, scenarios_per_split={"train": scenarios - 1, "val": 1},
                          frames_per_scenario=per_scenario, image_size=(1600, 900), bev_size=1200)
        source = DeepAccidentSource(root)
        start = time.perf_counter()
        frames = [f for split in source.plan(source.default_splits()).values() for f in split]
        plan_ms = (time.perf_counter() - start) / len(frames) * 1000.0
        bev = [read_bev_image(f.label_key.bev_path) for f in frames]
        fast, reference = mean_ms(bev_labels, bev), mean_ms(reference_labels, bev)
        read = mean_ms(lambda f: read_bev_image(f.label_key.bev_path), frames, repeats=1)
        run(source, Path(tmp))
    print(f"per frame: plan {plan_ms:.2f} ms (calib pickle + rig reuse); BEV npz read {read:.1f} ms; "
          f"label {fast:.2f} ms vs reference one-hot-then-resize {reference:.2f} ms ({reference / fast:.1f}x)")
    print(load_average("end"))


if __name__ == "__main__":
    main()

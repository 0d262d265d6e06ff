"""Does training learn the view? The tiny preset on a varied synthetic world, scored on held-out scenes.

Synthesises (once per size, kept in ``OUT/data-SCENESxFRAMES``) a nuScenes v1.0-trainval root (``--scenes``, about two thirds in the devkit's ``train`` split and
one third in ``val``: different scenes, so different districts and layouts), builds it with ``--classes
map+objects``, trains the ``tiny`` preset on ``train`` for ``--epochs`` and scores ``val`` every
``--eval-every`` epochs. ``val`` is held out: it is only scored (``keep_best`` off: no best.pt, nothing is
selected on it), and the prior baseline (each class's mean ``train`` mask as a constant prediction) is scored
on the same frames. Writes ``OUT/learning.json`` (the curve, the final per-class table, the class pixel
ratios of ``val``, timings) and ``OUT/learning.png``, and prints the curve and the final table.

Target (issue 25): held-out mIoU@max >= 2x the prior's, and every class with >= 1 % of the held-out pixels
above its prior IoU.

Run: ``.venv/bin/python bench/bench_learning.py [--quick] [--out DIR]`` (``make bench-learning``; the default
run, 6 epochs of 440 steps, takes about 25 minutes on 2 quiet cores, ``--quick`` a few).
"""

from __future__ import annotations

import argparse
import json
import shutil
import time
from pathlib import Path

from benchlib import load_average

from onebev_model.training import train
from onebev_model.training_config import resolve
from stitcher.build import BuildOptions, prepare_build, run_build
from stitcher.reports.preview import learning_chart
from stitcher.reports.stats import shard_set_stats
from stitcher.sources.nuscenes import NuScenesSource
from stitcher.sources.nuscenes_objects import ObjectLabels
from stitcher.synth.nuscenes import make_nuscenes

MIN_PIXEL_SHARE = 0.01


def synthesise_and_build(data: Path, scenes: int, frames_per_scene: int, workers: int) -> dict[str, float]:
    """DATA/raw (the synthetic root) and DATA/n360 (its shards), each skipped when already complete."""
    seconds = {}
    if not (data / "raw" / "v1.0-trainval" / "scene.json").exists():
        start = time.perf_counter()
        shutil.rmtree(data / "raw", ignore_errors=True)
        make_nuscenes(data / "raw", version="v1.0-trainval", scenes=scenes, frames_per_scene=frames_per_scene)
        seconds["synth_s"] = time.perf_counter() - start
    start = time.perf_counter()
    source = NuScenesSource(data / "raw", "v1.0-trainval", objects=ObjectLabels())
    run_build(prepare_build(source, data / "n360", options=BuildOptions(workers=workers, shard_size=64),
                            splits=["train", "val"]))
    seconds["build_s"] = time.perf_counter() - start
    return seconds


def report(out: Path, data: Path, run: Path, seconds: dict[str, float]) -> dict:
    """OUT/learning.json and OUT/learning.png from the run's evaluations on the shards in DATA/n360; prints the
    curve and the final table."""
    record = json.loads((run / "config.json").read_text())
    classes = record["classes"]
    curve = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines() if line]
    share = dict(zip(classes, shard_set_stats(data / "n360", "val").counts.pixel_ratio.tolist()))
    last = curve[-1]
    judged = [c for c in classes if share[c] >= MIN_PIXEL_SHARE]
    result = {
        "train_frames": shard_set_stats(data / "n360", "train").splits["train"].frames,
        "val_frames": last["frames"], "steps": last["step"], "seconds": seconds,
        "curve": [{"step": r["step"], "epoch": r["epoch"], "miou@max": r["miou@max"], "iou@max": r["iou@max"],
                   "rings": {ring: v["miou@max"] for ring, v in r.get("rings", {}).items()}} for r in curve],
        "final": {"miou@max": last["miou@max"], "miou@0.5": last["miou@0.5"], "iou@max": last["iou@max"],
                  "iou@0.5": last["iou@0.5"], "prior_miou@max": last["prior_miou@max"],
                  "prior_iou@max": last["prior_iou@max"]},
        "val_pixel_ratio": share,
        "target": {"ratio": last["miou@max"] / max(last["prior_miou@max"], 1e-9),
                   "classes_judged": judged,
                   "classes_not_above_prior": [c for c in judged if last["iou@max"][c] <= last["prior_iou@max"][c]]},
    }
    (out / "learning.json").write_text(json.dumps(result, indent=2) + "\n")
    learning_chart(record["dataset"], classes, curve, out / "learning.png",
                   f"tiny preset, {result['train_frames']} train frames; held-out val ({last['frames']} frames)")
    print(f"{'step':>7} {'epoch':>6} {'mIoU@max':>9} {'prior':>7} {'ratio':>6}")
    for r in curve:
        print(f"{r['step']:>7} {r['epoch']:>6} {100 * r['miou@max']:>9.1f} {100 * r['prior_miou@max']:>7.1f} "
              f"{r['miou@max'] / max(r['prior_miou@max'], 1e-9):>6.2f}")
    print(f"\n{'class':<15} {'pixels %':>9} {'IoU@max':>8} {'prior':>7} {'IoU@0.5':>8}")
    for c in classes:
        print(f"{c:<15} {100 * share[c]:>9.2f} {100 * last['iou@max'][c]:>8.1f} {100 * last['prior_iou@max'][c]:>7.1f} "
              f"{100 * last['iou@0.5'][c]:>8.1f}")
    target = result["target"]
    print(f"\nheld-out mIoU@max {100 * last['miou@max']:.1f} vs prior {100 * last['prior_miou@max']:.1f}: "
          f"{target['ratio']:.2f}x (target >= 2x); classes with >= 1 % of the pixels not above their prior: "
          f"{', '.join(target['classes_not_above_prior']) or 'none'}")
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("bench-out/learning"))
    parser.add_argument("--scenes", type=int, default=66, help="synthetic trainval scenes (2/3 train, 1/3 val)")
    parser.add_argument("--frames-per-scene", type=int, default=20)
    parser.add_argument("--epochs", type=int, default=6)
    parser.add_argument("--eval-every", type=int, default=1)
    parser.add_argument("--workers", type=int, default=2, help="build workers")
    parser.add_argument("--quick", action="store_true", help="9 scenes of 8 frames, 3 epochs: checks the chain")
    args = parser.parse_args()
    if args.quick:
        args.scenes, args.frames_per_scene, args.epochs, args.eval_every = 9, 8, 3, 1
    print(load_average("start"))
    data = args.out / f"data-{args.scenes}x{args.frames_per_scene}"  # kept between runs of the same size
    seconds = synthesise_and_build(data, args.scenes, args.frames_per_scene, args.workers)
    run = args.out / "run"
    shutil.rmtree(run, ignore_errors=True)  # a fresh curve every time
    cfg = resolve("tiny", {"train_split": "train", "val_split": "val", "epochs": str(args.epochs),
                           "warmup_epochs": "0.25", "cosine_epochs": str(args.epochs - 0.25),
                           "eval_every": str(args.eval_every), "keep_best": "false"})
    start = time.perf_counter()
    train(data / "n360", run, cfg, device="cpu")
    seconds["train_s"] = time.perf_counter() - start
    report(args.out, data, run, seconds)
    print(", ".join(f"{name} {value:.0f}" for name, value in seconds.items()))
    print(load_average("end"))


if __name__ == "__main__":
    main()

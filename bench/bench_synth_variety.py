"""How much onebev-synth's nuScenes scenes differ in layout: mean pairwise label IoU across scenes and within one.

Run: ``.venv/bin/python bench/bench_synth_variety.py [--quick] [--version V] [--scenes N] [--frames-per-scene F]
[--seed S] [--data BUILT]``. By default it synthesises the demo's root (v1.0-mini: 10 scenes of 24 key frames; 8
with ``--quick``) with small camera images, since labels need no pixels, and labels every key frame with the
builder's own map rasterisation (``stitcher.synth.variety.root_labels``); ``--data`` reads a built benchmark's
shards instead, its object classes included. Prints per class the mean IoU of the frame pairs of one scene
(within) and of two different scenes (across), their ratio, the across figure of the scenes' first frames alone,
and the means over the classes. Scenes that repeat one layout score across close to within; held-out scenes
test generalisation where across is far below it.
"""

from __future__ import annotations

import argparse
import tempfile
import time

import numpy as np
from benchlib import load_average

from stitcher.synth.nuscenes import make_nuscenes
from stitcher.synth.variety import Variety, label_variety, root_labels, shard_labels


def first_frames(labels: np.ndarray, scenes: list[str]) -> tuple[np.ndarray, list[str]]:
    """The first listed frame of each scene (frames are listed in time order within a scene)."""
    first = [scenes.index(name) for name in dict.fromkeys(scenes)]
    return labels[first], [scenes[i] for i in first]


def table(variety: Variety, first: Variety) -> list[str]:
    rows = [f"{'class':<18} {'within':>7} {'across':>7} {'across/within':>14} {'across, first frames':>21}"]
    figures = [*zip(variety.classes, variety.within, variety.across, first.across),
               ("mean over classes", variety.mean(variety.within), variety.mean(variety.across),
                first.mean(first.across))]
    for name, within, across, first_across in figures:
        rows.append(f"{name:<18} {within:>7.3f} {across:>7.3f} {across / within:>14.2f} {first_across:>21.3f}")
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="8 key frames per scene instead of 24")
    parser.add_argument("--version", default="v1.0-mini", help="table folder and split names (default v1.0-mini)")
    parser.add_argument("--scenes", type=int, default=None, help="scenes to synthesise (default: all 10 of mini)")
    parser.add_argument("--frames-per-scene", type=int, default=None, help="key frames per scene (default 24)")
    parser.add_argument("--seed", type=int, default=0, help="world seed (default 0, the demo's)")
    parser.add_argument("--data", default=None, help="a built benchmark to read instead of synthesising a root")
    args = parser.parse_args()
    print(load_average("start"))
    start = time.perf_counter()
    if args.data is not None:
        labels, scenes, classes = shard_labels(args.data)
        source = f"the shards of {args.data}"
    else:
        frames = args.frames_per_scene or (8 if args.quick else 24)
        with tempfile.TemporaryDirectory() as root:
            make_nuscenes(root, seed=args.seed, version=args.version, scenes=args.scenes, frames_per_scene=frames,
                          image_size=(64, 36))
            labels, scenes, classes = root_labels(root, args.version)
        source = f"onebev-synth nuscenes --version {args.version} --seed {args.seed} ({frames} key frames a scene)"
    variety = label_variety(labels, scenes, classes)
    first = label_variety(*first_frames(labels, scenes), classes)
    print(f"{len(scenes)} frames of {len(set(scenes))} scenes from {source}: {variety.pairs_within} frame pairs "
          f"within a scene, {variety.pairs_across} across scenes, {first.pairs_across} across first frames "
          f"({time.perf_counter() - start:.0f} s)")
    print("\n".join(table(variety, first)))
    print(load_average("end"))


if __name__ == "__main__":
    main()

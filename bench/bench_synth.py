"""How long onebev-synth takes per frame: nuScenes at the default and at 1600x900, DeepAccident.

Run: ``.venv/bin/python bench/bench_synth.py [--quick]``. Prints one table row per case; the
first (untimed) warm-up run loads or compiles the numba ray caster.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from stitcher.synth import make_deepaccident, make_nuscenes


def _timed(make, **kwargs) -> tuple[int, float]:
    with tempfile.TemporaryDirectory() as out:
        start = time.perf_counter()
        summary = make(Path(out), **kwargs)
        return summary.get("samples", summary.get("frames")), time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true", help="fewer frames per case")
    args = parser.parse_args()
    frames = 2 if args.quick else 8
    _timed(make_nuscenes, scenes=1, frames_per_scene=1, image_size=(64, 36))  # warm-up
    cases = [
        ("nuscenes 400x225", make_nuscenes, dict(scenes=2, frames_per_scene=frames // 2 or 1)),
        ("nuscenes 1600x900", make_nuscenes, dict(scenes=1, frames_per_scene=2, image_size=(1600, 900))),
        ("nuscenes 400x225 + gt pano", make_nuscenes, dict(scenes=1, frames_per_scene=1)),
        ("deepaccident 1600x900", make_deepaccident,
         dict(scenarios_per_split={"train": 1}, frames_per_scenario=1 if args.quick else 3)),
    ]
    print(f"{'case':<30} {'frames':>6} {'seconds':>8} {'frames/s':>9}")
    for name, make, kwargs in cases:
        with tempfile.TemporaryDirectory() as pano:
            count, seconds = _timed(make, **kwargs, **({"gt_pano_dir": pano} if "gt pano" in name else {}))
        print(f"{name:<30} {count:>6} {seconds:>8.2f} {count / seconds:>9.2f}")


if __name__ == "__main__":
    main()

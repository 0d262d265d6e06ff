"""How long onebev-synth takes: whole datasets per frame, and the ray caster per image.

Run: ``.venv/bin/python bench/bench_synth.py [--quick]``. Prints one table row per case; the
first (untimed) warm-up run loads or compiles the numba ray caster. Dataset rows time
``make_nuscenes`` / ``make_deepaccident`` end to end (world, map, rendering, encoding, tables);
render rows time the caster alone on one prepared ``Scene``: a 1600x900 camera (the six real
cameras in turn) and the ideal 600x9600 panorama. The machine may be shared: compare rows of
runs made back to back, as ratios.
"""

from __future__ import annotations

import argparse
import math
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

from benchlib import load_average

from stitcher.synth.deepaccident import make_deepaccident
from stitcher.synth.nuscenes import make_nuscenes
from stitcher.synth.render import Scene, render_camera, render_panorama
from stitcher.synth.rig import nuscenes_rig
from stitcher.synth.world import make_world


def _timed_make(make, **kwargs) -> tuple[int, float, float | None]:
    """(frames, seconds, None) of one whole dataset written end to end."""
    with tempfile.TemporaryDirectory() as out:
        start = time.perf_counter()
        summary = make(Path(out), **kwargs)
        return summary.get("samples", summary.get("frames")), time.perf_counter() - start, None


def _timed_pano_make() -> tuple[int, float, float | None]:
    with tempfile.TemporaryDirectory() as pano:
        return _timed_make(make_nuscenes, scenes=1, frames_per_scene=1, gt_pano_dir=pano)


def _timed_renders(count: int, render: Callable[[int], object]) -> tuple[int, float, float | None]:
    """(images, seconds, images/s after the first image) of ``count`` renders (steady: None for one image)."""
    start = time.perf_counter()
    render(0)
    first = time.perf_counter()
    for k in range(1, count):
        render(k)
    end = time.perf_counter()
    return count, end - start, (count - 1) / (end - first) if count > 1 else None


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true", help="fewer frames per case")
    args = parser.parse_args()
    frames = 2 if args.quick else 8
    print(load_average("start"))
    _timed_make(make_nuscenes, scenes=1, frames_per_scene=1, image_size=(64, 36))  # warm-up
    world = make_world("singapore-onenorth", 0)
    scene, rig = Scene(world), nuscenes_rig((1600, 900))
    front = rig[3].rotation[:, 2]
    front_yaw = math.atan2(front[1], front[0])

    def camera(k: int) -> object:
        return render_camera(scene, rig[k % 6], world.pose_at(100.0 + 20.0 * (k // 6)))

    def panorama(k: int) -> object:
        return render_panorama(scene, rig.mean_translation, front_yaw, world.pose_at(100.0 + 20.0 * k))

    cases = [
        ("nuscenes 400x225", lambda: _timed_make(make_nuscenes, scenes=2, frames_per_scene=frames // 2 or 1)),
        ("nuscenes 1600x900", lambda: _timed_make(make_nuscenes, scenes=1, frames_per_scene=2,
                                                  image_size=(1600, 900))),
        ("nuscenes 400x225 + gt pano", _timed_pano_make),
        ("deepaccident 1600x900", lambda: _timed_make(make_deepaccident, scenarios_per_split={"train": 1},
                                                      frames_per_scenario=1 if args.quick else 3)),
        ("render camera 1600x900", lambda: _timed_renders(6 if args.quick else 12, camera)),
        ("render panorama 600x9600", lambda: _timed_renders(1 if args.quick else 3, panorama)),
    ]
    print("items: frames or images; whole: all of the row's items, the first included; steady: after the first")
    print(f"{'case':<30} {'items':>6} {'seconds':>8} {'items/s whole':>14} {'items/s steady':>15}")
    for name, run in cases:
        count, seconds, steady = run()
        steady_text = "-" if steady is None else f"{steady:.2f}"
        print(f"{name:<30} {count:>6} {seconds:>8.2f} {count / seconds:>14.2f} {steady_text:>15}", flush=True)
    print(load_average("end"))


if __name__ == "__main__":
    main()

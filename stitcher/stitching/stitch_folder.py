"""``onebev-stitch``: panoramas of a user's own rig from a folder of camera images.

See docs/panorama.md ("Your own rig").

Images are read from ``IMAGES/<camera>/<frame>.<jpg|png>``; a frame is a name some camera has, and it
must be there for every camera (or is skipped with ``skip_bad``). Each frame's panorama is written as
``OUT/<frame>.jpg`` (or ``.png``), atomically, in the calibrated geometry; ``OUT/stitch.json`` records
the rig, the geometry and its coverage and the frames. A rerun resumes: panoramas already written are
kept, provided the rig and the options are the ones ``OUT/.stitch-plan.json`` recorded.
"""

from __future__ import annotations

import json
import multiprocessing
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numba

from stitcher.errors import ConfigError, DataError
from stitcher.formats.atomic import make_folder, write_bytes_atomic, write_text_atomic
from stitcher.formats.codec import CODECS, decode_image, encode_panorama
from stitcher.stitching.camera import Rig
from stitcher.stitching.geometry import CalibratedGeometry
from stitcher.stitching.lut import get_lookup_table
from stitcher.stitching.rig_file import rig_document

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")
PANORAMA_SUFFIX = {"jpeg": ".jpg", "png": ".png"}
PLAN_FILE, SUMMARY_FILE = ".stitch-plan.json", "stitch.json"
Progress = Callable[[int, int], None]  # (frames stitched, frames skipped) since the last call


@dataclass(frozen=True)
class StitchOptions:
    """How to stitch: the geometry (calibrated, with its radius), the encoding, workers, cache, bad frames."""

    geometry: CalibratedGeometry = field(default_factory=CalibratedGeometry)
    codec: str = "jpeg"
    quality: int = 95
    workers: int = 1
    cache_dir: Path | None = None
    skip_bad: bool = False

    def plan_record(self, rig: Rig) -> dict[str, Any]:
        """What a resumed run must share with the first (the panoramas depend on nothing else)."""
        return {"rig": rig.fingerprint(), **self.geometry.manifest_entry(), "codec": self.codec,
                "quality": self.quality}


@dataclass(frozen=True)
class StitchPlan:
    """Frames found in the image folder: ``frames`` (name -> one image path per camera, rig order) and
    ``skipped`` (frame, reason) for frames missing a camera."""

    frames: dict[str, tuple[Path, ...]]
    skipped: list[tuple[str, str]]


def find_frames(rig: Rig, images_dir: Path, skip_bad: bool = False) -> StitchPlan:
    """The frames of ``images_dir``: names present for every camera of ``rig``, in sorted order.

    Raises:
        DataError: naming the folder when a camera's folder is missing or a camera has a frame twice (as
            .jpg and .png), and, unless ``skip_bad``, naming the frame and camera of an incomplete frame.
    """
    found: list[dict[str, Path]] = []
    for name in rig.names:
        folder = images_dir / name
        if not folder.is_dir():
            raise DataError(f"{folder}: no image folder for camera {name}")
        images: dict[str, Path] = {}
        for path in sorted(folder.iterdir()):
            if path.suffix.lower() in IMAGE_SUFFIXES and not path.name.startswith("."):
                if path.stem in images:
                    raise DataError(f"{path}: camera {name} has frame {path.stem} twice ({images[path.stem].name})")
                images[path.stem] = path
        found.append(images)
    frames, skipped = {}, []
    for frame in sorted(set().union(*found)):
        missing = [name for name, images in zip(rig.names, found) if frame not in images]
        if missing:
            reason = f"frame {frame}: no image for camera {missing[0]} in {images_dir / missing[0]}"
            if not skip_bad:
                raise DataError(f"{reason} (such frames can be skipped)")
            skipped.append((frame, reason))
            continue
        frames[frame] = tuple(images[frame] for images in found)
    if not frames and not skipped:
        raise DataError(f"{images_dir}: no images (expected {images_dir}/<camera>/<frame>.jpg or .png)")
    return StitchPlan(frames, skipped)


def check_plan(out_dir: Path, record: dict[str, Any]) -> None:
    """Record the run's rig and options in ``out_dir``, or check them against an earlier run's (resume).

    Raises:
        DataError: naming the folder and the first differing setting.
    """
    path = out_dir / PLAN_FILE
    if path.exists():
        try:
            earlier = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            earlier = None
        if earlier != record:
            key = next((k for k in record if not isinstance(earlier, dict) or earlier.get(k) != record[k]), "plan")
            before = earlier.get(key) if isinstance(earlier, dict) else "unreadable"
            raise DataError(f"{out_dir}: panoramas of another run ({key} {before!r}, now {record[key]!r}); "
                            f"write into another folder or remove it")
        return
    make_folder(out_dir)
    write_text_atomic(path, json.dumps(record, indent=1, sort_keys=True) + "\n")


def panorama_path(out_dir: Path, frame: str, codec: str) -> Path:
    return out_dir / f"{frame}{PANORAMA_SUFFIX[codec]}"


def stitch_frame(rig: Rig, options: StitchOptions, paths: tuple[Path, ...], out_path: Path) -> None:
    """Stitch one frame's images into ``out_path`` (the rig's table from the cache, built once per process).

    Raises:
        DataError: naming the image that is missing, corrupt or of the wrong size.
    """
    table = get_lookup_table(rig, options.geometry, cache_dir=options.cache_dir, on_cache_error=lambda error: None)
    frame = paths[0].stem
    images = []
    for path, name in zip(paths, rig.names):
        try:
            images.append(decode_image(path))
        except DataError as error:
            raise DataError(f"frame {frame}: camera {name}: {error}") from None
    try:
        pano = table.stitch(images)
    except DataError as error:  # "camera NAME: image is WxH but the calibration is for ..."
        raise DataError(f"frame {frame}: {error}") from None
    write_bytes_atomic(out_path, encode_panorama(pano, options.codec, options.quality))


def _stitch_in_worker(rig: Rig, options: StitchOptions, frame: str, paths: tuple[Path, ...],
                      out_path: str) -> tuple[str, str | None]:
    """One frame in a worker process: (frame, None) or (frame, the reason it is bad)."""
    cv2.setNumThreads(1)
    numba.set_num_threads(1)
    try:
        stitch_frame(rig, options, paths, Path(out_path))
    except DataError as error:
        return frame, str(error)
    return frame, None


def stitch_folder(rig: Rig, images_dir: Path, out_dir: Path, options: StitchOptions,
                  progress: Progress | None = None) -> dict[str, Any]:
    """Stitch every frame of ``images_dir`` not yet in ``out_dir``; returns what ``OUT/stitch.json`` records.

    The table is built (or loaded from the cache) before any frame; ``options.workers`` processes then
    stitch the frames. A bad frame stops the run (panoramas written so far stay) unless ``skip_bad``.

    Raises:
        ConfigError: an unknown codec.
        DataError: a bad folder, image or earlier run (see :func:`find_frames`, :func:`check_plan`).
    """
    if options.codec not in CODECS:
        raise ConfigError("codec", options.codec, f"choose from {', '.join(CODECS)}")
    plan = find_frames(rig, images_dir, options.skip_bad)
    check_plan(out_dir, options.plan_record(rig))
    table = get_lookup_table(rig, options.geometry, cache_dir=options.cache_dir, on_cache_error=lambda error: None)
    skipped = [{"frame": frame, "reason": reason} for frame, reason in plan.skipped]
    if progress is not None and skipped:
        progress(0, len(skipped))
    todo = {frame: panorama_path(out_dir, frame, options.codec) for frame in plan.frames}
    done = [frame for frame, path in todo.items() if path.exists()]
    if progress is not None and done:
        progress(len(done), 0)
    pending = [frame for frame in todo if frame not in done]

    def finished(frame: str, problem: str | None) -> None:
        if problem is None:
            done.append(frame)
        elif options.skip_bad:
            skipped.append({"frame": frame, "reason": problem})
        else:
            raise DataError(problem)
        if progress is not None:
            progress(int(problem is None), int(problem is not None))

    if options.workers > 1 and len(pending) > 1:
        context = multiprocessing.get_context("forkserver")
        with ProcessPoolExecutor(min(options.workers, len(pending)), mp_context=context) as pool:
            futures = [pool.submit(_stitch_in_worker, rig, options, frame, plan.frames[frame], str(todo[frame]))
                       for frame in pending]
            try:
                for future in as_completed(futures):
                    finished(*future.result())
            except BaseException:
                for future in futures:
                    future.cancel()
                raise
    else:
        for frame in pending:
            try:
                stitch_frame(rig, options, plan.frames[frame], todo[frame])
                finished(frame, None)
            except DataError as error:
                finished(frame, str(error))
    summary = {**options.plan_record(rig), "seen_fraction": round(table.seen_fraction, 6),
               "panorama": {"height": table.pano_size[0], "width": table.pano_size[1]},
               "frames": sorted(done), "skipped": sorted(skipped, key=lambda item: item["frame"]),
               "images": str(images_dir.resolve()), "rig_file": rig_document(rig)}
    write_text_atomic(out_dir / SUMMARY_FILE, json.dumps(summary, indent=1, sort_keys=True) + "\n")
    return summary


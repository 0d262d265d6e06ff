"""Check a shard folder (a build, an import or a copy of either) against its own ``manifest.json``.

A manifest records each shard's sha256 and frame count, the classes, the panorama size and the label
grid (docs/shards.md). :func:`verify_shard_set` recomputes every shard's sha256 and reads every
shard's attributes and datasets back, so a copy that lost, truncated or changed a file is found;
``deep`` also decodes every panorama (:func:`stitcher.formats.codec.decode_panorama`, what training reads) and
reads every label, to name the frames a damaged shard can no longer give. The sha256 finds any changed
byte; decoding finds only the damage a JPEG decoder notices, so a shard whose sha256 differs is
untrustworthy even when each of its frames still decodes.

Shards are checked on a pool of threads: hashing, file reads and JPEG decoding release the GIL.
"""

from __future__ import annotations

import json
import threading
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

from stitcher.classes import CLASS_SETS, DEEPACCIDENT_CLASSES
from stitcher.errors import ConfigError, DataError
from stitcher.formats.codec import decode_panorama
from stitcher.formats.shards import MANIFEST_NAME, ShardReader, file_sha256, read_manifest

# The class lists each benchmark can have; a dataset not named here is only checked for consistency.
KNOWN_CLASSES = {
    "nuscenes-360": tuple(list(class_set.classes) for class_set in CLASS_SETS.values()),
    "deepaccident-360": (list(DEEPACCIDENT_CLASSES),),
}

Progress = Callable[[int], None]
"""Called with the number of frames checked since the previous call (from any thread, one at a time)."""


@dataclass(frozen=True)
class Problem:
    """One thing wrong: the file (relative to the shard folder), the frame index where there is one, what."""

    file: str
    frame: int | None
    what: str

    def __str__(self) -> str:
        return self.located(Path())

    def located(self, out_dir: Path) -> str:
        """``OUT/FILE: frame N: what`` (no frame part where there is no frame)."""
        frame = "" if self.frame is None else f": frame {self.frame}"
        return f"{out_dir / self.file}{frame}: {self.what}"


@dataclass
class SplitVerdict:
    """What was found in one split's shards against what the manifest lists for it."""

    split: str
    listed_frames: int
    listed_scenes: int
    shards: int
    frames: int = 0  # frames found in the shards that could be opened
    scenes: set[str] = field(default_factory=set)
    problems: list[Problem] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.problems


@dataclass
class Verification:
    """The outcome of :func:`verify_shard_set`: manifest-level problems, then one verdict per split."""

    out_dir: Path
    dataset: str
    deep: bool
    problems: list[Problem]
    splits: dict[str, SplitVerdict]

    @property
    def ok(self) -> bool:
        return not self.problems and all(split.ok for split in self.splits.values())

    @property
    def frames(self) -> int:
        return sum(split.listed_frames for split in self.splits.values())

    def all_problems(self) -> list[Problem]:
        return [*self.problems, *(p for split in self.splits.values() for p in split.problems)]


@dataclass(frozen=True)
class _Expected:
    """What every shard must hold, from the manifest."""

    dataset: str
    classes: tuple[str, ...]
    bev: tuple[int, int, int]
    pano: tuple[int, int, int]


@dataclass
class _ShardResult:
    frames: int = 0
    scenes: set[str] = field(default_factory=set)
    problems: list[Problem] = field(default_factory=list)


def _one_line(text: str) -> str:
    """A message on one line (HDF5 errors carry newlines)."""
    return " ".join(text.split())


def _what(error: DataError, path: Path, frame: int | None = None) -> str:
    """The error's message without the ``PATH: `` and ``frame N: `` its raiser put first."""
    text = _one_line(str(error))
    for prefix in (f"{path}: ", f"frame {frame}: "):
        text = text.removeprefix(prefix)
    return text


def _class_problems(manifest: dict) -> list[Problem]:
    known = KNOWN_CLASSES.get(manifest["dataset"])
    if known is None or manifest["classes"] in known:
        return []
    expected = " or ".join(json.dumps(classes) for classes in known)
    return [Problem(MANIFEST_NAME, None, f"classes {json.dumps(manifest['classes'])} are not the "
                                         f"{manifest['dataset']} classes {expected}")]


def _check_attributes(shard: ShardReader, split: str, expected: _Expected) -> list[str]:
    """What is wrong with an opened shard's attributes and label shape."""
    found = {"dataset": shard.dataset, "split": shard.split, "classes": shard.classes}
    wanted = {"dataset": expected.dataset, "split": split, "classes": expected.classes}
    wrong = [f"attribute {name} is {json.dumps(found[name])}, the manifest says {json.dumps(wanted[name])}"
             for name in found if found[name] != wanted[name]]
    bev = shard.bev_shape
    if bev != expected.bev:
        wrong.append(f"labels are {bev[0]} x {bev[1]} x {bev[2]} (classes x cells), the manifest says "
                     f"{expected.bev[0]} x {expected.bev[1]} x {expected.bev[2]}")
    return wrong


def _check_frame(shard: ShardReader, index: int, expected: _Expected) -> str | None:
    """What is wrong with one frame's panorama and label, or None."""
    try:
        pano = decode_panorama(shard.pano_bytes(index))
        labels = shard.bev(index)
    except DataError as error:
        return _what(error, shard.path, index)
    if pano.shape != expected.pano:
        return (f"panorama is {pano.shape[1]}x{pano.shape[0]}, the manifest says "
                f"{expected.pano[1]}x{expected.pano[0]}")
    peaks = labels.max(axis=(1, 2), initial=0)
    if peaks.max() > 1:
        worst = int(peaks.argmax())
        return f"label values must be 0 or 1, found {int(peaks[worst])} in class {expected.classes[worst]}"
    return None


def _check_shard(out_dir: Path, split: str, entry: dict, expected: _Expected, deep: bool,
                 progress: Progress) -> _ShardResult:
    """Every check of one shard listed in the manifest; reports its frames to ``progress`` as it goes."""
    result = _ShardResult()
    path = out_dir / entry["file"]

    def problem(what: str, frame: int | None = None) -> None:
        result.problems.append(Problem(entry["file"], frame, what))

    if not path.is_file():
        problem(f"missing (listed in {MANIFEST_NAME})")
        progress(entry["frames"])
        return result
    digest = file_sha256(path)
    if digest != entry["sha256"]:
        problem(f"sha256 {digest[:16]}... is not the manifest's {entry['sha256'][:16]}...: the file changed "
                "after it was written (damaged or incomplete copy)")
    reported = 0
    try:
        with ShardReader(path) as shard:
            for wrong in _check_attributes(shard, split, expected):
                problem(wrong)
            result.frames = len(shard)
            if result.frames != entry["frames"]:
                problem(f"holds {result.frames} frames, the manifest says {entry['frames']}")
            result.scenes = set(shard.scenes())
            if deep:
                for index in range(result.frames):
                    wrong = _check_frame(shard, index, expected)
                    if wrong:
                        problem(wrong, index)
                    progress(1)
                    reported += 1
    except DataError as error:
        problem(_what(error, path))
    except (OSError, ValueError, KeyError, RuntimeError) as error:  # h5py's own, on damage ShardReader does not name
        problem(f"cannot be read ({type(error).__name__}: {_one_line(str(error))})")
    progress(max(0, entry["frames"] - reported))
    return result


def verify_shard_set(out_dir: str | Path, *, deep: bool = False, workers: int = 1,
                     progress: Progress | None = None) -> Verification:
    """Check every shard ``OUT/manifest.json`` lists; see the module docstring for what is checked.

    Args:
        out_dir: the shard folder.
        deep: also decode every panorama and read every label.
        workers: threads checking shards at once.
        progress: told the frames checked (per frame with ``deep``, else per shard).

    Raises:
        ConfigError: ``workers`` below 1.
        DataError: the manifest is missing or not a valid manifest (naming the file); every other
            problem is reported in the result.
    """
    if workers < 1:
        raise ConfigError("workers", workers, "must be at least 1")
    out = Path(out_dir)
    manifest = read_manifest(out)
    bev = manifest["bev"]["size"]
    pano = manifest["panorama"]
    expected = _Expected(manifest["dataset"], tuple(manifest["classes"]),
                         bev=(len(manifest["classes"]), int(bev[0]), int(bev[1])),
                         pano=(int(pano["height"]), int(pano["width"]), 3))
    lock = threading.Lock()

    def report(frames: int) -> None:
        if progress is not None and frames:
            with lock:
                progress(frames)

    verdicts = {name: SplitVerdict(name, split["frames"], split["scenes"], len(split["shards"]))
                for name, split in manifest["splits"].items()}
    jobs = [(name, entry) for name, split in manifest["splits"].items() for entry in split["shards"]]
    with ThreadPoolExecutor(workers, thread_name_prefix="onebev-verify") as pool:
        results = list(pool.map(lambda job: _check_shard(out, *job, expected, deep, report), jobs))
    for (name, _), result in zip(jobs, results):
        verdict = verdicts[name]
        verdict.frames += result.frames
        verdict.scenes |= result.scenes
        verdict.problems += result.problems
    for verdict in verdicts.values():
        if verdict.ok and len(verdict.scenes) != verdict.listed_scenes:
            verdict.problems.append(Problem(MANIFEST_NAME, None, f"split {verdict.split}: the shards hold "
                                            f"{len(verdict.scenes)} scenes, the manifest says {verdict.listed_scenes}"))
    return Verification(out, manifest["dataset"], deep, _class_problems(manifest), verdicts)

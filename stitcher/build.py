"""The one build pipeline: a data source's planned frames -> HDF5 shards + manifest (docs/shards.md).

Stages, all driven by :func:`prepare_build` then :func:`run_build`:

1. Plan before pixels: the source lists every frame of every split; frames are cut into shards of
   ``shard_size`` (split, index in split, frame ids). A fingerprint of source, options and frame ids
   is checked against ``OUT/.build/plan.json``: a run (a resume, or another part) with a
   different fingerprint is refused instead of mixing two builds in one OUT. Preparing writes
   nothing; the plan is recorded when the build starts.
2. Part selection: the global ordinal of a shard is its position in the plan (splits in order);
   part ``I/N`` (0-based I) builds the shards with ``ordinal % N == I``.
3. Resume check: a shard is complete when its receipt ``OUT/.build/done/<split>-shard-NNNNN.json``
   matches the plan and the shard file has the size the receipt records. Shard files appear only
   by atomic rename, and receipts are written after the rename, so a killed build never leaves
   anything that passes this check half-written.
   Before the pixel work, :func:`check_free_space` compares the free space of OUT's file system with
   :func:`estimate_build`, which builds a few frames in memory (a dry run prints that estimate).
4. Each distinct rig's lookup table is built or loaded once (so workers never race to build one),
   then workers build whole shards (decode x6 -> stitch -> encode -> label per frame, with a reader
   thread fetching the next frames' files and a writer thread appending the previous frame), report
   each frame to the parent for progress, commit the shard and write its receipt. Several workers are
   processes forked from a fork server that imported the libraries once (no fork of a parent
   holding threads or the dataset tables); one worker runs in-process.
5. Whichever run finds every planned shard complete writes ``manifest.json`` from the receipts.
"""

from __future__ import annotations

import hashlib
import json
import math
import multiprocessing
import os
import queue
import time
import zlib
from collections import deque
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, ThreadPoolExecutor, wait
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numba
import numpy as np

from stitcher.errors import ConfigError, DataError, OneBevError
from stitcher.formats.atomic import stale_temporaries, write_failure, write_text_atomic
from stitcher.formats.codec import CODECS, decode_image_bytes, encode_panorama
from stitcher.formats.inputs import read_bytes
from stitcher.formats.shards import BEV_COMPRESSION, ShardWriter, make_manifest, shard_relpath, write_manifest
from stitcher.sources.base import DataSource, FrameRef
from stitcher.stitching.camera import Rig
from stitcher.stitching.camera_subset import CameraSubset
from stitcher.stitching.geometry import Geometry, PaperGeometry
from stitcher.stitching.lut import get_lookup_table
from stitcher.stitching.panorama import PANO_HEIGHT, PANO_WIDTH

STATE_DIR = ".build"
PLAN_FILE = "plan.json"
RECEIPT_DIR = "done"
_READ_AHEAD = 2  # frames whose files are read while an earlier one is computed
ESTIMATE_SAMPLES = 4  # frames built in memory for an estimate
# Shard bytes beyond the encoded panoramas and compressed labels, measured on shards of 1 to 256 frames
# (h5py 3.16, HDF5 2.0): about 15 KB a shard (superblock, object headers, chunk indices) and at most
# 400 B a frame (heap and index entries, frame id, scene, timestamp).
SHARD_OVERHEAD_BYTES = 16_000
FRAME_OVERHEAD_BYTES = 400
# Standard errors below the estimate that still exceed the free space: then the build clearly does not fit.
SPACE_CHECK_ERRORS = 3

Progress = Callable[[int, int], None]
"""Progress callback: (frames built, frames skipped) since the previous call."""
Warn = Callable[[str], None]
"""Told a one-line warning (the build goes on)."""


def available_cores() -> int:
    """Cores this process may run on (a SLURM or cgroup allocation, not the whole node)."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


@dataclass(frozen=True)
class Part:
    """Part ``index`` of ``count`` disjoint parts of one build (0-based index, e.g. a SLURM array task)."""

    index: int = 0
    count: int = 1

    def __post_init__(self) -> None:
        if not 0 <= self.index < self.count:
            raise ConfigError("part", f"{self.index}/{self.count}", "need 0 <= I < N")

    @classmethod
    def parse(cls, text: str) -> Part:
        """``"I/N"`` -> Part(I, N); raises ConfigError (field ``part``) otherwise."""
        try:
            index, count = (int(v) for v in text.split("/"))
        except ValueError:
            raise ConfigError("part", text, "expected I/N with 0 <= I < N, e.g. 0/4") from None
        return cls(index, count)

    def selects(self, ordinal: int) -> bool:
        return ordinal % self.count == self.index


@dataclass(frozen=True)
class BuildOptions:
    """Every user choice of a build. Only :meth:`content` (what ends up in the shards) is fingerprinted.

    Raises:
        ConfigError: naming the first refused field.
    """

    geometry: Geometry = PaperGeometry()
    codec: str = "jpeg"
    quality: int = 95
    shard_size: int = 256
    limit: int | None = None
    skip_bad: bool = False
    workers: int = field(default_factory=available_cores)
    part: Part = Part()
    cache_dir: Path | None = None
    cameras: CameraSubset | None = None  # None stitches every camera

    def __post_init__(self) -> None:
        if not isinstance(self.geometry, Geometry):
            raise TypeError(f"geometry must be a stitcher.stitching.geometry.Geometry (see resolve), "
                            f"got {self.geometry!r}")
        problems = {
            "codec": self.codec not in CODECS and f"choose from {', '.join(CODECS)}",
            "quality": not 1 <= self.quality <= 100 and "must be in 1..100",
            "shard_size": self.shard_size < 1 and "must be at least 1",
            "limit": self.limit is not None and self.limit < 1 and "must be at least 1",
            "workers": self.workers < 1 and "must be at least 1",
        }
        for name, problem in problems.items():
            if problem:
                raise ConfigError(name, getattr(self, name), problem)

    def content(self) -> dict[str, Any]:
        """The options that change shard contents (part, workers, skip_bad and caching do not)."""
        cameras = self.cameras.content() if self.cameras is not None else {}
        return {**self.geometry.content(), **cameras, "codec": self.codec, "quality": self.quality,
                "shard_size": self.shard_size, "limit": self.limit}


@dataclass(frozen=True, eq=False)
class ShardPlan:
    """One work unit: the frames of shard ``index`` of ``split``, at position ``ordinal`` of the plan."""

    split: str
    index: int
    ordinal: int
    frames: tuple[FrameRef, ...]
    fingerprint: str

    @property
    def relpath(self) -> str:
        return shard_relpath(self.split, self.index)

    @property
    def receipt_name(self) -> str:
        return f"{self.split}-{Path(self.relpath).stem}.json"


@dataclass(frozen=True)
class Receipt:
    """What a committed shard holds, written next to the plan after the shard's rename."""

    file: str
    fingerprint: str
    frames: int
    size: int
    sha256: str
    scenes: list[str]
    skipped: list[dict[str, str]]


@dataclass
class PreparedBuild:
    """A fixed plan plus the resume state of this part: what :func:`run_build` will do."""

    source: DataSource
    out_dir: Path
    options: BuildOptions
    splits: tuple[str, ...]
    shards: list[ShardPlan]
    todo: list[ShardPlan]
    kept: list[ShardPlan]
    fingerprint: str

    @property
    def todo_frames(self) -> int:
        return sum(len(s.frames) for s in self.todo)

    @property
    def rigs(self) -> int:
        """Distinct rigs (so lookup tables) in the whole plan."""
        return len(_distinct_rigs(_frames(self.shards)))


@dataclass(frozen=True)
class BuildEstimate:
    """Output size and build time of this part's remaining shards, from ``sampled`` frames built in memory.

    Each figure has its standard error: the spread of the sampled frames over the square root of their
    number, shrinking to 0 when every frame was sampled. The time assumes the workers scale linearly.
    """

    frames: int
    shards: int
    sampled: int
    output_bytes: float
    output_error: float
    seconds: float
    seconds_error: float
    workers: int


@dataclass(frozen=True)
class SplitSummary:
    frames: int
    scenes: int
    skipped: int
    shards: int


@dataclass(frozen=True)
class BuildSummary:
    """Outcome of one run. Per-split counts cover every complete shard in OUT, not only this run's."""

    splits: dict[str, SplitSummary]
    built_frames: int
    skipped_frames: int
    built_shards: int
    kept_shards: int
    missing_shards: int
    manifest_written: bool
    wall_s: float
    rigs: int = 0  # distinct rigs (so lookup tables) in the whole plan
    notes: tuple[str, ...] = ()  # the source's facts about its input (DataSource.notes)

    @property
    def frames_per_s(self) -> float:
        return self.built_frames / self.wall_s if self.wall_s > 0 else 0.0


def _digest(payload: Any) -> str:
    return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()


def plan_shards(frames_by_split: dict[str, list[FrameRef]], shard_size: int, base: str) -> list[ShardPlan]:
    """Cut each split's frames into consecutive shards; ``base`` seeds every shard's fingerprint."""
    shards: list[ShardPlan] = []
    for split, frames in frames_by_split.items():
        for index, start in enumerate(range(0, len(frames), shard_size)):
            chunk = tuple(frames[start:start + shard_size])
            fingerprint = _digest([base, split, index, [f.frame_id for f in chunk]])
            shards.append(ShardPlan(split, index, len(shards), chunk, fingerprint))
    return shards


def _write_json(path: Path, payload: Any) -> None:
    write_text_atomic(path, json.dumps(payload, indent=1, sort_keys=True) + "\n")


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None


def _source_entry(source: DataSource, splits: Sequence[str], options: BuildOptions) -> dict[str, Any]:
    return {**source.describe(), "splits": list(splits), "limit": options.limit}


def _check_plan(out_dir: Path, fingerprint: str, shards: list[ShardPlan], record: bool) -> None:
    """Refuse if OUT already holds a different plan; with ``record``, write the plan if it has none."""
    path = out_dir / STATE_DIR / PLAN_FILE
    existing = _read_json(path)
    if existing is not None and existing.get("fingerprint") != fingerprint:
        raise DataError(f"{out_dir}: holds a build with other input or options "
                        f"(plan {existing.get('fingerprint', '?')[:12]}, now {fingerprint[:12]}); "
                        "build into another folder or delete it")
    if existing is None and record:
        _write_json(path, {"fingerprint": fingerprint, "shards": [
            {"file": s.relpath, "fingerprint": s.fingerprint, "frames": [f.frame_id for f in s.frames]}
            for s in shards]})


def _receipt(out_dir: Path, shard: ShardPlan) -> Receipt | None:
    """The shard's receipt if the shard is complete and belongs to this plan, else None."""
    record = _read_json(out_dir / STATE_DIR / RECEIPT_DIR / shard.receipt_name)
    if not isinstance(record, dict) or record.get("fingerprint") != shard.fingerprint:
        return None
    try:
        receipt = Receipt(**record)
        complete = (out_dir / shard.relpath).stat().st_size == receipt.size
    except (TypeError, OSError):
        return None
    return receipt if complete else None


def _remove_stale_temporaries(out_dir: Path, shard: ShardPlan) -> None:
    """Delete leftovers of a killed writer of this shard (never another part's live shard).

    Raises WriteError naming the shard when its folder refuses the deletion (read-only).
    """
    final = out_dir / shard.relpath
    try:
        for path in stale_temporaries(final):
            path.unlink(missing_ok=True)
        if final.exists():  # renamed into place but its receipt never written: rebuild it
            final.unlink()
    except OSError as error:
        raise write_failure(final, error) from None


def prepare_build(source: DataSource, out_dir: str | os.PathLike, *, options: BuildOptions,
                  splits: Sequence[str] | None = None) -> PreparedBuild:
    """Plan every shard, check OUT against the plan and find this part's incomplete shards (writes nothing).

    Raises ConfigError for unknown splits or splits without frames; DataError for bad input or an OUT
    built with other options.
    """
    out = Path(out_dir).absolute()
    chosen = tuple(dict.fromkeys(splits)) if splits else source.default_splits()
    frames = source.plan(chosen, options.limit)
    if not any(frames.values()):
        raise ConfigError("splits", ",".join(chosen), "no frames to build in these splits")
    base = _digest([source.dataset, list(source.classes), _source_entry(source, chosen, options),
                    options.content()])
    shards = plan_shards(frames, options.shard_size, base)
    fingerprint = _digest([s.fingerprint for s in shards])
    _check_plan(out, fingerprint, shards, record=False)
    mine = [s for s in shards if options.part.selects(s.ordinal)]
    kept = [s for s in mine if _receipt(out, s) is not None]
    todo = [s for s in mine if s not in kept]
    return PreparedBuild(source, out, options, chosen, shards, todo, kept, fingerprint)


# ---- worker side ---------------------------------------------------------------------------------

class _Aborted(Exception):
    """Another shard failed: stop this one (its writer removes the temporary file)."""


FrameInput = bytes | list[bytes | None]
"""What a frame's pixels need from disk: a source's encoded panorama, or the six image files' bytes
(None for a dropped camera)."""


@dataclass
class _Worker:
    """Per-process state: set once per worker by :func:`_init_worker`, or in-process for one worker.

    Each shard runs as three overlapping stages: a reader thread fetches the next frames' files, this
    thread decodes, stitches, encodes and labels, and a writer thread appends the previous frame to the
    shard. File I/O and the OpenCV calls release the GIL; the compute stays on this one thread, so a
    worker keeps to about one core.
    """

    source: DataSource
    out_dir: Path
    options: BuildOptions
    report: Progress | None = None
    aborted: Callable[[], bool] | None = None
    _panorama: np.ndarray | None = field(default=None, init=False, repr=False)  # reused frame to frame

    def read(self, frame: FrameRef) -> FrameInput:
        """The frame's files (run on the reader thread). Raises DataError naming a missing file."""
        pano = self.source.panorama(frame)
        if pano is not None:
            return pano
        kept = self.options.cameras
        # A dropped camera's image is never read.
        return [read_bytes(path, "image") if kept is None or kept.keeps(index) else None
                for index, path in enumerate(frame.image_paths)]

    def frame(self, frame: FrameRef, data: FrameInput) -> tuple[bytes, np.ndarray]:
        """One frame's encoded panorama (stitched here unless the source has it encoded) and BEV label."""
        if isinstance(data, bytes):
            pano = data
        else:
            images = [None if image is None else decode_image_bytes(image, path)
                      for image, path in zip(data, frame.image_paths)]
            # a cache that cannot be written was reported by table(), which ran first for every rig
            table = get_lookup_table(frame.rig, self.options.geometry, cache_dir=self.options.cache_dir,
                                     cameras=self.options.cameras, on_cache_error=lambda error: None)
            if self._panorama is None or self._panorama.shape[:2] != table.pano_size:
                self._panorama = np.empty((*table.pano_size, 3), dtype=np.uint8)
            pano = encode_panorama(table.stitch(images, out=self._panorama), self.options.codec,
                                   self.options.quality)
        return pano, self.source.labels(frame)

    def shard(self, shard: ShardPlan) -> Receipt:
        """Build, commit and receipt one shard; bad frames are skipped or abort it (see ``skip_bad``)."""
        skipped: list[dict[str, str]] = []
        scenes: list[str] = []
        path = self.out_dir / shard.relpath
        with ShardWriter(path, dataset=self.source.dataset, split=shard.split,
                         classes=list(self.source.classes)) as writer, \
                ThreadPoolExecutor(1, thread_name_prefix="onebev-read") as reader, \
                ThreadPoolExecutor(1, thread_name_prefix="onebev-write") as appender:
            # Leaving the block waits for both threads before the writer closes (or removes) the file.
            reads = deque(reader.submit(self.read, frame) for frame in shard.frames[:_READ_AHEAD])
            appended: Future | None = None
            for position, frame in enumerate(shard.frames):
                if position + _READ_AHEAD < len(shard.frames):
                    reads.append(reader.submit(self.read, shard.frames[position + _READ_AHEAD]))
                if self.aborted is not None and self.aborted():
                    raise _Aborted
                try:
                    pano, bev = self.frame(frame, reads.popleft().result())
                except DataError as error:  # a missing/corrupt image or label of this frame
                    if not self.options.skip_bad:
                        raise DataError(str(error)) from None  # plain DataError: picklable across processes
                    skipped.append({"frame_id": frame.frame_id, "reason": str(error)})
                    self._report(0, 1)
                    continue
                if appended is not None:
                    appended.result()  # the previous frame is in the shard (or its error is raised here)
                appended = appender.submit(writer.append, pano=pano, bev=bev, frame_id=frame.frame_id,
                                           scene=frame.scene, timestamp=frame.timestamp)
                if not scenes or scenes[-1] != frame.scene:
                    scenes.append(frame.scene)
                self._report(1, 0)
            if appended is not None:
                appended.result()
            sha256 = writer.commit()
        receipt = Receipt(file=shard.relpath, fingerprint=shard.fingerprint,
                          frames=len(shard.frames) - len(skipped), size=path.stat().st_size,
                          sha256=sha256, scenes=scenes, skipped=skipped)
        _write_json(self.out_dir / STATE_DIR / RECEIPT_DIR / shard.receipt_name, asdict(receipt))
        return receipt

    def _report(self, built: int, skipped: int) -> None:
        if self.report is not None:
            self.report(built, skipped)

    def table(self, rig: Rig) -> str | None:
        """Build (or load) a rig's lookup table so that later shards only read the disk cache; returns why
        the cache could not be written (each process then builds the table once, in memory), or None."""
        problems: list[DataError] = []
        get_lookup_table(rig, self.options.geometry, cache_dir=self.options.cache_dir, cameras=self.options.cameras,
                         on_cache_error=problems.append)
        return str(problems[0]) if problems else None


_WORKER: _Worker | None = None


def _init_worker(state: _Worker, events, abort) -> None:
    global _WORKER
    # One process per core already: threads inside a worker would only oversubscribe the cores.
    cv2.setNumThreads(1)
    numba.set_num_threads(1)
    state.report = lambda built, skipped: events.put((built, skipped))
    state.aborted = abort.is_set
    _WORKER = state


def _run_shard(shard: ShardPlan) -> Receipt:
    return _WORKER.shard(shard)


def _run_table(rig: Rig) -> str | None:
    return _WORKER.table(rig)


# ---- parent side ---------------------------------------------------------------------------------

def _frames(shards: Iterable[ShardPlan]) -> list[FrameRef]:
    return [frame for shard in shards for frame in shard.frames]


def _distinct_rigs(frames: Iterable[FrameRef]) -> list[Rig]:
    rigs = {}
    for frame in frames:
        if frame.rig is not None:
            rigs.setdefault(frame.rig.fingerprint(), frame.rig)
    return list(rigs.values())


def _run_pool(state: _Worker, todo: list[ShardPlan], workers: int, progress: Progress | None,
              warn: Warn | None) -> list[Receipt]:
    """Tables first (one worker per distinct rig), then shards; the first error aborts the rest."""
    context = multiprocessing.get_context("forkserver")
    # The fork server imports the heavy modules once; each worker then starts as a cheap fork.
    context.set_forkserver_preload(["stitcher.build", type(state.source).__module__])
    events, abort = context.Queue(), context.Event()

    def drain() -> None:
        while True:
            try:
                event = events.get_nowait()
            except queue.Empty:
                return
            if progress is not None:
                progress(*event)

    with ProcessPoolExecutor(workers, mp_context=context, initializer=_init_worker,
                             initargs=(state, events, abort)) as pool:
        tables = [pool.submit(_run_table, rig) for rig in _distinct_rigs(_frames(todo))]
        _warn_cache([future.result() for future in tables], warn)
        pending: set[Future] = {pool.submit(_run_shard, shard) for shard in todo}
        receipts: list[Receipt] = []
        failure: BaseException | None = None
        while pending:
            done, pending = wait(pending, timeout=0.1, return_when=FIRST_COMPLETED)
            drain()
            for future in done:
                if future.cancelled():
                    continue
                error = future.exception()
                if error is None:
                    receipts.append(future.result())
                elif failure is None and not isinstance(error, _Aborted):
                    failure = error
                    abort.set()
                    for other in pending:
                        other.cancel()
    drain()  # the workers have exited, so every event they queued has arrived
    if failure is not None:
        raise failure
    return receipts


def _warn_cache(problems: list[str | None], warn: Warn | None) -> None:
    """Pass the first table-cache problem of a build to ``warn``, once."""
    found = [problem for problem in problems if problem]
    if found and warn is not None:
        warn(f"{found[0]}; lookup tables are built in memory by every worker instead")


def run_build(prepared: PreparedBuild, *, progress: Progress | None = None,
              warn: Warn | None = None) -> BuildSummary:
    """Build this part's incomplete shards, then write the manifest if every shard is complete.

    Raises the first bad frame's DataError unless ``skip_bad``; shards completed before it stay. A
    write the file system refuses is a WriteError naming the file; nothing it left passes for complete.
    ``warn`` is told, once, when the lookup-table cache cannot be written (the build goes on without it).
    """
    start = time.perf_counter()
    options, out = prepared.options, prepared.out_dir
    _check_plan(out, prepared.fingerprint, prepared.shards, record=True)
    for shard in prepared.todo:
        _remove_stale_temporaries(out, shard)
    state = _Worker(prepared.source, out, options)
    workers = min(options.workers, len(prepared.todo))
    if workers > 1:
        built = _run_pool(state, prepared.todo, workers, progress, warn)
    else:  # in-process: no start-up cost, and the tables stay in this process's memory cache
        state.report = progress
        _warn_cache([state.table(rig) for rig in _distinct_rigs(_frames(prepared.todo))], warn)
        built = [state.shard(shard) for shard in prepared.todo]
    receipts = {s.ordinal: _receipt(out, s) for s in prepared.shards}
    missing = sum(r is None for r in receipts.values())
    if missing == 0:
        write_manifest(out, _manifest(prepared, receipts))
    return BuildSummary(
        splits=_split_summaries(prepared, receipts), built_frames=sum(r.frames for r in built),
        skipped_frames=sum(len(r.skipped) for r in built),
        built_shards=len(prepared.todo), kept_shards=len(prepared.kept), missing_shards=missing,
        manifest_written=missing == 0, wall_s=time.perf_counter() - start,
        rigs=prepared.rigs, notes=tuple(prepared.source.notes()),
    )


def write_manifest_only(prepared: PreparedBuild) -> None:
    """Only write the manifest, from the receipts (once every part has finished); DataError if a shard is missing."""
    receipts = {s.ordinal: _receipt(prepared.out_dir, s) for s in prepared.shards}
    missing = [s.relpath for s in prepared.shards if receipts[s.ordinal] is None]
    if missing:
        raise DataError(f"{prepared.out_dir}: {len(missing)} of {len(prepared.shards)} shards are not "
                        f"complete yet (first: {missing[0]})")
    write_manifest(prepared.out_dir, _manifest(prepared, receipts))


def _split_summaries(prepared: PreparedBuild, receipts: dict[int, Receipt | None]) -> dict[str, SplitSummary]:
    """Per-split totals over the complete shards."""
    summaries = {}
    for split in prepared.splits:
        done = [r for s in prepared.shards if s.split == split and (r := receipts[s.ordinal]) is not None]
        summaries[split] = SplitSummary(
            frames=sum(r.frames for r in done), scenes=len({scene for r in done for scene in r.scenes}),
            skipped=sum(len(r.skipped) for r in done), shards=len(done))
    return summaries


def _manifest(prepared: PreparedBuild, receipts: dict[int, Receipt]) -> dict[str, Any]:
    """The manifest of a build whose every shard is complete (``receipts`` has no None)."""
    source, options = prepared.source, prepared.options
    totals = _split_summaries(prepared, receipts)
    splits = {
        split: {"frames": totals[split].frames, "scenes": totals[split].scenes,
                "shards": [{"file": receipts[s.ordinal].file, "frames": receipts[s.ordinal].frames,
                            "sha256": receipts[s.ordinal].sha256} for s in prepared.shards if s.split == split]}
        for split in prepared.splits
    }
    grid = source.bev_grid
    return make_manifest(
        dataset=source.dataset, classes=list(source.classes),
        panorama={"height": PANO_HEIGHT, "width": PANO_WIDTH, "codec": options.codec,
                  "quality": options.quality, **options.geometry.manifest_entry(),
                  **(options.cameras.content() if options.cameras is not None else {})},  # absent: all six
        bev={"size": list(grid.size), "resolution_m": grid.resolution_m, "range_m": list(grid.range_m)},
        splits=splits,
        skipped=[item for s in prepared.shards for item in receipts[s.ordinal].skipped],
        source={**_source_entry(source, prepared.splits, options), "shard_size": options.shard_size,
                "rigs": prepared.rigs, "rig_coverage": _rig_coverage(prepared)},
    )


def _rig_coverage(prepared: PreparedBuild) -> list[dict[str, Any]]:
    """Per distinct rig of the plan, its fingerprint and the fraction of panorama pixels at least one
    stitched camera sees (the rest are black), from its lookup table (cached by the build)."""
    options = prepared.options
    entries = []
    for rig in _distinct_rigs(_frames(prepared.shards)):
        table = get_lookup_table(rig, options.geometry, cache_dir=options.cache_dir, cameras=options.cameras,
                                 on_cache_error=lambda error: None)
        entries.append({"fingerprint": rig.fingerprint(), "seen_fraction": round(table.seen_fraction, 6)})
    return entries


# ---- size, time and space, before the pixel work -----------------------------------------------------

def format_bytes(count: float) -> str:
    """``count`` bytes in the largest decimal unit below it, e.g. ``41.2 GB``."""
    for unit in ("B", "kB", "MB", "GB"):
        if abs(count) < 1000:
            return f"{count:.0f} {unit}" if unit == "B" else f"{count:.1f} {unit}"
        count /= 1000
    return f"{count:.1f} TB"


def free_bytes(path: Path) -> int:
    """Bytes an unprivileged writer may still use on the file system that holds ``path`` (or would)."""
    existing = path
    while not existing.exists() and existing != existing.parent:
        existing = existing.parent
    stats = os.statvfs(existing)
    return stats.f_bavail * stats.f_frsize


def _mean_and_error(values: list[float], population: int) -> tuple[float, float]:
    """Mean of a sample of ``population`` values and its standard error (with the finite-population
    correction, so 0 when every value was sampled; the mean itself when one value stands for several)."""
    mean = sum(values) / len(values)
    if len(values) >= population:
        return mean, 0.0
    if len(values) == 1:
        return mean, mean
    spread = math.sqrt(sum((v - mean) ** 2 for v in values) / (len(values) - 1))
    return mean, spread / math.sqrt(len(values)) * math.sqrt((population - len(values)) / (population - 1))


def estimate_build(prepared: PreparedBuild, samples: int = ESTIMATE_SAMPLES,
                   warn: Warn | None = None) -> BuildEstimate:
    """Build ``samples`` frames spread over this part's remaining shards in memory and scale them up.

    A frame's time is that of the slower of its two overlapping stages in a build: reading its files
    (the first read, as the build meets them) and computing it, timed the second time (the first
    indexes a map, warms the decoders: once-per-worker costs a long build spreads over its frames).
    The sampled frames' lookup tables are loaded or built, and cached as a build caches them (``warn``
    is told when the cache cannot be written); their time is added per table. Nothing is written to
    OUT. Bad frames are left out of the sample; DataError if every sampled frame is bad.
    """
    frames = _frames(prepared.todo)
    workers = max(1, min(prepared.options.workers, len(prepared.todo)))
    if not frames:
        return BuildEstimate(0, 0, 0, 0.0, 0.0, 0.0, 0.0, workers)
    count = min(samples, len(frames))
    picks = [frames[round(k * (len(frames) - 1) / max(count - 1, 1))] for k in range(count)]
    state = _Worker(prepared.source, prepared.out_dir, prepared.options)
    start = time.perf_counter()
    rigs = _distinct_rigs(picks)
    _warn_cache([state.table(rig) for rig in rigs], warn)
    table_s = (time.perf_counter() - start) / len(rigs) if rigs else 0.0
    sizes: list[float] = []
    seconds: list[float] = []
    failure: DataError | None = None
    for frame in picks:
        try:
            start = time.perf_counter()
            data = state.read(frame)
            read_s = time.perf_counter() - start
            state.frame(frame, data)
            start = time.perf_counter()
            pano, bev = state.frame(frame, data)
        except DataError as error:
            failure = failure or error
            continue
        seconds.append(max(read_s, time.perf_counter() - start))
        sizes.append(len(pano) + len(zlib.compress(bev.tobytes(), BEV_COMPRESSION[1])) + FRAME_OVERHEAD_BYTES)
    if not sizes:
        raise failure
    size, size_error = _mean_and_error(sizes, len(frames))
    frame_s, frame_s_error = _mean_and_error(seconds, len(frames))
    tables = len(_distinct_rigs(frames))
    return BuildEstimate(
        frames=len(frames), shards=len(prepared.todo), sampled=len(sizes),
        output_bytes=len(frames) * size + len(prepared.todo) * SHARD_OVERHEAD_BYTES,
        output_error=len(frames) * size_error,
        seconds=(math.ceil(tables / workers) * table_s + len(frames) * frame_s / workers),
        seconds_error=len(frames) * frame_s_error / workers, workers=workers)


def _worst_case_bytes(prepared: PreparedBuild) -> int:
    """An upper bound of the remaining shards' size: every panorama and label stored uncompressed (+10 %)."""
    label = len(prepared.source.classes) * prepared.source.bev_grid.size[0] * prepared.source.bev_grid.size[1]
    frame = int(1.1 * (PANO_HEIGHT * PANO_WIDTH * 3 + label)) + FRAME_OVERHEAD_BYTES
    return prepared.todo_frames * frame + len(prepared.todo) * SHARD_OVERHEAD_BYTES


def check_free_space(prepared: PreparedBuild, warn: Warn | None = None) -> None:
    """Refuse, before anything is written, a build that clearly does not fit on OUT's file system.

    When even uncompressed frames would fit, nothing is measured; otherwise :func:`estimate_build`
    runs (``warn`` as there). Raises OneBevError (naming OUT, needed and free bytes) when the estimate
    less ``SPACE_CHECK_ERRORS`` standard errors exceeds the free space.
    """
    free = free_bytes(prepared.out_dir)
    if _worst_case_bytes(prepared) <= free:
        return
    estimate = estimate_build(prepared, warn=warn)
    if estimate.output_bytes - SPACE_CHECK_ERRORS * estimate.output_error > free:
        raise OneBevError(f"{prepared.out_dir}: needs about {format_bytes(estimate.output_bytes)} "
                          f"(± {format_bytes(estimate.output_error)}) for {estimate.frames} frames, its file "
                          f"system has {format_bytes(free)} free")

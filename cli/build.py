"""``onebev-build``: build a OneBEV benchmark (panorama + BEV label shards) from a public dataset.

One pipeline (``stitcher.build``) serves every dataset; each subcommand only constructs its data
source. The options shared by all datasets are declared once, in :func:`build_options`, and parsed once,
by :func:`build_from_flags`, into the typed :class:`BuildOptions` that :func:`build_dataset` builds with
(``onebev-import dataset`` builds with it too).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

import click

from cli.errors import OneLineGroup, user_error
from cli.progress import ProgressBar
from cli.version import version_option
from stitcher.build import (CODECS, BuildEstimate, BuildOptions, BuildSummary, Part, PreparedBuild, available_cores,
                            check_free_space, estimate_build, format_bytes, free_bytes, prepare_build, run_build,
                            write_manifest_only)
from stitcher.classes import CLASS_SETS, DEEPACCIDENT_CAMERAS, NUSCENES_CAMERAS, NUSCENES_CLASS_LAYERS
from stitcher.errors import OneBevError
from stitcher.formats.codec import PNG_DEFAULT_LEVEL
from stitcher.sources.base import DataSource
from stitcher.stitching.camera_subset import CameraSubset
from stitcher.stitching.geometry import DEFAULT_SPHERE_RADIUS_M, GEOMETRY_NAMES, Geometry, resolve

QUALITY_HELP = f"JPEG quality (for png: the zlib level 1..9; a value above 9 gives level {PNG_DEFAULT_LEVEL})."
"""``--quality`` of every command that encodes panoramas (``onebev-build``, ``onebev-stitch``)."""


def build_options(command: Callable) -> Callable:
    """Add the options every ``onebev-build`` subcommand shares."""
    options = [
        click.option("--out", required=True, type=click.Path(file_okay=False, path_type=Path),
                     help="Output folder: manifest.json and <split>/shard-NNNNN.h5."),
        click.option("--splits", default=None, metavar="A,B",
                     help="Comma-separated splits [default: every split of the dataset version]."),
        click.option("--workers", type=click.IntRange(min=1), default=None,
                     help="Worker processes [default: the cores this process may use]."),
        click.option("--shard-size", type=click.IntRange(min=1), default=256, show_default=True,
                     help="Frames per shard (the work unit of workers and --part)."),
        click.option("--geometry", type=click.Choice(GEOMETRY_NAMES), default="paper", show_default=True,
                     help="paper: the authors' stitching model; calibrated: full intrinsics + feathered blend."),
        click.option("--sphere-radius", default=None, metavar="METRES",
                     help="--geometry calibrated only (refused with paper, which has no sphere): radius of the "
                          "sphere the panorama is projected from, a positive number of metres or inf (no "
                          "parallax: seamless for far scenes) "
                          f"[default: {DEFAULT_SPHERE_RADIUS_M:g}]."),
        click.option("--cameras", default=None, metavar="NAME,...",
                     help="Stitch only these cameras (dataset channel names), as if the others had failed: "
                          "where only dropped cameras see, the panorama is black [default: all six]."),
        click.option("--codec", type=click.Choice(CODECS), default="jpeg", show_default=True,
                     help="Panorama encoding."),
        click.option("--quality", type=click.IntRange(1, 100), default=95, show_default=True,
                     help=QUALITY_HELP),
        click.option("--limit", type=click.IntRange(min=1), default=None,
                     help="Only the first N frames of each split (a quick look)."),
        click.option("--skip-bad", is_flag=True,
                     help="Skip frames with a missing or corrupt input (listed in the manifest's 'skipped')."),
        click.option("--part", default="0/1", show_default=True, metavar="I/N",
                     help="Build only the shards whose plan position is I mod N (0-based I), e.g. "
                          "--part $SLURM_ARRAY_TASK_ID/$SLURM_ARRAY_TASK_COUNT."),
        click.option("--cache-dir", type=click.Path(file_okay=False, path_type=Path), default=None,
                     help="Lookup-table cache [default: $ONEBEV_CACHE_DIR or ~/.cache/onebev/tables]."),
        click.option("--manifest-only", is_flag=True,
                     help="Only write manifest.json (once every part has finished)."),
    ]
    command = plan_options(command)
    for option in reversed(options):
        command = option(command)
    return command


def plan_options(command: Callable) -> Callable:
    """Add ``--dry-run`` and ``--no-space-check`` (``onebev-build`` and ``onebev-import dataset``)."""
    command = click.option("--no-space-check", is_flag=True,
                           help="Build even when the estimate says the output does not fit in the free space.")(command)
    return click.option("--dry-run", is_flag=True,
                        help="Print the plan (frames and shards per split, rigs) and an estimate of output size and "
                             "build time from a few frames built in memory; write nothing into --out.")(command)


def split_names(text: str | None) -> list[str] | None:
    """``--splits A,B`` as a list of split names; None (every split of the source) when not given."""
    return [s.strip() for s in text.split(",") if s.strip()] if text else None


@click.group(cls=OneLineGroup)
@version_option
def main() -> None:
    """Build a OneBEV benchmark: 600x9600 panoramas + BEV labels in HDF5 shards with a manifest.

    Rerunning the same command resumes: complete shards are kept, incomplete ones rebuilt.
    """


@main.command("nuscenes")
@click.option("--root", required=True, type=click.Path(path_type=Path), help="nuScenes data root.")
@click.option("--version", default="v1.0-trainval", show_default=True,
              help="v1.0-trainval, v1.0-mini or v1.0-test.")
@click.option("--drivable-area", type=click.Choice(list(NUSCENES_CLASS_LAYERS)), default="layer", show_default=True,
              help="layer: the devkit's drivable_area layer (as released); segments: road_segment + lane (paper).")
@click.option("--classes", "class_set", type=click.Choice(list(CLASS_SETS)), default="map", show_default=True,
              help="map: the 6 map classes; map+objects: then vehicle and pedestrian from the annotated boxes.")
@click.option("--min-visibility", type=int, default=None,
              help="With map+objects: drop boxes whose nuScenes visibility token is lower "
                   "(1: 0-40 %, 2: 40-60 %, 3: 60-80 %, 4: 80-100 % visible) [default: keep every box].")
@build_options
def nuscenes(root: Path, version: str, drivable_area: str, class_set: str, min_visibility: int | None,
             **common) -> None:
    """nuScenes -> nuScenes-360 (6 map classes [+ 2 object classes], the key frames of the chosen splits)."""
    # nuScenes rigs are true camera poses (every geometry fits) and image sizes come from the tables.
    def source(_: Geometry, __: CameraSubset) -> DataSource:
        from stitcher.sources.nuscenes import NuScenesSource  # imports the devkit (~1.5 s)
        from stitcher.sources.nuscenes_objects import object_labels

        objects = object_labels(class_set, min_visibility)  # refused before the tables load, not after
        click.echo(f"loading nuScenes {version} tables from {root} ...", err=True)
        return NuScenesSource(root, version, drivable_area=drivable_area, objects=objects)

    build_from_flags(source, NUSCENES_CAMERAS, flags={"class_set": "--classes"}, **common)


@main.command("deepaccident")
@click.option("--root", required=True, type=click.Path(path_type=Path),
              help="DeepAccident data root (train.txt, val.txt, test.txt and the scenario-type folders).")
@build_options
def deepaccident(root: Path, **common) -> None:
    """DeepAccident -> DeepAccident-360 (17 CARLA classes, every ego_vehicle frame; default splits train,val).

    The rig follows --geometry: paper feeds the stitcher lidar_to_Camera_* as the authors do,
    calibrated uses true camera->ego poses decomposed from the calib files.
    """
    def source(geometry: Geometry, cameras: CameraSubset) -> DataSource:
        from stitcher.sources.deepaccident import DeepAccidentSource

        return DeepAccidentSource(root, geometry=geometry, cameras=cameras)

    build_from_flags(source, DEEPACCIDENT_CAMERAS, **common)


def build_from_flags(make_source: Callable[[Geometry, CameraSubset], DataSource], camera_names: tuple[str, ...],
                     *, flags: Mapping[str, str] | None = None, out: Path, splits: str | None, workers: int | None,
                     shard_size: int, geometry: str, sphere_radius: str | None, cameras: str | None, codec: str,
                     quality: int, limit: int | None, skip_bad: bool, part: str, cache_dir: Path | None,
                     manifest_only: bool, dry_run: bool, no_space_check: bool) -> None:
    """Parse the shared flags' text into typed build options, make the source from them and build it.

    ``geometry`` and ``sphere_radius`` become the one geometry object that ``make_source`` and the options
    receive, ``cameras`` the subset of the dataset's ``camera_names`` both receive too. A refused value is
    one line under its flag; ``flags`` names the flag of each field whose flag is not the field's own name.
    """
    try:
        options = BuildOptions(geometry=resolve(geometry, sphere_radius), codec=codec, quality=quality,
                               shard_size=shard_size, limit=limit, skip_bad=skip_bad, part=Part.parse(part),
                               cache_dir=cache_dir, cameras=CameraSubset.parse(cameras, camera_names),
                               workers=workers or available_cores())
        source = make_source(options.geometry, options.cameras)
    except OneBevError as error:
        raise user_error(error, flags) from None
    build_dataset(source, out, options, split_names(splits), manifest_only=manifest_only, dry_run=dry_run,
                  space_check=not no_space_check)


def build_dataset(source: DataSource, out: Path, options: BuildOptions, splits: Sequence[str] | None = None, *,
                  manifest_only: bool = False, dry_run: bool = False, space_check: bool = True) -> None:
    """Plan, check the free space, build this part and print the summary; every OneBevError becomes a
    one-line error.

    ``splits`` None builds every split of the source; ``manifest_only`` only writes the manifest of a build
    whose parts have all finished; ``dry_run`` prints the plan and its estimate instead of building.
    """
    try:
        prepared = prepare_build(source, out, options=options, splits=splits)
        warned: list[str] = []

        def warn(text: str) -> None:  # once a command: the estimate and the build may meet the same problem
            if not warned:
                warned.append(text)
                click.echo(f"warning: {text}", err=True)

        if manifest_only:
            write_manifest_only(prepared)
            click.echo(f"wrote {prepared.out_dir / 'manifest.json'}")
            return
        if dry_run:
            click.echo(format_plan(prepared, estimate_build(prepared, warn=warn)))
            return
        if space_check:
            try:
                check_free_space(prepared, warn=warn)
            except OneBevError as error:  # the remedy is a flag: the CLI's to name
                raise click.ClickException(f"{error}; free space or pass --no-space-check") from None
        click.echo(_plan_line(prepared), err=True)
        with ProgressBar(unit="frame", total=prepared.todo_frames) as bar:
            summary = run_build(prepared, progress=bar.advance, warn=warn)
    except OneBevError as error:
        raise user_error(error) from None
    click.echo(format_summary(prepared, summary))


def _plan_line(prepared: PreparedBuild) -> str:
    part = prepared.options.part
    scope = f"part {part.index}/{part.count}: " if part.count > 1 else ""
    return (f"{scope}{len(prepared.shards)} shards planned, {len(prepared.kept)} already complete, "
            f"{len(prepared.todo)} to build ({prepared.todo_frames} frames)")


def _table(rows: list[tuple[str, ...]]) -> list[str]:
    """Rows as aligned lines: the first column left-aligned, the others right-aligned."""
    widths = [max(len(row[i]) for row in rows) for i in range(len(rows[0]))]
    return ["  ".join(cell.rjust(w) if i else cell.ljust(w) for i, (cell, w) in enumerate(zip(row, widths)))
            for row in rows]


def _duration(seconds: float) -> str:
    """``12.3 s``, ``4.5 min`` or ``6.7 h``."""
    if seconds < 120:
        return f"{seconds:.1f} s"
    return f"{seconds / 60:.1f} min" if seconds < 7200 else f"{seconds / 3600:.1f} h"


def format_plan(prepared: PreparedBuild, estimate: BuildEstimate) -> str:
    """``--dry-run``: frames and shards per split, rigs, then the estimate of size and time and the free space."""
    rows = [("split", "frames", "shards", "to build")]
    for split in prepared.splits:
        planned = [s for s in prepared.shards if s.split == split]
        rows.append((split, str(sum(len(s.frames) for s in planned)), str(len(planned)),
                     str(sum(s.split == split for s in prepared.todo))))
    lines = [f"dry run, nothing written: {_plan_line(prepared)}", *_table(rows)]
    if prepared.rigs:  # an import of stitched panoramas has none
        lines.append(f"{prepared.rigs} distinct camera rigs (one lookup table each)")
    if estimate.frames:
        workers = f"{estimate.workers} worker" + ("s" if estimate.workers > 1 else "")
        size = f"{format_bytes(estimate.output_bytes)} ± {format_bytes(estimate.output_error)}"
        lines.append(f"estimate from {estimate.sampled} frames built in memory (± one standard error): "
                     f"{size} of shards to write, "
                     f"{_duration(estimate.seconds)} ± {_duration(estimate.seconds_error)} with {workers}")
    lines.append(f"{prepared.out_dir}: {format_bytes(free_bytes(prepared.out_dir))} free")
    return "\n".join(lines)


def format_summary(prepared: PreparedBuild, summary: BuildSummary) -> str:
    """The end-of-build table: frames, scenes and skipped frames per split, then wall time and speed."""
    rows = [("split", "frames", "scenes", "skipped", "shards")]
    rows += [(name, str(s.frames), str(s.scenes), str(s.skipped), str(s.shards)) for name, s in summary.splits.items()]
    lines = _table(rows)
    lines.append(f"built {summary.built_frames} frames ({summary.skipped_frames} skipped) in "
                 f"{summary.built_shards} shards, kept {summary.kept_shards}; "
                 f"{summary.wall_s:.1f} s, {summary.frames_per_s:.1f} frames/s")
    if summary.rigs:  # an import of stitched panoramas has none
        lines.append(f"{summary.rigs} distinct camera rigs (one lookup table each)")
    lines += summary.notes
    if summary.manifest_written:
        lines.append(f"wrote {prepared.out_dir / 'manifest.json'}")
    else:
        lines.append(f"manifest not written yet: {summary.missing_shards} shards of other parts are not complete")
    return "\n".join(lines)

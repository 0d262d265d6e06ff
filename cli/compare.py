"""``onebev-compare``: two shard sets of one dataset frame by frame (e.g. our build against the release)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import click
import numpy as np

from cli.errors import OneLineCommand, check_split, user_error
from cli.progress import ProgressBar
from cli.version import version_option
from onebev_model.metrics import format_table
from stitcher.errors import OneBevError
from stitcher.formats.atomic import write_text_atomic
from stitcher.reports.compare import Comparison, compare_shard_sets, plot_psnr


def _db(value: float | None) -> str:
    if value is None:
        return "-"
    return "identical" if math.isinf(value) else f"{value:.2f}"


def format_comparison(comparison: Comparison) -> str:
    """Per split: frame counts, frames in one set only, PSNR median / 5th percentile / worst; then label IoU."""
    lines = [f"{comparison.dataset}: B = {comparison.b} against A = {comparison.a}, "
             f"frames paired by {comparison.paired_by}"]
    for side, splits in (("A", comparison.splits_only_in_a), ("B", comparison.splits_only_in_b)):
        if splits:
            lines.append(f"splits only in {side}: {', '.join(splits)}")
    header = ("split", "frames A", "frames B", "paired", "only A", "only B", "PSNR median", "PSNR p5", "PSNR min")
    rows = [header]
    for name, split in comparison.splits.items():
        psnr = split.psnr_summary()
        rows.append((name, str(split.frames_a), str(split.frames_b), str(len(split.pairs)), str(len(split.only_in_a)),
                     str(len(split.only_in_b)), _db(psnr["median"]), _db(psnr["p5"]), _db(psnr["min"])))
    widths = [max(len(row[i]) for row in rows) for i in range(len(header))]
    lines += ["  ".join(cell.rjust(w) if i else cell.ljust(w) for i, (cell, w) in enumerate(zip(row, widths)))
              for row in rows]
    for name, split in comparison.splits.items():
        psnr = split.psnr_summary()
        for side, ids in (("A", split.only_in_a), ("B", split.only_in_b)):
            if ids:
                lines.append(f"{name}: only in {side}: {', '.join(ids[:5])}" + (" ..." if len(ids) > 5 else ""))
        if psnr["worst"]:
            worst = ", ".join(f"{p.b} ({_db(p.psnr_db)} dB)" for p in psnr["worst"])
            lines.append(f"{name}: worst frames: {worst}; {psnr['identical']} identical")
    paired = {name: split for name, split in comparison.splits.items() if split.pairs}
    if paired:
        lines += ["", "label IoU of B against A (%), per class:"]
        rows = {}
        for name, split in paired.items():
            iou = split.iou()
            present = iou[~np.isnan(iou)]  # mean over the classes either set has
            rows[name] = (dict(zip(comparison.classes, iou)), float(present.mean()) if present.size else math.nan)
        lines.append(format_table(comparison.classes, rows))
    return "\n".join(lines)


@click.command(cls=OneLineCommand)
@version_option
@click.argument("a", type=click.Path(path_type=Path, file_okay=False))
@click.argument("b", type=click.Path(path_type=Path, file_okay=False))
@click.option("--split", "splits", multiple=True, help="Split to compare (repeatable) [default: every common one].")
@click.option("--json", "json_path", type=click.Path(path_type=Path, dir_okay=False), default=None,
              help="Also write the comparison, every frame's PSNR included, as JSON.")
@click.option("--plot", type=click.Path(path_type=Path, dir_okay=False), default=None,
              help="Also draw the PSNR distribution (histogram and CDF) into this PNG.")
def main(a: Path, b: Path, splits: tuple[str, ...], json_path: Path | None, plot: Path | None) -> None:
    """Compare shard set B against A: frames in one only, panorama PSNR, label IoU per class.

    Frames are paired by frame_id, or by timestamp for nuscenes-360 (the release names frames by timestamp).
    """
    try:
        for split in splits:
            check_split(a, split)
            check_split(b, split)
        with ProgressBar(unit="frame") as bar:
            comparison = compare_shard_sets(a, b, splits or None, progress=bar.advance)
        if plot is not None:
            plot_psnr(comparison, plot)
    except OneBevError as error:
        raise user_error(error, {"splits": "--split"}) from None
    click.echo(format_comparison(comparison))
    if json_path is not None:
        write_text_atomic(json_path, json.dumps(comparison.to_json(), indent=1, allow_nan=False) + "\n")
        click.echo(f"wrote {json_path}")
    if plot is not None:
        click.echo(f"wrote {plot}")

"""``onebev-stats``: per-class pixel and presence ratios and the dataset table (paper section 3.2)."""

from __future__ import annotations

import json
from pathlib import Path

import click

from cli.errors import OneLineCommand, check_split, user_error
from cli.version import version_option
from stitcher.errors import OneBevError
from stitcher.reports.preview import ratio_chart
from stitcher.reports.stats import ALL_SPLITS, DatasetStats, raw_deepaccident_stats, shard_set_stats


def format_report(stats: DatasetStats) -> str:
    """The class table (ratios in %) followed by the paper's dataset table (Table 1)."""
    width = max(len("class"), *(len(c) for c in stats.classes))
    lines = [f"{stats.dataset}: {stats.counts.frames:,} frames of {', '.join(stats.splits)}",
             f"{'class':<{width}}  {'pixel ratio %':>13}  {'presence ratio %':>16}"]
    for name, pixel, presence in zip(stats.classes, stats.counts.pixel_ratio, stats.counts.presence_ratio):
        lines.append(f"{name:<{width}}  {100 * pixel:>13.3f}  {100 * presence:>16.2f}")
    rows = [*stats.splits.items(), ("total", stats.total())]
    label = max(len(f"{stats.dataset} {name}") for name, _ in rows)
    lines += ["", f"{'dataset':<{label}}  {'#scene':>7}  {'#frame':>9}  {'#class':>6}"]
    for name, size in rows:
        lines.append(f"{stats.dataset + ' ' + name:<{label}}  {size.scenes:>7,}  {size.frames:>9,}  "
                     f"{len(stats.classes):>6}")
    return "\n".join(lines)


@click.command(cls=OneLineCommand)
@version_option
@click.argument("path", type=click.Path(path_type=Path))
@click.option("--split", default=ALL_SPLITS, show_default=True,
              help="Split to count, or 'all' (with --raw: train and val).")
@click.option("--json", "as_json", is_flag=True, help="Print the statistics as JSON instead of tables.")
@click.option("--plot", type=click.Path(dir_okay=False, path_type=Path),
              help="Also draw both ratios per class as a bar chart into this PNG.")
@click.option("--raw", type=click.Choice(["deepaccident"]),
              help="PATH is a raw dataset root: count all 23 CARLA tags of its BEV images.")
@click.option("--workers", type=click.IntRange(min=1), default=1, show_default=True,
              help="Processes reading the raw images (with --raw).")
def main(path: Path, split: str, as_json: bool, plot: Path | None, raw: str | None, workers: int) -> None:
    """Class statistics of the shard set PATH (the OUT of onebev-build), or of a raw dataset root."""
    try:
        if not raw and split != ALL_SPLITS:
            check_split(path, split)
        stats = raw_deepaccident_stats(path, split, workers) if raw else shard_set_stats(path, split)
        if plot is not None:
            ratio_chart(stats.dataset, stats.classes, stats.counts.pixel_ratio,
                        stats.counts.presence_ratio, stats.counts.frames, plot)
    except OneBevError as err:
        raise user_error(err, {"splits": "--split"}) from None
    click.echo(json.dumps(stats.to_json(), indent=2) if as_json else format_report(stats))
    if plot is not None:
        click.echo(f"plot written to {plot}", err=True)

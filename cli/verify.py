"""``onebev-verify``: check a benchmark folder (built, imported or copied) against its manifest."""

from __future__ import annotations

import time
from pathlib import Path

import click

from cli.errors import OneLineCommand, user_error
from cli.progress import ProgressBar
from cli.version import version_option
from stitcher.build import available_cores
from stitcher.errors import OneBevError
from stitcher.formats.shards import read_manifest
from stitcher.reports.verify import Verification, verify_shard_set


def format_verification(verification: Verification, wall_s: float) -> str:
    """A verdict line per split, each problem on its own line (file, frame, what), then the overall verdict."""
    out = verification.out_dir
    lines = [problem.located(out) for problem in verification.problems]
    for name, split in verification.splits.items():
        counts = f"({split.listed_frames} frames, {split.shards} shards)"
        lines.append(f"{name}: ok {counts}" if split.ok else f"{name}: BAD, {len(split.problems)} problems {counts}")
        lines += [f"  {problem.located(out)}" for problem in split.problems]
    checks = "sha256, attributes, counts" + (", every panorama decoded, every label read" if verification.deep
                                            else "")
    rate = verification.frames / wall_s if wall_s > 0 else 0.0
    problems = len(verification.all_problems())
    verdict = "OK" if verification.ok else f"{problems} problems"
    lines.append(f"{verification.dataset} {out}: {verdict} ({checks}; {verification.frames} frames in "
                 f"{wall_s:.1f} s, {rate:.1f} frames/s)")
    return "\n".join(lines)


@click.command(cls=OneLineCommand)
@version_option
@click.argument("out", type=click.Path(path_type=Path, file_okay=False))
@click.option("--deep", is_flag=True,
              help="Also decode every panorama and read every label (shape, values 0/1): names the bad frames.")
@click.option("--workers", type=click.IntRange(min=1), default=None,
              help="Shards checked at once [default: the cores this process may use].")
def main(out: Path, deep: bool, workers: int | None) -> None:
    """Check the shard folder OUT (onebev-build or onebev-import output, or a copy) against OUT/manifest.json.

    Recomputes every shard's sha256 and checks its attributes, frame count and classes. Exits 1 when
    anything is wrong, 0 when all is well.
    """
    start = time.perf_counter()
    try:
        frames = sum(split["frames"] for split in read_manifest(out)["splits"].values())
        with ProgressBar(unit="frame", total=frames) as bar:
            verification = verify_shard_set(out, deep=deep, workers=workers or available_cores(),
                                            progress=bar.advance)
    except OneBevError as error:
        raise user_error(error) from None
    click.echo(format_verification(verification, time.perf_counter() - start))
    if not verification.ok:
        raise SystemExit(1)

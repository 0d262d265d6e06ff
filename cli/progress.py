"""The one progress adapter of the commands: tqdm bars (rate, ETA) that turn themselves off without a terminal.

The libraries never print; they report progress through a callback or a reporter object, and
:class:`ProgressBar` is what every command hands them: ``advance`` for ``stitcher.build.run_build``
and ``stitcher.reports.compare`` (frames built and skipped since the last call), ``reached`` for the
synthesisers (done of total),
and ``progress``/``step``/``info`` for ``onebev_model.training``'s ``Reporter`` (one bar per loop).
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import TypeVar

from tqdm import tqdm

T = TypeVar("T")


class ProgressBar:
    """A progress bar on stderr; use as a context manager (or call :meth:`close`) to finish it."""

    def __init__(self, *, unit: str = "it", total: int | None = None) -> None:
        """``total`` opens the bar at once; without it the first report opens it."""
        self.unit = unit
        self.skipped = 0
        self._bar: tqdm | None = None
        if total is not None:
            self._open(total)

    def _open(self, total: int, items: Iterable | None = None, description: str | None = None,
              leave: bool = True) -> tqdm:
        self.close()
        self._bar = tqdm(items, total=total, desc=description, unit=self.unit, dynamic_ncols=True, disable=None,
                         leave=leave)
        return self._bar

    def __enter__(self) -> ProgressBar:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None

    def advance(self, built: int, skipped: int = 0) -> None:
        """``stitcher.build.Progress``: counts since the previous call; skipped items go in the postfix."""
        bar = self._bar if self._bar is not None else self._open(0)
        if skipped:
            self.skipped += skipped
            bar.set_postfix(skipped=self.skipped, refresh=False)
        bar.update(built + skipped)

    def reached(self, done: int, total: int) -> None:
        """A ``progress(done, total)`` callback: ``done`` of ``total`` items are finished."""
        bar = self._bar if self._bar is not None else self._open(total)
        bar.update(done - bar.n)

    # ---- onebev_model.training.Reporter ---------------------------------------------------------

    def progress(self, items: Iterable[T], total: int, description: str) -> Iterable[T]:
        """``items`` shown as a bar of ``total`` steps that disappears when the loop ends."""
        return self._open(total, items, description, leave=False)

    def step(self, values: dict[str, float]) -> None:
        """Show the latest loss and learning rate in the bar."""
        if self._bar is not None:
            self._bar.set_postfix(loss=f"{values['loss']:.4f}", lr=f"{values['lr']:.3g}", refresh=False)

    def info(self, text: str) -> None:
        """A line above the bar."""
        tqdm.write(text)

"""Checks shared by the build tests of both data sources."""

from __future__ import annotations

from pathlib import Path


def assert_fails_naming(result, culprit: str, out: Path | None = None) -> None:
    """A CLI run failed with one ``Error:`` line naming ``culprit`` and left no half-written output in ``out``."""
    assert result.exit_code != 0
    message = [line for line in result.output.splitlines() if line.startswith("Error:")]
    assert len(message) == 1 and culprit in message[0], result.output
    if out is not None:
        assert not (out / "manifest.json").exists()
        assert [p for p in out.rglob("*.h5*") if p.suffix != ".h5"] == []

"""Reading input files with the one-line error the CLI shows when one cannot be read."""

from __future__ import annotations

import os

from stitcher.errors import DataError


def read_bytes(path: str | os.PathLike, what: str) -> bytes:
    """The whole content of ``path``; DataError naming the file (and ``what`` it should be) otherwise."""
    try:
        with open(path, "rb") as handle:
            return handle.read()
    except OSError as error:
        raise DataError(f"{path}: cannot read {what} ({error.strerror or error})") from None

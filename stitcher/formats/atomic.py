"""The one way files are written: to a temporary name beside the target, flushed, then renamed.

A file under its final name is therefore always complete, whoever reads it and whenever the writer
was killed. The temporary name carries the host, the process and the thread, so writers on several
machines sharing one folder (the parts of one build) or threads of one process never share a temporary
file; two writers of the same file race only on the final ``os.replace``, which is atomic, so the
file is one writer's whole content. Leftovers of killed writers are found by
:func:`stale_temporaries`, which follows the same naming. A write the file system refuses (full,
read-only) is a :class:`WriteError` naming the file and the cause, and leaves no temporary file.
"""

from __future__ import annotations

import contextlib
import errno
import os
import socket
import threading
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any, TypeVar

from stitcher.errors import OneBevError

_MARK = ".tmp-"
T = TypeVar("T")


class WriteError(OneBevError, OSError):
    """The file system refused a write (full, read-only, ...): ``PATH: cannot write: cause (ENOSPC)``.

    Also an OSError (errno, strerror, filename), so callers that tolerate a failed write still catch it,
    and it crosses process boundaries as one.
    """

    def __str__(self) -> str:
        code = errno.errorcode.get(self.errno) if isinstance(self.errno, int) else None
        return f"{self.filename}: cannot write: {self.strerror}" + (f" ({code})" if code else "")


def write_failure(path: str | os.PathLike, error: OSError) -> WriteError:
    """``error``, raised while writing ``path``, as the :class:`WriteError` that names ``path``."""
    # HDF5's messages run over several lines and name the temporary file: the errno says it in brief
    if isinstance(error.errno, int):
        cause = os.strerror(error.errno)
    else:
        cause = " ".join(str(error).split()) or type(error).__name__
    return WriteError(error.errno, cause, str(path))


def temporary_path(path: str | os.PathLike) -> Path:
    """``.<name>.tmp-<host>-<pid>-<thread>`` beside ``path`` (hidden; never ends in the target's suffix)."""
    path = Path(path)
    host = socket.gethostname().replace(os.sep, "_") or "host"
    return path.with_name(f".{path.name}{_MARK}{host}-{os.getpid()}-{threading.get_ident()}")


def stale_temporaries(path: str | os.PathLike) -> list[Path]:
    """Every temporary file of ``path`` (of any host or process) that exists now."""
    path = Path(path)
    if not path.parent.is_dir():
        return []
    return sorted(path.parent.glob(f".{path.name}{_MARK}*"))


def commit(temporary: Path, path: str | os.PathLike, alongside: Callable[[], T] | None = None) -> T | None:
    """Flush ``temporary`` to disk and rename it to ``path`` (a finished :func:`temporary_path` file).

    ``alongside`` (e.g. a checksum of the file) runs on this thread while a second thread waits for the
    flush: one reads the page cache, the other waits on the disk, so the two overlap instead of adding
    up. Its result is returned; if it raises, nothing is renamed.
    """
    # the final name must never point at data still in the page cache
    if alongside is None:
        _fsync(temporary)
        result = None
    else:
        with ThreadPoolExecutor(1, thread_name_prefix="onebev-fsync") as flusher:
            flushed = flusher.submit(_fsync, temporary)
            result = alongside()
            flushed.result()
    os.replace(temporary, path)
    with contextlib.suppress(OSError):  # make the rename itself durable where the platform allows it
        folder = os.open(Path(path).parent, os.O_RDONLY)
        try:
            os.fsync(folder)
        finally:
            os.close(folder)
    return result


def _fsync(path: Path) -> None:
    """Wait until ``path``'s data is on disk."""
    with open(path, "rb") as handle:
        os.fsync(handle.fileno())


def write_atomic(path: str | os.PathLike, writer: Callable[[Path], Any]) -> None:
    """Let ``writer`` fill a temporary file beside ``path`` (parents created), then :func:`commit` it.

    ``writer`` receives the temporary path and writes the whole file there. On any error the
    temporary file is removed and the error propagates, an OSError as the :class:`WriteError` naming
    ``path``; ``path`` is then untouched.
    """
    path = Path(path)
    temporary = temporary_path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        writer(temporary)
        commit(temporary, path)
    except WriteError:
        raise
    except OSError as error:
        raise write_failure(path, error) from None
    finally:
        with contextlib.suppress(OSError):  # gone after the rename, or never created
            temporary.unlink()


def write_bytes_atomic(path: str | os.PathLike, data: bytes) -> None:
    """:func:`write_atomic` of ``data``."""
    write_atomic(path, lambda temporary: temporary.write_bytes(data))


def write_text_atomic(path: str | os.PathLike, text: str) -> None:
    """:func:`write_atomic` of ``text`` as UTF-8."""
    write_bytes_atomic(path, text.encode("utf-8"))


def make_folder(path: str | os.PathLike) -> None:
    """Create the folder ``path`` with its parents (an existing one is fine); a refusal is a :class:`WriteError`."""
    try:
        Path(path).mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise write_failure(path, error) from None


def append_text(path: str | os.PathLike, text: str) -> None:
    """Append ``text`` as UTF-8 to the file ``path`` (created if absent), whole or not at all: a log's new rows.

    A write the file system refuses cuts the file back to the length it had and raises the :class:`WriteError`
    naming ``path``, so a later reader never meets half a row.
    """
    data = memoryview(text.encode("utf-8"))
    try:
        with open(path, "ab", buffering=0) as handle:  # unbuffered: a refused write fails here, not at close
            start = handle.seek(0, os.SEEK_END)
            try:
                while data:
                    data = data[handle.write(data):]
            except OSError:
                handle.truncate(start)
                raise
    except OSError as error:
        raise write_failure(path, error) from None

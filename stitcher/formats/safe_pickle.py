"""A restricted unpickler for dataset files (DeepAccident's calib ``.pkl``): data only, never code.

``pickle.load`` imports and calls whatever a file names, so a downloaded pickle could run anything.
This unpickler resolves only the globals that numpy arrays, dtypes and scalars need (plus the bytes
helpers of protocols 0-2, which array buffers use); dicts, lists, tuples, str, bytes, int, float, bool and None
are pickle opcodes and need none. Any other global is refused before it is imported.
"""

from __future__ import annotations

import codecs
import io
import os
import pickle
from typing import Any

import numpy as np

from stitcher.errors import DataError
from stitcher.formats.inputs import read_bytes


def _numpy_globals() -> dict[str, Any]:
    """The callables numpy's own reducers emit, taken from them so no private module is imported."""
    array = np.zeros(1)
    return {
        "_reconstruct": array.__reduce__()[0],  # ndarray, protocols 0-4
        "_frombuffer": array.__reduce_ex__(5)[0],  # ndarray, protocol 5
        "scalar": np.float64(0).__reduce__()[0],  # numpy scalars
    }


_NUMPY = _numpy_globals()
# numpy 1.x pickles name numpy.core, numpy 2.x numpy._core; both resolve to this numpy's functions.
ALLOWED_GLOBALS: dict[tuple[str, str], Any] = {
    **{(f"numpy.{core}.{module}", name): _NUMPY[name]
       for core in ("core", "_core")
       for module, name in (("multiarray", "_reconstruct"), ("multiarray", "scalar"), ("numeric", "_frombuffer"))},
    ("numpy", "ndarray"): np.ndarray,
    ("numpy", "dtype"): np.dtype,
    # Protocols 0-2 store bytes as encode(latin-1 str), empty bytes as bytes() (Python 2 module name).
    ("_codecs", "encode"): codecs.encode,
    ("builtins", "bytes"): bytes,
    ("__builtin__", "bytes"): bytes,
}


class _ForbiddenGlobal(pickle.UnpicklingError):
    def __init__(self, module: str, name: str):
        super().__init__(f"{module}.{name}")
        self.qualified = f"{module}.{name}"


class _DataUnpickler(pickle.Unpickler):
    def find_class(self, module: str, name: str) -> Any:
        try:
            return ALLOWED_GLOBALS[(module, name)]
        except KeyError:
            raise _ForbiddenGlobal(module, name) from None


def loads(data: bytes, name: str) -> Any:
    """Unpickle ``data`` admitting only numpy arrays/dtypes/scalars and plain containers.

    ``name`` (the file name) goes into errors. Python 2 pickles are read with ``latin1``, the
    encoding that keeps numpy array buffers intact.

    Raises:
        DataError: naming ``name`` and the forbidden global, or saying why the bytes do not unpickle.
    """
    try:
        return _DataUnpickler(io.BytesIO(data), encoding="latin1").load()
    except _ForbiddenGlobal as error:
        raise DataError(f"{name}: pickle refers to {error.qualified}, which is not allowed "
                        "(only numpy arrays and plain containers are read)") from None
    except Exception as error:  # noqa: BLE001 - a corrupt pickle can fail with almost any exception type
        raise DataError(f"{name}: not a readable pickle ({type(error).__name__}: {error})") from None


def load(path: str | os.PathLike) -> Any:
    """Read and unpickle a file with :func:`loads`; DataError naming the file if it cannot be read."""
    return loads(read_bytes(path, "pickle"), str(path))

"""Writers of the synthetic datasets' files, all through the one atomic writer (``stitcher.formats.atomic``)."""

from __future__ import annotations

import io
import json
import pickle
import zipfile
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from stitcher.formats.atomic import write_bytes_atomic as write_bytes


def write_json(path: Path, obj: Any) -> None:
    """JSON with a stable layout (records keep their field order; indent 1 like nuScenes' tables)."""
    write_bytes(path, json.dumps(obj, indent=1).encode())


def write_image(path: Path, image: np.ndarray, jpeg_quality: int = 90) -> None:
    """Encode a BGR image by the file's extension (.jpg or .png) and write it atomically."""
    suffix = Path(path).suffix.lower()
    params = [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality] if suffix in (".jpg", ".jpeg") else []
    ok, encoded = cv2.imencode(suffix, image, params)
    if not ok:
        raise OSError(f"{path}: cannot encode image")
    write_bytes(path, encoded.tobytes())


def write_pickle(path: Path, obj: Any) -> None:
    write_bytes(path, pickle.dumps(obj, protocol=4))


def write_npz(path: Path, **arrays: np.ndarray) -> None:
    """A compressed ``.npz`` readable by ``np.load``, byte-identical for identical arrays.

    ``np.savez_compressed`` stamps the current time into the zip entries, hence this writer.
    """
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", compression=zipfile.ZIP_DEFLATED) as archive:
        for name, array in arrays.items():
            entry = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            entry.compress_type = zipfile.ZIP_DEFLATED
            with archive.open(entry, "w") as member:
                np.lib.format.write_array(member, np.asarray(array), allow_pickle=False)
    write_bytes(path, buffer.getvalue())

"""JPEG structure read without decoding: the frame size from the SOF header, and the end marker.

A release holds tens of thousands of panoramas; a full decode (~15 ms each at 600x9600) would be most
of an import, while the header gives the decoded size and the end-of-image marker tells a complete file
from a truncated one (libjpeg silently pads a truncated stream with grey, so decoding alone would not).
"""

from __future__ import annotations

from typing import NamedTuple

from stitcher.errors import DataError

SOI, EOI = b"\xff\xd8", b"\xff\xd9"
# The end marker must sit near the end of the file; a little trailing data after it is tolerated.
_TAIL = 4096
# Start-of-frame markers (baseline, progressive, lossless, arithmetic): C0..CF except DHT, JPG and DAC.
_SOF_MARKERS = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}
# Markers without a length field: TEM and the restart markers.
_STANDALONE = frozenset([0x01, *range(0xD0, 0xD8)])
_START_OF_SCAN = 0xDA


class JpegFrame(NamedTuple):
    """What a JPEG's start-of-frame header says the decoded image is."""

    height: int
    width: int
    components: int


def require_end_marker(data: bytes, name: str) -> None:
    """Raise DataError naming ``name`` unless the end-of-image marker closes the stream."""
    if EOI not in data[-_TAIL:]:
        raise DataError(f"{name}: truncated JPEG (no end-of-image marker)")


def read_jpeg_frame(data: bytes, name: str) -> JpegFrame:
    """Size and channel count of a complete JPEG, from its markers only.

    Raises:
        DataError: naming ``name`` when the bytes are not a JPEG, lack the end marker, or their
            header is cut or has no start-of-frame segment before the scan.
    """
    if data[:2] != SOI:
        raise DataError(f"{name}: not a JPEG file (no start-of-image marker)")
    require_end_marker(data, name)
    pos = 2
    while pos + 4 <= len(data):
        if data[pos] != 0xFF:
            raise DataError(f"{name}: corrupt JPEG header (no marker at byte {pos})")
        marker = data[pos + 1]
        if marker == 0xFF:  # fill byte before a marker
            pos += 1
            continue
        if marker in _STANDALONE:
            pos += 2
            continue
        if marker == _START_OF_SCAN or marker == EOI[1]:
            break
        length = int.from_bytes(data[pos + 2:pos + 4], "big")
        if length < 2:
            raise DataError(f"{name}: corrupt JPEG header (segment length {length} at byte {pos})")
        if marker in _SOF_MARKERS:
            if pos + 10 > len(data):
                break
            return JpegFrame(height=int.from_bytes(data[pos + 5:pos + 7], "big"),
                             width=int.from_bytes(data[pos + 7:pos + 9], "big"), components=data[pos + 9])
        pos += 2 + length
    raise DataError(f"{name}: JPEG header has no frame size (start-of-frame) segment")

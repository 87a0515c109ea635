"""Byte-level primitives every ADS layout uses: the buffer type, payload-size checks and
Windows-1252 PLC strings (TwinCAT's ``STRING`` encoding, NUL-terminated on the wire)."""

from __future__ import annotations

from typing import TypeAlias

from shared.errors import ProtocolError

__all__ = [
    "PLC_ENCODING",
    "ReadableBuffer",
    "decode_plc_string",
    "encode_plc_string",
    "encode_text",
    "expect_min",
    "expect_size",
]

ReadableBuffer: TypeAlias = bytes | bytearray | memoryview
"""Anything the decoders accept: a contiguous byte buffer."""

#: Encoding of PLC strings and names.
PLC_ENCODING = "cp1252"


def expect_size(what: str, data: ReadableBuffer, size: int, fields: str) -> None:
    """Raise :class:`ProtocolError` unless ``data`` is exactly ``size`` bytes."""
    if len(data) != size:
        raise ProtocolError(f"{what}: payload is {len(data)} bytes, expected {size} ({fields})")


def expect_min(what: str, data: ReadableBuffer, size: int, fields: str) -> None:
    """Raise :class:`ProtocolError` if ``data`` is shorter than ``size`` bytes."""
    if len(data) < size:
        raise ProtocolError(
            f"{what}: payload is {len(data)} bytes, needs at least {size} ({fields})"
        )


def encode_text(what: str, text: str) -> bytes:
    """``text`` as Windows-1252 without NUL; :class:`ProtocolError` naming ``what`` if not."""
    try:
        raw = text.encode(PLC_ENCODING)
    except UnicodeEncodeError as exc:
        raise ProtocolError(f"{what} {text!r} is not encodable as Windows-1252") from exc
    if 0 in raw:
        raise ProtocolError(f"{what} {text!r} contains a NUL character")
    return raw


def decode_plc_string(data: ReadableBuffer) -> str:
    """Text up to the first NUL (or the end), decoded as Windows-1252.

    For names in 0xF003/0xF004/0xF009/0xF011 requests, which arrive NUL-terminated.
    """
    raw = bytes(data)
    nul = raw.find(0)
    if nul >= 0:
        raw = raw[:nul]
    try:
        return raw.decode(PLC_ENCODING)
    except UnicodeDecodeError as exc:
        raise ProtocolError(f"PLC string is not valid Windows-1252: {exc.reason}") from None


def encode_plc_string(text: str) -> bytes:
    """``text`` as Windows-1252 plus the terminating NUL."""
    return encode_text("PLC string", text) + b"\x00"

"""ADS symbol and data-type entries (the 0xF009 reply, 0xF00B upload elements, 0xF00E/0xF011
elements) and the uploads made of them, the upload infos (0xF00C, 0xF00F) and the symbol handle
replies (0xF003, 0xF006): dataclasses, encoders and decoders. Pure: no I/O."""

from __future__ import annotations

import struct
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

from rt_controller.ads.constants import (
    ADSDATATYPEFLAG_ATTRIBUTES,
    ADSDATATYPEFLAG_COPYMASK,
    ADSDATATYPEFLAG_DATATYPE,
    ADSDATATYPEFLAG_ENUMINFOS,
    ADSDATATYPEFLAG_METHODINFOS,
    ADSDATATYPEFLAG_TYPEGUID,
    ADSSYMBOLFLAG_ATTRIBUTES,
    ADSSYMBOLFLAG_EXTENDEDFLAGS,
    ADSSYMBOLFLAG_TYPEGUID,
)
from rt_controller.ads.primitives import PLC_ENCODING, ReadableBuffer, encode_text
from shared.errors import ProtocolError

__all__ = [
    "HANDLE_SIZE",
    "UPLOAD_INFO2_SIZES",
    "UPLOAD_INFO_SIZE",
    "AdsDataTypeEntry",
    "AdsEnumInfo",
    "AdsSymbolEntry",
    "ArrayInfo",
    "decode_data_type_entry",
    "decode_data_type_upload",
    "decode_handle",
    "decode_symbol_entry",
    "decode_symbol_upload",
    "encode_data_type_entry",
    "encode_data_type_upload",
    "encode_handle_reply",
    "encode_handle_tail",
    "encode_symbol_entry",
    "encode_symbol_upload",
    "encode_upload_info",
    "encode_upload_info2",
]

# Data-type entries nest (struct in struct); a bound keeps hostile input from recursing deeply.
_MAX_DATA_TYPE_DEPTH = 32

_U16 = struct.Struct("<H")
_U32 = struct.Struct("<I")
_SYMBOL_HEAD = struct.Struct("<IIIIIHHHHH")
_DATA_TYPE_HEAD = struct.Struct("<IIIIIIIIHHHHH")
_ARRAY_INFO = struct.Struct("<iI")
_HANDLE_EXT_TAIL = struct.Struct("<IIH")  # size, typeDecoration, typeNameLen (after the handle)
_UPLOAD_INFO = struct.Struct("<II")
_UPLOAD_INFO2 = struct.Struct("<16I")

#: Bytes of a symbol handle (0xF003 reply, 0xF006 write data, 0xF005 index offset).
HANDLE_SIZE = _U32.size
#: Bytes of the 0xF00C upload info: symbol count u32, symbol upload length u32.
UPLOAD_INFO_SIZE = _UPLOAD_INFO.size
#: The lengths of the 0xF00F upload info clients read (TwinCAT answers the largest that fits).
UPLOAD_INFO2_SIZES = (64, 24, 8)

# Trailing sections an entry's flags announce but this codec does not write: a client that saw
# the flag would read bytes that are not there.
_SYMBOL_FLAGS_UNSUPPORTED = (
    ADSSYMBOLFLAG_TYPEGUID | ADSSYMBOLFLAG_ATTRIBUTES | ADSSYMBOLFLAG_EXTENDEDFLAGS
)
_DATA_TYPE_FLAGS_UNSUPPORTED = (
    ADSDATATYPEFLAG_TYPEGUID
    | ADSDATATYPEFLAG_COPYMASK
    | ADSDATATYPEFLAG_METHODINFOS
    | ADSDATATYPEFLAG_ATTRIBUTES
)


# ============================================================================================
# Symbol and data-type entries (0xF009 reply, 0xF00B elements, 0xF00E/0xF011 elements)
# ============================================================================================


@dataclass(frozen=True, slots=True)
class ArrayInfo:
    """One array dimension: ``elements`` entries starting at index ``lower_bound``."""

    lower_bound: int
    elements: int


@dataclass(frozen=True, slots=True)
class AdsSymbolEntry:
    """An ADS symbol as announced by 0xF009 (one entry) and 0xF00B (concatenated entries).

    Parameters
    ----------
    name : str
        Full symbol path, e.g. ``"MAIN.fbAxis.fActPos"``.
    type_name : str
        PLC type as written in IEC 61131-3, e.g. ``"LREAL"``, ``"ARRAY [0..4] OF LREAL"``.
    index_group, index_offset : int
        Where the value lives (e.g. 0x4040 and its byte offset).
    size : int
        Value size in bytes.
    data_type : int
        ``ADST_*`` id (``ADST_BIGTYPE`` for structs).
    flags : int
        ``ADSSYMBOLFLAG_*`` bits, 16 bits wide: the upper half of the wire field carries the
        array dimension count (ads-client reads u16 flags + u16 arrayDim).
    comment : str
    array_info : tuple of ArrayInfo
        One entry per array dimension.
    """

    name: str
    type_name: str
    index_group: int
    index_offset: int
    size: int
    data_type: int
    flags: int = 0
    comment: str = ""
    array_info: tuple[ArrayInfo, ...] = ()


@dataclass(frozen=True, slots=True)
class AdsEnumInfo:
    """One enumerator of an enum data type: ``name`` and its integer ``value``."""

    name: str
    value: int


@dataclass(frozen=True, slots=True)
class AdsDataTypeEntry:
    """An ADS data type as served by 0xF00E (concatenated) and 0xF011 (one entry).

    A struct is an entry with ``sub_items``, each an entry for one member with flags
    ``ADSDATATYPEFLAG_DATAITEM``, ``name`` = member name, ``type_name`` = member type and
    ``offset`` = byte offset in the struct. An array type names its element type in
    ``type_name`` and lists its dimensions in ``array_info``. An enum sets
    ``ADSDATATYPEFLAG_ENUMINFOS`` and lists ``enum_infos`` (values ``size`` bytes wide).

    Parameters
    ----------
    name : str
        Type name (``"ST_AxisState"``), or member name for a sub-item.
    type_name : str
        Base/element type name, ``""`` for a struct.
    size : int
        Bytes.
    data_type : int
        ``ADST_*`` id (``ADST_BIGTYPE`` for structs).
    flags : int
        ``ADSDATATYPEFLAG_*`` bits; GUID, copy-mask, method and attribute sections are not
        supported.
    offset : int
        Byte offset inside the parent (sub-items), else 0.
    comment : str
    array_info : tuple of ArrayInfo
    sub_items : tuple of AdsDataTypeEntry
    enum_infos : tuple of AdsEnumInfo
    version : int
        Entry version; TwinCAT writes 1.
    hash_value, type_hash_value : int
        Type hashes; 0 is accepted by the clients.
    """

    name: str
    type_name: str
    size: int
    data_type: int
    flags: int = ADSDATATYPEFLAG_DATATYPE
    offset: int = 0
    comment: str = ""
    array_info: tuple[ArrayInfo, ...] = ()
    sub_items: tuple[AdsDataTypeEntry, ...] = ()
    enum_infos: tuple[AdsEnumInfo, ...] = ()
    version: int = 1
    hash_value: int = 0
    type_hash_value: int = 0


def _encode_entry_strings(what: str, *texts: str) -> list[bytes]:
    out = []
    for text in texts:
        raw = encode_text(what, text)
        if len(raw) > 0xFFFF:
            raise ProtocolError(f"{what}: string of {len(raw)} bytes exceeds the u16 length field")
        out.append(raw)
    return out


def _encode_array_info(array_info: Sequence[ArrayInfo]) -> bytes:
    return b"".join(_ARRAY_INFO.pack(a.lower_bound, a.elements) for a in array_info)


def encode_symbol_entry(entry: AdsSymbolEntry) -> bytes:
    """Encode one symbol entry; its ``entryLength`` covers every byte returned.

    Layout: entryLength u32, ig u32, io u32, size u32, dataType u32, flags u16, arrayDim u16,
    nameLen u16, typeLen u16, commentLen u16, name\\0, type\\0, comment\\0,
    arrayDim x (lBound i32, elements u32). pyads requires the 0xF009 reply to be exactly
    entryLength bytes.
    """
    if entry.flags & ~0xFFFF or entry.flags & _SYMBOL_FLAGS_UNSUPPORTED:
        raise ProtocolError(
            f"symbol {entry.name!r}: flags 0x{entry.flags:X} must fit 16 bits and not announce "
            "GUID/attribute/extended sections"
        )
    if len(entry.array_info) > 0xFFFF:
        raise ProtocolError(f"symbol {entry.name!r}: too many array dimensions")
    name, type_name, comment = _encode_entry_strings(
        f"symbol {entry.name!r}", entry.name, entry.type_name, entry.comment
    )
    arrays = _encode_array_info(entry.array_info)
    entry_length = _SYMBOL_HEAD.size + len(name) + len(type_name) + len(comment) + 3 + len(arrays)
    return b"".join(
        (
            _SYMBOL_HEAD.pack(
                entry_length,
                entry.index_group,
                entry.index_offset,
                entry.size,
                entry.data_type,
                entry.flags,
                len(entry.array_info),
                len(name),
                len(type_name),
                len(comment),
            ),
            name,
            b"\x00",
            type_name,
            b"\x00",
            comment,
            b"\x00",
            arrays,
        )
    )


def encode_data_type_entry(entry: AdsDataTypeEntry) -> bytes:
    """Encode one data type entry (recursively with its sub-items).

    Layout: entryLength u32, version u32, hashValue u32, typeHashValue u32, size u32,
    offset u32, dataType u32, flags u32, nameLen u16, typeLen u16, commentLen u16, arrayDim u16,
    subItems u16, name\\0, type\\0, comment\\0, arrayDim x (lBound i32, elements u32),
    subItems x entry (each with its own entryLength), and with ``ADSDATATYPEFLAG_ENUMINFOS``:
    count u16, count x (nameLen u8, name\\0, value[size]).
    """
    where = f"data type {entry.name!r}"
    if entry.flags & _DATA_TYPE_FLAGS_UNSUPPORTED:
        raise ProtocolError(
            f"{where}: flags 0x{entry.flags:X} announce GUID/copy-mask/method/attribute "
            "sections, which are not supported"
        )
    has_enum_flag = bool(entry.flags & ADSDATATYPEFLAG_ENUMINFOS)
    if has_enum_flag != bool(entry.enum_infos):
        raise ProtocolError(f"{where}: ADSDATATYPEFLAG_ENUMINFOS must be set iff enum_infos given")
    if len(entry.array_info) > 0xFFFF or len(entry.sub_items) > 0xFFFF:
        raise ProtocolError(f"{where}: too many array dimensions or sub-items")
    name, type_name, comment = _encode_entry_strings(
        where, entry.name, entry.type_name, entry.comment
    )
    tail = [_encode_array_info(entry.array_info)]
    tail.extend(encode_data_type_entry(sub) for sub in entry.sub_items)
    if entry.enum_infos:
        tail.append(_encode_enum_infos(where, entry))
    tail_size = sum(len(t) for t in tail)
    entry_length = _DATA_TYPE_HEAD.size + len(name) + len(type_name) + len(comment) + 3 + tail_size
    head = _DATA_TYPE_HEAD.pack(
        entry_length,
        entry.version,
        entry.hash_value,
        entry.type_hash_value,
        entry.size,
        entry.offset,
        entry.data_type,
        entry.flags,
        len(name),
        len(type_name),
        len(comment),
        len(entry.array_info),
        len(entry.sub_items),
    )
    return b"".join((head, name, b"\x00", type_name, b"\x00", comment, b"\x00", *tail))


def _encode_enum_infos(where: str, entry: AdsDataTypeEntry) -> bytes:
    if entry.size not in (1, 2, 4, 8) or len(entry.enum_infos) > 0xFFFF:
        raise ProtocolError(f"{where}: enum needs size 1, 2, 4 or 8 and at most 65535 values")
    parts = [_U16.pack(len(entry.enum_infos))]
    for info in entry.enum_infos:
        raw = encode_text(f"{where} enumerator", info.name)
        if len(raw) > 0xFF:
            raise ProtocolError(f"{where}: enumerator name {info.name!r} exceeds 255 bytes")
        try:
            value = info.value.to_bytes(entry.size, "little", signed=True)
        except OverflowError:
            raise ProtocolError(
                f"{where}: enumerator {info.name!r} value {info.value} does not fit "
                f"{entry.size} bytes"
            ) from None
        parts.extend((bytes((len(raw),)), raw, b"\x00", value))
    return b"".join(parts)


def _decode_entry_strings(
    what: str, buf: ReadableBuffer, pos: int, end: int, lengths: Sequence[int]
) -> tuple[list[str], int]:
    texts = []
    for field, length in zip(("name", "type", "comment"), lengths, strict=False):
        if length + 1 > end - pos:
            raise ProtocolError(f"{what}: {field} of {length} bytes + NUL overruns the entry")
        if buf[pos + length] != 0:
            raise ProtocolError(f"{what}: {field} is not NUL-terminated")
        try:
            texts.append(bytes(buf[pos : pos + length]).decode(PLC_ENCODING))
        except UnicodeDecodeError:
            raise ProtocolError(f"{what}: {field} is not valid Windows-1252") from None
        pos += length + 1
    return texts, pos


def _decode_array_info(
    what: str, buf: ReadableBuffer, pos: int, end: int, dims: int
) -> tuple[tuple[ArrayInfo, ...], int]:
    if 8 * dims > end - pos:
        raise ProtocolError(f"{what}: {dims} array dimensions overrun the entry")
    infos = tuple(ArrayInfo(*_ARRAY_INFO.unpack_from(buf, pos + 8 * i)) for i in range(dims))
    return infos, pos + 8 * dims


def _entry_bounds(what: str, buf: ReadableBuffer, offset: int, head_size: int) -> int:
    if offset < 0 or len(buf) - offset < head_size:
        raise ProtocolError(f"{what}: needs {head_size} header bytes, got {len(buf) - offset}")
    entry_length = _U32.unpack_from(buf, offset)[0]
    if not head_size <= entry_length <= len(buf) - offset:
        raise ProtocolError(
            f"{what}: entryLength {entry_length} outside {head_size}..{len(buf) - offset}"
        )
    return offset + entry_length


def decode_symbol_entry(buf: ReadableBuffer, offset: int = 0) -> tuple[AdsSymbolEntry, int]:
    """Decode one symbol entry at ``offset``; return it and the offset of the next entry.

    Decodes the layout :func:`encode_symbol_entry` writes; bytes after the array info (GUID,
    attributes of real TwinCAT entries) are skipped via entryLength.
    """
    what = "symbol entry"
    end = _entry_bounds(what, buf, offset, _SYMBOL_HEAD.size)
    (_, group, ioffs, size, dtype, flags, dims, n_name, n_type, n_comment) = (
        _SYMBOL_HEAD.unpack_from(buf, offset)
    )
    texts, pos = _decode_entry_strings(
        what, buf, offset + _SYMBOL_HEAD.size, end, (n_name, n_type, n_comment)
    )
    arrays, pos = _decode_array_info(what, buf, pos, end, dims)
    entry = AdsSymbolEntry(texts[0], texts[1], group, ioffs, size, dtype, flags, texts[2], arrays)
    return entry, end


def decode_data_type_entry(buf: ReadableBuffer, offset: int = 0) -> tuple[AdsDataTypeEntry, int]:
    """Decode one data type entry at ``offset``; return it and the offset of the next entry.

    Decodes what :func:`encode_data_type_entry` writes (sub-items nest at most 32 deep);
    entries announcing unsupported sections (GUID, copy mask, methods, attributes) are
    rejected, since the enum section after them could not be located.
    """
    return _decode_data_type_entry(buf, offset, 0)


def _decode_data_type_entry(
    buf: ReadableBuffer, offset: int, depth: int
) -> tuple[AdsDataTypeEntry, int]:
    what = "data type entry"
    if depth > _MAX_DATA_TYPE_DEPTH:
        raise ProtocolError(f"{what}: sub-items nest deeper than {_MAX_DATA_TYPE_DEPTH}")
    end = _entry_bounds(what, buf, offset, _DATA_TYPE_HEAD.size)
    (
        _,
        version,
        hash_value,
        type_hash_value,
        size,
        member_offset,
        dtype,
        flags,
        n_name,
        n_type,
        n_comment,
        dims,
        n_sub,
    ) = _DATA_TYPE_HEAD.unpack_from(buf, offset)
    if flags & _DATA_TYPE_FLAGS_UNSUPPORTED:
        raise ProtocolError(f"{what}: flags 0x{flags:X} announce unsupported sections")
    texts, pos = _decode_entry_strings(
        what, buf, offset + _DATA_TYPE_HEAD.size, end, (n_name, n_type, n_comment)
    )
    arrays, pos = _decode_array_info(what, buf, pos, end, dims)
    subs = []
    for _ in range(n_sub):
        # A sub-item must lie inside its parent: bound the view to the parent's entryLength.
        sub, pos = _decode_data_type_entry(memoryview(buf)[:end], pos, depth + 1)
        subs.append(sub)
    enums: tuple[AdsEnumInfo, ...] = ()
    if flags & ADSDATATYPEFLAG_ENUMINFOS:
        enums, pos = _decode_enum_infos(what, buf, pos, end, size)
    entry = AdsDataTypeEntry(
        name=texts[0],
        type_name=texts[1],
        size=size,
        data_type=dtype,
        flags=flags,
        offset=member_offset,
        comment=texts[2],
        array_info=arrays,
        sub_items=tuple(subs),
        enum_infos=enums,
        version=version,
        hash_value=hash_value,
        type_hash_value=type_hash_value,
    )
    return entry, end


def _decode_enum_infos(
    what: str, buf: ReadableBuffer, pos: int, end: int, size: int
) -> tuple[tuple[AdsEnumInfo, ...], int]:
    if end - pos < 2:
        raise ProtocolError(f"{what}: enum count overruns the entry")
    count = _U16.unpack_from(buf, pos)[0]
    pos += 2
    infos = []
    for i in range(count):
        if end - pos < 1:
            raise ProtocolError(f"{what}: enumerator {i} overruns the entry")
        n_name = buf[pos]
        texts, pos = _decode_entry_strings(what, buf, pos + 1, end, (n_name,))
        if size > end - pos:
            raise ProtocolError(f"{what}: enumerator {i} value of {size} bytes overruns the entry")
        value = int.from_bytes(buf[pos : pos + size], "little", signed=True)
        infos.append(AdsEnumInfo(texts[0], value))
        pos += size
    return tuple(infos), pos


def encode_symbol_upload(entries: Iterable[AdsSymbolEntry]) -> bytes:
    """Read data of a 0xF00B reply: the symbol entries back to back."""
    return b"".join(encode_symbol_entry(e) for e in entries)


def decode_symbol_upload(buf: ReadableBuffer) -> tuple[AdsSymbolEntry, ...]:
    """Split a 0xF00B reply into its symbol entries."""
    entries = []
    pos = 0
    while pos < len(buf):
        entry, pos = decode_symbol_entry(buf, pos)
        entries.append(entry)
    return tuple(entries)


def encode_data_type_upload(entries: Iterable[AdsDataTypeEntry]) -> bytes:
    """Read data of a 0xF00E reply: the data type entries back to back."""
    return b"".join(encode_data_type_entry(e) for e in entries)


def decode_data_type_upload(buf: ReadableBuffer) -> tuple[AdsDataTypeEntry, ...]:
    """Split a 0xF00E reply into its data type entries."""
    entries = []
    pos = 0
    while pos < len(buf):
        entry, pos = decode_data_type_entry(buf, pos)
        entries.append(entry)
    return tuple(entries)


# ============================================================================================
# Upload infos (0xF00C, 0xF00F) and symbol handles (0xF003, 0xF006)
# ============================================================================================


def encode_upload_info(symbol_count: int, symbol_bytes: int) -> bytes:
    """0xF00C reply: symbol count u32, length of the 0xF00B symbol upload u32."""
    return _UPLOAD_INFO.pack(symbol_count, symbol_bytes)


def encode_upload_info2(
    symbol_count: int,
    symbol_bytes: int,
    data_type_count: int,
    data_type_bytes: int,
    encoding: int,
    read_length: int = 64,
) -> bytes:
    """0xF00F reply: the largest of 64, 24 or 8 bytes that fits ``read_length`` (at least 8).

    u32 fields: symbol count, symbol upload length, data-type count, data-type upload length,
    max / used / invalid dynamic symbols (0), code page (``encoding``), flags (0), 7 reserved.
    """
    full = _UPLOAD_INFO2.pack(
        symbol_count, symbol_bytes, data_type_count, data_type_bytes, 0, 0, 0, encoding, 0,
        *([0] * 7),
    )  # fmt: skip
    size = next((n for n in UPLOAD_INFO2_SIZES if read_length >= n), None)
    if size is None:
        raise ProtocolError(f"upload info: read length {read_length} is below 8 bytes")
    return full[:size]


def encode_handle_tail(size: int, type_name: str) -> bytes:
    """What follows the handle in an extended 0xF003 reply (ads-client): symbol size u32,
    typeDecoration u32 (0), typeNameLen u16, typeName + NUL (Windows-1252)."""
    raw = encode_text("type name", type_name)
    return _HANDLE_EXT_TAIL.pack(size, 0, len(raw)) + raw + b"\x00"


def encode_handle_reply(handle: int, tail: bytes = b"") -> bytes:
    """0xF003 reply: handle u32, then ``tail`` (:func:`encode_handle_tail`) when the client
    asked for the extended form (pyads reads 4 bytes; ads-client more)."""
    return _U32.pack(handle) + tail


def decode_handle(data: ReadableBuffer) -> int:
    """The u32 handle of a 0xF006 release request (exactly ``HANDLE_SIZE`` bytes)."""
    if len(data) != HANDLE_SIZE:
        raise ProtocolError(f"symbol handle: payload is {len(data)} bytes, expected 4 (handle)")
    return int(_U32.unpack(data)[0])

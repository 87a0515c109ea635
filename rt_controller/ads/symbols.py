"""The PLC symbol table generated from :mod:`shared.ads_contract`, and the index-group services
on it: handles, values by handle and by name, symbol and data-type info and uploads, and raw
reads/writes of PLC memory (index group 0x4040, index offset = image offset).

Two layers: :class:`SymbolTable` is pure (contract -> encoded entries, name lookup, access
checks); :class:`PlcMemory` binds it to the process image and answers ``(index group, index
offset)`` requests with ``(ADS result, data)``. Per-connection symbol handles live in a
:class:`HandleTable`. Nothing here does I/O or raises on client input: every failure is an ADS
return code.

Access rule (documented in docs/ads-interface.md): a write that touches any byte of a
controller-owned symbol (``Access.CONTROLLER_WRITES``) is refused with
``AdsErrorCode.INVALID_ACCESS`` (0x704, "reading/writing not permitted"), the code TwinCAT uses
for writes to read-only symbols; 0x723 "access denied" is left to authentication failures.
"""

from __future__ import annotations

import re
from bisect import bisect_right
from collections.abc import Iterable
from dataclasses import dataclass

from rt_controller.ads.codec import (
    HANDLE_SIZE,
    UPLOAD_INFO2_SIZES,
    UPLOAD_INFO_SIZE,
    AdsDataTypeEntry,
    AdsSymbolEntry,
    ArrayInfo,
    ReadableBuffer,
    decode_handle,
    encode_data_type_entry,
    encode_data_type_upload,
    encode_handle_reply,
    encode_handle_tail,
    encode_symbol_entry,
    encode_symbol_upload,
    encode_upload_info,
    encode_upload_info2,
)
from rt_controller.ads.constants import (
    ADSDATATYPEFLAG_DATAITEM,
    ADSIGRP_SYM_DT_INFOBYNAMEEX,
    ADSIGRP_SYM_DT_UPLOAD,
    ADSIGRP_SYM_HNDBYNAME,
    ADSIGRP_SYM_INFOBYNAMEEX,
    ADSIGRP_SYM_RELEASEHND,
    ADSIGRP_SYM_UPLOAD,
    ADSIGRP_SYM_UPLOADINFO,
    ADSIGRP_SYM_UPLOADINFO2,
    ADSIGRP_SYM_VALBYHND,
    ADSIGRP_SYM_VALBYNAME,
    ADSIGRP_SYM_VERSION,
    ADSSYMBOLFLAG_READONLY,
    ADST_BIGTYPE,
    ADST_STRING,
    AdsErrorCode,
)
from rt_controller.image import ProcessImage
from rt_controller.layout import overlaps_status, status_range
from shared.ads_contract import (
    IMAGE_SIZE,
    INDEXGROUP_DATA,
    STRUCT_TYPES,
    SYMBOLS,
    Access,
    BaseType,
    StructType,
    Symbol,
)
from shared.errors import ConfigError

__all__ = [
    "DEFAULT_MAX_HANDLES",
    "DEFAULT_MAX_NAME_BYTES",
    "DEFAULT_PATH_CACHE_ENTRIES",
    "NATURAL_SIZE",
    "SYMBOL_VERSION",
    "UPLOAD_INFO_ENCODING_CP1252",
    "HandleTable",
    "PlcMemory",
    "SymbolInfo",
    "SymbolTable",
    "plc_comment",
]

#: ``read_length`` meaning "the natural size" (ads-client for 0xF003/0xF004/0xF009/0xF011).
NATURAL_SIZE = 0xFFFFFFFF
#: Symbol table version served by 0xF008 (one byte); constant, the contract is fixed at build.
SYMBOL_VERSION = 1
#: Code page announced in the 64-byte upload info: names are Windows-1252 (TwinCAT's default).
UPLOAD_INFO_ENCODING_CP1252 = 1252
#: Default for the per-connection symbol handle limit.
DEFAULT_MAX_HANDLES = 1000
#: Default for the number of array-element paths (``aCommands[17].nCycle``) cached per table;
#: the oldest entry makes room for a new one. Names that resolve to nothing are not cached.
DEFAULT_PATH_CACHE_ENTRIES = 4096
#: Default for the longest symbol or type name accepted (bytes before the NUL); TwinCAT's
#: longest paths of this contract are under 60 bytes.
DEFAULT_MAX_NAME_BYTES = 255

_E = AdsErrorCode
_OK = int(_E.NO_ERROR)
_NOT_FOUND = int(_E.SYMBOL_NOT_FOUND)
_BAD_SIZE = int(_E.INVALID_SIZE)
_BAD_OFFSET = int(_E.INVALID_INDEX_OFFSET)
_BAD_GROUP = int(_E.INVALID_INDEX_GROUP)
_NOT_PERMITTED = int(_E.INVALID_ACCESS)
_UNSUPPORTED = int(_E.SERVICE_NOT_SUPPORTED)
_NO_HANDLES = int(_E.NO_MORE_HANDLES)

_EMPTY = b""


# One path segment after the root symbol: ".member" or "[index]".
_JOINS = (b"", b".", b"[")
_SEGMENT = re.compile(r"\.\s*([A-Za-z_][A-Za-z0-9_]*)\s*|\[\s*(-?\d+)\s*\]\s*")


@dataclass(frozen=True, slots=True)
class SymbolInfo:
    """A resolved symbol path: a contract symbol, or a member / element of one.

    Parameters
    ----------
    name : str
        Path as the contract spells it, e.g. ``"GVL_Twin.stStatus.fAxisAct[2]"``.
    type_name : str
        IEC type, e.g. ``"LREAL"``, ``"ARRAY [0..4] OF LREAL"``, ``"ST_TwinCommand"``.
    offset : int
        Image offset = ADS index offset in index group 0x4040, bytes.
    size : int
        Bytes.
    ads_type : int
        ``ADST_*`` id (``ADST_BIGTYPE`` for structs and arrays of structs).
    writable : bool
        True if clients may write it (its root symbol is ``Access.CLIENT_WRITES``).
    seqlocked : bool
        True if it overlaps ``GVL_Twin.stStatus`` (read under the image's seqlock).
    entry : bytes
        Encoded ``AdsSymbolEntry`` (the 0xF009 reply; exactly ``entryLength`` bytes).
    handle_tail : bytes
        What follows the handle in an extended 0xF003 reply: size u32, typeDecoration u32,
        typeNameLen u16, typeName + NUL.
    """

    name: str
    type_name: str
    offset: int
    size: int
    ads_type: int
    writable: bool
    seqlocked: bool
    entry: bytes
    handle_tail: bytes


def _type_name(type_: BaseType | StructType, count: int) -> str:
    return type_.name if count == 1 else f"ARRAY [0..{count - 1}] OF {type_.name}"


def _ads_type(type_: BaseType | StructType) -> int:
    return type_.ads_type if isinstance(type_, BaseType) else ADST_BIGTYPE


def _array_info(count: int) -> tuple[ArrayInfo, ...]:
    return (ArrayInfo(0, count),) if count > 1 else ()


def _make_info(
    name: str,
    type_: BaseType | StructType,
    count: int,
    offset: int,
    access: Access,
    comment: str,
) -> SymbolInfo:
    type_name = _type_name(type_, count)
    size = type_.size * count
    writable = access == Access.CLIENT_WRITES
    entry = encode_symbol_entry(
        AdsSymbolEntry(
            name=name,
            type_name=type_name,
            index_group=INDEXGROUP_DATA,
            index_offset=offset,
            size=size,
            data_type=_ads_type(type_),
            flags=0 if writable else ADSSYMBOLFLAG_READONLY,
            comment=plc_comment(comment),
            array_info=_array_info(count),
        )
    )
    return SymbolInfo(
        name=name,
        type_name=type_name,
        offset=offset,
        size=size,
        ads_type=_ads_type(type_),
        writable=writable,
        seqlocked=overlaps_status(offset, size),
        entry=entry,
        handle_tail=encode_handle_tail(size, type_name),
    )


# Contract comments are Unicode; PLC strings are Windows-1252. Spell out what it lacks.
_COMMENT_SPELLING = str.maketrans({"Δ": "Delta ", "θ": "theta", "ε": "eps", "→": "->", "≤": "<="})


def plc_comment(text: str) -> str:
    """``text`` made encodable as Windows-1252 (Greek letters spelled out, else ``?``)."""
    spelled = text.translate(_COMMENT_SPELLING)
    return spelled.encode("cp1252", "replace").decode("cp1252")


def _normalise(raw: ReadableBuffer) -> bytes:
    """Name bytes up to the first NUL, stripped and ASCII-lower-cased (the lookup key)."""
    data = bytes(raw)
    nul = data.find(0)
    if nul >= 0:
        data = data[:nul]
    return data.strip().lower()


class SymbolTable:
    """Symbols, members, elements and data types of the contract, with their ADS encodings.

    Built once from the contract (validated there); lookups are dictionary hits for every
    symbol and every member of a non-array struct, and a short parse for array elements
    (``GVL_Twin.aCommands[17].fAxisCmd[2]``), cached up to a bound.

    Parameters
    ----------
    symbols : iterable of Symbol
        Contract symbols with their offsets (default: all of ``shared.ads_contract``).
    struct_types : iterable of StructType
        Struct types to serve in the data-type table.
    image_size : int
        Bytes of PLC memory (index group 0x4040 covers ``0 .. image_size - 1``).
    max_name_bytes : int
        Longest name looked up (bytes before the NUL); :meth:`name_too_long` tells the caller.
    path_cache_entries : int
        Resolved array-element paths kept; the oldest makes room for a new one.
    """

    def __init__(
        self,
        symbols: Iterable[Symbol] = SYMBOLS,
        struct_types: Iterable[StructType] = STRUCT_TYPES,
        image_size: int = IMAGE_SIZE,
        *,
        max_name_bytes: int = DEFAULT_MAX_NAME_BYTES,
        path_cache_entries: int = DEFAULT_PATH_CACHE_ENTRIES,
    ) -> None:
        if max_name_bytes < 1 or path_cache_entries < 0:
            raise ConfigError(
                f"max_name_bytes must be >= 1 and path_cache_entries >= 0, got "
                f"{max_name_bytes}, {path_cache_entries}"
            )
        self.max_name_bytes = max_name_bytes
        self.path_cache_entries = path_cache_entries
        self.symbols: tuple[Symbol, ...] = tuple(symbols)
        self.image_size = image_size
        for s in self.symbols:
            if s.offset < 0 or s.offset + s.size > image_size:
                raise ConfigError(f"symbol {s.name} [{s.offset}, +{s.size}) outside the image")
        self._roots = sorted(
            ((s.name.lower().encode("ascii"), s) for s in self.symbols),
            key=lambda kv: -len(kv[0]),
        )
        self._by_key: dict[bytes, SymbolInfo] = {}
        self._element_cache: dict[bytes, SymbolInfo] = {}
        for s in self.symbols:
            self._add_tree(s.name, s.type, s.count, s.offset, s.access, s.comment)
        # Controller-owned byte ranges, sorted, for the write check.
        owned = sorted(
            (s.offset, s.offset + s.size)
            for s in self.symbols
            if s.access == Access.CONTROLLER_WRITES
        )
        self._owned_starts = [a for a, _ in owned]
        self._owned_ends = [b for _, b in owned]

        self.symbol_upload = encode_symbol_upload(
            AdsSymbolEntry(
                name=s.name,
                type_name=s.type_name,
                index_group=INDEXGROUP_DATA,
                index_offset=s.offset,
                size=s.size,
                data_type=s.ads_type,
                flags=0 if s.access == Access.CLIENT_WRITES else ADSSYMBOLFLAG_READONLY,
                comment=plc_comment(s.comment),
                array_info=_array_info(s.count),
            )
            for s in self.symbols
        )
        self.symbol_count = len(self.symbols)
        data_types = _data_types(tuple(struct_types), self.symbols)
        self._data_types = {
            e.name.lower().encode("cp1252"): encode_data_type_entry(e) for e in data_types
        }
        self.data_type_upload = encode_data_type_upload(data_types)
        self.data_type_count = len(data_types)

    # ------------------------------------------------------------------ lookup
    def _add_tree(
        self,
        name: str,
        type_: BaseType | StructType,
        count: int,
        offset: int,
        access: Access,
        comment: str,
    ) -> None:
        self._by_key[name.lower().encode("ascii")] = _make_info(
            name, type_, count, offset, access, comment
        )
        if count == 1 and isinstance(type_, StructType):
            for m, off in zip(type_.members, type_.offsets, strict=True):
                self._add_tree(f"{name}.{m.name}", m.type, m.count, offset + off, access, m.comment)

    def name_too_long(self, raw: ReadableBuffer) -> bool:
        """True if the name in request bytes ``raw`` (up to its NUL) exceeds ``max_name_bytes``."""
        limit = self.max_name_bytes
        if len(raw) <= limit:
            return False
        with memoryview(raw) as view:
            return bytes(view[: limit + 1]).find(0) < 0

    def lookup(self, name: str | ReadableBuffer) -> SymbolInfo | None:
        """The symbol, member or element called ``name``, or None.

        ``name`` may be text or the raw request bytes: it is cut at the first NUL, stripped
        and matched case-insensitively, as TwinCAT matches names. A name longer than
        ``max_name_bytes`` is not looked up (None).
        """
        if isinstance(name, str):
            key = name.split("\x00", 1)[0].strip().lower().encode("cp1252", "replace")
        else:
            if self.name_too_long(name):
                return None
            with memoryview(name) as view:  # the NUL is within the first max_name_bytes + 1
                key = _normalise(view[: self.max_name_bytes + 1])
        if len(key) > self.max_name_bytes:
            return None
        info = self._by_key.get(key)
        if info is not None:
            return info
        if b"[" not in key:
            return None
        cache = self._element_cache
        info = cache.get(key)
        if info is not None:
            return info
        info = self._resolve(key)
        if info is not None and self.path_cache_entries:
            if len(cache) >= self.path_cache_entries:
                del cache[next(iter(cache))]  # the oldest: dicts keep insertion order
            cache[key] = info
        return info

    @property
    def cached_paths(self) -> int:
        """Array-element paths in the cache (at most ``path_cache_entries``)."""
        return len(self._element_cache)

    def _resolve(self, key: bytes) -> SymbolInfo | None:
        try:
            text = key.decode("ascii")
        except UnicodeDecodeError:
            return None
        root = next(
            (
                (root_key, sym)
                for root_key, sym in self._roots
                if key.startswith(root_key) and key[len(root_key) : len(root_key) + 1] in _JOINS
            ),
            None,
        )
        if root is None:
            return None
        root_key, sym = root
        type_: BaseType | StructType = sym.type
        count = sym.count
        offset = sym.offset
        name = sym.name
        comment = sym.comment
        pos = len(root_key)
        while pos < len(text):
            match = _SEGMENT.match(text, pos)
            if match is None:
                return None
            pos = match.end()
            member, index = match.group(1), match.group(2)
            if index is not None:
                i = int(index)
                if count == 1 or not 0 <= i < count:
                    return None
                offset += i * type_.size
                count = 1
                name = f"{name}[{i}]"
            else:
                if count != 1 or not isinstance(type_, StructType):
                    return None
                found = next(
                    (
                        (m, off)
                        for m, off in zip(type_.members, type_.offsets, strict=True)
                        if m.name.lower() == member
                    ),
                    None,
                )
                if found is None:
                    return None
                m, off = found
                type_, count, offset = m.type, m.count, offset + off
                name = f"{name}.{m.name}"
                comment = m.comment
        return _make_info(name, type_, count, offset, sym.access, comment)

    def data_type_entry(self, name: ReadableBuffer) -> bytes | None:
        """Encoded data-type entry (0xF011 reply) of a struct, array or string type, or None.

        Elementary types (LREAL, UDINT, ...) are not served: clients fall back to built-ins
        on 0x710, as TwinCAT 2 targets make them.
        """
        if self.name_too_long(name):
            return None
        with memoryview(name) as view:
            return self._data_types.get(_normalise(view[: self.max_name_bytes + 1]))

    # ------------------------------------------------------------------ memory checks
    def check_range(self, offset: int, length: int) -> int:
        """ADS result for touching ``length`` bytes of PLC memory at ``offset``."""
        if offset >= self.image_size:
            return _BAD_OFFSET
        if offset + length > self.image_size:
            return _BAD_SIZE
        return _OK

    def check_write(self, offset: int, length: int) -> int:
        """ADS result for a client write: bounds, then controller ownership (0x704)."""
        code = self.check_range(offset, length)
        if code or not length:
            return code
        i = bisect_right(self._owned_ends, offset)
        if i < len(self._owned_starts) and self._owned_starts[i] < offset + length:
            return _NOT_PERMITTED
        return _OK

    def upload_info2(self, read_length: int) -> tuple[int, bytes]:
        """0xF00F reply: exactly 64, 24 or 8 bytes, the largest that fits ``read_length``."""
        if read_length < min(UPLOAD_INFO2_SIZES):
            return _BAD_SIZE, _EMPTY
        return _OK, encode_upload_info2(
            self.symbol_count,
            len(self.symbol_upload),
            self.data_type_count,
            len(self.data_type_upload),
            UPLOAD_INFO_ENCODING_CP1252,
            read_length,
        )


def _data_types(
    struct_types: tuple[StructType, ...], symbols: tuple[Symbol, ...]
) -> tuple[AdsDataTypeEntry, ...]:
    """Struct, array and string types of the contract, elements before their users."""
    entries: dict[str, AdsDataTypeEntry] = {}

    def add_scalar(type_: BaseType) -> None:
        if type_.ads_type == ADST_STRING and type_.name not in entries:
            entries[type_.name] = AdsDataTypeEntry(
                name=type_.name, type_name="", size=type_.size, data_type=ADST_STRING
            )

    def add_array(type_: BaseType | StructType, count: int) -> None:
        name = _type_name(type_, count)
        if count > 1 and name not in entries:
            entries[name] = AdsDataTypeEntry(
                name=name,
                type_name=type_.name,
                size=type_.size * count,
                data_type=_ads_type(type_),
                array_info=_array_info(count),
            )

    for st in struct_types:
        for m in st.members:
            if isinstance(m.type, BaseType):
                add_scalar(m.type)
            add_array(m.type, m.count)
        entries[st.name] = AdsDataTypeEntry(
            name=st.name,
            type_name="",
            size=st.size,
            data_type=ADST_BIGTYPE,
            comment=plc_comment(st.comment),
            sub_items=tuple(
                AdsDataTypeEntry(
                    name=m.name,
                    type_name=m.type_name,
                    size=m.size,
                    data_type=_ads_type(m.type),
                    flags=ADSDATATYPEFLAG_DATAITEM,
                    offset=off,
                    comment=plc_comment(m.comment),
                    array_info=_array_info(m.count),
                )
                for m, off in zip(st.members, st.offsets, strict=True)
            ),
        )
    for s in symbols:
        if isinstance(s.type, BaseType):
            add_scalar(s.type)
        add_array(s.type, s.count)
    return tuple(entries.values())


class HandleTable:
    """One connection's symbol handles (0xF003 create, 0xF005 use, 0xF006 release).

    Parameters
    ----------
    limit : int
        Most handles open at once; creating one more answers 0x716 (no more handles).
    """

    __slots__ = ("_handles", "_limit", "_next")

    def __init__(self, limit: int = DEFAULT_MAX_HANDLES) -> None:
        if limit < 1:
            raise ConfigError(f"handle limit must be at least 1, got {limit}")
        self._limit = limit
        self._handles: dict[int, SymbolInfo] = {}
        self._next = 1

    def __len__(self) -> int:
        return len(self._handles)

    def create(self, info: SymbolInfo) -> int | None:
        """A new handle for ``info``, or None at the limit."""
        if len(self._handles) >= self._limit:
            return None
        handle = self._next
        while handle in self._handles or handle == 0:
            handle = (handle + 1) & 0xFFFFFFFF
        self._next = (handle + 1) & 0xFFFFFFFF
        self._handles[handle] = info
        return handle

    def get(self, handle: int) -> SymbolInfo | None:
        return self._handles.get(handle)

    def release(self, handle: int) -> bool:
        """Forget ``handle``; False if it was not open."""
        return self._handles.pop(handle, None) is not None

    def clear(self) -> None:
        self._handles.clear()


class PlcMemory:
    """Answers the PLC's index groups on the process image: ``(result, data)`` per request.

    Returned ``data`` may be a view of the image (PLC memory outside the status struct):
    copy it before yielding to the event loop. ``data`` is never longer than the requested
    read length.

    Parameters
    ----------
    table : SymbolTable
    image : ProcessImage
        Attached shared-memory image; symbol bytes at ``image.image[offset:]``.
    """

    __slots__ = ("_image", "_mem", "table")

    def __init__(self, table: SymbolTable, image: ProcessImage) -> None:
        if len(image.image) < table.image_size:
            raise ConfigError(
                f"process image has {len(image.image)} bytes, the symbol table needs "
                f"{table.image_size}"
            )
        self.table = table
        self._image = image
        self._mem = image.image

    @property
    def image(self) -> ProcessImage:
        return self._image

    @property
    def status_range(self) -> tuple[int, int]:
        """Image offsets [start, end) of ``GVL_Twin.stStatus``, read under the seqlock."""
        return status_range()

    # ------------------------------------------------------------------ raw memory
    def view(self, offset: int, length: int, seqlocked: bool | None = None) -> ReadableBuffer:
        """Bytes of PLC memory (bounds already checked): a view, or a seqlock-consistent copy."""
        if seqlocked is None:
            seqlocked = overlaps_status(offset, length)
        if seqlocked:
            return self._image.read(offset, length)
        return self._mem[offset : offset + length]

    def overlaps_status(self, offset: int, length: int) -> bool:
        """True if the range touches ``GVL_Twin.stStatus`` (read it under the seqlock)."""
        return overlaps_status(offset, length)

    # ------------------------------------------------------------------ services
    def read(
        self, handles: HandleTable, group: int, offset: int, length: int
    ) -> tuple[int, ReadableBuffer]:
        """ADS Read of ``length`` bytes at (``group``, ``offset``)."""
        table = self.table
        if group == INDEXGROUP_DATA:
            code = table.check_range(offset, length)
            if code:
                return code, _EMPTY
            return _OK, self.view(offset, length)
        if group == ADSIGRP_SYM_VALBYHND:
            info = handles.get(offset)
            if info is None:
                return _NOT_FOUND, _EMPTY
            if length > info.size:
                if info.ads_type != ADST_STRING:
                    return _BAD_SIZE, _EMPTY
                # pyads reads STRINGs into a 1024-byte buffer; TwinCAT answers the string's size.
                length = info.size
            return _OK, self.view(info.offset, length, info.seqlocked)
        if group == ADSIGRP_SYM_UPLOAD:
            return _whole(table.symbol_upload, length)
        if group == ADSIGRP_SYM_DT_UPLOAD:
            return _whole(table.data_type_upload, length)
        if group == ADSIGRP_SYM_UPLOADINFO2:
            return table.upload_info2(length)
        if group == ADSIGRP_SYM_UPLOADINFO:
            if length < UPLOAD_INFO_SIZE:
                return _BAD_SIZE, _EMPTY
            return _OK, encode_upload_info(table.symbol_count, len(table.symbol_upload))
        if group == ADSIGRP_SYM_VERSION:
            if length < 1:
                return _BAD_SIZE, _EMPTY
            return _OK, bytes((SYMBOL_VERSION,))
        if group in _NAME_GROUPS or group == ADSIGRP_SYM_RELEASEHND:
            return _UNSUPPORTED, _EMPTY
        return _BAD_GROUP, _EMPTY

    def write(self, handles: HandleTable, group: int, offset: int, data: ReadableBuffer) -> int:
        """ADS Write of ``data`` at (``group``, ``offset``)."""
        if group == INDEXGROUP_DATA:
            code = self.table.check_write(offset, len(data))
            if code == _OK and data:
                self._mem[offset : offset + len(data)] = data
            return code
        if group == ADSIGRP_SYM_VALBYHND:
            info = handles.get(offset)
            if info is None:
                return _NOT_FOUND
            return self._write_symbol(info, data)
        if group == ADSIGRP_SYM_RELEASEHND:
            if len(data) != HANDLE_SIZE:
                return _BAD_SIZE
            return _OK if handles.release(decode_handle(data)) else _NOT_FOUND
        if group in _READ_ONLY_GROUPS or group in _NAME_GROUPS:
            return _UNSUPPORTED
        return _BAD_GROUP

    def _write_symbol(self, info: SymbolInfo, data: ReadableBuffer) -> int:
        if len(data) > info.size:
            return _BAD_SIZE
        if not info.writable:
            return _NOT_PERMITTED
        self._mem[info.offset : info.offset + len(data)] = data
        return _OK

    def read_write(
        self, handles: HandleTable, group: int, offset: int, read_length: int, data: ReadableBuffer
    ) -> tuple[int, ReadableBuffer]:
        """ADS ReadWrite: the by-name services, else write ``data`` (if any) then read."""
        table = self.table
        if group in _NAME_GROUPS and table.name_too_long(data):
            return _BAD_SIZE, _EMPTY
        if group == ADSIGRP_SYM_HNDBYNAME:
            info = table.lookup(data)
            if info is None:
                return _NOT_FOUND, _EMPTY
            # pyads asks rlen 4 (u32 handle only); ads-client asks 0xFFFFFFFF (single) or
            # 0xFFFF (inside a sum read-write) and parses the extended reply.
            extended = read_length >= HANDLE_SIZE + len(info.handle_tail)
            if read_length < HANDLE_SIZE:
                return _BAD_SIZE, _EMPTY
            handle = handles.create(info)
            if handle is None:
                return _NO_HANDLES, _EMPTY
            return _OK, encode_handle_reply(handle, info.handle_tail if extended else b"")
        if group == ADSIGRP_SYM_INFOBYNAMEEX:
            info = table.lookup(data)
            if info is None:
                return _NOT_FOUND, _EMPTY
            return _whole(info.entry, read_length)
        if group == ADSIGRP_SYM_VALBYNAME:
            info = table.lookup(data)
            if info is None:
                return _NOT_FOUND, _EMPTY
            if read_length != NATURAL_SIZE and read_length < info.size:
                return _BAD_SIZE, _EMPTY
            return _OK, self.view(info.offset, info.size, info.seqlocked)
        if group == ADSIGRP_SYM_DT_INFOBYNAMEEX:
            entry = table.data_type_entry(data)
            if entry is None:
                return _NOT_FOUND, _EMPTY
            return _whole(entry, read_length)
        if group == ADSIGRP_SYM_RELEASEHND:
            return self.write(handles, group, offset, data), _EMPTY
        if data:
            code = self.write(handles, group, offset, data)
            if code:
                return code, _EMPTY
        if not read_length:
            return _OK, _EMPTY
        return self.read(handles, group, offset, read_length)


_NAME_GROUPS = frozenset(
    (
        ADSIGRP_SYM_HNDBYNAME,
        ADSIGRP_SYM_VALBYNAME,
        ADSIGRP_SYM_INFOBYNAMEEX,
        ADSIGRP_SYM_DT_INFOBYNAMEEX,
    )
)
_READ_ONLY_GROUPS = frozenset(
    (
        ADSIGRP_SYM_UPLOAD,
        ADSIGRP_SYM_DT_UPLOAD,
        ADSIGRP_SYM_UPLOADINFO,
        ADSIGRP_SYM_UPLOADINFO2,
        ADSIGRP_SYM_VERSION,
    )
)


def _whole(blob: bytes, read_length: int) -> tuple[int, bytes]:
    """All of ``blob`` if it fits ``read_length`` (or the natural size is asked), else 0x705."""
    if read_length != NATURAL_SIZE and read_length < len(blob):
        return _BAD_SIZE, _EMPTY
    return _OK, blob

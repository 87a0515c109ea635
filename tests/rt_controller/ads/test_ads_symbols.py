"""The symbol table agrees with the contract; lookups, access checks, entries and uploads."""

from __future__ import annotations

import struct
from collections.abc import Iterator

import pytest

from rt_controller.ads import codec
from rt_controller.ads.constants import (
    ADSDATATYPEFLAG_DATAITEM,
    ADSIGRP_SYM_DT_UPLOAD,
    ADSIGRP_SYM_UPLOAD,
    ADSIGRP_SYM_VALBYHND,
    ADSSYMBOLFLAG_READONLY,
    ADST_BIGTYPE,
    ADST_REAL64,
    ADST_STRING,
    ADST_UINT64,
    AdsErrorCode,
)
from rt_controller.ads.symbols import (
    NATURAL_SIZE,
    HandleTable,
    PlcMemory,
    SymbolTable,
    plc_comment,
)
from rt_controller.image import ProcessImage
from shared.ads_contract import (
    IMAGE_SIZE,
    INDEXGROUP_DATA,
    ST_TWIN_STATUS,
    STATUS_DTYPE,
    STRUCT_TYPES,
    SYMBOLS,
    Access,
    StructType,
    symbol,
)
from shared.errors import ConfigError

E = AdsErrorCode


@pytest.fixture(scope="module")
def table() -> SymbolTable:
    return SymbolTable()


@pytest.fixture(scope="module")
def image() -> Iterator[ProcessImage]:
    img = ProcessImage.create()
    yield img
    img.close()


def test_every_contract_symbol_and_member_resolves(table: SymbolTable) -> None:
    for s in SYMBOLS:
        info = table.lookup(s.name)
        assert info is not None
        assert (info.offset, info.size, info.type_name) == (s.offset, s.size, s.type_name)
        assert info.writable == (s.access == Access.CLIENT_WRITES)
        if isinstance(s.type, StructType) and s.count == 1:
            for m, off in zip(s.type.members, s.type.offsets, strict=True):
                member = table.lookup(f"{s.name}.{m.name}")
                assert member is not None
                assert (member.offset, member.size) == (s.offset + off, m.size)
                assert member.type_name == m.type_name


def test_lookup_is_case_insensitive_and_strips_nul_and_spaces(table: SymbolTable) -> None:
    info = table.lookup(b"  gvl_twin.NHEARTBEAT\x00garbage")
    assert info is not None and info.name == "GVL_Twin.nHeartbeat"
    assert table.lookup("GVL_TWIN.stStatus.NCYCLE") is table.lookup("GVL_Twin.stStatus.nCycle")
    assert table.lookup("GVL_Twin.nope") is None
    assert table.lookup(b"\xff\xfe[") is None
    assert table.lookup("") is None


@pytest.mark.parametrize(
    ("path", "offset", "size", "type_name"),
    [
        ("GVL_Twin.aCommands[0]", symbol("GVL_Twin.aCommands").offset, 184, "ST_TwinCommand"),
        (
            "GVL_Twin.aCommands[4095].nFlags",
            symbol("GVL_Twin.aCommands").offset + 4095 * 184 + 176,
            4,
            "UDINT",
        ),
        (
            "GVL_Twin.aSamples[2].fAxisAct[4]",
            symbol("GVL_Twin.aSamples").offset + 2 * 232 + 8 + 32,
            8,
            "LREAL",
        ),
        ("GVL_Twin.stStatus.fAxisAct [ 1 ]", 80 + 8, 8, "LREAL"),
        (
            "gvl_twin.aCommands[7] . fTipRef",
            symbol("GVL_Twin.aCommands").offset + 7 * 184 + 88,
            24,
            "ARRAY [0..2] OF LREAL",
        ),
    ],
)
def test_array_elements_and_their_members(
    table: SymbolTable, path: str, offset: int, size: int, type_name: str
) -> None:
    info = table.lookup(path)
    assert info is not None
    assert (info.offset, info.size, info.type_name) == (offset, size, type_name)
    assert table.lookup(path) is info  # cached


@pytest.mark.parametrize(
    "path",
    [
        "GVL_Twin.aCommands[4096]",
        "GVL_Twin.aCommands[-1]",
        "GVL_Twin.aCommands.nCycle",
        "GVL_Twin.nHeartbeat[0]",
        "GVL_Twin.aCommands[1][2]",
        "GVL_Twin.aCommands[1].nope",
        "GVL_Twin.aCommands[x]",
        "GVL_Twin.aCommandsX[1]",
        "GVL_Twin.stStatus.fAxisAct[5]",
    ],
)
def test_invalid_paths(table: SymbolTable, path: str) -> None:
    assert table.lookup(path) is None


def test_symbol_entries_decode_to_the_contract(table: SymbolTable) -> None:
    info = table.lookup("GVL_Twin.nCmdReadIndex")
    assert info is not None
    entry, end = codec.decode_symbol_entry(info.entry)
    assert end == len(info.entry)
    assert entry.index_group == INDEXGROUP_DATA
    assert entry.data_type == ADST_UINT64
    assert entry.flags == ADSSYMBOLFLAG_READONLY  # controller-owned
    fdu = table.lookup("GVL_Twin.stParams.fDuMax")
    assert fdu is not None
    entry, _ = codec.decode_symbol_entry(fdu.entry)
    assert (entry.data_type, entry.flags, entry.array_info) == (
        ADST_REAL64,
        0,
        (codec.ArrayInfo(0, 5),),
    )
    assert "Delta u_max" in entry.comment  # Δ spelled out: PLC strings are Windows-1252


def test_extended_handle_tail(table: SymbolTable) -> None:
    info = table.lookup("GVL_Twin.stStatus.sLastError")
    assert info is not None
    size, decoration, n = struct.unpack_from("<IIH", info.handle_tail)
    assert (size, decoration) == (81, 0)
    assert info.handle_tail[10:] == b"STRING(80)\x00" and n == 10


def test_symbol_upload_lists_the_contract(table: SymbolTable) -> None:
    entries = codec.decode_symbol_upload(table.symbol_upload)
    assert [e.name for e in entries] == [s.name for s in SYMBOLS]
    for e, s in zip(entries, SYMBOLS, strict=True):
        assert (e.index_offset, e.size, e.type_name) == (s.offset, s.size, s.type_name)
        assert e.data_type == (ADST_BIGTYPE if isinstance(s.type, StructType) else s.type.ads_type)
        assert e.array_info == ((codec.ArrayInfo(0, s.count),) if s.count > 1 else ())


def test_data_type_upload_has_structs_arrays_and_strings(table: SymbolTable) -> None:
    entries = {e.name: e for e in codec.decode_data_type_upload(table.data_type_upload)}
    for st in STRUCT_TYPES:
        e = entries[st.name]
        assert (e.size, e.data_type, e.type_name) == (st.size, ADST_BIGTYPE, "")
        assert [(s.name, s.type_name, s.offset, s.size) for s in e.sub_items] == [
            (m.name, m.type_name, off, m.size)
            for m, off in zip(st.members, st.offsets, strict=True)
        ]
        assert all(s.flags == ADSDATATYPEFLAG_DATAITEM for s in e.sub_items)
    ring = entries["ARRAY [0..4095] OF ST_TwinCommand"]
    assert ring.type_name == "ST_TwinCommand" and ring.array_info == (codec.ArrayInfo(0, 4096),)
    assert entries["ARRAY [0..4] OF LREAL"].data_type == ADST_REAL64
    assert entries["STRING(80)"].data_type == ADST_STRING and entries["STRING(80)"].size == 81
    # Every type a struct member or symbol names is served (ads-client resolves them by name).
    for e in entries.values():
        for sub in e.sub_items:
            assert sub.type_name in entries or sub.type_name in {"LREAL", "ULINT", "UDINT", "BOOL"}
    assert table.data_type_count == len(entries)
    assert table.data_type_entry(b"st_twinparams\x00") == codec.encode_data_type_entry(
        entries["ST_TwinParams"]
    )
    assert table.data_type_entry(b"LREAL\x00") is None


def test_write_access_follows_ownership(table: SymbolTable) -> None:
    for s in SYMBOLS:
        expected = 0 if s.access == Access.CLIENT_WRITES else E.INVALID_ACCESS
        assert table.check_write(s.offset, s.size) == expected, s.name
        assert table.check_write(s.offset + s.size - 1, 1) == expected, s.name
    heartbeat = symbol("GVL_Twin.nHeartbeat")
    assert table.check_write(heartbeat.offset + 4, 4) == 0  # padding belongs to nobody
    assert table.check_write(IMAGE_SIZE - 1, 1) in (0, E.INVALID_ACCESS)
    assert table.check_write(IMAGE_SIZE, 0) == E.INVALID_INDEX_OFFSET
    assert table.check_write(IMAGE_SIZE - 1, 2) == E.INVALID_SIZE
    assert table.check_write(0, 0) == 0


def test_upload_info_sizes(table: SymbolTable) -> None:
    for rlen, size in ((NATURAL_SIZE, 64), (100, 64), (30, 24), (8, 8)):
        code, data = table.upload_info2(rlen)
        assert (code, len(data)) == (0, size)
    assert table.upload_info2(7)[0] == E.INVALID_SIZE
    _, data = table.upload_info2(64)
    assert struct.unpack_from("<8I", data)[7] == 1252


def test_table_refuses_symbols_outside_the_image() -> None:
    with pytest.raises(ConfigError, match="outside the image"):
        SymbolTable(image_size=100)


def test_handle_table_limit_and_release() -> None:
    table = SymbolTable()
    info = table.lookup("GVL_Twin.nHeartbeat")
    assert info is not None
    handles = HandleTable(limit=2)
    a, b = handles.create(info), handles.create(info)
    assert a is not None and b is not None and a != b and 0 not in (a, b)
    assert handles.create(info) is None
    assert handles.release(a) and not handles.release(a)
    assert handles.create(info) not in (None, b)
    handles.clear()
    assert len(handles) == 0
    with pytest.raises(ConfigError):
        HandleTable(limit=0)


def test_memory_reads_status_under_the_seqlock(image: ProcessImage) -> None:
    memory = PlcMemory(SymbolTable(), image)
    status = bytearray(ST_TWIN_STATUS.size)
    record = memoryview(status).cast("B")
    struct.pack_into("<Q", record, 0, 1234)
    image.publish_status(status)
    handles = HandleTable()
    code, data = memory.read(handles, INDEXGROUP_DATA, 0, 8)
    assert code == 0 and isinstance(data, bytes) and struct.unpack("<Q", data)[0] == 1234
    code, data = memory.read(handles, INDEXGROUP_DATA, symbol("GVL_Twin.aCommands").offset, 8)
    assert code == 0 and isinstance(data, memoryview)
    assert STATUS_DTYPE.itemsize == ST_TWIN_STATUS.size


def test_memory_refuses_a_too_small_image() -> None:
    table = SymbolTable()

    class Tiny:
        image = memoryview(bytearray(10))

    with pytest.raises(ConfigError, match="process image"):
        PlcMemory(table, Tiny())  # type: ignore[arg-type]


def test_uploads_through_memory_need_room(image: ProcessImage) -> None:
    memory = PlcMemory(SymbolTable(), image)
    handles = HandleTable()
    n = len(memory.table.symbol_upload)
    assert memory.read(handles, ADSIGRP_SYM_UPLOAD, 0, n)[0] == 0
    assert memory.read(handles, ADSIGRP_SYM_UPLOAD, 0, n - 1)[0] == E.INVALID_SIZE
    assert memory.read(handles, ADSIGRP_SYM_DT_UPLOAD, 0, 1 << 24)[0] == 0
    assert memory.read(handles, ADSIGRP_SYM_VALBYHND, 12345, 4)[0] == E.SYMBOL_NOT_FOUND


def test_plc_comment_is_cp1252() -> None:
    assert plc_comment("Δu_max ≤ 5 µm → ok ✓") == "Delta u_max <= 5 µm -> ok ?"
    for s in SYMBOLS:
        plc_comment(s.comment).encode("cp1252")

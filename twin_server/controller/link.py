"""ADS client for the symbol contract, over pyads (Beckhoff's AdsLib), for any compliant target.

Nothing here is emulator-specific: symbols are resolved by name at connect (symbol info, 0xF009)
and their sizes checked against the contract, so a TwinCAT PLC that declares ``GVL_Twin`` with
its own memory layout works the same. Values then move by (index group, index offset), rings in
blocks of many records per call, several small values per sum read (0xF080).
"""

from __future__ import annotations

import contextlib
import ctypes
import functools
import struct
from dataclasses import dataclass
from typing import Any

import numpy as np
import pyads
from numpy.typing import NDArray
from pyads.structs import SAdsSumRequest, SAdsSymbolEntry

from shared.ads_contract import (
    COMMAND_CAPACITY,
    COMMAND_DTYPE,
    CONTROL_DTYPE,
    PARAMS_DTYPE,
    SAMPLE_CAPACITY,
    SAMPLE_DTYPE,
    STATUS_DTYPE,
    SYM_CMD_READ_INDEX,
    SYM_CMD_WRITE_INDEX,
    SYM_COMMANDS,
    SYM_CONTROL,
    SYM_HEARTBEAT,
    SYM_PARAMS,
    SYM_SAMPLE_READ_INDEX,
    SYM_SAMPLE_WRITE_INDEX,
    SYM_SAMPLES,
    SYM_STATUS,
    SYMBOLS,
    ControlCommand,
)
from shared.ads_numbers import (
    ADSIGRP_SUMUP_READ,
    ADSIGRP_SYM_INFOBYNAMEEX,
    AMS_TCP_PORT,
    PORT_TC3PLC1,
)
from shared.errors import ContourTwinError

RING_RECORDS_PER_CALL = 512
"""Records per ADS call when moving ring data (68-119 KB per frame)."""

_U64 = struct.Struct("<Q")
_U32 = struct.Struct("<I")


class LinkError(ContourTwinError, ConnectionError):
    """The controller cannot be reached or answered with an ADS error (code in the message)."""

    def __init__(self, message: str, ads_code: int | None = None) -> None:
        super().__init__(message)
        self.ads_code = ads_code


class ContractMismatchError(LinkError):
    """The target's symbols do not match the contract (missing symbol, wrong size)."""


@dataclass(frozen=True, slots=True)
class ResolvedSymbol:
    name: str
    index_group: int
    index_offset: int
    size: int


@dataclass(frozen=True, slots=True)
class LinkAddress:
    """Where a controller is: AMS net id, host and AMS/TCP port."""

    ams_net_id: str
    host: str
    tcp_port: int = AMS_TCP_PORT
    ams_port: int = PORT_TC3PLC1


def _bytes_type(n: int) -> Any:
    return ctypes.c_ubyte * n


@functools.lru_cache(maxsize=64)
def _bytes_block(n: int) -> Any:
    """A ctypes structure of ``n`` raw bytes for writes. pyads rebuilds a ctypes *array* value
    element by element (``plc_data_type(*value)``: one Python int per byte, under the GIL, which
    made streaming the commands most of a busy server's GIL time); a structure instance of the
    given type is passed to AdsLib as it is."""
    return type(
        f"Bytes{n}", (ctypes.Structure,), {"_pack_": 1, "_fields_": [("b", ctypes.c_ubyte * n)]}
    )


def _symbol_info(conn: pyads.Connection, name: str) -> SAdsSymbolEntry:
    """0xF009 (symbol info by name): the target's entry for ``name`` (group, offset, size)."""
    return conn.read_write(ADSIGRP_SYM_INFOBYNAMEEX, 0, SAdsSymbolEntry, name, pyads.PLCTYPE_STRING)


def _sum_read_bytes(conn: pyads.Connection, entries: list[tuple[int, int, int]]) -> bytes:
    """One 0xF080 sum read of ``entries`` ``(index group, index offset, size)``: the raw reply,
    n x result u32 then the n values at their sizes.

    pyads has no public call for a sum read by (group, offset), only by name
    (``read_list_by_name``, which asks the target for symbol info or handles first). Its
    public ``Connection.read_write`` sends one when given index group 0xF080, the entry count
    as index offset and an array of ``pyads.structs.SAdsSumRequest`` (it sizes the reply from
    the entries; what ``pyads_ex.adsSumReadBytes`` does): this is the one place that relies on
    that, so a pyads upgrade is checked here (tests/twin_server/services/test_e2e_jobs.py runs it).
    """
    requests = (SAdsSumRequest * len(entries))()
    for request, (group, offset, size) in zip(requests, entries, strict=True):
        request.iGroup, request.iOffset, request.size = group, offset, size
    raw = conn.read_write(
        ADSIGRP_SUMUP_READ, len(entries), None, requests, None, check_length=False
    )
    return bytes(raw)


def set_local_net_id(net_id: str) -> None:
    """The twin's own AMS NetId, the one a PLC's route must name (pyads otherwise takes the
    local IP of its first connection + ``.1.1``). Process-wide; before the first link opens."""
    try:
        pyads.set_local_address(net_id)
    except (pyads.ADSError, ValueError, OSError) as exc:
        raise LinkError(f"local AMS NetId {net_id}: {exc}") from None


class ControllerLink:
    """One pyads connection to a controller that implements the contract.

    Not thread-safe: one link per thread (pyads itself shares the TCP socket per host).
    """

    def __init__(self, address: LinkAddress, timeout_ms: int = 2000) -> None:
        self.address = address
        self._timeout_ms = timeout_ms
        self._conn: pyads.Connection | None = None
        self._symbols: dict[str, ResolvedSymbol] = {}

    # ------------------------------------------------------------------ connection
    def open(self) -> None:
        """Connect, then resolve and check every contract symbol by name."""
        a = self.address
        conn = pyads.Connection(a.ams_net_id, a.ams_port, f"{a.host}:{a.tcp_port}")
        try:
            conn.open()
            conn.set_timeout(self._timeout_ms)
            self._conn = conn
            self._resolve()
        except pyads.ADSError as exc:
            self.close()
            raise LinkError(f"{a.host}:{a.tcp_port} ({a.ams_net_id}): {exc}", exc.err_code) from exc

    def close(self) -> None:
        if self._conn is not None:
            with contextlib.suppress(pyads.ADSError):
                self._conn.close()
            self._conn = None

    def __enter__(self) -> ControllerLink:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def is_open(self) -> bool:
        return self._conn is not None

    def _resolve(self) -> None:
        assert self._conn is not None
        resolved = {}
        for sym in SYMBOLS:
            try:
                info = _symbol_info(self._conn, sym.name)
            except pyads.ADSError as exc:
                raise ContractMismatchError(
                    f"target has no symbol {sym.name} ({exc})", exc.err_code
                ) from exc
            if info.size != sym.size:
                raise ContractMismatchError(
                    f"symbol {sym.name}: the target says {info.size} bytes, the contract "
                    f"{sym.size} (check the struct layout / pack mode)"
                )
            resolved[sym.name] = ResolvedSymbol(sym.name, info.iGroup, info.iOffs, info.size)
        self._symbols = resolved

    def _sym(self, name: str) -> ResolvedSymbol:
        try:
            return self._symbols[name]
        except KeyError:
            raise LinkError("link is not open (call open() first)") from None

    def _c(self) -> pyads.Connection:
        if self._conn is None:
            raise LinkError("link is not open (call open() first)")
        return self._conn

    # ------------------------------------------------------------------ raw access
    def read_raw(self, name: str, offset: int = 0, size: int | None = None) -> bytes:
        """Bytes of symbol ``name`` from ``offset`` (default: all of it)."""
        sym = self._sym(name)
        n = sym.size - offset if size is None else size
        try:
            data = self._c().read(
                sym.index_group, sym.index_offset + offset, _bytes_type(n), return_ctypes=True
            )
        except pyads.ADSError as exc:
            raise LinkError(f"read {name}: {exc}", exc.err_code) from exc
        return bytes(data)

    def write_raw(self, name: str, data: bytes, offset: int = 0) -> None:
        sym = self._sym(name)
        block = _bytes_block(len(data))
        buf = block.from_buffer_copy(data)
        try:
            self._c().write(sym.index_group, sym.index_offset + offset, buf, block)
        except pyads.ADSError as exc:
            raise LinkError(f"write {name}: {exc}", exc.err_code) from exc

    def sum_read(self, names: list[str]) -> list[bytes]:
        """Whole values of several symbols in one ADS round trip (0xF080)."""
        syms = [self._sym(n) for n in names]
        conn = self._c()
        try:
            data = _sum_read_bytes(conn, [(s.index_group, s.index_offset, s.size) for s in syms])
        except pyads.ADSError as exc:
            raise LinkError(f"sum read: {exc}", exc.err_code) from exc
        out = []
        pos = 4 * len(syms)
        for i, s in enumerate(syms):
            code = _U32.unpack_from(data, 4 * i)[0]
            if code:
                raise LinkError(f"sum read {s.name}: ADS error {code:#x}", code)
            out.append(data[pos : pos + s.size])
            pos += s.size
        return out

    # ------------------------------------------------------------------ contract values
    def read_status(self) -> NDArray[Any]:
        """``GVL_Twin.stStatus`` as one ``STATUS_DTYPE`` record."""
        return np.frombuffer(self.read_raw(SYM_STATUS), dtype=STATUS_DTYPE)[0]

    def read_indices(self) -> tuple[NDArray[Any], int, int, int]:
        """Status, command read index, command write index, sample write index in one call."""
        st, cr, cw, sw = self.sum_read(
            [
                SYM_STATUS,
                SYM_CMD_READ_INDEX,
                SYM_CMD_WRITE_INDEX,
                SYM_SAMPLE_WRITE_INDEX,
            ]
        )
        status = np.frombuffer(st, dtype=STATUS_DTYPE)[0]
        return status, _U64.unpack(cr)[0], _U64.unpack(cw)[0], _U64.unpack(sw)[0]

    def write_params(
        self, k_ce: float, du_max: tuple[float, ...], watchdog_s: float, feedback: bool
    ) -> None:
        rec = np.zeros(1, dtype=PARAMS_DTYPE)
        rec["fKce"] = k_ce
        rec["fDuMax"] = du_max
        rec["fWatchdog_s"] = watchdog_s
        rec["bFeedback"] = feedback
        self.write_raw(SYM_PARAMS, rec.tobytes())

    def control(self, command: ControlCommand) -> int:
        """Issue a control command; returns the sequence number to wait for in nCommandAck."""
        cur = np.frombuffer(self.read_raw(SYM_CONTROL), dtype=CONTROL_DTYPE)[0]
        seq = (int(cur["nSequence"]) + 1) & 0xFFFFFFFF
        rec = np.zeros(1, dtype=CONTROL_DTYPE)
        rec["nCommand"] = int(command)
        rec["nSequence"] = seq
        self.write_raw(SYM_CONTROL, rec.tobytes())
        return seq

    def heartbeat(self, value: int) -> None:
        self.write_raw(SYM_HEARTBEAT, _U32.pack(value & 0xFFFFFFFF))

    def write_commands(self, first_index: int, records: NDArray[Any]) -> None:
        """Write records for ring indices ``first_index ...`` then advance nCmdWriteIndex.

        The caller keeps ``first_index + len(records) - nCmdReadIndex <= capacity``.
        """
        if records.dtype != COMMAND_DTYPE:
            raise LinkError("records must have the contract's COMMAND_DTYPE")
        size = COMMAND_DTYPE.itemsize
        pos = 0
        n = records.shape[0]
        while pos < n:
            slot = (first_index + pos) % COMMAND_CAPACITY
            count = min(n - pos, COMMAND_CAPACITY - slot, RING_RECORDS_PER_CALL)
            self.write_raw(SYM_COMMANDS, records[pos : pos + count].tobytes(), slot * size)
            pos += count
        self.write_raw(SYM_CMD_WRITE_INDEX, _U64.pack(first_index + n))

    def read_samples(self, first_index: int, count: int) -> NDArray[Any]:
        """Sample records ``first_index .. first_index + count - 1`` from the sample ring."""
        size = SAMPLE_DTYPE.itemsize
        parts = []
        pos = 0
        while pos < count:
            slot = (first_index + pos) % SAMPLE_CAPACITY
            n = min(count - pos, SAMPLE_CAPACITY - slot, RING_RECORDS_PER_CALL)
            parts.append(self.read_raw(SYM_SAMPLES, slot * size, n * size))
            pos += n
        return np.frombuffer(b"".join(parts), dtype=SAMPLE_DTYPE)

    def ack_samples(self, index: int) -> None:
        self.write_raw(SYM_SAMPLE_READ_INDEX, _U64.pack(index))

    def read_u64(self, name: str) -> int:
        return int(_U64.unpack(self.read_raw(name))[0])

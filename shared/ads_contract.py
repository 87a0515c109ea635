"""The ADS symbol contract between the twin and a controller, declared once.

Both sides are generated from this module: the rt_controller lays out its process image and
symbol table from it, the twin's ADS client packs and unpacks records with the numpy dtypes and
``struct`` layouts it derives. A TwinCAT PLC project that declares the same ``GVL_Twin``
(docs/ads-interface.md) works with the twin unchanged.

Layout rules: structs use natural alignment (each member aligned to its own size, at most 8 bytes;
struct size a multiple of its largest alignment), as TwinCAT 3 does on x64 by default. All
symbols live in index group ``0x4040`` (PLC memory) at the byte offsets computed here. Values
are SI (m, rad, s, A) and little-endian.
"""

from __future__ import annotations

import struct
from collections.abc import Iterator
from dataclasses import dataclass, field
from enum import IntEnum, IntFlag
from typing import Any

import numpy as np

from shared.ads_numbers import ADST_BIGTYPE
from shared.ads_numbers import INDEXGROUP_DATA as INDEXGROUP_DATA  # where every symbol lives
from shared.axes import N_AXES
from shared.errors import ContractError

COMMAND_CAPACITY = 4096
"""Records in the command ring: 8.19 s at 2 ms."""
SAMPLE_CAPACITY = 4096
"""Records in the sample ring: 8.19 s at 2 ms."""
ERROR_TEXT_LEN = 80


# ---------------------------------------------------------------------------- types
@dataclass(frozen=True, slots=True)
class BaseType:
    """An IEC 61131-3 elementary type with its ADS type id and byte codes."""

    name: str
    size: int
    ads_type: int
    struct_code: str
    numpy_code: str

    @property
    def alignment(self) -> int:
        return min(self.size, 8) if not self.name.startswith("STRING") else 1


LREAL = BaseType("LREAL", 8, 5, "d", "<f8")
ULINT = BaseType("ULINT", 8, 21, "Q", "<u8")
UDINT = BaseType("UDINT", 4, 19, "I", "<u4")
DINT = BaseType("DINT", 4, 3, "i", "<i4")
UINT = BaseType("UINT", 2, 18, "H", "<u2")
BOOL = BaseType("BOOL", 1, 33, "?", "?")


def string_type(length: int) -> BaseType:
    """``STRING(length)``: ``length`` characters plus the terminating NUL."""
    return BaseType(f"STRING({length})", length + 1, 30, f"{length + 1}s", f"S{length + 1}")


@dataclass(frozen=True, slots=True)
class Member:
    """A struct member: ``count > 1`` makes it ``ARRAY[0..count-1] OF type``."""

    name: str
    type: BaseType
    count: int = 1
    comment: str = ""

    @property
    def size(self) -> int:
        return self.type.size * self.count

    @property
    def type_name(self) -> str:
        if self.count == 1:
            return self.type.name
        return f"ARRAY [0..{self.count - 1}] OF {self.type.name}"


@dataclass(frozen=True)
class StructType:
    """A PLC ``STRUCT`` with computed offsets, a ``struct`` layout and a numpy dtype."""

    name: str
    members: tuple[Member, ...]
    comment: str = ""
    offsets: tuple[int, ...] = field(init=False)
    size: int = field(init=False)
    alignment: int = field(init=False)

    def __post_init__(self) -> None:
        offset = 0
        offsets = []
        align = 1
        for m in self.members:
            a = m.type.alignment
            align = max(align, a)
            offset = (offset + a - 1) // a * a
            offsets.append(offset)
            offset += m.size
        size = (offset + align - 1) // align * align
        object.__setattr__(self, "offsets", tuple(offsets))
        object.__setattr__(self, "size", size)
        object.__setattr__(self, "alignment", align)

    def member(self, name: str) -> tuple[Member, int]:
        """The member called ``name`` and its byte offset."""
        for m, off in zip(self.members, self.offsets, strict=True):
            if m.name == name:
                return m, off
        raise ContractError(f"{self.name} has no member {name!r}")

    def struct_format(self) -> str:
        """``struct`` format of one record: little-endian, padding written out, no auto-align."""
        parts = ["<"]
        pos = 0
        for m, off in zip(self.members, self.offsets, strict=True):
            if off > pos:
                parts.append(f"{off - pos}x")
            code = m.type.struct_code
            parts.append(code if m.count == 1 else f"{m.count}{code}")
            pos = off + m.size
        if self.size > pos:
            parts.append(f"{self.size - pos}x")
        return "".join(parts)

    def compiled(self) -> struct.Struct:
        return struct.Struct(self.struct_format())

    def dtype(self) -> np.dtype[Any]:
        """numpy structured dtype with the same offsets and itemsize."""
        names = [m.name for m in self.members]
        formats: list[Any] = [
            m.type.numpy_code if m.count == 1 else (m.type.numpy_code, (m.count,))
            for m in self.members
        ]
        return np.dtype(
            {
                "names": names,
                "formats": formats,
                "offsets": list(self.offsets),
                "itemsize": self.size,
            }
        )


class Access(IntEnum):
    """Who writes a symbol: the client (twin), or only the controller."""

    CLIENT_WRITES = 1
    CONTROLLER_WRITES = 2


@dataclass(frozen=True)
class Symbol:
    """A PLC variable of the contract."""

    name: str
    type: BaseType | StructType
    count: int = 1
    access: Access = Access.CONTROLLER_WRITES
    comment: str = ""
    offset: int = 0

    @property
    def size(self) -> int:
        return self.type.size * self.count

    @property
    def element_type_name(self) -> str:
        return self.type.name

    @property
    def type_name(self) -> str:
        if self.count == 1:
            return self.type.name
        return f"ARRAY [0..{self.count - 1}] OF {self.type.name}"

    @property
    def ads_type(self) -> int:
        return self.type.ads_type if isinstance(self.type, BaseType) else ADST_BIGTYPE


# ---------------------------------------------------------------------------- enums
class TwinState(IntEnum):
    """``GVL_Twin.stStatus.eState``."""

    IDLE = 0
    """Ready; no run in progress."""
    RUNNING = 1
    """Consuming one command record per cycle."""
    HOLDING = 2
    """Controlled stop in progress or held (hold command, underrun or watchdog)."""
    DONE = 3
    """The last record (CommandFlag.LAST) was consumed."""
    FAULT = 4
    """Stopped on an error; see nLastError / sLastError. RESET returns to IDLE."""


class ControlCommand(IntEnum):
    """``GVL_Twin.stControl.nCommand``; acted on when ``nSequence`` changes."""

    NONE = 0
    START = 1
    HOLD = 2
    STOP = 3
    RESET = 4


class CommandFlag(IntFlag):
    """``ST_TwinCommand.nFlags``."""

    LAST = 1
    """The final record of the run."""


class StatusFlag(IntFlag):
    """``ST_TwinStatus.nFlags`` and ``ST_TwinSample.nFlags``."""

    UNDERRUN = 1
    """The command ring ran empty while running."""
    WATCHDOG = 2
    """The client's heartbeat stopped for longer than the watchdog time."""
    FEEDBACK_LIMITED = 4
    """The online correction was clipped at Δu_max on some axis."""
    HOLD_GENERATED = 8
    """This cycle's command was generated by the controlled stop, not read from the ring."""
    COMMAND_LIMIT = 16
    """The applied command exceeded a command limit (velocity, acceleration or jerk)."""


class LoopError(IntEnum):
    """``ST_TwinStatus.nLastError`` codes (``sLastError`` holds the details).

    The rt_controller reports these; a PLC that implements the contract uses the same codes
    (``GVL_TwinConst.LoopError_*`` in plc/TwinCAT) so the twin can name them."""

    NONE = 0
    NON_FINITE_RECORD = 1
    """A command record holds NaN or infinity (FAULT)."""
    CYCLE_SEQUENCE = 2
    """A record's ``nCycle`` is not the next cycle index of the run (FAULT)."""
    ORIENTATION_NOT_UNIT = 3
    """A record's ``fOriRef`` is not a unit vector (FAULT)."""
    RING_OVERFLOW = 4
    """``nCmdWriteIndex`` is behind ``nCmdReadIndex`` or more than the capacity ahead (FAULT)."""
    INVALID_PARAMS = 5
    """``stParams`` rejected at START (the run does not start)."""
    COMMAND_REFUSED = 6
    """A control command not allowed in the current state (no state change)."""
    UNKNOWN_COMMAND = 7
    """``stControl.nCommand`` is not a :class:`ControlCommand` (no state change)."""
    FOLLOWING_ERROR = 8
    """A drive faulted on its following-error window and disabled itself (FAULT; the other
    axes make the controlled stop). ``sLastError`` names axis, error and window."""
    INTERNAL = 99
    """An unexpected exception inside the cycle (FAULT; the plant is frozen until START)."""


# ---------------------------------------------------------------------------- structs
ST_TWIN_COMMAND = StructType(
    "ST_TwinCommand",
    (
        Member("nCycle", ULINT, comment="cycle index within the run, 0, 1, 2, ..."),
        Member("fAxisCmd", LREAL, N_AXES, "interpolated axis command X, Y, Z (m), A, C (rad)"),
        Member("fAxisPrecomp", LREAL, N_AXES, "pre-compensated axis command u_r (m, rad)"),
        Member("fTipRef", LREAL, 3, "reference tool tip (m)"),
        Member("fOriRef", LREAL, 3, "reference tool orientation, unit vector tip -> pivot"),
        Member(
            "fTorqueOffset",
            LREAL,
            N_AXES,
            "torque/force feed-forward per drive, motor side (N m; N for linear motors)",
        ),
        Member("nFlags", UDINT, comment="CommandFlag bits"),
        Member("nReserved", UDINT),
    ),
    "one interpolation cycle sent by the twin",
)

ST_TWIN_SAMPLE = StructType(
    "ST_TwinSample",
    (
        Member("nCycle", ULINT, comment="cycle index within the run"),
        Member("fAxisAct", LREAL, N_AXES, "measured axis position at the start of the cycle"),
        Member("fAxisVel", LREAL, N_AXES, "axis velocity (m/s, rad/s)"),
        Member("fMotorCurrent", LREAL, N_AXES, "motor current (A)"),
        Member("fAxisApplied", LREAL, N_AXES, "command applied to the drives (u_r + correction)"),
        Member("fFeedback", LREAL, N_AXES, "online contour-error correction (m, rad)"),
        Member("fTtpError", LREAL, comment="estimated tool-tip contour error (m)"),
        Member("fToriError", LREAL, comment="estimated tool-orientation contour error (rad)"),
        Member("nIterations", UDINT, comment="foot-point search iterations"),
        Member("nFlags", UDINT, comment="StatusFlag bits of this cycle"),
    ),
    "one cycle sampled by the controller",
)

ST_TWIN_STATUS = StructType(
    "ST_TwinStatus",
    (
        Member("nCycle", ULINT, comment="controller cycles since start-up"),
        Member("nJobCycle", ULINT, comment="records consumed in the current run"),
        Member("nOverruns", ULINT, comment="cycles that started late by more than one period"),
        Member("nLostCycles", ULINT, comment="cycles skipped (stays 0: late cycles are caught up)"),
        Member("nSamplesLost", ULINT, comment="samples overwritten before the client acknowledged"),
        Member("fLateLast_us", LREAL, comment="lateness of the last cycle's wake-up (µs)"),
        Member("fLateMax_us", LREAL, comment="largest lateness since the last RESET (µs)"),
        Member("fLateP99_us", LREAL, comment="99th percentile lateness over the last 10 s (µs)"),
        Member("fComputeLast_us", LREAL, comment="compute time of the last cycle (µs)"),
        Member("fComputeMax_us", LREAL, comment="largest compute time since the last RESET (µs)"),
        Member("fAxisAct", LREAL, N_AXES, "latest measured axis positions (m, rad)"),
        Member("fTtpError", LREAL, comment="latest estimated TTP contour error (m)"),
        Member("fToriError", LREAL, comment="latest estimated TORI contour error (rad)"),
        Member("eState", UDINT, comment="TwinState"),
        Member("nFlags", UDINT, comment="StatusFlag bits (sticky until RESET)"),
        Member("nUnderruns", UDINT, comment="times the command ring ran empty while running"),
        Member("nCmdFill", UDINT, comment="records waiting in the command ring"),
        Member("nCommandAck", UDINT, comment="nSequence of the last control command acted on"),
        Member("nLastError", UDINT, comment="code of the last error, 0 = none"),
        Member(
            "nCmdLimitCycles",
            UDINT,
            comment="cycles of this run whose applied command exceeded a command limit",
        ),
        Member("sLastError", string_type(ERROR_TEXT_LEN), comment="text of the last error"),
    ),
    "controller status, refreshed every cycle, polled by the twin every 100 ms",
)

ST_TWIN_CONTROL = StructType(
    "ST_TwinControl",
    (
        Member("nCommand", UDINT, comment="ControlCommand"),
        Member("nSequence", UDINT, comment="increment to issue nCommand; echoed in nCommandAck"),
    ),
    "control word written by the twin",
)

ST_TWIN_PARAMS = StructType(
    "ST_TwinParams",
    (
        Member("fKce", LREAL, comment="online feedback gain K_ce (Eq. 26)"),
        Member("fDuMax", LREAL, N_AXES, "correction limit per axis Δu_max (m, rad)"),
        Member("fWatchdog_s", LREAL, comment="hold when nHeartbeat is unchanged this long (s)"),
        Member("bFeedback", BOOL, comment="online contour-error feedback on/off"),
    ),
    "run parameters, read by the controller at START",
)

STRUCT_TYPES: tuple[StructType, ...] = (
    ST_TWIN_COMMAND,
    ST_TWIN_SAMPLE,
    ST_TWIN_STATUS,
    ST_TWIN_CONTROL,
    ST_TWIN_PARAMS,
)


# ---------------------------------------------------------------------------- symbols
# The contract's symbol names, spelled once: call sites use these, never string literals.
SYM_STATUS = "GVL_Twin.stStatus"
SYM_CONTROL = "GVL_Twin.stControl"
SYM_PARAMS = "GVL_Twin.stParams"
SYM_HEARTBEAT = "GVL_Twin.nHeartbeat"
SYM_CMD_WRITE_INDEX = "GVL_Twin.nCmdWriteIndex"
SYM_CMD_READ_INDEX = "GVL_Twin.nCmdReadIndex"
SYM_SAMPLE_WRITE_INDEX = "GVL_Twin.nSampleWriteIndex"
SYM_SAMPLE_READ_INDEX = "GVL_Twin.nSampleReadIndex"
SYM_COMMANDS = "GVL_Twin.aCommands"
SYM_SAMPLES = "GVL_Twin.aSamples"


def _layout(symbols: list[Symbol]) -> tuple[Symbol, ...]:
    out = []
    offset = 0
    for s in symbols:
        offset = (offset + 7) // 8 * 8
        out.append(Symbol(s.name, s.type, s.count, s.access, s.comment, offset))
        offset += s.size
    return tuple(out)


SYMBOLS: tuple[Symbol, ...] = _layout(
    [
        Symbol(SYM_STATUS, ST_TWIN_STATUS, comment="status, poll every 100 ms"),
        Symbol(SYM_CONTROL, ST_TWIN_CONTROL, access=Access.CLIENT_WRITES),
        Symbol(SYM_PARAMS, ST_TWIN_PARAMS, access=Access.CLIENT_WRITES),
        Symbol(
            SYM_HEARTBEAT,
            UDINT,
            access=Access.CLIENT_WRITES,
            comment="the client changes it at least every fWatchdog_s / 2 while a run is active",
        ),
        Symbol(
            SYM_CMD_WRITE_INDEX,
            ULINT,
            access=Access.CLIENT_WRITES,
            comment="records written so far (monotonic); write records first, then this",
        ),
        Symbol(
            SYM_CMD_READ_INDEX,
            ULINT,
            comment="records consumed so far (monotonic); ring slot = index mod capacity",
        ),
        Symbol(SYM_SAMPLE_WRITE_INDEX, ULINT, comment="samples published so far (monotonic)"),
        Symbol(
            SYM_SAMPLE_READ_INDEX,
            ULINT,
            access=Access.CLIENT_WRITES,
            comment="samples the client has read; overwriting unread ones counts in nSamplesLost",
        ),
        Symbol(
            SYM_COMMANDS,
            ST_TWIN_COMMAND,
            COMMAND_CAPACITY,
            Access.CLIENT_WRITES,
            "command ring: record i goes to slot i mod capacity",
        ),
        Symbol(
            SYM_SAMPLES,
            ST_TWIN_SAMPLE,
            SAMPLE_CAPACITY,
            comment="sample ring: sample i is in slot i mod capacity",
        ),
    ]
)

IMAGE_SIZE = (SYMBOLS[-1].offset + SYMBOLS[-1].size + 7) // 8 * 8
"""Bytes of the process image holding every symbol."""

_BY_NAME = {s.name.lower(): s for s in SYMBOLS}


def symbol(name: str) -> Symbol:
    """The contract symbol called ``name`` (case-insensitive, as TwinCAT matches names)."""
    try:
        return _BY_NAME[name.lower()]
    except KeyError:
        raise ContractError(f"no symbol {name!r} in the contract") from None


def iter_symbols() -> Iterator[Symbol]:
    """All symbols in image order."""
    return iter(SYMBOLS)


COMMAND_DTYPE = ST_TWIN_COMMAND.dtype()
SAMPLE_DTYPE = ST_TWIN_SAMPLE.dtype()
STATUS_DTYPE = ST_TWIN_STATUS.dtype()
PARAMS_DTYPE = ST_TWIN_PARAMS.dtype()
CONTROL_DTYPE = ST_TWIN_CONTROL.dtype()

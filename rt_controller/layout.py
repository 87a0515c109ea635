"""Where each contract symbol sits in the process image, computed once from
:mod:`shared.ads_contract`: the status struct's byte range (published under the seqlock) and
the element indices through which the loop reads and writes the image.

Offsets here are image offsets (ADS index offsets in index group 0x4040), without the shared
memory header of :mod:`rt_controller.image`. Element indices are ``offset // size`` into the
``memoryview`` casts of the image (``"d"`` and ``"Q"``: 8 bytes, ``"I"``: 4 bytes), so the
cyclic code does no offset arithmetic; each is checked for alignment when it is computed.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

from shared.ads_contract import (
    COMMAND_CAPACITY,
    SAMPLE_CAPACITY,
    ST_TWIN_COMMAND,
    ST_TWIN_CONTROL,
    ST_TWIN_PARAMS,
    ST_TWIN_SAMPLE,
    ST_TWIN_STATUS,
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
    StructType,
    symbol,
)
from shared.errors import ContractError

__all__ = ["STATUS_SLOTS", "LoopIndices", "loop_indices", "overlaps_status", "status_range"]

STATUS_SLOTS = {
    "nCycle": 0,
    "nJobCycle": 1,
    "nOverruns": 2,
    "nLostCycles": 3,
    "nSamplesLost": 4,
    "fLateLast_us": 5,
    "fLateMax_us": 6,
    "fLateP99_us": 7,
    "fComputeLast_us": 8,
    "fComputeMax_us": 9,
    "fAxisAct": 10,
    "fTtpError": 15,
    "fToriError": 16,
    "eState": 34,
    "nFlags": 35,
    "nUnderruns": 36,
    "nCmdFill": 37,
    "nCommandAck": 38,
    "nLastError": 39,
    "nCmdLimitCycles": 40,
}
"""Where ``TwinLoop._publish`` writes each ``ST_TwinStatus`` member (``sLastError`` aside): the
index into the u64/f64 view of the struct, or for u32 members into its u32 view. The loop
writes these indices as literals; :func:`loop_indices` checks them against the contract."""


@functools.cache
def status_range() -> tuple[int, int]:
    """Image offsets ``[start, end)`` of ``GVL_Twin.stStatus``: the bytes a reader takes under
    the image's seqlock (the loop publishes them as a whole)."""
    start = symbol(SYM_STATUS).offset
    return start, start + ST_TWIN_STATUS.size


_STATUS_START, _STATUS_END = status_range()


def overlaps_status(offset: int, length: int) -> bool:
    """True if image bytes ``[offset, offset + length)`` touch ``GVL_Twin.stStatus`` (so they
    are to be read under the seqlock)."""
    return offset < _STATUS_END and offset + length > _STATUS_START


def _index(name: str, size: int) -> int:
    off = symbol(name).offset
    if off % size:
        raise ContractError(f"{name} at offset {off} is not {size}-byte aligned")
    return off // size


def _member_index(struct_type: StructType, name: str, size: int, base: int = 0) -> int:
    off = base + struct_type.member(name)[1]
    if off % size:
        raise ContractError(f"{struct_type.name}.{name} at offset {off} is not {size}-byte aligned")
    return off // size


@dataclass(frozen=True, slots=True)
class LoopIndices:
    """Element indices of the loop's symbols in the image views.

    ``d`` = the f64 view, ``q`` = the u64 view, ``w`` = the u32 view of the image. Ring
    members (``c_*`` of ``ST_TwinCommand``, ``s_*`` of ``ST_TwinSample``) are indices within a
    record, in the record's 8-byte elements (``nFlags``/``nIterations``: 4-byte elements, add
    twice the record's 8-byte base). Status members are indices into the loop's private
    status buffer.

    Attributes
    ----------
    ctl_command, ctl_sequence : int
        ``stControl.nCommand`` / ``nSequence`` in ``w``.
    params_kce, params_du_max, params_watchdog : int
        ``stParams.fKce``, ``fDuMax[0]``, ``fWatchdog_s`` in ``d``.
    params_feedback : int
        ``stParams.bFeedback``, image byte offset.
    heartbeat : int
        ``nHeartbeat`` in ``w``.
    cmd_write_index, cmd_read_index, sample_write_index, sample_read_index : int
        The ring indices in ``q``.
    commands, samples : int
        First element of ``aCommands`` / ``aSamples`` in ``d``.
    command_record, sample_record : int
        8-byte elements per record.
    command_capacity, sample_capacity : int
        Records per ring.
    c_cycle, c_axis_cmd, c_precomp, c_tip_ref, c_ori_ref, c_torque_offset, c_flags : int
        ``ST_TwinCommand`` members (``fOriRef`` follows ``fTipRef``: the loop reads them as
        one 6-vector).
    s_cycle, s_axis_act, s_axis_vel, s_motor_current, s_axis_applied, s_feedback,
    s_ttp_error, s_tori_error, s_iterations, s_flags : int
        ``ST_TwinSample`` members.
    status_u32 : int
        ``eState`` in the status buffer's u32 view (the six u32 members follow it).
    status_error_text : int
        ``sLastError``, byte offset in the status buffer.
    """

    ctl_command: int
    ctl_sequence: int
    params_kce: int
    params_du_max: int
    params_watchdog: int
    params_feedback: int
    heartbeat: int
    cmd_write_index: int
    cmd_read_index: int
    sample_write_index: int
    sample_read_index: int
    commands: int
    command_record: int
    command_capacity: int
    c_cycle: int
    c_axis_cmd: int
    c_precomp: int
    c_tip_ref: int
    c_ori_ref: int
    c_torque_offset: int
    c_flags: int
    samples: int
    sample_record: int
    sample_capacity: int
    s_cycle: int
    s_axis_act: int
    s_axis_vel: int
    s_motor_current: int
    s_axis_applied: int
    s_feedback: int
    s_ttp_error: int
    s_tori_error: int
    s_iterations: int
    s_flags: int
    status_u32: int
    status_error_text: int


@functools.cache
def loop_indices() -> LoopIndices:
    """The :class:`LoopIndices` of the contract, checked (alignment, adjacency, status slots).

    Raises
    ------
    ContractError
        A member is not aligned to its size, ``fTipRef``/``fOriRef`` are not adjacent, or the
        status struct's layout no longer matches :data:`STATUS_SLOTS`.
    """
    ctl = symbol(SYM_CONTROL).offset
    prm = symbol(SYM_PARAMS).offset
    c, s, t = ST_TWIN_COMMAND, ST_TWIN_SAMPLE, ST_TWIN_STATUS
    slots = {
        m.name: _member_index(t, m.name, 8 if m.type.size == 8 else 4)
        for m in t.members
        if m.name != "sLastError"
    }
    if slots != STATUS_SLOTS:
        raise ContractError(
            "ST_TwinStatus layout changed: update STATUS_SLOTS and TwinLoop._publish"
        )
    indices = LoopIndices(
        ctl_command=_member_index(ST_TWIN_CONTROL, "nCommand", 4, ctl),
        ctl_sequence=_member_index(ST_TWIN_CONTROL, "nSequence", 4, ctl),
        params_kce=_member_index(ST_TWIN_PARAMS, "fKce", 8, prm),
        params_du_max=_member_index(ST_TWIN_PARAMS, "fDuMax", 8, prm),
        params_watchdog=_member_index(ST_TWIN_PARAMS, "fWatchdog_s", 8, prm),
        params_feedback=prm + ST_TWIN_PARAMS.member("bFeedback")[1],
        heartbeat=_index(SYM_HEARTBEAT, 4),
        cmd_write_index=_index(SYM_CMD_WRITE_INDEX, 8),
        cmd_read_index=_index(SYM_CMD_READ_INDEX, 8),
        sample_write_index=_index(SYM_SAMPLE_WRITE_INDEX, 8),
        sample_read_index=_index(SYM_SAMPLE_READ_INDEX, 8),
        commands=_index(SYM_COMMANDS, 8),
        command_record=c.size // 8,
        command_capacity=COMMAND_CAPACITY,
        c_cycle=_member_index(c, "nCycle", 8),
        c_axis_cmd=_member_index(c, "fAxisCmd", 8),
        c_precomp=_member_index(c, "fAxisPrecomp", 8),
        c_tip_ref=_member_index(c, "fTipRef", 8),
        c_ori_ref=_member_index(c, "fOriRef", 8),
        c_torque_offset=_member_index(c, "fTorqueOffset", 8),
        c_flags=_member_index(c, "nFlags", 4),
        samples=_index(SYM_SAMPLES, 8),
        sample_record=s.size // 8,
        sample_capacity=SAMPLE_CAPACITY,
        s_cycle=_member_index(s, "nCycle", 8),
        s_axis_act=_member_index(s, "fAxisAct", 8),
        s_axis_vel=_member_index(s, "fAxisVel", 8),
        s_motor_current=_member_index(s, "fMotorCurrent", 8),
        s_axis_applied=_member_index(s, "fAxisApplied", 8),
        s_feedback=_member_index(s, "fFeedback", 8),
        s_ttp_error=_member_index(s, "fTtpError", 8),
        s_tori_error=_member_index(s, "fToriError", 8),
        s_iterations=_member_index(s, "nIterations", 4),
        s_flags=_member_index(s, "nFlags", 4),
        status_u32=STATUS_SLOTS["eState"],
        status_error_text=t.member("sLastError")[1],
    )
    if indices.c_tip_ref + 3 != indices.c_ori_ref:
        raise ContractError("fTipRef and fOriRef must be adjacent")
    return indices

"""The process image's layout, computed once: the status range every reader and writer uses,
and the loop's element indices."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from rt_controller.ads.symbols import PlcMemory, SymbolTable
from rt_controller.image import HEADER_SIZE, ProcessImage
from rt_controller.layout import (
    STATUS_SLOTS,
    loop_indices,
    overlaps_status,
    status_range,
)
from shared.ads_contract import (
    COMMAND_DTYPE,
    SAMPLE_DTYPE,
    ST_TWIN_STATUS,
    STATUS_DTYPE,
    SYM_COMMANDS,
    SYM_SAMPLES,
    SYM_STATUS,
    symbol,
)


def test_status_range_is_the_status_symbol() -> None:
    start, end = status_range()
    assert (start, end - start) == (symbol(SYM_STATUS).offset, ST_TWIN_STATUS.size)
    assert overlaps_status(start, 1) and overlaps_status(end - 1, 1)
    assert overlaps_status(start - 4, 8) and overlaps_status(0, start + 1)
    assert not overlaps_status(start - 8, 8) and not overlaps_status(end, 8)
    assert not overlaps_status(start, 0)


def test_the_server_and_the_image_use_the_one_range() -> None:
    image = ProcessImage.create()
    try:
        memory = PlcMemory(SymbolTable(), image)
        assert memory.status_range == status_range()
        start, end = status_range()
        info = SymbolTable().lookup(SYM_STATUS + ".nCycle")
        assert info is not None and info.seqlocked
        # The seqlocked publish writes exactly the range (in the block, after the header).
        image.publish_status(b"\xab" * ST_TWIN_STATUS.size)
        block = bytes(image.buf[HEADER_SIZE + start - 1 : HEADER_SIZE + end + 1])
        assert block == b"\x00" + b"\xab" * (end - start) + b"\x00"
        assert image.read(start, end - start) == b"\xab" * (end - start)
    finally:
        image.close()


def _field(dtype: np.dtype[Any], name: str) -> tuple[int, int]:
    """(offset, item size) of field ``name`` of a record dtype."""
    assert dtype.fields is not None
    field_dtype, offset = dtype.fields[name][:2]
    return int(offset), int(field_dtype.base.itemsize)


def test_loop_indices_match_the_numpy_records() -> None:
    ix = loop_indices()
    assert loop_indices() is ix  # computed once
    assert ix.commands * 8 == symbol(SYM_COMMANDS).offset
    assert ix.samples * 8 == symbol(SYM_SAMPLES).offset
    assert ix.command_record * 8 == COMMAND_DTYPE.itemsize
    assert ix.sample_record * 8 == SAMPLE_DTYPE.itemsize
    for index, dtype, name, size in [
        (ix.c_axis_cmd, COMMAND_DTYPE, "fAxisCmd", 8),
        (ix.c_tip_ref, COMMAND_DTYPE, "fTipRef", 8),
        (ix.c_flags, COMMAND_DTYPE, "nFlags", 4),
        (ix.s_axis_applied, SAMPLE_DTYPE, "fAxisApplied", 8),
        (ix.s_iterations, SAMPLE_DTYPE, "nIterations", 4),
    ]:
        assert index * size == _field(dtype, name)[0], name
    assert ix.c_ori_ref == ix.c_tip_ref + 3
    # The status slots the loop writes as literals are the struct's, by the numpy record.
    for name, slot in STATUS_SLOTS.items():
        offset, item = _field(STATUS_DTYPE, name)
        assert slot * (4 if item == 4 else 8) == offset, name
    assert ix.status_error_text == _field(STATUS_DTYPE, "sLastError")[0]


@pytest.mark.parametrize("name", ["fAxisCmd", "nFlags"])
def test_command_members_are_aligned(name: str) -> None:
    offset = _field(COMMAND_DTYPE, name)[0]
    assert offset % (8 if name.startswith("f") else 4) == 0

"""docs/ads-interface.md declares exactly the contract: every symbol and struct member with its
type (and nothing else), offsets, owners, enum values and flags, so doc and contract cannot
drift."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from shared.ads_contract import (
    COMMAND_CAPACITY,
    IMAGE_SIZE,
    INDEXGROUP_DATA,
    SAMPLE_CAPACITY,
    STRUCT_TYPES,
    SYMBOLS,
    Access,
    CommandFlag,
    ControlCommand,
    StatusFlag,
    StructType,
    TwinState,
)

DOC = Path(__file__).resolve().parents[2] / "docs" / "ads-interface.md"
DECLARATION = re.compile(r"^\s*([A-Za-z_][A-Za-z0-9_]*)\s*:\s*([^;]+?)\s*;", re.MULTILINE)


@pytest.fixture(scope="module")
def text() -> str:
    return DOC.read_text(encoding="utf-8")


def _block(text: str, start: str, end: str) -> str:
    match = re.search(rf"^{re.escape(start)}\s*$(.*?)^{re.escape(end)}\s*$", text, re.S | re.M)
    assert match is not None, f"no block {start!r} ... {end!r} in {DOC.name}"
    return match.group(1)


def _declarations(block: str) -> list[tuple[str, str]]:
    return [(name, " ".join(type_.split())) for name, type_ in DECLARATION.findall(block)]


@pytest.mark.parametrize("struct", STRUCT_TYPES, ids=lambda s: s.name)
def test_every_struct_is_declared_with_its_members_and_types(text: str, struct: StructType) -> None:
    block = _block(text, f"TYPE {struct.name} :", "END_TYPE")
    assert _declarations(block) == [(m.name, m.type_name) for m in struct.members]
    for m, offset in zip(struct.members, struct.offsets, strict=True):
        assert re.search(rf"^\s*{m.name}\s*:.*\(\* \+{offset}\b", block, re.M), (
            f"{struct.name}.{m.name}: offset +{offset} missing"
        )
    assert f"{struct.name}: {struct.comment}; {struct.size} bytes" in text


def test_the_gvl_declares_every_symbol_with_its_type(text: str) -> None:
    block = _block(text, "VAR_GLOBAL", "END_VAR")
    assert _declarations(block) == [(s.name.split(".", 1)[1], s.type_name) for s in SYMBOLS]
    for s in SYMBOLS:
        owner = "client" if s.access == Access.CLIENT_WRITES else "controller"
        short = s.name.split(".", 1)[1]
        assert re.search(
            rf"^\s*{short}\s*:.*\(\* IO {s.offset}, {s.size} B, {owner} \*\)", block, re.M
        )
    assert all(s.name.startswith("GVL_Twin.") for s in SYMBOLS)
    assert "object name GVL_Twin" in text


def test_the_symbol_table_lists_address_size_and_owner(text: str) -> None:
    for s in SYMBOLS:
        owner = "client" if s.access == Access.CLIENT_WRITES else "controller"
        row = f"| `{s.name}` | `{s.type_name}` | {s.offset} | {s.size} | {owner} | {s.comment} |"
        assert row in text, row
    assert f"0x{INDEXGROUP_DATA:X}" in text
    assert f"The image is {IMAGE_SIZE} bytes" in text
    assert f"`COMMAND_CAPACITY` = {COMMAND_CAPACITY}" in text
    assert f"`SAMPLE_CAPACITY` = {SAMPLE_CAPACITY}" in text


def test_enum_values_and_flags(text: str) -> None:
    for state in TwinState:
        assert f"| `{state.name}` | {state.value} |" in text
    for command in ControlCommand:
        assert f"| `{command.name}` | {command.value} |" in text
    for flag in (*CommandFlag, *StatusFlag):
        assert f"| `{type(flag).__name__}.{flag.name}` | {flag.value} |" in text


def test_record_sizes_used_in_the_ring_protocol(text: str) -> None:
    command = next(s for s in STRUCT_TYPES if s.name == "ST_TwinCommand")
    assert f"(i mod {COMMAND_CAPACITY}) · {command.size}" in text

"""TwinCAT 3 Structured Text for the contract's data types and ``GVL_Twin``, written from it.

``python -m shared.plc_source plc/TwinCAT`` rewrites the generated files of the shipped PLC
source (the DUTs, the GVL and the enumeration constants); the consumer POU beside them is
hand-written. tests/shared/test_plc_source.py parses every shipped file with blark and checks it
against :mod:`shared.ads_contract`, so a contract change that is not regenerated fails there.
"""

from __future__ import annotations

import argparse
import sys
from enum import IntEnum, IntFlag
from pathlib import Path

from shared.ads_contract import (
    STRUCT_TYPES,
    SYMBOLS,
    CommandFlag,
    ControlCommand,
    LoopError,
    StatusFlag,
    StructType,
    TwinState,
)

GENERATED_NOTE = (
    "(* Generated from shared/ads_contract.py by `python -m shared.plc_source`: do not edit. *)"
)
GVL_NAME = "GVL_Twin"
CONSTANTS_NAME = "GVL_TwinConst"
"""Global constants list with the enumeration values (plain UDINTs on the wire)."""


def _comment(text: str) -> str:
    # ST block comments cannot nest: keep the text free of comment delimiters.
    return text.replace("(*", "( *").replace("*)", "* )")


def dut_source(struct_type: StructType) -> str:
    """``TYPE ... END_TYPE`` of one contract struct, offsets in the member comments."""
    width = max(len(m.name) for m in struct_type.members)
    lines = [
        GENERATED_NOTE,
        f"(* {struct_type.name}: {_comment(struct_type.comment)}; {struct_type.size} bytes *)",
        f"TYPE {struct_type.name} :",
        "STRUCT",
    ]
    for m, off in zip(struct_type.members, struct_type.offsets, strict=True):
        note = f"+{off}" + (f": {_comment(m.comment)}" if m.comment else "")
        lines.append(f"    {m.name.ljust(width)} : {m.type_name}; (* {note} *)")
    lines += ["END_STRUCT", "END_TYPE", ""]
    return "\n".join(lines)


def gvl_source() -> str:
    """``VAR_GLOBAL`` of ``GVL_Twin``: every contract symbol, owner and size in the comment."""
    prefix = GVL_NAME + "."
    width = max(len(s.name) - len(prefix) for s in SYMBOLS)
    lines = [
        GENERATED_NOTE,
        f"(* Global variable list, object name {GVL_NAME}: the symbols are {GVL_NAME}.<name> *)",
        "{attribute 'qualified_only'}",
        "VAR_GLOBAL",
    ]
    for s in SYMBOLS:
        owner = "client writes" if s.access.name == "CLIENT_WRITES" else "controller writes"
        note = f"{s.size} B, {owner}" + (f": {_comment(s.comment)}" if s.comment else "")
        lines.append(f"    {s.name[len(prefix) :].ljust(width)} : {s.type_name}; (* {note} *)")
    lines += ["END_VAR", ""]
    return "\n".join(lines)


ENUMS: tuple[type[IntEnum] | type[IntFlag], ...] = (
    TwinState,
    ControlCommand,
    CommandFlag,
    StatusFlag,
    LoopError,
)
"""The contract's enumerations and flag sets, as UDINT constants ``<Enum>_<MEMBER>``."""


def constants_source() -> str:
    """``VAR_GLOBAL CONSTANT`` with every enumeration value of the contract."""
    lines = [
        GENERATED_NOTE,
        f"(* {CONSTANTS_NAME}: the contract's enumeration values (UDINT on the wire) *)",
        "{attribute 'qualified_only'}",
        "VAR_GLOBAL CONSTANT",
    ]
    for enum in ENUMS:
        for member in enum:
            assert member.name is not None
            lines.append(f"    {enum.__name__}_{member.name} : UDINT := {int(member)};")
    lines += ["END_VAR", ""]
    return "\n".join(lines)


def generated_files() -> dict[str, str]:
    """File name (relative to the PLC source folder) → text, for every generated file."""
    files = {f"DUTs/{t.name}.st": dut_source(t) for t in STRUCT_TYPES}
    files[f"GVLs/{GVL_NAME}.st"] = gvl_source()
    files[f"GVLs/{CONSTANTS_NAME}.st"] = constants_source()
    return files


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m shared.plc_source",
        description="Write the contract's DUTs and GVLs as TwinCAT 3 Structured Text.",
    )
    parser.add_argument("folder", type=Path, help="the PLC source folder (plc/TwinCAT)")
    args = parser.parse_args(argv)
    for name, text in generated_files().items():
        path = args.folder / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text, encoding="utf-8")
        print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())

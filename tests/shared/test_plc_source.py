"""The shipped TwinCAT 3 source (plc/TwinCAT) parses as Structured Text and matches the contract.

blark (a TwinCAT ST parser) reads every file; the DUTs, the GVL and the constants must declare
exactly the contract's members, symbols and values, and the hand-written consumer POU may only
name symbols the contract has and only write those the controller owns. The source is parsed,
not compiled or executed: no TwinCAT runtime runs here.
"""

from __future__ import annotations

import re
from functools import cache
from pathlib import Path
from typing import Any

import pytest

from shared.ads_contract import STRUCT_TYPES, SYMBOLS, Access, StructType, symbol
from shared.errors import ContractError
from shared.plc_source import CONSTANTS_NAME, ENUMS, GVL_NAME, generated_files

blark_parse = pytest.importorskip("blark.parse")

PLC_DIR = Path(__file__).resolve().parents[2] / "plc" / "TwinCAT"
POUS = ("POUs/FB_TwinLink.st", "POUs/F_TwinFinite.st", "POUs/MAIN.st")


@cache
def _parse(rel: str) -> Any:
    """The blark source tree of one shipped file; a syntax error fails with blark's message."""
    result = blark_parse.parse_source_code((PLC_DIR / rel).read_text(encoding="utf-8"))
    assert result.exception is None, f"{rel}: {result.exception}"
    return result.transform()


def _code(rel: str) -> str:
    """The file's text without comments (block comments do not nest in this source)."""
    text = (PLC_DIR / rel).read_text(encoding="utf-8")
    text = re.sub(r"\(\*.*?\*\)", " ", text, flags=re.S)
    return re.sub(r"//[^\n]*", " ", text)


def test_generated_files_are_current() -> None:
    for rel, text in generated_files().items():
        shipped = (PLC_DIR / rel).read_text(encoding="utf-8")
        assert shipped == text, f"{rel} is stale: run `python -m shared.plc_source plc/TwinCAT`"


@pytest.mark.parametrize("struct_type", STRUCT_TYPES, ids=lambda t: t.name)
def test_dut_declares_the_contract_members(struct_type: StructType) -> None:
    (item,) = _parse(f"DUTs/{struct_type.name}.st").items
    decl = item.declaration
    assert str(decl.name) == struct_type.name
    parsed = [
        (str(v.variable.name), str(el.init.spec)) for el in decl.declarations for v in el.variables
    ]
    assert parsed == [(m.name, m.type_name) for m in struct_type.members]


def test_gvl_declares_every_contract_symbol_in_order() -> None:
    (gvl,) = _parse(f"GVLs/{GVL_NAME}.st").items
    parsed = [(str(it.spec), str(it.init.spec)) for it in gvl.items]
    expected = [(s.name.split(".", 1)[1], s.type_name) for s in SYMBOLS]
    assert parsed == expected
    assert "qualified_only" in (PLC_DIR / f"GVLs/{GVL_NAME}.st").read_text()


def _constants() -> dict[str, int]:
    (gvl,) = _parse(f"GVLs/{CONSTANTS_NAME}.st").items
    assert str(gvl.attrs) == "CONSTANT"
    return {str(it.spec): int(str(it.init.value)) for it in gvl.items}


def test_constants_hold_every_enumeration_value() -> None:
    expected = {f"{e.__name__}_{m.name}": int(m) for e in ENUMS for m in e}
    assert _constants() == expected


@pytest.mark.parametrize("rel", POUS)
def test_pou_parses(rel: str) -> None:
    assert _parse(rel).items, f"{rel} declares nothing"


def _resolve(path: str) -> tuple[str, Access]:
    """Check ``GVL_Twin.sym[..].member[..]...`` against the contract; the symbol and its owner."""
    parts = re.sub(r"\[[^\]]*\]", "", path).split(".")
    sym = symbol(".".join(parts[:2]))
    t: Any = sym.type
    for name in parts[2:]:
        if not isinstance(t, StructType):
            raise ContractError(f"{path}: {t.name} has no members")
        t = t.member(name)[0].type
    return sym.name, sym.access


def test_consumer_names_only_contract_symbols_and_writes_only_its_own() -> None:
    code = _code("POUs/FB_TwinLink.st")
    refs = re.findall(r"GVL_Twin\.[A-Za-z_]\w*(?:\[[^\]]*\]|\.[A-Za-z_]\w*)*", code)
    assert len(refs) > 50
    read_syms = {_resolve(r)[0] for r in refs}
    # The consumer must read what the twin writes (control, params, heartbeat, ring).
    for sym in SYMBOLS:
        if sym.access == Access.CLIENT_WRITES:
            assert sym.name in read_syms, f"FB_TwinLink never reads {sym.name}"
    targets = re.findall(
        r"^\s*(GVL_Twin\.[A-Za-z_]\w*(?:\[[^\]]*\]|\.[A-Za-z_]\w*)*)\s*:=", code, flags=re.M
    )
    assert targets
    for target in targets:
        _, access = _resolve(target)
        assert access == Access.CONTROLLER_WRITES, f"FB_TwinLink writes client symbol {target}"
    consts = _constants()
    for used in re.findall(rf"{CONSTANTS_NAME}\.(\w+)", code):
        assert used in consts, f"{CONSTANTS_NAME}.{used} is not a contract constant"


def test_resolver_refuses_names_outside_the_contract() -> None:
    with pytest.raises(ContractError):
        _resolve("GVL_Twin.stStatus.nNoSuchMember")
    with pytest.raises(ContractError):
        _resolve("GVL_Twin.nNoSuchSymbol")

"""Programs of other controls' languages are named as such, with the dialects that are read."""

from __future__ import annotations

import pytest

from twin_server.toolpath.gcode import SUPPORTED_DIALECTS, lex
from twin_server.toolpath.nurbs import ToolpathError

ISO_PROGRAM = "%\nO0001 (PART)\nG90 G21 G43.4 H1\nG01 X0 Y0 Z0 A0 C0 F600\nG01 X10 Y5\nM30\n%\n"


@pytest.mark.parametrize(
    ("program", "line", "dialect"),
    [
        ("0 BEGIN PGM PART MM\n1 TOOL CALL 1 Z S5000\n", 1, "Heidenhain Klartext"),
        ("G90\nL X+10 Y+5 R0 FMAX\n", 2, "Heidenhain Klartext"),
        ("7 CYCL DEF 19.0 WORKING PLANE\n", 1, "Heidenhain Klartext"),
        ("N10 G54\nN20 TRAORI\nN30 G01 X10 A3=0 B3=0 C3=1\n", 2, "Siemens Sinumerik"),
        ('N10 CYCLE800(1,"TABLE",0,57,0,0,0,0,0,0,0,0,0,-1)\n', 1, "Siemens Sinumerik"),
        ("DEF REAL R_X\n", 1, "Siemens Sinumerik"),
    ],
)
def test_foreign_dialect_is_named(program: str, line: int, dialect: str) -> None:
    with pytest.raises(ToolpathError) as exc:
        lex(program)
    message = str(exc.value)
    assert message.startswith(f"line {line}: this looks like a {dialect} program")
    assert SUPPORTED_DIALECTS in message


def test_iso_program_is_not_mistaken_for_another_dialect() -> None:
    blocks = lex(ISO_PROGRAM)
    assert [b.line for b in blocks][:2] == [2, 3]

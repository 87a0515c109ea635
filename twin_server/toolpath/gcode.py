"""G-code reading shared by the G06.2 and G01 importers: blocks, modal words, options, conventions.

:func:`lex` splits a program into :class:`Block` objects (one per line with code): comments
``( ... )`` and ``; ...`` removed, ``N`` numbers dropped, words checked. :class:`ModalState` applies
the words both importers treat alike (G90, G21, G43.4, F, M codes, ...) and refuses the ones the
twin does not support. Every error is a :class:`ToolpathError` ``"line 12: ..."`` with
``where="line 12"``. Numbers are mm, degrees and mm/min; a number without a decimal point means
the same value with one (``X10`` is 10 mm).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from enum import StrEnum

import numpy as np
from numpy.typing import NDArray

from shared.kinematics import AcHeadKinematics
from shared.units import M_PER_S_PER_MM_PER_MIN, RAD_PER_DEG
from twin_server.toolpath.fit import (
    DEFAULT_CHORD_DEVIATION_M,
    DEFAULT_ORIENTATION_TOLERANCE_RAD,
    DEFAULT_TIP_TOLERANCE_M,
)
from twin_server.toolpath.nurbs import ToolpathError

Array = NDArray[np.float64]

TOOL_VECTOR_COMMENT = "TOOLVEC"
"""A comment ``(TOOLVEC I.. J.. K..)`` carries a G06.2 block's tool vector (there K is the knot)."""

TIP_WORDS = ("X", "Y", "Z")
"""Tool-tip coordinates, mm."""
ROTARY_WORDS = ("A", "C")
"""Rotary axes, degrees."""
VECTOR_WORDS = ("I", "J", "K")
"""Tool-vector components (G01 programs; in G06.2 ``K`` is the knot)."""

_NUMBER = r"[+-]?(?:\d+\.?\d*|\.\d+)"
_WORD = re.compile(rf"([A-Z])({_NUMBER})")
_TOOL_VECTOR = re.compile(
    rf"{TOOL_VECTOR_COMMENT}\s*I\s*({_NUMBER})\s*J\s*({_NUMBER})\s*K\s*({_NUMBER})\s*$",
    re.IGNORECASE,
)
_KNOWN_LETTERS = set("GMNOXYZACIJKRPQFSTHD")
_LETTER_HINTS = {
    "B": "this machine has the rotary axes A and C only",
    "U": "this machine has the linear axes X, Y and Z only",
    "V": "this machine has the linear axes X, Y and Z only",
    "W": "this machine has the linear axes X, Y and Z only",
    "L": "L words (G10, repetitions) are not supported",
    "E": "E words are not supported",
}

SUPPORTED_DIALECTS = (
    "ISO / Fanuc-style programs: G06.2 NURBS (Fanuc 30i) and G01 blocks with A/C angles or "
    "I/J/K tool vectors (G43.4/G43.5)"
)
_FOREIGN_DIALECTS = (
    (re.compile(r"\b(BEGIN|END)\s+PGM\b|\bTOOL\s+CALL\b|\bCYCL\s+DEF\b|\bPLANE\s+[A-Z]+|"
                r"\bLBL\s|^\s*\d*\s*L\s+[XYZABC]?[+-]", re.I), "Heidenhain Klartext"),
    (re.compile(r"\b(TRAORI|TRAFOOF|TRANSMIT|ORI(WKS|MKS|VECT|AXES|CONE|EULER|RPY)|CYCLE\d+|"
                r"MSG\s*\(|DEF\s+(REAL|INT)|PROC\s)", re.I), "Siemens Sinumerik"),
)  # fmt: skip


def _foreign_dialect(code: str) -> str | None:
    """The name of another control's programming language that ``code`` is written in."""
    for pattern, name in _FOREIGN_DIALECTS:
        if pattern.search(code):
            return name
    return None


# G-codes accepted without effect on the path (plane, units mm, offsets, modes, cancels).
_NEUTRAL_G = {
    "G17", "G18", "G19", "G21", "G40", "G49", "G54", "G55", "G56", "G57", "G58", "G59",
    "G54.1", "G61", "G64", "G80", "G90", "G94", "G15",
}  # fmt: skip
# G-codes with parameter words P/Q (high-precision and look-ahead modes).
_PARAMETER_G = {"G5", "G5.1", "G8"}
_MOTION_G = {"G0", "G1", "G6.2"}
_TCP_G = {"G43.4", "G43.5"}
_REFUSED_G = {
    "G2": "circular interpolation (G02) is not supported: program the arc as G01 points or NURBS",
    "G3": "circular interpolation (G03) is not supported: program the arc as G01 points or NURBS",
    "G4": "dwell (G04) is not supported",
    "G20": "inch input (G20) is not supported: program in mm (G21)",
    "G28": "reference-point return (G28) is not supported",
    "G41": "cutter radius compensation (G41) is not supported: program the tool-tip path",
    "G42": "cutter radius compensation (G42) is not supported: program the tool-tip path",
    "G43": "G43 (tool length offset without tool-centre-point control) is not supported: "
    "the twin reads X Y Z as the tool tip (G43.4 with A/C, G43.5 with I J K)",
    "G53": "machine-coordinate moves (G53) are not supported",
    "G68": "coordinate rotation (G68) is not supported",
    "G68.2": "tilted working plane (G68.2) is not supported",
    "G91": "incremental positioning (G91) is not supported: program absolute coordinates (G90)",
    "G93": "inverse-time feed (G93) is not supported: program F in mm/min (G94)",
    "G95": "feed per revolution (G95) is not supported: program F in mm/min (G94)",
}
_ALLOWED_M = {0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 30}


def line_error(line: int, rule: str) -> ToolpathError:
    """The error for ``rule`` broken on ``line`` (1-based): ``"line 12: <rule>"``."""
    return ToolpathError(f"line {line}: {rule}", where=f"line {line}")


class VectorConvention(StrEnum):
    """What a tool vector (I J K) in a program means; the twin stores the paper's convention."""

    TIP_TO_PIVOT = "tip_to_pivot"
    """The paper's Eq. 3: from the tool tip towards the pivot; A = 0 is (0, 0, -1). Default."""
    PIVOT_TO_TIP = "pivot_to_tip"
    """The opposite sign: A = 0 is (0, 0, 1); vectors are negated at import and export."""

    @property
    def sign(self) -> float:
        """Factor from the program's vectors to the paper's (and back)."""
        return 1.0 if self is VectorConvention.TIP_TO_PIVOT else -1.0


_DEFAULT_KINEMATICS = AcHeadKinematics(tool_length_m=1.0)  # orientation rows need a0, c0 only


@dataclass(frozen=True, slots=True)
class GcodeOptions:
    """How a G-code program is read.

    Attributes
    ----------
    kinematics : AcHeadKinematics or None
        Converts A/C to orientation (only its zero offsets a0, c0 matter); ``None``: a0 = c0 = 0.
    vector_convention : VectorConvention
        Sign of the program's tool vectors (I J K, TOOLVEC comments).
    tip_tolerance_m : float
        Largest tool-tip error of a G01 fit at the programmed points, m.
    orientation_tolerance_rad : float
        Largest orientation error of a fit (G01, or G06.2 with A/C), rad.
    chord_deviation_max_m : float
        Largest distance the smoothed G01 path may leave a programmed straight move, m
        (measured at the move's middle); more is refused with the move's lines.
    """

    kinematics: AcHeadKinematics | None = None
    vector_convention: VectorConvention = VectorConvention.TIP_TO_PIVOT
    tip_tolerance_m: float = DEFAULT_TIP_TOLERANCE_M
    orientation_tolerance_rad: float = DEFAULT_ORIENTATION_TOLERANCE_RAD
    chord_deviation_max_m: float = DEFAULT_CHORD_DEVIATION_M

    def __post_init__(self) -> None:
        for name in ("tip_tolerance_m", "orientation_tolerance_rad", "chord_deviation_max_m"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ToolpathError(f"{name}: expected a finite value > 0, got {value!r}")

    def orientations_from_ac(self, a_deg: Array, c_deg: Array) -> Array:
        """Unit orientations ``(m, 3)`` for A, C ``(m,)`` in degrees (forward kinematics)."""
        kin = self.kinematics or _DEFAULT_KINEMATICS
        q = np.zeros((a_deg.size, 5))
        q[:, 3] = a_deg * RAD_PER_DEG
        q[:, 4] = c_deg * RAD_PER_DEG
        return kin.forward_many(q)[1]


@dataclass(frozen=True, slots=True)
class Block:
    """One line of a program that holds code.

    Attributes
    ----------
    line : int
        1-based line number in the text.
    g : tuple of str
        G-codes in canonical form (``G1``, ``G6.2``, ``G43.4``).
    m : tuple of int
    words : dict
        The other words, letter -> value (``N`` and ``O`` dropped).
    tool_vector : tuple of 3 floats or None
        From a ``(TOOLVEC I.. J.. K..)`` comment, as written.
    """

    line: int
    g: tuple[str, ...]
    m: tuple[int, ...]
    words: dict[str, float]
    tool_vector: tuple[float, float, float] | None = None


def _canonical_g(line: int, text: str) -> str:
    if text.startswith(("+", "-")):
        raise line_error(line, f"bad G-code G{text}")
    whole, _, frac = text.partition(".")
    frac = frac.rstrip("0")
    return f"G{int(whole or 0)}" + (f".{frac}" if frac else "")


def _split_comments(line: int, raw: str) -> tuple[str, list[str]]:
    """Code and comment texts of one line."""
    code: list[str] = []
    comments: list[str] = []
    i = 0
    while i < len(raw):
        ch = raw[i]
        if ch == ";":
            comments.append(raw[i + 1 :].strip())
            break
        if ch == "(":
            end = raw.find(")", i + 1)
            if end < 0:
                raise line_error(line, "comment '(' is not closed with ')'")
            inner = raw[i + 1 : end]
            if "(" in inner:
                raise line_error(line, "nested comments are not allowed")
            comments.append(inner.strip())
            i = end + 1
            continue
        if ch == ")":
            raise line_error(line, "')' without an opening '('")
        code.append(ch)
        i += 1
    return "".join(code), comments


def _tool_vector(line: int, comments: list[str]) -> tuple[float, float, float] | None:
    found = None
    for text in comments:
        if not text.upper().startswith(TOOL_VECTOR_COMMENT):
            continue
        match = _TOOL_VECTOR.match(text)
        if match is None:
            raise line_error(
                line, f"bad tool-vector comment ({text}): expected (TOOLVEC I.. J.. K..)"
            )
        if found is not None:
            raise line_error(line, "two tool-vector comments in one block")
        found = (float(match[1]), float(match[2]), float(match[3]))
    return found


def lex_line(line: int, raw: str) -> Block | None:
    """The :class:`Block` of one program line, or ``None`` for a line without code or comment."""
    code, comments = _split_comments(line, raw)
    dialect = _foreign_dialect(code)
    if dialect is not None:
        raise line_error(
            line, f"this looks like a {dialect} program, which is not supported; "
            f"supported: {SUPPORTED_DIALECTS}",
        )  # fmt: skip
    code = code.replace(" ", "").replace("\t", "").upper()
    if code in ("", "%") and not comments:
        return None
    if code.startswith("/"):
        raise line_error(line, "block delete ('/') is not supported")
    if code.startswith("%"):
        code = code[1:]
    if any(ch in code for ch in "#[]="):
        raise line_error(line, "macro variables and expressions are not supported")
    g: list[str] = []
    m: list[int] = []
    words: dict[str, float] = {}
    pos = 0
    for match in _WORD.finditer(code):
        if match.start() != pos:
            break
        pos = match.end()
        letter, text = match[1], match[2]
        if letter not in _KNOWN_LETTERS:
            hint = _LETTER_HINTS.get(letter, "unknown address")
            raise line_error(line, f"unsupported word {letter}{text}: {hint}")
        if letter == "G":
            g.append(_canonical_g(line, text))
        elif letter == "M":
            if "." in text or text.startswith(("+", "-")):
                raise line_error(line, f"bad M-code M{text}")
            m.append(int(text))
        elif letter in "NO":
            continue
        elif letter in words:
            raise line_error(line, f"word {letter} given twice in one block")
        else:
            words[letter] = float(text)
    if pos != len(code):
        rest = code[pos:]
        raise line_error(line, f"bad word {rest[:12]!r}: expected a letter and a number")
    return Block(line, tuple(g), tuple(m), words, _tool_vector(line, comments))


def lex(text: str) -> list[Block]:
    """Split ``text`` into blocks; raises :class:`ToolpathError` ``"line N: ..."``."""
    blocks = []
    for i, raw in enumerate(text.splitlines(), start=1):
        block = lex_line(i, raw)
        if block is not None:
            blocks.append(block)
    return blocks


@dataclass
class ModalState:
    """The modal words both importers track while walking a program.

    Attributes
    ----------
    motion : str or None
        Active motion G-code (``G0``, ``G1``, ``G6.2``).
    feed_mm_per_min : float or None
    tcp : str or None
        ``G43.4`` (A/C programming) or ``G43.5`` (tool vectors) if programmed.
    cut_feed_mm_per_min : float or None
        The feed of the first cutting move (see :meth:`cutting_feed`).
    cut_feed_line : int
        Its line.
    """

    motion: str | None = None
    feed_mm_per_min: float | None = None
    tcp: str | None = None
    cut_feed_mm_per_min: float | None = None
    cut_feed_line: int = 0

    def apply(self, block: Block) -> tuple[str | None, dict[str, float]]:
        """Apply ``block``'s modal words; return the G-code that starts motion here and the rest.

        The first element is the motion G-code written in this block (``None`` if none); the
        second holds the words left for the importer (axes, I J K, K, R, P of G06.2).
        """
        line = block.line
        motion = None
        words = dict(block.words)
        for code in block.g:
            if code in _MOTION_G:
                if motion is not None:
                    raise line_error(line, f"two motion G-codes ({motion}, {code}) in one block")
                motion = code
            elif code in _TCP_G:
                self.tcp = code
            elif code in _REFUSED_G:
                raise line_error(line, _REFUSED_G[code])
            elif code not in _NEUTRAL_G and code not in _PARAMETER_G:
                raise line_error(line, f"unknown or unsupported G-code {code}")
        if any(code in _PARAMETER_G for code in block.g):
            words.pop("P", None)
            words.pop("Q", None)
        for code_m in block.m:
            if code_m not in _ALLOWED_M:
                raise line_error(line, f"unsupported M-code M{code_m}")
        for letter in "STHD":
            words.pop(letter, None)
        if "F" in words:
            feed = words.pop("F")
            if feed <= 0:
                raise line_error(line, f"feed F must be > 0 mm/min, got F{feed:g}")
            self.feed_mm_per_min = feed
        if motion is not None:
            self.motion = motion
        return motion, words

    def cutting_feed(self, line: int) -> None:
        """Record the feed of a cutting move on ``line``: it must be set and never change."""
        feed = self.feed_mm_per_min
        if feed is None:
            raise line_error(line, "no feed F programmed before the first cutting move")
        if self.cut_feed_mm_per_min is None:
            self.cut_feed_mm_per_min = feed
            self.cut_feed_line = line
        elif feed != self.cut_feed_mm_per_min:
            raise line_error(
                line,
                f"feed F{feed:g} differs from F{self.cut_feed_mm_per_min:g} (line "
                f"{self.cut_feed_line}): one toolpath has one programmed feed; split the program",
            )

    @property
    def feed_m_per_s(self) -> float:
        """The cutting feed in m/s (after :meth:`cutting_feed` was called)."""
        assert self.cut_feed_mm_per_min is not None
        return self.cut_feed_mm_per_min * M_PER_S_PER_MM_PER_MIN


SIGNIFICANT_DIGITS = 12
"""Digits written per number: far below any control's resolution, and the SI-to-mm conversion
noise (``12.345000000000001``) does not show."""


def format_number(value: float) -> str:
    """``value`` with at most 12 significant digits, a decimal point and no exponent (``10.``).

    The decimal point matters: some controls read ``X10`` as 10 increments of the input unit.
    """
    return np.format_float_positional(
        value, precision=SIGNIFICANT_DIGITS, unique=True, fractional=False, trim="."
    )

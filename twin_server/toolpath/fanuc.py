"""Fanuc G06.2 NURBS programs: importer (with the Fanuc validation rules) and exporter.

A program holds one curve::

    G06.2 P4 K0. X.. Y.. Z.. [A.. C..] [R..] [F..] [(TOOLVEC I.. J.. K..)]   first control point
    K.. X.. Y.. Z.. [A.. C..] [R..] [(TOOLVEC ...)]                         one block per point
    K..                                                                     rank P knot-only
    ...                                                                     blocks close it

P is the rank (degree + 1, 2..4, default 4), K a knot, X Y Z a tool-tip control point (mm), R its
weight (default 1), F the feed (mm/min). The tool orientation comes from the A and C axes
(degrees, converted through the forward kinematics, then fitted on the tip curve's knots and
weights) or from one ``(TOOLVEC I J K)`` comment per control block (the orientation curve's control
point, exact). Rules (Fanuc Series 15i/30i, alarm numbers where Fanuc has one): every control
block carries a knot (PS1002); knots never decrease; the first and last P knots are equal
(clamped, PS1007); no knot value repeats more than P times (PS1008), inside the curve not more
than P - 1 times (the curve would break); #knots = #control points + P; weights > 0.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from shared.units import M_PER_MM, MM_PER_M
from twin_server.toolpath.fit import fit_orientation
from twin_server.toolpath.gcode import (
    ROTARY_WORDS,
    TIP_WORDS,
    TOOL_VECTOR_COMMENT,
    VECTOR_WORDS,
    Block,
    GcodeOptions,
    ModalState,
    VectorConvention,
    format_number,
    lex,
    line_error,
)
from twin_server.toolpath.model import FitReport, Toolpath
from twin_server.toolpath.nurbs import DualNurbsPath, Nurbs, OrientationForm, ToolpathError

DEFAULT_RANK = 4
RANKS = (2, 3, 4)
# The first control point must be the current position (where a control starts the curve).
START_TOLERANCE_MM = 1e-3

_KIND_NAMES: dict[str | None, str] = {
    "ac": "A/C",
    "vector": "a tool vector",
    None: "no orientation words",
}


@dataclass
class _Curve:
    """A curve being read: per control point the values and the line they came from."""

    start_line: int
    rank: int
    knots: list[float] = field(default_factory=list)
    knot_lines: list[int] = field(default_factory=list)
    points_mm: list[tuple[float, float, float]] = field(default_factory=list)
    weights: list[float] = field(default_factory=list)
    rotary_deg: list[tuple[float, float]] = field(default_factory=list)
    vectors: list[tuple[float, float, float]] = field(default_factory=list)
    closing: int = 0

    @property
    def complete(self) -> bool:
        return self.closing == self.rank


class _Reader:
    """Walks the blocks of a G06.2 program, checking the rules block by block."""

    def __init__(self) -> None:
        self.modal = ModalState()
        self.position: dict[str, float] = {}
        self.curve: _Curve | None = None
        self.orientation_words: str | None = None  # "ac" or "vector" once seen in the curve

    def read(self, blocks: list[Block]) -> _Curve:
        for block in blocks:
            motion, words = self.modal.apply(block)
            curve = self.curve
            if curve is not None and not curve.complete:
                self._curve_block(curve, block, motion, words)
            elif motion == "G6.2":
                if curve is not None:
                    raise line_error(
                        block.line,
                        f"only one NURBS curve per program (the first starts on line "
                        f"{curve.start_line})",
                    )
                self._start(block, words)
            else:
                self._other_block(block, words)
        curve = self.curve
        if curve is None:
            raise ToolpathError("no G06.2 NURBS curve in the program")
        if not curve.complete:
            last = blocks[-1].line if blocks else 0
            raise self._not_closed(last, curve)
        return curve

    # -------------------------------------------------------------- outside the curve
    def _other_block(self, block: Block, words: dict[str, float]) -> None:
        line = block.line
        if words and self.modal.motion == "G6.2":
            raise line_error(
                line,
                "NURBS block after the closed curve: one curve per program, and a curve of "
                "rank P ends with exactly P knot-only blocks (#knots = #control points + rank)",
            )
        for letter in words:
            if letter not in TIP_WORDS + ROTARY_WORDS:
                raise line_error(line, f"word {letter} is not allowed outside a NURBS curve")
        if words and self.modal.motion is None:
            raise line_error(line, "axis words without a motion mode (G00, G01 or G06.2)")
        self.position.update(words)

    # -------------------------------------------------------------- the curve
    def _start(self, block: Block, words: dict[str, float]) -> None:
        line = block.line
        rank_value = words.pop("P", DEFAULT_RANK)
        if rank_value not in RANKS:
            raise line_error(line, f"rank P must be 2, 3 or 4 (degree 1 to 3), got P{rank_value:g}")
        self.curve = _Curve(start_line=line, rank=int(rank_value))
        self._control_block(self.curve, block, words)

    def _not_closed(self, line: int, curve: _Curve) -> ToolpathError:
        return line_error(
            line,
            f"the curve is not closed: rank P{curve.rank} needs {curve.rank} knot-only blocks "
            f"after the last control point, got {curve.closing} (#knots must equal "
            f"#control points + rank)",
        )

    def _curve_block(
        self, curve: _Curve, block: Block, motion: str | None, words: dict[str, float]
    ) -> None:
        line = block.line
        if motion is not None and motion != "G6.2":
            raise self._not_closed(line, curve)
        if motion == "G6.2":
            raise line_error(
                line, f"G06.2 while the curve of line {curve.start_line} is not closed"
            )
        if "P" in words:
            raise line_error(line, "the rank P belongs in the G06.2 block only")
        has_point = any(k in words for k in (*TIP_WORDS, *ROTARY_WORDS, "R")) or block.tool_vector
        if not has_point and "K" not in words:
            if words or block.m or block.g:
                raise line_error(
                    line, "only NURBS blocks (K ...) may follow G06.2 until the curve is closed"
                )
            return  # a comment line
        if not has_point:
            self._closing_block(curve, line, words["K"])
        elif curve.closing:
            raise line_error(
                line,
                f"control point after the closing knot-only blocks (from line "
                f"{curve.knot_lines[-curve.closing]})",
            )
        else:
            self._control_block(curve, block, words)

    def _add_knot(self, curve: _Curve, line: int, knot: float, *, closing: bool) -> None:
        knots = curve.knots
        if knots and knot < knots[-1]:
            raise line_error(
                line,
                f"knot K{knot:g} is smaller than the previous knot K{knots[-1]:g} "
                f"(knots must be non-decreasing)",
            )
        if not closing and 0 < len(knots) < curve.rank and knot != knots[0]:
            raise line_error(
                line,
                f"the curve must be clamped: the first P{curve.rank} knots must be equal "
                f"(K{knots[0]:g} on line {curve.knot_lines[0]}), got K{knot:g} "
                f"(Fanuc alarm PS1007)",
            )
        if closing and curve.closing > 0 and knot != knots[-1]:
            raise line_error(
                line,
                f"the curve must be clamped: the {curve.rank} closing knots must be equal "
                f"(K{knots[-1]:g} on line {curve.knot_lines[-1]}), got K{knot:g} "
                f"(Fanuc alarm PS1007)",
            )
        run = 1
        while run <= len(knots) and knots[-run] == knot:
            run += 1
        if run > curve.rank:
            raise line_error(
                line,
                f"knot K{knot:g} repeated more than P{curve.rank} = {curve.rank} times "
                f"(Fanuc alarm PS1008)",
            )
        if not closing and knots and knot != knots[0] and run > curve.rank - 1:
            raise line_error(
                line,
                f"inner knot K{knot:g} repeated more than P{curve.rank} - 1 = "
                f"{curve.rank - 1} times: the curve would break",
            )
        knots.append(knot)
        curve.knot_lines.append(line)

    def _control_block(self, curve: _Curve, block: Block, words: dict[str, float]) -> None:
        line = block.line
        if "K" not in words:
            raise line_error(
                line, "control point without knot K: every control block carries a knot"
            )
        self._add_knot(curve, line, words["K"], closing=False)
        weight = words.get("R", 1.0)
        if weight <= 0:
            raise line_error(line, f"weight R must be > 0, got R{weight:g}")
        for letter in words:
            if letter not in (*TIP_WORDS, *ROTARY_WORDS, "K", "R"):
                raise line_error(line, f"word {letter} is not allowed in a NURBS block")
        first = not curve.points_mm
        previous = (
            self.position if first else dict(zip(TIP_WORDS, curve.points_mm[-1], strict=True))
        )
        point = []
        for axis in TIP_WORDS:
            value = words.get(axis, previous.get(axis))
            if value is None:
                raise line_error(line, f"{axis} has no value yet: give X, Y and Z here")
            point.append(value)
        if first and all(axis in self.position for axis in TIP_WORDS):
            gap = max(abs(point[i] - self.position[a]) for i, a in enumerate(TIP_WORDS))
            if gap > START_TOLERANCE_MM:
                where = " ".join(f"{a}{format_number(self.position[a])}" for a in TIP_WORDS)
                raise line_error(line, f"the curve must start at the current position {where}")
        curve.points_mm.append((point[0], point[1], point[2]))
        curve.weights.append(weight)
        self._orientation(curve, block, words, first)
        self.modal.cutting_feed(line)

    def _orientation(
        self, curve: _Curve, block: Block, words: dict[str, float], first: bool
    ) -> None:
        line = block.line
        has_ac = any(k in words for k in ROTARY_WORDS)
        has_vector = block.tool_vector is not None
        if has_ac and has_vector:
            raise line_error(line, "A/C and a tool vector in one block: use one of them")
        kind = "ac" if has_ac else "vector" if has_vector else None
        if first:
            self.orientation_words = kind
        elif kind is not None and kind != self.orientation_words:
            raise line_error(
                line,
                f"{_KIND_NAMES[kind]} here, but the first control block (line "
                f"{curve.knot_lines[0]}) has {_KIND_NAMES[self.orientation_words]}: "
                f"use one kind throughout",
            )
        if self.orientation_words == "vector":
            if block.tool_vector is None:
                raise line_error(line, f"control point without its ({TOOL_VECTOR_COMMENT} ...)")
            if not any(block.tool_vector):
                raise line_error(line, "the tool vector (0, 0, 0) is no orientation")
            curve.vectors.append(block.tool_vector)
        else:
            previous = (
                dict(zip(ROTARY_WORDS, curve.rotary_deg[-1], strict=True))
                if curve.rotary_deg
                else self.position
            )
            curve.rotary_deg.append(
                (words.get("A", previous.get("A", 0.0)), words.get("C", previous.get("C", 0.0)))
            )

    def _closing_block(self, curve: _Curve, line: int, knot: float) -> None:
        if curve.closing == 0 and len(curve.points_mm) < curve.rank:
            raise line_error(
                line,
                f"rank P{curve.rank} needs at least {curve.rank} control points, got "
                f"{len(curve.points_mm)}",
            )
        self._add_knot(curve, line, knot, closing=True)
        curve.closing += 1


def read_g06_2(
    text: str, *, name: str = "g06.2 program", options: GcodeOptions | None = None
) -> Toolpath:
    """Import a Fanuc G06.2 NURBS program.

    Parameters
    ----------
    text : str
        The program.
    name : str
        Name of the resulting toolpath.
    options : GcodeOptions, optional
        Kinematics for A/C, tool-vector sign, orientation tolerance of the A/C fit.

    Returns
    -------
    Toolpath
        Vector-form dual NURBS of degree P - 1 on the program's knots and weights; its ``fit``
        reports the A/C conversion (``None`` for tool vectors and constant orientation, which
        are exact); ``source_lines`` pairs every knot with the line of its block.

    Raises
    ------
    ToolpathError
        ``"line N: <rule>"`` for the first rule the program breaks.
    """
    opts = options or GcodeOptions()
    reader = _Reader()
    curve = reader.read(lex(text))
    degree = curve.rank - 1
    weights = np.asarray(curve.weights)
    tip = Nurbs(degree, curve.knots, np.asarray(curve.points_mm) * M_PER_MM, weights)
    fit: FitReport | None = None
    if reader.orientation_words == "vector":
        vectors = np.asarray(curve.vectors) * opts.vector_convention.sign
        second = Nurbs(degree, curve.knots, vectors, weights)
    else:
        rotary = np.asarray(curve.rotary_deg)
        if np.all(rotary == rotary[0]):
            o = opts.orientations_from_ac(rotary[:1, 0], rotary[:1, 1])
            second = Nurbs(degree, curve.knots, np.repeat(o, len(rotary), axis=0), weights)
        else:
            rotary_curve = Nurbs(
                degree, curve.knots, np.column_stack([rotary, np.zeros(len(rotary))]), weights
            )

            def orientation_at(u: np.ndarray) -> np.ndarray:
                ac = rotary_curve(u)
                return opts.orientations_from_ac(ac[:, 0], ac[:, 1])

            tip, second, fit = fit_orientation(
                tip,
                orientation_at,
                orientation_tolerance_rad=opts.orientation_tolerance_rad,
                n_points=len(rotary),
            )
    path = DualNurbsPath(tip, second, OrientationForm.VECTOR, reader.modal.feed_m_per_s)
    # Every knot is a parameter value written on one block: a place between two knots lies
    # between their blocks (knots are non-decreasing, so the sites are sorted).
    sources = tuple(zip(curve.knots, curve.knot_lines, strict=True))
    return Toolpath(name=name, path=path, fit=fit, source_lines=sources)


def _comment_text(text: str) -> str:
    return text.replace("(", "[").replace(")", "]").replace("\n", " ")


def write_g06_2(
    toolpath: Toolpath,
    *,
    vector_convention: VectorConvention = VectorConvention.TIP_TO_PIVOT,
    program_number: int = 1,
) -> str:
    """A G06.2 program of ``toolpath`` with a tool vector comment per control block.

    Numbers are written with 12 significant digits, so :func:`read_g06_2` gives back the same
    curves to about 1e-12 relative. A second-point curve is written as the vector form
    ``(Q_i - P_i) / d``, which gives the same orientations (both curves share the weights).
    Per-path limits are not carried.

    Raises
    ------
    ToolpathError
        If the degree is above 3 (rank 2..4) or the two curves have different weights (G06.2
        has one R per block).
    """
    path = toolpath.path
    tip = path.tip
    if tip.degree + 1 not in RANKS:
        raise ToolpathError(f"G06.2 takes degree 1 to 3 (rank P2..P4), the path has {tip.degree}")
    if not np.array_equal(tip.weights, path.second.weights):
        raise ToolpathError("G06.2 carries one weight per block: the curves' weights differ")
    if path.form is OrientationForm.VECTOR:
        vectors = path.second.points
    else:
        assert toolpath.second_point_distance_m is not None  # guaranteed by Toolpath
        vectors = (path.second.points - tip.points) / toolpath.second_point_distance_m
    vectors = vectors * vector_convention.sign
    points_mm = tip.points * MM_PER_M
    f = format_number
    lines = [
        "%",
        f"O{program_number:04d} (CONTOUR-TWIN TOOLPATH {_comment_text(toolpath.name)})",
        f"(TOOL VECTORS IN {TOOL_VECTOR_COMMENT} COMMENTS, {vector_convention.value.upper()})",
        "G90 G21 G94 G17",
        "G00 " + " ".join(f"{a}{f(v)}" for a, v in zip(TIP_WORDS, points_mm[0], strict=True)),
    ]
    feed = f(path.feed_m_per_s * MM_PER_M * 60.0)
    for i, (point, weight, vector) in enumerate(zip(points_mm, tip.weights, vectors, strict=True)):
        head = f"G06.2 P{tip.degree + 1} " if i == 0 else ""
        words = " ".join(f"{a}{f(v)}" for a, v in zip(TIP_WORDS, point, strict=True))
        tail = f" F{feed}" if i == 0 else ""
        tv = " ".join(f"{a}{f(v)}" for a, v in zip(VECTOR_WORDS, vector, strict=True))
        lines.append(
            f"{head}K{f(tip.knots[i])} {words} R{f(weight)}{tail} ({TOOL_VECTOR_COMMENT} {tv})"
        )
    lines.extend(f"K{f(k)}" for k in tip.knots[len(points_mm) :])
    lines.extend(["M30", "%"])
    return "\n".join(lines) + "\n"

"""Plain five-axis G01 programs (X Y Z with A C, or with I J K) fitted into a dual NURBS.

The programmed poses (the position before the first G01, if known, and every G01 end point) are
fitted by :func:`~twin_server.toolpath.fit.fit_poses` within the options' tolerances, so the
interpolator serves these programs exactly like NURBS ones. X Y Z are the tool tip
(tool-centre-point programming, G43.4/G43.5), A and C in degrees, F in mm/min; words are modal.
G00 moves may position the tool before the first G01 and retract after the last one; they are
not part of the path.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
from numpy.typing import NDArray

from shared.units import M_PER_MM, MM_PER_M
from twin_server.toolpath.fit import fit_poses, parameterize
from twin_server.toolpath.gcode import (
    ROTARY_WORDS,
    TIP_WORDS,
    VECTOR_WORDS,
    GcodeOptions,
    ModalState,
    lex,
    line_error,
)
from twin_server.toolpath.model import FitReport, Toolpath
from twin_server.toolpath.nurbs import DualNurbsPath, Nurbs, OrientationForm, ToolpathError

Array = NDArray[np.float64]

_KIND_NAMES = {"ac": "A/C", "vector": "I J K"}
_TCP_KIND = {"G43.4": "ac", "G43.5": "vector"}


def read_g01(
    text: str, *, name: str = "g01 program", options: GcodeOptions | None = None
) -> Toolpath:
    """Import a five-axis G01 program.

    Parameters
    ----------
    text : str
        The program.
    name : str
        Name of the resulting toolpath.
    options : GcodeOptions, optional
        Kinematics for A/C, tool-vector sign, fit tolerances.

    Returns
    -------
    Toolpath
        Cubic vector-form dual B-spline; ``fit`` reports the largest errors at the programmed
        poses (within the tolerances) and the deviation from the straight moves in between;
        ``source_lines`` gives the line of every fitted pose at its parameter.

    Raises
    ------
    ToolpathError
        ``"line N: <rule>"`` for the first rule the program breaks, or a fit that misses the
        tolerance.
    """
    opts = options or GcodeOptions()
    modal = ModalState()
    values: dict[str, float] = {}
    kind: str | None = None  # "ac" or "vector" once the program has used one
    kind_line = 0
    poses: list[tuple[float, ...]] = []  # X Y Z and A C or I J K, program units
    lines: list[int] = []
    rapid_after_cut_line = 0

    def pose_words() -> tuple[str, ...]:
        return TIP_WORDS + (
            ROTARY_WORDS if kind == "ac" else VECTOR_WORDS if kind == "vector" else ()
        )

    for block in lex(text):
        line = block.line
        motion, words = modal.apply(block)
        if motion == "G6.2":
            raise line_error(line, "a NURBS block (G06.2): read this program as format g06.2")
        for letter in words:
            if letter not in (*TIP_WORDS, *ROTARY_WORDS, *VECTOR_WORDS):
                raise line_error(line, f"word {letter} is not allowed in a G01 program")
        if not words:
            continue
        has_ac = any(k in words for k in ROTARY_WORDS)
        has_vector = any(k in words for k in VECTOR_WORDS)
        if has_ac and has_vector:
            raise line_error(line, "A/C and a tool vector (I J K) in one block: use one of them")
        block_kind = "ac" if has_ac else "vector" if has_vector else None
        tcp_kind = _TCP_KIND.get(modal.tcp or "")
        if block_kind is not None and tcp_kind is not None and tcp_kind != block_kind:
            raise line_error(
                line,
                f"{_KIND_NAMES[block_kind]} under {modal.tcp}, which programs "
                f"{_KIND_NAMES[tcp_kind]}",
            )
        if block_kind is not None and kind is not None and block_kind != kind:
            raise line_error(
                line,
                f"{_KIND_NAMES[block_kind]} here, but line {kind_line} used "
                f"{_KIND_NAMES[kind]}: use one kind throughout",
            )
        if kind is None and block_kind is not None:
            if poses:
                raise line_error(
                    line,
                    f"{_KIND_NAMES[block_kind]} appear only after the cut started (line "
                    f"{lines[0]}): give the orientation from the first cutting move on",
                )
            kind, kind_line = block_kind, line
        if modal.motion is None:
            raise line_error(line, "axis words without a motion mode (G00 or G01)")
        if modal.motion == "G0":
            if poses:
                rapid_after_cut_line = rapid_after_cut_line or line
            values.update(words)
            continue
        # A cutting move (G01).
        if rapid_after_cut_line:
            raise line_error(
                line,
                f"a cutting move after the rapid move of line {rapid_after_cut_line}: one "
                f"continuous path per program",
            )
        modal.cutting_feed(line)
        if not poses and all(a in values for a in pose_words()):
            poses.append(tuple(values[a] for a in pose_words()))  # where the first cut starts
            lines.append(line)
        values.update(words)
        missing = [a for a in pose_words() if a not in values]
        if missing:
            raise line_error(
                line,
                f"{', '.join(missing)} has no value yet: the first cutting move must give "
                f"{' '.join(pose_words())}",
            )
        poses.append(tuple(values[a] for a in pose_words()))
        lines.append(line)
    if not poses:
        raise ToolpathError("no cutting move (G01) in the program")
    data = np.asarray(poses)
    tips_m = data[:, :3] * M_PER_MM
    if kind == "vector":
        raw = data[:, 3:] * opts.vector_convention.sign
        norm = np.linalg.norm(raw, axis=1)
        if np.any(norm == 0.0):
            bad = lines[int(np.argmax(norm == 0.0))]
            raise line_error(bad, "the tool vector (0, 0, 0) is no orientation")
        orientations = raw / norm[:, None]
    elif kind == "ac":
        orientations = opts.orientations_from_ac(data[:, 3], data[:, 4])
    else:  # no orientation words: the tool stays at A = C = 0
        orientations = np.repeat(opts.orientations_from_ac(np.zeros(1), np.zeros(1)), len(data), 0)
    # Consecutive equal poses (a repeated block, a G01 to where the tool is) carry no path.
    keep = np.ones(len(data), dtype=bool)
    keep[1:] = np.any(np.diff(tips_m, axis=0) != 0, axis=1) | np.any(
        np.diff(orientations, axis=0) != 0, axis=1
    )
    if np.count_nonzero(keep) < 2:
        raise ToolpathError("the program has fewer than two distinct cutting poses")
    tip, ori, report, sources = _fit_within_chords(
        tips_m[keep], orientations[keep], [ln for ln, k in zip(lines, keep, strict=True) if k], opts
    )
    path = DualNurbsPath(tip, ori, OrientationForm.VECTOR, modal.feed_m_per_s)
    return Toolpath(name=name, path=path, fit=report, source_lines=sources)


def _distance_to_moves(points: Array, tips: Array) -> Array:
    """Distance ``(m - 1,)`` of ``points[i]`` from the straight move ``tips[i] -> tips[i + 1]``
    (to the segment, not to its midpoint: moving along the move is no deviation)."""
    a = tips[:-1]
    d = tips[1:] - a
    length2 = np.einsum("ij,ij->i", d, d)
    t = np.clip(np.einsum("ij,ij->i", points - a, d) / np.where(length2 > 0, length2, 1.0), 0, 1)
    return np.linalg.norm(points - (a + t[:, None] * d), axis=1)


CHORD_REFINEMENT_ROUNDS = 8
"""Rounds of adding chord midpoints where the smoothed path leaves a straight move (each round
halves the spacing next to a corner, so its overshoot shrinks about geometrically)."""


def _fit_within_chords(
    tips_m: Array,
    orientations: Array,
    lines: list[int],
    opts: GcodeOptions,
) -> tuple[Nurbs, Nurbs, FitReport, tuple[tuple[float, int], ...]]:
    """Fit the poses so that the curve stays within ``opts.chord_deviation_max_m`` of every
    programmed straight move: where it leaves one by more (the spline rounding a corner), the
    move's midpoint becomes a fitted point and the fit is repeated, as a CNC's corner blending
    keeps within its tolerance. Refused with the move's lines when that does not converge.

    Returns the curves, the report and the ``(u, line)`` site of every fitted pose (an added
    midpoint carries the line of the move it lies on), for :attr:`Toolpath.source_lines`."""
    tips, oris, src = tips_m, orientations, np.asarray(lines)
    for _ in range(CHORD_REFINEMENT_ROUNDS + 1):
        tip, ori, report = fit_poses(
            tips,
            oris,
            tip_tolerance_m=opts.tip_tolerance_m,
            orientation_tolerance_rad=opts.orientation_tolerance_rad,
        )
        u = parameterize(tips, oris)
        mid_tips = 0.5 * (tips[:-1] + tips[1:])
        deviation = _distance_to_moves(tip(0.5 * (u[:-1] + u[1:])), tips)
        bad = np.flatnonzero(deviation > opts.chord_deviation_max_m)
        if bad.size == 0:
            added = len(tips) - len(tips_m)
            sources = tuple((float(a), int(b)) for a, b in zip(u, src, strict=True))
            report = replace(report, n_points=len(tips_m), chord_points_added=added)
            return tip, ori, report, sources
        mid_oris = oris[bad] + oris[bad + 1]
        mid_oris /= np.linalg.norm(mid_oris, axis=1)[:, None]
        tips = np.insert(tips, bad + 1, mid_tips[bad], axis=0)
        oris = np.insert(oris, bad + 1, mid_oris, axis=0)
        src = np.insert(src, bad + 1, src[bad + 1])
    worst = int(np.argmax(deviation))
    raise line_error(
        int(src[worst + 1]),
        f"the smoothed path leaves the straight move ending here by "
        f"{deviation[worst] * MM_PER_M:.4g} mm, more than the chord tolerance "
        f"{opts.chord_deviation_max_m * MM_PER_M:.4g} mm after {CHORD_REFINEMENT_ROUNDS} "
        "refinements: program the corner with more points, or raise chord_tolerance_mm",
    )

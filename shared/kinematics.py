"""AC-head five-axis kinematics: forward (:func:`tool_pose_into`), inverse, Jacobian ``C_t``.

Axis positions ``q = (X, Y, Z, A, C)`` in m and rad; tool tip ``P (3,)`` in m; tool orientation
``O (3,)`` a unit vector pointing from the tool tip towards the pivot (A = 0 gives
``O = (0, 0, -1)``). With ``a = A - a0`` and ``c = C - c0``:

    P = (X - x0 + L sin a sin c,  Y - y0 - L sin a cos c,  Z - z0 + L cos a)
    O = (-sin a sin c,  sin a cos c,  -cos a)

The paper applies a0/c0 to the orientation rows only; here the physical angles ``a``, ``c`` are
used in both, which is the consistent reading (identical for a0 = c0 = 0, see docs/model.md).
Every function comes as a single-pose and a batch (``_many``) variant; ``*_into`` variants take
and fill plain float lists for the 2 ms loop and allocate no arrays.

The forward kinematics is written once, :func:`tool_pose_into`, plain Python on indexable
floats: the 2 ms loop calls it as it is, and :meth:`AcHeadKinematics.forward_many` and the MPCC
recursion call it compiled by numba (:func:`jit_tool_pose_into`). numba is imported on the first
compiled use only, so the rt_controller, which needs the plain function alone, never loads it.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable, MutableSequence, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from shared.axes import N_AXES, Axis
from shared.errors import KinematicsError
from shared.validate import as_float_array

TWO_PI = 2.0 * math.pi

Array = NDArray[np.float64]


def tool_pose_into(q: Any, geometry: Any, out: Any) -> None:
    """Forward kinematics of the AC head (Eq. 3): tool pose of axis positions ``q``, into ``out``.

    The one definition of the forward kinematics; trusted input, no checks, no allocation.

    Parameters
    ----------
    q : sequence of 5 floats or ndarray, shape (5,)
        Axis positions X, Y, Z (m), A, C (rad).
    geometry : sequence of 6 floats or ndarray, shape (6,)
        ``(L, x0, y0, z0, a0, c0)``: tool length and zero offsets, m and rad
        (:attr:`AcHeadKinematics.geometry`).
    out : mutable sequence of 6 floats or ndarray, shape (6,)
        Receives the tool tip ``(px, py, pz)`` in m and the unit orientation ``(oi, oj, ok)``
        (tip towards pivot).
    """
    a = q[3] - geometry[4]
    c = q[4] - geometry[5]
    sa = math.sin(a)
    ca = math.cos(a)
    sc = math.sin(c)
    cc = math.cos(c)
    length = geometry[0]
    out[0] = q[0] - geometry[1] + length * sa * sc
    out[1] = q[1] - geometry[2] - length * sa * cc
    out[2] = q[2] - geometry[3] + length * ca
    out[3] = -sa * sc
    out[4] = sa * cc
    out[5] = -ca


def _tool_poses(q: Array, geometry: Array, tips: Array, oris: Array) -> None:
    """:func:`tool_pose_into` for each row of ``q (n, 5)`` into ``tips (n, 3)``, ``oris (n, 3)``.

    Compiled by numba (:func:`_jit_kernels`); written as plain Python for that.
    """
    pose = np.empty(6)
    for k in range(q.shape[0]):
        tool_pose_into(q[k], geometry, pose)
        for i in range(3):
            tips[k, i] = pose[i]
            oris[k, i] = pose[3 + i]


@dataclass(frozen=True, slots=True)
class _Kernels:
    tool_pose_into: Callable[..., None]  # (q (5,), geometry (6,), out (6,))
    tool_poses: Callable[..., None]  # (q (n, 5), geometry (6,), tips (n, 3), oris (n, 3))


_JIT_LOCK = threading.Lock()
_JIT: list[_Kernels] = []


def _jit_kernels() -> _Kernels:
    """The numba-compiled :func:`tool_pose_into` and batch kernel, built on first use.

    Deferred so that a process that only runs the plain-Python 2 ms path (the rt_controller)
    does not import numba (a quarter of a second and an LLVM in memory). ``register_jitable``
    lets compiled code call :func:`tool_pose_into` by name and leaves it a plain function.
    """
    if not _JIT:
        with _JIT_LOCK:
            if not _JIT:
                import numba
                from numba.extending import register_jitable

                register_jitable(tool_pose_into)
                _JIT.append(
                    _Kernels(
                        tool_pose_into=numba.njit(cache=True)(tool_pose_into),
                        tool_poses=numba.njit(cache=True)(_tool_poses),
                    )
                )
    return _JIT[0]


def jit_tool_pose_into() -> Callable[..., None]:
    """:func:`tool_pose_into` compiled by numba, for other compiled code (the MPCC recursion).

    Calling it also registers :func:`tool_pose_into` with numba, so compiled functions may call
    the plain function by name as well. numba's cache of a caller watches only the caller's own
    file: after a change to :func:`tool_pose_into`, clear the callers' caches (``__pycache__``).
    """
    return _jit_kernels().tool_pose_into


@dataclass(frozen=True, slots=True)
class AcHeadKinematics:
    """Geometry of an AC head and its axis travel.

    Attributes
    ----------
    tool_length_m : float
        Pivot-to-tip distance L, m.
    x0_m, y0_m, z0_m : float
        Zero offsets WCS to MCS, m.
    a0_rad, c0_rad : float
        Rotary zero offsets, rad.
    travel_min, travel_max : tuple of 5 floats
        Axis travel limits in axis units (m, rad), order X, Y, Z, A, C.
    singular_tol_rad : float
        Below this tilt ``|a|`` the C axis is undefined (tool along the C axis): the inverse then
        holds C at its reference instead of computing it.
    """

    tool_length_m: float
    x0_m: float = 0.0
    y0_m: float = 0.0
    z0_m: float = 0.0
    a0_rad: float = 0.0
    c0_rad: float = 0.0
    travel_min: tuple[float, ...] = (-math.inf,) * N_AXES
    travel_max: tuple[float, ...] = (math.inf,) * N_AXES
    singular_tol_rad: float = 1e-7
    geometry: tuple[float, float, float, float, float, float] = field(
        init=False, repr=False, compare=False
    )
    """``(L, x0, y0, z0, a0, c0)``, the ``geometry`` argument of :func:`tool_pose_into`."""

    def __post_init__(self) -> None:
        if not (math.isfinite(self.tool_length_m) and self.tool_length_m > 0.0):
            raise KinematicsError(
                f"tool_length_m: expected a finite value > 0, got {self.tool_length_m!r}"
            )
        for name in ("x0_m", "y0_m", "z0_m", "a0_rad", "c0_rad"):
            if not math.isfinite(getattr(self, name)):
                raise KinematicsError(
                    f"{name}: expected a finite value, got {getattr(self, name)!r}"
                )
        if len(self.travel_min) != N_AXES or len(self.travel_max) != N_AXES:
            raise KinematicsError("travel_min/travel_max: expected 5 values each (X, Y, Z, A, C)")
        for axis in Axis:
            lo, hi = self.travel_min[axis], self.travel_max[axis]
            if not lo < hi:
                raise KinematicsError(
                    f"travel of axis {axis.name}: min {lo!r} must be < max {hi!r}"
                )
        if not 0.0 < self.singular_tol_rad < 0.1:
            raise KinematicsError(
                f"singular_tol_rad: expected 0 < value < 0.1, got {self.singular_tol_rad!r}"
            )
        geometry = (self.tool_length_m, self.x0_m, self.y0_m, self.z0_m, self.a0_rad, self.c0_rad)
        object.__setattr__(self, "geometry", tuple(float(v) for v in geometry))

    # ------------------------------------------------------------------ helpers
    @property
    def negative_tilt_allowed(self) -> bool:
        """Whether A may take values below its zero (both branches ``±a`` are reachable)."""
        return self.travel_min[Axis.A] < self.a0_rad

    def _period(self) -> float:
        # Candidate C values for one orientation are c_p + k*pi (A sign alternating with k) when
        # negative tilt is reachable, else c_p + 2k*pi with A >= 0.
        return math.pi if self.negative_tilt_allowed else TWO_PI

    # ------------------------------------------------------------------ forward
    def forward(self, q: ArrayLike) -> tuple[Array, Array]:
        """Tool tip ``(3,)`` in m and unit orientation ``(3,)`` for axis positions ``q (5,)``."""
        qa = as_float_array("q", q, (N_AXES,))
        tips, oris = self.forward_many(qa[None, :])
        return tips[0], oris[0]

    def forward_many(self, q: ArrayLike) -> tuple[Array, Array]:
        """Batch forward kinematics: ``q (n, 5)`` -> tips ``(n, 3)``, orientations ``(n, 3)``."""
        qa = as_float_array("q", q, (None, N_AXES))
        tips = np.empty((qa.shape[0], 3))
        oris = np.empty((qa.shape[0], 3))
        _jit_kernels().tool_poses(qa, np.asarray(self.geometry), tips, oris)
        return tips, oris

    def forward_into(self, q: Sequence[float], out: MutableSequence[float]) -> None:
        """Trusted fast path: ``(px, py, pz, oi, oj, ok)`` of ``q`` (5 floats) into ``out``.

        :func:`tool_pose_into` as plain Python (no numba call overhead, no allocation).
        """
        tool_pose_into(q, self.geometry, out)

    # ------------------------------------------------------------------ inverse
    def inverse(
        self, tip: ArrayLike, orientation: ArrayLike, c_ref_rad: float | None = None
    ) -> Array:
        """Axis positions ``(5,)`` for one tool pose.

        Parameters
        ----------
        tip : array_like, shape (3,)
            Tool tip, m.
        orientation : array_like, shape (3,)
            Tool orientation (tip towards pivot); normalised here, must not be zero.
        c_ref_rad : float, optional
            The current C. The C branch (and, if negative tilt is reachable, the A sign) nearest to
            it is chosen, and at the singularity (A = a0) C is held at it. Without a reference the
            branch with A >= a0 and the principal C in (-pi, pi] + c0 is returned, and C = c0 at
            the singularity.

        Raises
        ------
        KinematicsError
            Zero orientation vector, or the chosen pose is outside the axis travel.
        """
        t = as_float_array("tip", tip, (3,))
        o = as_float_array("orientation", orientation, (3,))
        c_ref = None if c_ref_rad is None else as_float_array("c_ref_rad", c_ref_rad, ())
        q = self.inverse_many(t[None], o[None], None if c_ref is None else float(c_ref))
        return q[0]

    def inverse_many(
        self, tips: ArrayLike, orientations: ArrayLike, c_ref_rad: float | None = None
    ) -> Array:
        """Batch inverse kinematics (Eq. 4) along a path: ``(n, 3), (n, 3)`` -> ``q (n, 5)``.

        C is unwrapped along the path: each sample takes the branch nearest the previous sample's
        C (the first sample's nearest ``c_ref_rad``, see :meth:`inverse`). Samples at the
        singularity hold the previous C. Raises :class:`KinematicsError` naming the first sample
        with a zero orientation vector or outside travel.
        """
        t = as_float_array("tips", tips, (None, 3))
        o = as_float_array("orientations", orientations, (None, 3))
        if t.shape[0] != o.shape[0]:
            raise KinematicsError(f"tips has {t.shape[0]} rows but orientations has {o.shape[0]}")
        n = t.shape[0]
        if n == 0:
            return np.empty((0, N_AXES))
        norm = np.linalg.norm(o, axis=1)
        if np.any(norm < 1e-12):
            i = int(np.argmax(norm < 1e-12))
            raise KinematicsError(f"orientations[{i}]: zero orientation vector {o[i].tolist()}")
        o = o / norm[:, None]
        oi, oj, ok = o[:, 0], o[:, 1], o[:, 2]
        s = np.hypot(oi, oj)
        singular = s < math.sin(self.singular_tol_rad)
        c_p = np.arctan2(-oi, oj)
        period = self._period()
        # Reference for the first sample, in physical C (c = C - c0).
        if c_ref_rad is None:
            first_ref = float(c_p[0]) if not singular[0] else 0.0
        else:
            first_ref = float(c_ref_rad) - self.c0_rad
        c_p = np.where(singular, np.nan, c_p)
        if np.isnan(c_p[0]):
            c_p[0] = first_ref
        # Hold C through singular samples: forward-fill the last defined value.
        idx = np.where(np.isnan(c_p), 0, np.arange(n))
        np.maximum.accumulate(idx, out=idx)
        c_p = c_p[idx]
        c_p[0] = c_p[0] + period * round((first_ref - c_p[0]) / period)
        c = np.unwrap(c_p, period=period)
        # Signed tilt consistent with the chosen C (covers both branches and the singular hold).
        a = np.arctan2(-oi * np.sin(c) + oj * np.cos(c), -ok)
        sa, ca, sc, cc = np.sin(a), np.cos(a), np.sin(c), np.cos(c)
        L = self.tool_length_m
        q = np.empty((n, N_AXES))
        q[:, Axis.X] = t[:, 0] + self.x0_m - L * sa * sc
        q[:, Axis.Y] = t[:, 1] + self.y0_m + L * sa * cc
        q[:, Axis.Z] = t[:, 2] + self.z0_m - L * ca
        q[:, Axis.A] = a + self.a0_rad
        q[:, Axis.C] = c + self.c0_rad
        self.check_travel(q)
        return q

    def inverse_into(
        self, pose: Sequence[float], c_ref_rad: float, out: MutableSequence[float]
    ) -> None:
        """Trusted fast path of :meth:`inverse`: axes of ``pose`` (6 floats) into ``out`` (5).

        ``pose = (px, py, pz, oi, oj, ok)``, its orientation a unit vector; the branch nearest
        ``c_ref_rad`` is taken and C is held at it at the singularity. No travel check.
        """
        oi = pose[3]
        oj = pose[4]
        ok = pose[5]
        c_ref = c_ref_rad - self.c0_rad
        if math.hypot(oi, oj) < math.sin(self.singular_tol_rad):
            c = c_ref
        else:
            c = math.atan2(-oi, oj)
            period = math.pi if self.travel_min[3] < self.a0_rad else TWO_PI
            c += period * round((c_ref - c) / period)
        sc = math.sin(c)
        cc = math.cos(c)
        a = math.atan2(-oi * sc + oj * cc, -ok)
        sa = math.sin(a)
        L = self.tool_length_m
        out[0] = pose[0] + self.x0_m - L * sa * sc
        out[1] = pose[1] + self.y0_m + L * sa * cc
        out[2] = pose[2] + self.z0_m - L * math.cos(a)
        out[3] = a + self.a0_rad
        out[4] = c + self.c0_rad

    def check_travel(self, q: Array) -> None:
        """Raise :class:`KinematicsError` for the first sample of ``q (n, 5)`` outside travel."""
        lo = np.asarray(self.travel_min)
        hi = np.asarray(self.travel_max)
        bad = (q < lo) | (q > hi)
        if np.any(bad):
            i, ax = (int(v) for v in np.argwhere(bad)[0])
            raise KinematicsError(
                f"sample {i}: axis {Axis(ax).name} = {q[i, ax]:.9g} outside travel "
                f"[{lo[ax]:.9g}, {hi[ax]:.9g}]"
            )

    # ------------------------------------------------------------------ Jacobian
    def jacobian(self, q: ArrayLike) -> Array:
        """``C_t (6, 5)`` at one pose ``q (5,)`` (see :meth:`jacobian_many`)."""
        qa = as_float_array("q", q, (N_AXES,))
        return self.jacobian_many(qa[None])[0]

    def jacobian_many(self, q: ArrayLike) -> Array:
        """Jacobian ``C_t`` (Eq. 13-14, errata rows): ``q (n, 5)`` -> ``(n, 6, 5)``.

        ``C_t`` maps axis-position increments to tool-pose increments ``(ΔP, ΔO)``.

        ``C_t = [[I3, -L T_R], [0, T_R]]`` with
        ``T_R = [[-cos a sin c, -sin a cos c], [cos a cos c, -sin a sin c], [sin a, 0]]``.
        """
        qa = as_float_array("q", q, (None, N_AXES))
        a = qa[:, Axis.A] - self.a0_rad
        c = qa[:, Axis.C] - self.c0_rad
        sa, ca, sc, cc = np.sin(a), np.cos(a), np.sin(c), np.cos(c)
        n = qa.shape[0]
        t_r = np.empty((n, 3, 2))
        t_r[:, 0, 0] = -ca * sc
        t_r[:, 0, 1] = -sa * cc
        t_r[:, 1, 0] = ca * cc
        t_r[:, 1, 1] = -sa * sc
        t_r[:, 2, 0] = sa
        t_r[:, 2, 1] = 0.0
        jac = np.zeros((n, 6, N_AXES))
        jac[:, 0, 0] = jac[:, 1, 1] = jac[:, 2, 2] = 1.0
        jac[:, :3, 3:] = -self.tool_length_m * t_r
        jac[:, 3:, 3:] = t_r
        return jac

"""Online contour-error feedback (paper Eq. 26, errata reading): the law the 2 ms loop runs.

The foot pose (P_f, O_f) from the contour-error search is mapped to axis positions by inverse
kinematics (branch nearest the actual C); its difference from the actual axis positions is the
contour error projected on each axis, ``ε_m``. The correction applied on top of the
pre-compensated command is proportional and clipped per axis, every cycle anew (accumulating it
diverges, errata):

    u(k) = u_r(k) + clip(K_ce ε_m(k), -Δu_max, +Δu_max)

The same class serves the offline cases (twin_server) and the rt_controller, so both run
identical arithmetic.
"""

from __future__ import annotations

import math
from collections.abc import MutableSequence, Sequence

from shared.axes import N_AXES
from shared.command_limits import USAGE_SLACK, CommandLimits
from shared.errors import FeedbackError
from shared.kinematics import AcHeadKinematics
from shared.units import M_PER_MM

PAPER_DU_MAX_MM_OR_RAD = 0.02
"""The paper's Δu_max: 0.02 mm on linear axes and 0.02 rad on rotary axes, taken literally."""
DU_MAX_PAPER: tuple[float, ...] = (PAPER_DU_MAX_MM_OR_RAD * M_PER_MM,) * 3 + (
    PAPER_DU_MAX_MM_OR_RAD,
) * 2
"""The paper's Δu_max per axis X, Y, Z (m), A, C (rad): the default correction limit wherever
one is needed (offline cases, simulation, jobs)."""


class ContourFeedback:
    """Eq. 26 per cycle, plain floats, no allocation.

    Parameters
    ----------
    kinematics : AcHeadKinematics
        For the inverse kinematics of the foot pose.
    k_ce : float
        Feedback gain, >= 0 (0 disables the correction).
    du_max : sequence of 5 floats
        Per-axis limit of the correction, m or rad, > 0.
    """

    __slots__ = ("_du_max", "_foot_q", "_kin", "k_ce", "limited")

    def __init__(self, kinematics: AcHeadKinematics, k_ce: float, du_max: Sequence[float]) -> None:
        self._kin = kinematics
        self._foot_q = [0.0] * N_AXES
        self._du_max = [0.0] * N_AXES
        self.k_ce = 0.0
        self.limited = False
        """Whether the last correction was clipped on any axis."""
        self.configure(k_ce, du_max)

    def configure(self, k_ce: float, du_max: Sequence[float]) -> None:
        """Change gain and limits (validated; call between cycles, not per cycle)."""
        if not (math.isfinite(k_ce) and k_ce >= 0.0):
            raise FeedbackError(f"k_ce: expected a finite value >= 0, got {k_ce!r}")
        if len(du_max) != N_AXES or not all(math.isfinite(v) and v > 0.0 for v in du_max):
            raise FeedbackError(f"du_max: expected 5 finite values > 0, got {list(du_max)!r}")
        self.k_ce = float(k_ce)
        for q in range(N_AXES):
            self._du_max[q] = float(du_max[q])

    @property
    def du_max(self) -> list[float]:
        """The per-axis correction limit Δu_max (the list itself, updated by configure)."""
        return self._du_max

    def correction(
        self, q_act: Sequence[float], foot_pose: Sequence[float], out: MutableSequence[float]
    ) -> None:
        """Write the clipped correction ``Δu_r (5,)`` for actual axes ``q_act`` into ``out``.

        ``foot_pose`` is ``(px, py, pz, oi, oj, ok)`` of the foot point with unit orientation.
        """
        foot_q = self._foot_q
        self._kin.inverse_into(foot_pose, q_act[4], foot_q)
        k = self.k_ce
        du_max = self._du_max
        limited = False
        for q in range(N_AXES):
            v = k * (foot_q[q] - q_act[q])
            lim = du_max[q]
            if v > lim:
                v = lim
                limited = True
            elif v < -lim:
                v = -lim
                limited = True
            out[q] = v
        self.limited = limited


LIMITER_POLE_RAD_S = 150.0
"""Triple pole of the limiter's tracker in its linear range, rad/s (mean delay 3/p = 20 ms)."""


def _sat(x: float, level: float) -> float:
    return level if x > level else (-level if x < -level else x)


class CommandLimiter:
    """The applied stream ``u = u_r + δ`` kept within the command limits, per cycle.

    Eq. 26's clipped correction ``c`` is the *target* of the applied correction ``δ``, not
    ``δ`` itself: a jump of ``c`` by Δu_max in one cycle would be a jerk of Δu_max / T³
    (2500 m/s³ for 20 µm at 2 ms). Per axis ``δ`` is a discrete triple integrator on the
    backward differences the limits are judged by (``δa += T j``, ``δv += T δa``,
    ``δ += T δv``), steered to ``c`` by nested saturations, which are its braking criterion:
    the velocity it may have is ``k1 |c - δ|`` (so it approaches the target without overshoot)
    and each level is reachable from the one inside it::

        j = sat(k3 (sat(k2 (sat(k1 (c - δ), V1) - δv), A1) - δa), J1)

    with ``k3 = 3p``, ``k2 = p``, ``k1 = p/3`` (a triple pole at ``-p``), ``J1`` the jerk limit,
    ``A1 = J1 / k3``, ``V1 = A1 / k2``. Then ``j`` is reduced to what keeps the applied
    stream's jerk, acceleration and velocity (``u_r``'s backward differences plus ``δ``'s)
    within the limits, in that order of priority, each with
    :data:`~shared.command_limits.USAGE_SLACK`; where ``u_r`` alone exceeds a limit, the bound is
    ``u_r``'s own value there (the correction never makes it worse, and does not try to repair
    the plan). Finally ``|δ| <= Δu_max``. The state is the ``δ`` actually applied, so nothing
    winds up; with ``c = 0``, ``δ`` stays exactly 0 and ``u = u_r`` bit for bit.
    :attr:`exceeded` tells whether this cycle's applied command exceeded a limit.

    Parameters
    ----------
    limits : CommandLimits
        Per-axis velocity, acceleration and jerk limits (m or rad per s, s², s³).
    dt_s : float
        Cycle time, s.
    pole_rad_s : float
        ``p`` above, > 0.
    """

    __slots__ = (
        "_a",
        "_a1",
        "_a2",
        "_a3",
        "_check_a",
        "_check_j",
        "_check_v",
        "_d1",
        "_d2",
        "_dd",
        "_dt",
        "_j",
        "_k1",
        "_k2",
        "_k3",
        "_lev_a",
        "_lev_j",
        "_lev_v",
        "_r1",
        "_r2",
        "_r3",
        "_v",
        "exceeded",
    )

    def __init__(
        self, limits: CommandLimits, dt_s: float, pole_rad_s: float = LIMITER_POLE_RAD_S
    ) -> None:
        if not (math.isfinite(dt_s) and dt_s > 0.0):
            raise FeedbackError(f"dt_s: expected a finite value > 0, got {dt_s!r}")
        if not (math.isfinite(pole_rad_s) and pole_rad_s > 0.0):
            raise FeedbackError(f"pole_rad_s: expected a finite value > 0, got {pole_rad_s!r}")
        t = dt_s
        # Half the slack the usage check allows: a stream held at this bound stays inside the
        # check's threshold after the rounding of the differences (seen: 1 + 1.0000001e-6).
        slack = 1.0 + 0.5 * USAGE_SLACK
        self._dt = t
        # Limits as bounds on the backward differences (per-cycle units, no division).
        self._v = [v * t * slack for v in limits.velocity]
        self._a = [a * t * t * slack for a in limits.acceleration]
        self._j = [j * t * t * t * slack for j in limits.jerk]
        # The check of what was applied uses the usage check's own threshold.
        check = 1.0 + USAGE_SLACK
        self._check_v = [v * t * check for v in limits.velocity]
        self._check_a = [a * t * t * check for a in limits.acceleration]
        self._check_j = [j * t * t * t * check for j in limits.jerk]
        p = pole_rad_s
        # Gains per cycle: the chain works on differences (d1 = T δv, d2 = T² δa, d3 = T³ j).
        self._k1 = p / 3.0 * t
        self._k2 = p * t
        self._k3 = 3.0 * p * t
        self._lev_j = [j * t * t * t for j in limits.jerk]
        self._lev_a = [lj / self._k3 for lj in self._lev_j]
        self._lev_v = [la / self._k2 for la in self._lev_a]
        self._a1 = [0.0] * N_AXES
        self._a2 = [0.0] * N_AXES
        self._a3 = [0.0] * N_AXES
        self._r1 = [0.0] * N_AXES
        self._r2 = [0.0] * N_AXES
        self._r3 = [0.0] * N_AXES
        self._dd = [0.0] * N_AXES
        self._d1 = [0.0] * N_AXES
        self._d2 = [0.0] * N_AXES
        self.exceeded = False

    def start(self, u0: Sequence[float]) -> None:
        """A run begins at rest at ``u0`` (5): history ``u0``, no correction."""
        for q in range(N_AXES):
            v = u0[q]
            self._a1[q] = v
            self._a2[q] = v
            self._a3[q] = v
            self._r1[q] = v
            self._r2[q] = v
            self._r3[q] = v
            self._dd[q] = 0.0
            self._d1[q] = 0.0
            self._d2[q] = 0.0
        self.exceeded = False

    def _record(self, q: int, u: float) -> bool:
        """Shift the applied ``u`` into the history of axis ``q``; True if ``u`` exceeds a
        limit."""
        a1 = self._a1[q]
        a2 = self._a2[q]
        a3 = self._a3[q]
        d1 = u - a1
        d2 = d1 - (a1 - a2)
        d3 = d2 - (a1 - 2.0 * a2 + a3)
        self._a3[q] = a2
        self._a2[q] = a1
        self._a1[q] = u
        return (
            abs(d1) > self._check_v[q] or abs(d2) > self._check_a[q] or abs(d3) > self._check_j[q]
        )

    def pass_through(self, u_r: Sequence[float], out: MutableSequence[float]) -> None:
        """No correction (feedback off): ``out = u_r`` exactly; the history is kept."""
        exceeded = False
        for q in range(N_AXES):
            u = u_r[q]
            out[q] = u
            if self._record(q, u):
                exceeded = True
            # u_r's history becomes the applied one, so a later correction starts from rest.
            self._r1[q] = u
            self._r2[q] = self._a2[q]
            self._r3[q] = self._a3[q]
            self._dd[q] = 0.0
            self._d1[q] = 0.0
            self._d2[q] = 0.0
        self.exceeded = exceeded

    def apply(
        self,
        u_r: Sequence[float],
        target: Sequence[float],
        du_max: Sequence[float],
        out: MutableSequence[float],
    ) -> None:
        """Applied command ``out = u_r + δ`` (5) for the correction ``target`` (Eq. 26)."""
        k1 = self._k1
        k2 = self._k2
        k3 = self._k3
        exceeded = False
        for q in range(N_AXES):
            r0 = u_r[q]
            r1 = self._r1[q]
            r2 = self._r2[q]
            dd = self._dd[q]
            d1 = self._d1[q]
            d2 = self._d2[q]
            # The tracker's wish, in per-cycle differences.
            v_ref = _sat(k1 * (target[q] - dd), self._lev_v[q])
            a_ref = _sat(k2 * (v_ref - d1), self._lev_a[q])
            x = _sat(k3 * (a_ref - d2), self._lev_j[q])
            # u_r's own differences this cycle; the bounds it leaves for δ (never below u_r's
            # own usage, so the correction can always stay at rest).
            rv = r0 - r1
            ra = rv - (r1 - r2)
            rj = ra - (r1 - 2.0 * r2 + self._r3[q])
            lim = self._j[q]
            if -rj > lim:
                lim = -rj
            elif rj > lim:
                lim = rj
            lo = -lim - rj
            hi = lim - rj
            lim = self._a[q]
            if -ra > lim:
                lim = -ra
            elif ra > lim:
                lim = ra
            b = -lim - ra - d2
            if b > lo:
                lo = b if b <= hi else hi
            b = lim - ra - d2
            if b < hi:
                hi = b if b >= lo else lo
            lim = self._v[q]
            if -rv > lim:
                lim = -rv
            elif rv > lim:
                lim = rv
            b = -lim - rv - d1 - d2
            if b > lo:
                lo = b if b <= hi else hi
            b = lim - rv - d1 - d2
            if b < hi:
                hi = b if b >= lo else lo
            if x > hi:
                x = hi
            elif x < lo:
                x = lo
            d2_n = d2 + x
            d1_n = d1 + d2_n
            dd_n = dd + d1_n
            band = du_max[q]
            if dd_n > band or dd_n < -band:
                dd_n = band if dd_n > 0.0 else -band
                d1_n = dd_n - dd
                d2_n = d1_n - d1
            u = r0 + dd_n
            out[q] = u
            if self._record(q, u):
                exceeded = True
            self._r3[q] = self._r2[q]
            self._r2[q] = r1
            self._r1[q] = r0
            self._dd[q] = dd_n
            self._d1[q] = d1_n
            self._d2[q] = d2_n
        self.exceeded = exceeded

"""One cycle of the real-time controller's work, shared by the rt_controller and offline runs.

Order within cycle k (the rt_controller's loop and the twin's offline cases both call this,
so both compute bit-identical results for the same inputs):

1. push the reference pose of cycle k into the contour estimator;
2. read the encoders, forward kinematics -> actual tool pose;
3. foot-point search (incremental) -> TTP / TORI contour error, foot pose;
4. online feedback (Eq. 26) if enabled: the clipped correction from the foot pose and the
   actual axes is the target of the command limiter (:class:`shared.feedback.CommandLimiter`),
   which keeps ``u = u_r(k) + δ`` within the command limits; without feedback ``u = u_r(k)``;
5. count the cycle if ``u`` exceeds a command limit; apply ``u`` (and the torque offset) to
   the plant for one cycle.

Plain floats in preallocated lists: nothing is allocated per cycle.
"""

from __future__ import annotations

from collections.abc import Sequence

from shared.axes import N_AXES
from shared.command_limits import CommandLimits
from shared.contour import IncrementalContourEstimator
from shared.feedback import CommandLimiter, ContourFeedback
from shared.kinematics import AcHeadKinematics
from shared.plant import Plant


class OnlineCycle:
    """The controller side of one cycle: contour estimation, feedback, limiter, plant step.

    After :meth:`run`, the public lists hold the cycle's results: ``position`` (encoder, start of
    cycle), ``velocity``, ``current``, ``applied`` (command sent to the drives), ``correction``
    (``applied - u_r``, the correction actually applied), ``demand`` (Eq. 26's clipped
    correction, the limiter's target), and ``estimate`` (the estimator's result: ttp_error_m,
    tori_error_rad, iterations, ...). ``over_limit`` tells whether this cycle's applied command
    exceeded a command limit, ``limit_cycles`` counts such cycles since :meth:`reset`.

    Parameters
    ----------
    kinematics : AcHeadKinematics
    plant : Plant
    feedback : ContourFeedback
    estimator_capacity : int
        Reference points the contour estimator keeps.
    command_limits : CommandLimits or None
        The limits of the applied stream (``Machine.command_limits``); None: no limiter
        (``u = u_r + correction``) and nothing counted.
    """

    __slots__ = (
        "_est",
        "_foot",
        "_fresh",
        "_kin",
        "_limiter",
        "_plant",
        "_pose",
        "applied",
        "correction",
        "current",
        "demand",
        "feedback",
        "limit_cycles",
        "over_limit",
        "position",
        "velocity",
    )

    def __init__(
        self,
        kinematics: AcHeadKinematics,
        plant: Plant,
        feedback: ContourFeedback,
        estimator_capacity: int = 4096,
        command_limits: CommandLimits | None = None,
    ) -> None:
        self._kin = kinematics
        self._plant = plant
        self._est = IncrementalContourEstimator(estimator_capacity)
        self._limiter = (
            None if command_limits is None else CommandLimiter(command_limits, plant.dt_s)
        )
        self._fresh = True
        self.feedback = feedback
        self._pose = [0.0] * 6
        self._foot = [0.0] * 6
        self.position = [0.0] * N_AXES
        self.velocity = [0.0] * N_AXES
        self.current = [0.0] * N_AXES
        self.applied = [0.0] * N_AXES
        self.correction = [0.0] * N_AXES
        self.demand = [0.0] * N_AXES
        self.over_limit = False
        self.limit_cycles = 0

    @property
    def estimate(self) -> list[float]:
        """ttp_error_m, tori_error_rad, iterations, segment, h, foot x, y, z (see estimator)."""
        return self._est.result

    @property
    def plant(self) -> Plant:
        return self._plant

    @property
    def limiter(self) -> CommandLimiter | None:
        return self._limiter

    def reset(self) -> None:
        """Forget the reference path and the command history (a new run starts at rest at
        the first :meth:`run`'s ``u_r``); the limit counter restarts at 0."""
        self._est.reset()
        self._fresh = True
        self.over_limit = False
        self.limit_cycles = 0

    def push_reference(self, ref_pose: Sequence[float]) -> None:
        """Add a reference pose without running a cycle (e.g. while holding)."""
        self._est.push(ref_pose)

    def run(
        self,
        u_r: Sequence[float],
        ref_pose: Sequence[float],
        feedback_on: bool,
        torque_offset: Sequence[float] | None = None,
    ) -> None:
        """One cycle with pre-compensated command ``u_r`` (5) and reference pose (6).

        ``torque_offset`` (5, N m or N, None: zeros) goes to the drives with the command.
        """
        est = self._est
        est.push(ref_pose)
        position = self.position
        self._plant.sense(position)
        self._kin.forward_into(position, self._pose)
        est.estimate(self._pose, self._foot)
        limiter = self._limiter
        if self._fresh:
            self._fresh = False
            if limiter is not None:
                limiter.start(u_r)
        correction = self.correction
        demand = self.demand
        applied = self.applied
        if feedback_on:
            fb = self.feedback
            fb.correction(position, self._foot, demand)
            if limiter is not None:
                limiter.apply(u_r, demand, fb.du_max, applied)
                for q in range(N_AXES):
                    correction[q] = applied[q] - u_r[q]
            else:
                for q in range(N_AXES):
                    correction[q] = demand[q]
                    applied[q] = u_r[q] + demand[q]
        else:
            self.feedback.limited = False
            for q in range(N_AXES):
                correction[q] = 0.0
                demand[q] = 0.0
            if limiter is not None:
                limiter.pass_through(u_r, applied)
            else:
                for q in range(N_AXES):
                    applied[q] = u_r[q] + 0.0
        if limiter is not None and limiter.exceeded:
            self.over_limit = True
            self.limit_cycles += 1
        else:
            self.over_limit = False
        self._plant.step(applied, position, self.velocity, self.current, torque_offset)

"""The machine as the code sees it: kinematics, servo axes, limits, encoders, cycle time (SI).

Built from a machine file by :mod:`shared.machine_file`; a plant (the "true" machine the
rt_controller simulates) is the same machine with other servo parameters plus friction,
quantisation and disturbance settings, see :class:`PlantSpec`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from shared.axes import N_AXES, Axis
from shared.command_limits import CommandLimits
from shared.kinematics import AcHeadKinematics
from shared.plant import DriveLimits, Plant, PlantAxis
from shared.servo import DiscreteServo, ServoParams, StabilityReport, discretize, stability_report


@dataclass(frozen=True, slots=True)
class AxisLimits:
    """Dynamic limits of one axis in axis units (m or rad): velocity, acceleration, jerk."""

    velocity_max: float
    acceleration_max: float
    jerk_max: float


@dataclass(frozen=True, slots=True)
class Machine:
    """A five-axis AC-head machine.

    Attributes
    ----------
    name : str
    cycle_time_s : float
        Interpolation and control cycle, s (2 ms).
    kinematics : AcHeadKinematics
        Geometry and travel limits.
    servo : tuple of 5 ServoParams
        Per-axis servo model, order X, Y, Z, A, C.
    limits : tuple of 5 AxisLimits
    encoder_resolution : tuple of 5 floats
        Position quantum per axis, m or rad.
    description : str
    command_limit_override : CommandLimits or None
        Separate command limits declared by the machine file; None: the axis limits.
    command_limit_rationale : str
        Why the file declares them (``"X: ...; A: ..."``), "" without an override.
    drives : tuple of 5 DriveLimits, or ()
        Peak current, motor speed and following-error window per axis; () or a
        :class:`DriveLimits` with infinities: no limit.
    """

    name: str
    cycle_time_s: float
    kinematics: AcHeadKinematics
    servo: tuple[ServoParams, ...]
    limits: tuple[AxisLimits, ...]
    encoder_resolution: tuple[float, ...]
    description: str = ""
    command_limit_override: CommandLimits | None = None
    command_limit_rationale: str = ""
    drives: tuple[DriveLimits, ...] = ()

    def drive(self, axis: int) -> DriveLimits:
        """The drive limits of ``axis`` (no limits if the machine file declares none)."""
        return self.drives[axis] if self.drives else DriveLimits()

    @property
    def command_limits(self) -> CommandLimits:
        """What every command stream (planned and applied) must stay within, per axis."""
        if self.command_limit_override is not None:
            return self.command_limit_override
        return CommandLimits(
            velocity=tuple(lim.velocity_max for lim in self.limits),
            acceleration=tuple(lim.acceleration_max for lim in self.limits),
            jerk=tuple(lim.jerk_max for lim in self.limits),
        )

    def discrete_servos(self) -> tuple[DiscreteServo, ...]:
        """ZOH model of each axis at the cycle time."""
        return tuple(discretize(p, self.cycle_time_s) for p in self.servo)

    def stability(self) -> dict[Axis, StabilityReport]:
        """Stability report per axis."""
        return {axis: stability_report(self.servo[axis], self.cycle_time_s) for axis in Axis}

    def limit_array(self, name: str) -> NDArray[np.float64]:
        """One limit of all axes ``(5,)``: velocity_max, acceleration_max or jerk_max."""
        return np.array([getattr(lim, name) for lim in self.limits])

    def model_plant(
        self, *, friction: bool = True, quantise: bool = False, drives: bool = False
    ) -> Plant:
        """A :class:`Plant` equal to this machine's own model (the twin's simulation).

        ``drives``: with the machine's drive limits (current, speed, following-error window);
        by default the linear model MPCC sees.
        """
        axes = [
            PlantAxis(
                servo=self.servo[q],
                encoder_resolution=self.encoder_resolution[q] if quantise else 0.0,
                friction=friction,
                drive=self.drive(q) if drives else DriveLimits(),
            )
            for q in range(N_AXES)
        ]
        return Plant(axes, self.cycle_time_s)


@dataclass(frozen=True, slots=True)
class PlantSpec:
    """The "true" machine of a plant file: servo parameters, encoders, friction, disturbance."""

    name: str
    axes: tuple[PlantAxis, ...]
    seed: int
    description: str = ""

    def build(self, cycle_time_s: float) -> Plant:
        """A fresh simulator of this plant."""
        return Plant(self.axes, cycle_time_s, seed=self.seed)

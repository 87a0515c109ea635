"""Machine and plant files (TOML): the schema, validated with pydantic, and the loaders.

This is the one module of :mod:`shared` that reads files. Files use the units their keys name
(``travel_mm``, ``velocity_deg_per_s``, ...); servo parameters are SI as in the paper's Table 1.
Loading converts everything to the SI domain objects of :mod:`shared.machine`. Any problem is a
:class:`~shared.errors.ConfigError` naming the file, the key path and what is wrong.
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path
from typing import Annotated, Any

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    Strict,
    StrictBool,
    ValidationError,
    model_validator,
)

from shared.axes import LINEAR_AXES, Axis
from shared.command_limits import CommandLimits
from shared.errors import ConfigError, ContourTwinError
from shared.kinematics import AcHeadKinematics
from shared.machine import AxisLimits, Machine, PlantSpec
from shared.plant import Disturbance, DriveLimits, PlantAxis
from shared.servo import ServoParams, stability_report
from shared.units import M_PER_MM, M_PER_UM, RAD_PER_DEG

# Strict: a TOML string "30" is not a number and "yes" is not a boolean (ints are fine for floats).
PositiveFloat = Annotated[float, Strict(), Field(gt=0, allow_inf_nan=False)]
NonNegativeFloat = Annotated[float, Strict(), Field(ge=0, allow_inf_nan=False)]
FiniteFloat = Annotated[float, Strict(), Field(allow_inf_nan=False)]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class ServoSection(_Strict):
    """Table 1 parameters, SI (units as in the module docstring of :mod:`shared.servo`)."""

    kp: PositiveFloat
    kv: PositiveFloat
    kiv: PositiveFloat
    kt: PositiveFloat
    rg: PositiveFloat
    jm: PositiveFloat
    cm: NonNegativeFloat
    fc: NonNegativeFloat


class _TravelMixin(_Strict):
    @model_validator(mode="after")
    def _ordered(self) -> Any:
        travel = self.travel()
        if not travel[0] < travel[1]:
            raise ValueError(f"travel minimum {travel[0]} must be below maximum {travel[1]}")
        return self

    def travel(self) -> tuple[float, float]:
        raise NotImplementedError


def _one_speed(section: Any) -> None:
    given = [
        name
        for name in ("motor_speed_max_m_per_s", "motor_speed_max_rpm")
        if getattr(section, name, None) is not None
    ]
    if len(given) > 1:
        raise ValueError("give motor_speed_max_m_per_s or motor_speed_max_rpm, not both")


class LinearDriveSection(_Strict):
    """The drive of a linear axis: peak current, motor speed (m/s for a linear motor, rpm for a
    rotary motor on a screw), following-error window (mm)."""

    current_max_a: PositiveFloat
    motor_speed_max_m_per_s: PositiveFloat | None = None
    motor_speed_max_rpm: PositiveFloat | None = None
    following_error_window_mm: PositiveFloat

    @model_validator(mode="after")
    def _speed(self) -> Any:
        _one_speed(self)
        if self.motor_speed_max_m_per_s is None and self.motor_speed_max_rpm is None:
            raise ValueError("give motor_speed_max_m_per_s (linear motor) or motor_speed_max_rpm")
        return self


class RotaryDriveSection(_Strict):
    """The drive of a rotary axis (torque motor): peak current, speed (rpm), window (deg)."""

    current_max_a: PositiveFloat
    motor_speed_max_rpm: PositiveFloat
    following_error_window_deg: PositiveFloat


class LinearCommandLimitsSection(_Strict):
    """Separate command limits of a linear axis (mm), with the reason they differ."""

    velocity_mm_per_s: PositiveFloat
    acceleration_mm_per_s2: PositiveFloat
    jerk_mm_per_s3: PositiveFloat
    rationale: Annotated[str, Strict(), Field(min_length=1)]


class RotaryCommandLimitsSection(_Strict):
    """Separate command limits of a rotary axis (deg), with the reason they differ."""

    velocity_deg_per_s: PositiveFloat
    acceleration_deg_per_s2: PositiveFloat
    jerk_deg_per_s3: PositiveFloat
    rationale: Annotated[str, Strict(), Field(min_length=1)]


class LinearAxisSection(_TravelMixin):
    """A linear axis: lengths in mm."""

    servo: ServoSection
    travel_mm: tuple[FiniteFloat, FiniteFloat]
    velocity_mm_per_s: PositiveFloat
    acceleration_mm_per_s2: PositiveFloat
    jerk_mm_per_s3: PositiveFloat
    encoder_resolution_um: NonNegativeFloat
    drive: LinearDriveSection | None = None
    command_limits: LinearCommandLimitsSection | None = None

    @model_validator(mode="after")
    def _linear_motor(self) -> Any:
        if (
            self.drive is not None
            and self.drive.motor_speed_max_m_per_s is not None
            and self.servo.rg != 1.0
        ):
            raise ValueError(
                "drive.motor_speed_max_m_per_s is for a linear motor (servo.rg = 1); "
                "a rotary motor on a screw takes drive.motor_speed_max_rpm"
            )
        return self

    def travel(self) -> tuple[float, float]:
        return self.travel_mm


class RotaryAxisSection(_TravelMixin):
    """A rotary axis: angles in degrees, encoder in counts per revolution."""

    servo: ServoSection
    travel_deg: tuple[FiniteFloat, FiniteFloat]
    velocity_deg_per_s: PositiveFloat
    acceleration_deg_per_s2: PositiveFloat
    jerk_deg_per_s3: PositiveFloat
    encoder_counts_per_rev: Annotated[int, Strict(), Field(ge=0)]
    drive: RotaryDriveSection | None = None
    command_limits: RotaryCommandLimitsSection | None = None

    def travel(self) -> tuple[float, float]:
        return self.travel_deg


class AxesSection(_Strict):
    X: LinearAxisSection
    Y: LinearAxisSection
    Z: LinearAxisSection
    A: RotaryAxisSection
    C: RotaryAxisSection


class KinematicsSection(_Strict):
    """AC head: tool length and zero offsets (mm, deg)."""

    type: Annotated[str, Field(pattern="^ac_head$")] = "ac_head"
    tool_length_mm: PositiveFloat
    x0_mm: FiniteFloat = 0.0
    y0_mm: FiniteFloat = 0.0
    z0_mm: FiniteFloat = 0.0
    a0_deg: FiniteFloat = 0.0
    c0_deg: FiniteFloat = 0.0


class MachineFile(_Strict):
    """Top level of a machine file."""

    name: Annotated[str, Field(min_length=1, max_length=100)]
    description: str = ""
    cycle_time_s: Annotated[float, Strict(), Field(gt=0, le=0.1, allow_inf_nan=False)]
    kinematics: KinematicsSection
    axes: AxesSection


ServoFactor = Annotated[float, Strict(), Field(gt=0, le=10, allow_inf_nan=False)]


class PlantServoSection(_Strict):
    """Per-axis true servo parameters: a factor on the machine file's value or a value (SI)."""

    kp_factor: ServoFactor = 1.0
    kv_factor: ServoFactor = 1.0
    kiv_factor: ServoFactor = 1.0
    kt_factor: ServoFactor = 1.0
    rg_factor: ServoFactor = 1.0
    jm_factor: ServoFactor = 1.0
    cm_factor: ServoFactor = 1.0
    fc_factor: Annotated[float, Strict(), Field(ge=0, le=10, allow_inf_nan=False)] = 1.0
    kp: PositiveFloat | None = None
    kv: PositiveFloat | None = None
    kiv: PositiveFloat | None = None
    kt: PositiveFloat | None = None
    rg: PositiveFloat | None = None
    jm: PositiveFloat | None = None
    cm: NonNegativeFloat | None = None
    fc: NonNegativeFloat | None = None

    @model_validator(mode="after")
    def _not_both(self) -> Any:
        for name in ("kp", "kv", "kiv", "kt", "rg", "jm", "cm", "fc"):
            if getattr(self, name) is not None and getattr(self, name + "_factor") != 1.0:
                raise ValueError(f"give either {name} or {name}_factor, not both")
        return self


class DisturbanceSection(_Strict):
    """Load torque in N m (N for linear direct drives)."""

    constant: FiniteFloat = 0.0
    sine_amplitude: FiniteFloat = 0.0
    sine_hz: NonNegativeFloat = 0.0
    noise_std: NonNegativeFloat = 0.0


class SensorSection(_Strict):
    """Measurement noise (standard deviations) on what the drive reports; motion is unaffected."""

    current_noise_std: NonNegativeFloat = 0.0  # A
    velocity_noise_std: NonNegativeFloat = 0.0  # m/s or rad/s (axis velocity)


DriveFactor = Annotated[float, Strict(), Field(gt=0, le=100, allow_inf_nan=False)]


class PlantLinearDriveSection(_Strict):
    """The true drive of a linear axis: a factor on the machine file's value or a value."""

    current_max_a_factor: DriveFactor = 1.0
    current_max_a: PositiveFloat | None = None
    motor_speed_max_factor: DriveFactor = 1.0
    motor_speed_max_m_per_s: PositiveFloat | None = None
    motor_speed_max_rpm: PositiveFloat | None = None
    following_error_window_factor: DriveFactor = 1.0
    following_error_window_mm: PositiveFloat | None = None

    @model_validator(mode="after")
    def _not_both(self) -> Any:
        _one_speed(self)
        _drive_not_both(self, "following_error_window_mm")
        return self


class PlantRotaryDriveSection(_Strict):
    """The true drive of a rotary axis: a factor on the machine file's value or a value."""

    current_max_a_factor: DriveFactor = 1.0
    current_max_a: PositiveFloat | None = None
    motor_speed_max_factor: DriveFactor = 1.0
    motor_speed_max_rpm: PositiveFloat | None = None
    following_error_window_factor: DriveFactor = 1.0
    following_error_window_deg: PositiveFloat | None = None

    @model_validator(mode="after")
    def _not_both(self) -> Any:
        _drive_not_both(self, "following_error_window_deg")
        return self


def _drive_not_both(section: Any, window_key: str) -> None:
    pairs = (
        ("current_max_a", ("current_max_a",)),
        ("motor_speed_max", ("motor_speed_max_m_per_s", "motor_speed_max_rpm")),
        ("following_error_window", (window_key,)),
    )
    for stem, keys in pairs:
        for key in keys:
            if getattr(section, key, None) is not None and getattr(section, stem + "_factor") != 1:
                raise ValueError(f"give either {key} or {stem}_factor, not both")


class PlantAxisSection(_Strict):
    servo: PlantServoSection = PlantServoSection()
    disturbance: DisturbanceSection = DisturbanceSection()
    sensor: SensorSection = SensorSection()


class PlantLinearAxisSection(PlantAxisSection):
    drive: PlantLinearDriveSection = PlantLinearDriveSection()


class PlantRotaryAxisSection(PlantAxisSection):
    drive: PlantRotaryDriveSection = PlantRotaryDriveSection()


class PlantAxesSection(_Strict):
    X: PlantLinearAxisSection = PlantLinearAxisSection()
    Y: PlantLinearAxisSection = PlantLinearAxisSection()
    Z: PlantLinearAxisSection = PlantLinearAxisSection()
    A: PlantRotaryAxisSection = PlantRotaryAxisSection()
    C: PlantRotaryAxisSection = PlantRotaryAxisSection()


class PlantFile(_Strict):
    """Top level of a plant file."""

    name: Annotated[str, Field(min_length=1, max_length=100)]
    description: str = ""
    friction: StrictBool = True
    encoder_quantisation: StrictBool = True
    seed: Annotated[int, Strict(), Field(ge=0)] = 0
    axes: PlantAxesSection = PlantAxesSection()


def _read_toml(path: Path) -> dict[str, Any]:
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read: {exc.strerror or exc}") from exc
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path}: not UTF-8 text ({exc.reason} at byte {exc.start})") from exc
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: TOML syntax error: {exc}") from exc


def _format_validation(path: Path, exc: ValidationError) -> ConfigError:
    lines = []
    for err in exc.errors():
        loc = ".".join(str(part) for part in err["loc"]) or "(top level)"
        msg = err["msg"]
        if err["type"] == "extra_forbidden":
            msg = "unknown key (check spelling and units in the key name)"
        lines.append(f"{path}: {loc}: {msg}")
    return ConfigError("\n".join(lines))


def _validate(path: Path, model: type[_Strict], data: dict[str, Any]) -> Any:
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        raise _format_validation(path, exc) from None


def _servo(section: ServoSection) -> ServoParams:
    return ServoParams(**section.model_dump())


RAD_S_PER_RPM = 2.0 * math.pi / 60.0


def _drive(sec: LinearAxisSection | RotaryAxisSection) -> DriveLimits:
    drive = sec.drive
    if drive is None:
        return DriveLimits()
    if isinstance(drive, LinearDriveSection):
        window = drive.following_error_window_mm * M_PER_MM
        speed = (
            drive.motor_speed_max_m_per_s
            if drive.motor_speed_max_m_per_s is not None
            else (drive.motor_speed_max_rpm or math.inf) * RAD_S_PER_RPM
        )
    else:
        window = drive.following_error_window_deg * RAD_PER_DEG
        speed = drive.motor_speed_max_rpm * RAD_S_PER_RPM
    return DriveLimits(
        current_max_a=drive.current_max_a, motor_speed_max=speed, following_error_window=window
    )


def _command_limits(
    file: MachineFile, limits: list[AxisLimits]
) -> tuple[CommandLimits | None, str]:
    sections = [getattr(file.axes, axis.name).command_limits for axis in Axis]
    if all(s is None for s in sections):
        return None, ""
    vel: list[float] = []
    acc: list[float] = []
    jerk: list[float] = []
    reasons: list[str] = []
    for axis, sec, lim in zip(Axis, sections, limits, strict=True):
        if sec is None:
            vel.append(lim.velocity_max)
            acc.append(lim.acceleration_max)
            jerk.append(lim.jerk_max)
        elif isinstance(sec, LinearCommandLimitsSection):
            vel.append(sec.velocity_mm_per_s * M_PER_MM)
            acc.append(sec.acceleration_mm_per_s2 * M_PER_MM)
            jerk.append(sec.jerk_mm_per_s3 * M_PER_MM)
            reasons.append(f"{axis.name}: {sec.rationale}")
        else:
            vel.append(sec.velocity_deg_per_s * RAD_PER_DEG)
            acc.append(sec.acceleration_deg_per_s2 * RAD_PER_DEG)
            jerk.append(sec.jerk_deg_per_s3 * RAD_PER_DEG)
            reasons.append(f"{axis.name}: {sec.rationale}")
    return CommandLimits(tuple(vel), tuple(acc), tuple(jerk)), "; ".join(reasons)


def machine_from_file(file: MachineFile, source: str = "") -> Machine:
    """Convert a validated :class:`MachineFile` to SI domain objects."""
    axes = file.axes
    travel_min: list[float] = []
    travel_max: list[float] = []
    limits: list[AxisLimits] = []
    encoders: list[float] = []
    servos: list[ServoParams] = []
    drives: list[DriveLimits] = []
    for axis in Axis:
        sec = getattr(axes, axis.name)
        servos.append(_servo(sec.servo))
        drives.append(_drive(sec))
        if axis in LINEAR_AXES:
            travel_min.append(sec.travel_mm[0] * M_PER_MM)
            travel_max.append(sec.travel_mm[1] * M_PER_MM)
            limits.append(
                AxisLimits(
                    velocity_max=sec.velocity_mm_per_s * M_PER_MM,
                    acceleration_max=sec.acceleration_mm_per_s2 * M_PER_MM,
                    jerk_max=sec.jerk_mm_per_s3 * M_PER_MM,
                )
            )
            encoders.append(sec.encoder_resolution_um * M_PER_UM)
        else:
            travel_min.append(sec.travel_deg[0] * RAD_PER_DEG)
            travel_max.append(sec.travel_deg[1] * RAD_PER_DEG)
            limits.append(
                AxisLimits(
                    velocity_max=sec.velocity_deg_per_s * RAD_PER_DEG,
                    acceleration_max=sec.acceleration_deg_per_s2 * RAD_PER_DEG,
                    jerk_max=sec.jerk_deg_per_s3 * RAD_PER_DEG,
                )
            )
            counts = sec.encoder_counts_per_rev
            encoders.append(2.0 * math.pi / counts if counts else 0.0)
    kin = file.kinematics
    kinematics = AcHeadKinematics(
        tool_length_m=kin.tool_length_mm * M_PER_MM,
        x0_m=kin.x0_mm * M_PER_MM,
        y0_m=kin.y0_mm * M_PER_MM,
        z0_m=kin.z0_mm * M_PER_MM,
        a0_rad=kin.a0_deg * RAD_PER_DEG,
        c0_rad=kin.c0_deg * RAD_PER_DEG,
        travel_min=tuple(travel_min),
        travel_max=tuple(travel_max),
    )
    override, rationale = _command_limits(file, limits)
    return Machine(
        name=file.name,
        cycle_time_s=file.cycle_time_s,
        kinematics=kinematics,
        servo=tuple(servos),
        limits=tuple(limits),
        encoder_resolution=tuple(encoders),
        description=file.description or source,
        command_limit_override=override,
        command_limit_rationale=rationale,
        drives=tuple(drives),
    )


def load_machine(path: str | Path) -> Machine:
    """Read and validate a machine file; raises :class:`ConfigError` naming file and key."""
    p = Path(path)
    file = _validate(p, MachineFile, _read_toml(p))
    try:
        return machine_from_file(file, str(p))
    except ContourTwinError as exc:
        raise ConfigError(f"{p}: {exc}") from exc


def plant_from_file(file: PlantFile, machine: Machine) -> PlantSpec:
    """Apply a validated :class:`PlantFile` to ``machine``'s parameters."""
    axes: list[PlantAxis] = []
    for axis in Axis:
        sec: PlantLinearAxisSection | PlantRotaryAxisSection = getattr(file.axes, axis.name)
        base = machine.servo[axis]
        values: dict[str, float] = {}
        for name in ("kp", "kv", "kiv", "kt", "rg", "jm", "cm", "fc"):
            explicit = getattr(sec.servo, name)
            factor = getattr(sec.servo, name + "_factor")
            values[name] = explicit if explicit is not None else getattr(base, name) * factor
        dist = sec.disturbance
        base_drive = machine.drive(axis)
        drv = sec.drive
        current = (
            drv.current_max_a
            if drv.current_max_a is not None
            else base_drive.current_max_a * drv.current_max_a_factor
        )
        speed_m_per_s = getattr(drv, "motor_speed_max_m_per_s", None)
        if speed_m_per_s is not None and values["rg"] != 1.0:
            raise ContourTwinError(
                f"axes.{axis.name}.drive.motor_speed_max_m_per_s is for a linear motor "
                "(rg = 1); give motor_speed_max_rpm"
            )
        if speed_m_per_s is not None:
            speed = speed_m_per_s
        elif drv.motor_speed_max_rpm is not None:
            speed = drv.motor_speed_max_rpm * RAD_S_PER_RPM
        else:
            speed = base_drive.motor_speed_max * drv.motor_speed_max_factor
        window_mm = getattr(drv, "following_error_window_mm", None)
        window_deg = getattr(drv, "following_error_window_deg", None)
        if window_mm is not None:
            window = window_mm * M_PER_MM
        elif window_deg is not None:
            window = window_deg * RAD_PER_DEG
        else:
            window = base_drive.following_error_window * drv.following_error_window_factor
        axes.append(
            PlantAxis(
                servo=ServoParams(**values),
                encoder_resolution=machine.encoder_resolution[axis]
                if file.encoder_quantisation
                else 0.0,
                friction=file.friction,
                disturbance=Disturbance(
                    constant=dist.constant,
                    sine_amplitude=dist.sine_amplitude,
                    sine_hz=dist.sine_hz,
                    noise_std=dist.noise_std,
                ),
                current_noise_std=sec.sensor.current_noise_std,
                velocity_noise_std=sec.sensor.velocity_noise_std,
                drive=DriveLimits(
                    current_max_a=current, motor_speed_max=speed, following_error_window=window
                ),
            )
        )
    return PlantSpec(name=file.name, axes=tuple(axes), seed=file.seed, description=file.description)


def load_plant(path: str | Path, machine: Machine) -> PlantSpec:
    """Read a plant file and apply it to ``machine``; raises :class:`ConfigError`.

    A plant whose servo loop would be unstable is refused: the simulated machine must stay stable.
    """
    p = Path(path)
    file = _validate(p, PlantFile, _read_toml(p))
    try:
        spec = plant_from_file(file, machine)
    except ContourTwinError as exc:
        raise ConfigError(f"{p}: {exc}") from exc
    for axis, ax in zip(Axis, spec.axes, strict=True):
        report = stability_report(ax.servo, machine.cycle_time_s)
        if not report.stable:
            raise ConfigError(
                f"{p}: axes.{axis.name}.servo: the resulting servo loop is unstable "
                f"(largest discrete pole |z| = {abs(report.poles_discrete).max():.6f})"
            )
    return spec

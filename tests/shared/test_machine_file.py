from __future__ import annotations

import math
import re
from pathlib import Path

import pytest

from shared.axes import Axis
from shared.errors import ConfigError
from shared.machine import Machine
from shared.machine_file import load_machine, load_plant

ROOT = Path(__file__).resolve().parents[2]
PAPER = ROOT / "machines" / "paper_ac_head.toml"


def test_paper_machine_holds_table1(paper_machine: Machine) -> None:
    x, z, c = paper_machine.servo[Axis.X], paper_machine.servo[Axis.Z], paper_machine.servo[Axis.C]
    assert (x.kp, x.kv, x.kiv, x.kt, x.rg, x.jm, x.cm, x.fc) == (
        30.9370, 39.8174, 6910.4, 48.6, 1.0, 75.382, 70.6892, 59.6729,
    )  # fmt: skip
    assert z.rg == 0.01 and z.jm == 7.8262e-4
    assert c.fc == 0.0903
    assert paper_machine.cycle_time_s == 0.002
    assert paper_machine.kinematics.tool_length_m == pytest.approx(0.075)
    # Encoders: 0.1 µm linear, 2^20 and 2^17 counts per revolution.
    assert paper_machine.encoder_resolution[Axis.X] == pytest.approx(1e-7)
    assert paper_machine.encoder_resolution[Axis.A] == pytest.approx(2 * math.pi / 2**20)
    assert paper_machine.encoder_resolution[Axis.C] == pytest.approx(2 * math.pi / 2**17)
    assert paper_machine.kinematics.travel_max[Axis.A] == pytest.approx(math.radians(110))
    assert paper_machine.limits[Axis.X].velocity_max == pytest.approx(0.25)


def test_shipped_plants_load_and_are_stable(
    paper_machine: Machine, damped_machine: Machine
) -> None:
    for machine in (paper_machine, damped_machine):
        exact = load_plant(ROOT / "plants" / "exact.toml", machine)
        assert [a.servo for a in exact.axes] == list(machine.servo)
        assert not any(a.friction for a in exact.axes)
        mismatch = load_plant(ROOT / "plants" / "mismatch.toml", machine)
        ratios = [a.servo.jm / m.jm for a, m in zip(mismatch.axes, machine.servo, strict=True)]
        assert all(0.8 <= r <= 1.2 and r != 1.0 for r in ratios)
        assert mismatch.axes[Axis.X].servo.jm < machine.servo[Axis.X].jm


def write(tmp_path: Path, name: str, text: str) -> Path:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


def paper_text() -> str:
    return PAPER.read_text(encoding="utf-8")


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (
            lambda t: t.replace("jm = 75.382", "jm = -75.382"),
            r"axes\.X\.servo\.jm: Input should be greater than 0",
        ),
        (
            lambda t: t.replace("tool_length_mm = 75.0", 'tool_length_mm = "long"'),
            r"kinematics\.tool_length_mm: Input should be a valid number",
        ),
        (
            lambda t: t.replace("velocity_deg_per_s = 90.0", "velocity_mm_per_s = 90.0"),
            r"axes\.A\.velocity_mm_per_s: unknown key",
        ),
        (lambda t: t.replace("cycle_time_s = 0.002\n", ""), r"cycle_time_s: Field required"),
        (
            lambda t: t.replace("travel_mm = [-300.0, 300.0]", "travel_mm = [300.0, -300.0]"),
            r"axes\.X: Value error, travel minimum 300\.0 must be below maximum -300\.0",
        ),
        (
            lambda t: t.replace("kp = 30.9370", "kp = nan"),
            r"axes\.X\.servo\.kp: Input should be a finite number",
        ),
        (lambda t: t.replace("[axes.C]", "[axes.C\n"), r"TOML syntax error: .*line"),
    ],
)
def test_malformed_machine_file_names_file_key_problem(tmp_path: Path, edit, message) -> None:  # type: ignore[no-untyped-def]
    path = write(tmp_path, "bad.toml", edit(paper_text()))
    with pytest.raises(ConfigError, match=message) as info:
        load_machine(path)
    assert str(path) in str(info.value)


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"nope\.toml: cannot read"):
        load_machine(tmp_path / "nope.toml")


def test_not_utf8(tmp_path: Path) -> None:
    path = tmp_path / "bin.toml"
    path.write_bytes(b"name = \xff\xfe")
    with pytest.raises(ConfigError, match="not UTF-8"):
        load_machine(path)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        (
            'name = "p"\n[axes.X.servo]\njm_factor = 0\n',
            r"axes\.X\.servo\.jm_factor: Input should be greater than 0",
        ),
        (
            'name = "p"\n[axes.X.servo]\njm = 1.0\njm_factor = 1.1\n',
            r"axes\.X\.servo: Value error, give either jm or jm_factor",
        ),
        ('name = "p"\n[axes.Q]\n', r"axes\.Q: unknown key"),
        ('name = "p"\nfriction = "yes"\n', r"friction: Input should be a valid boolean"),
        # A heavier X than Table 1 is unstable: refused, naming the axis.
        (
            'name = "p"\n[axes.X.servo]\njm_factor = 1.05\n',
            r"axes\.X\.servo: the resulting servo loop is unstable",
        ),
    ],
)
def test_malformed_plant_file(
    tmp_path: Path, paper_machine: Machine, text: str, message: str
) -> None:
    path = write(tmp_path, "plant.toml", text)
    with pytest.raises(ConfigError, match=message) as info:
        load_plant(path, paper_machine)
    assert str(path) in str(info.value)


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (
            lambda t: t.replace("current_max_a = 30.0", "current_max_a = -30.0"),
            r"axes\.X\.drive\.current_max_a: Input should be greater than 0",
        ),
        (
            lambda t: t.replace(
                "following_error_window_mm = 20.0", "following_error_window = 20.0"
            ),
            r"axes\.X\.drive\.following_error_window: unknown key",
        ),
        (
            lambda t: t.replace(
                "following_error_window_deg = 10.0", "following_error_window_mm = 10"
            ),
            r"axes\.A\.drive\.following_error_window_mm: unknown key",
        ),
        (
            lambda t: t.replace("motor_speed_max_rpm = 6000.0", "motor_speed_max_m_per_s = 6.0"),
            r"axes\.Z: Value error, drive\.motor_speed_max_m_per_s is for a linear motor",
        ),
        (
            lambda t: t.replace(
                "motor_speed_max_m_per_s = 4.0\nfollowing_error_window_mm = 20.0",
                "motor_speed_max_m_per_s = 4.0\nmotor_speed_max_rpm = 100.0\n"
                "following_error_window_mm = 20.0",
            ),
            r"axes\.X\.drive: Value error, give motor_speed_max_m_per_s or motor_speed_max_rpm",
        ),
        (
            lambda t: (
                t + "\n[axes.Y.command_limits]\nvelocity_mm_per_s = 1.0\n"
                "acceleration_mm_per_s2 = 1.0\njerk_mm_per_s3 = 1.0\n"
            ),
            r"axes\.Y\.command_limits\.rationale: Field required",
        ),
    ],
)
def test_malformed_drive_and_command_limit_sections(tmp_path: Path, edit, message) -> None:  # type: ignore[no-untyped-def]
    path = write(tmp_path, "bad.toml", edit(paper_text()))
    with pytest.raises(ConfigError, match=message) as info:
        load_machine(path)
    assert str(path) in str(info.value)


def test_command_limits_section_overrides_the_axis_limits(tmp_path: Path) -> None:
    text = paper_text() + (
        "\n[axes.A.command_limits]\nvelocity_deg_per_s = 90.0\nacceleration_deg_per_s2 = 720.0\n"
        'jerk_deg_per_s3 = 28800.0\nrationale = "the drive takes twice the jerk the NC plans"\n'
    )
    machine = load_machine(write(tmp_path, "m.toml", text))
    assert machine.command_limit_override is not None
    lim = machine.command_limits
    assert lim.jerk[Axis.A] == pytest.approx(28800.0 * math.pi / 180.0)
    assert lim.jerk[Axis.X] == machine.limits[Axis.X].jerk_max
    assert "A: the drive takes twice" in machine.command_limit_rationale
    plain = load_machine(write(tmp_path, "p.toml", paper_text()))
    assert plain.command_limit_override is None


def test_machine_without_drive_sections_has_ideal_drives(tmp_path: Path) -> None:
    text = re.sub(r"\[axes\.[XYZAC]\.drive\]\n(?:[^\[\n][^\n]*\n|\n)*", "", paper_text())
    machine = load_machine(write(tmp_path, "m.toml", text))
    assert machine.drive(Axis.X).current_max_a == math.inf


def test_plant_file_changes_drive_values_per_axis(tmp_path: Path, paper_machine: Machine) -> None:
    text = (
        'name = "p"\n[axes.X.drive]\ncurrent_max_a_factor = 0.5\n'
        "following_error_window_mm = 5.0\n[axes.C.drive]\nmotor_speed_max_rpm = 60.0\n"
    )
    spec = load_plant(write(tmp_path, "plant.toml", text), paper_machine)
    assert spec.axes[Axis.X].drive.current_max_a == 15.0
    assert spec.axes[Axis.X].drive.following_error_window == pytest.approx(0.005)
    assert spec.axes[Axis.C].drive.motor_speed_max == pytest.approx(2 * math.pi)
    assert spec.axes[Axis.Y].drive == paper_machine.drive(Axis.Y)
    bad = write(
        tmp_path,
        "bad.toml",
        'name = "p"\n[axes.X.drive]\ncurrent_max_a = 5.0\ncurrent_max_a_factor = 2.0\n',
    )
    with pytest.raises(
        ConfigError, match=r"axes\.X\.drive: Value error, give either current_max_a"
    ):
        load_plant(bad, paper_machine)
    bad = write(
        tmp_path, "bad2.toml", 'name = "p"\n[axes.A.drive]\nfollowing_error_window_mm = 5.0\n'
    )
    with pytest.raises(
        ConfigError, match=r"axes\.A\.drive\.following_error_window_mm: unknown key"
    ):
        load_plant(bad, paper_machine)

from __future__ import annotations

import dataclasses
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from numpy.testing import assert_allclose

from shared.axes import Axis
from shared.errors import KinematicsError, NonFiniteError, ShapeError
from shared.kinematics import AcHeadKinematics, jit_tool_pose_into

ROOT = Path(__file__).resolve().parents[2]

TRAVEL_MIN = (-0.5, -0.5, -0.5, -math.radians(110), -math.radians(720))
TRAVEL_MAX = (0.5, 0.5, 0.5, math.radians(110), math.radians(720))


@pytest.fixture()
def ac_head() -> AcHeadKinematics:
    return AcHeadKinematics(
        tool_length_m=0.075,
        x0_m=0.012,
        y0_m=-0.003,
        z0_m=0.1,
        travel_min=TRAVEL_MIN,
        travel_max=TRAVEL_MAX,
    )


def random_poses(rng: np.random.Generator, n: int) -> np.ndarray:
    q = np.empty((n, 5))
    q[:, :3] = rng.uniform(-0.3, 0.3, (n, 3))
    # Away from the singularity: |A| >= 0.01 rad, either sign.
    q[:, Axis.A] = rng.uniform(0.01, math.radians(100), n) * rng.choice([-1.0, 1.0], n)
    q[:, Axis.C] = rng.uniform(-math.radians(700), math.radians(700), n)
    return q


def test_forward_matches_eq3_at_a_zero(ac_head: AcHeadKinematics) -> None:
    tip, ori = ac_head.forward([0.1, 0.2, 0.3, 0.0, 0.7])
    assert_allclose(ori, [0.0, 0.0, -1.0], atol=1e-15)
    # Eq. 3: p_tz = p_mz - z0 + L cos a; the pivot is tip + L O.
    assert_allclose(tip, [0.1 - 0.012, 0.2 + 0.003, 0.3 - 0.1 + 0.075], atol=1e-15)


def test_round_trip_random_poses(ac_head: AcHeadKinematics) -> None:
    rng = np.random.default_rng(20261214)
    q = random_poses(rng, 2000)
    tips, oris = ac_head.forward_many(q)
    for k in range(q.shape[0]):
        # Branch choice nearest the true C (within a quarter turn) recovers the same pose.
        c_ref = q[k, Axis.C] + rng.uniform(-0.7, 0.7)
        back = ac_head.inverse(tips[k], oris[k], c_ref_rad=c_ref)
        assert_allclose(back, q[k], atol=1e-9, rtol=0)


def test_round_trip_batch_path_unwraps_c(ac_head: AcHeadKinematics) -> None:
    # A path whose C turns through several revolutions and whose A changes sign away from 0.
    t = np.linspace(0.0, 1.0, 3001)
    q = np.zeros((t.size, 5))
    q[:, Axis.X] = 0.1 * np.sin(2 * np.pi * t)
    q[:, Axis.Y] = 0.05 * t
    q[:, Axis.A] = 0.6 + 0.3 * np.sin(6 * t)
    q[:, Axis.C] = -10.0 + 20.0 * t  # -10 .. +10 rad, crosses +-pi many times
    tips, oris = ac_head.forward_many(q)
    back = ac_head.inverse_many(tips, oris, c_ref_rad=q[0, Axis.C])
    assert_allclose(back, q, atol=1e-9, rtol=0)


def test_singularity_holds_c_and_keeps_pose(ac_head: AcHeadKinematics) -> None:
    tip = np.array([0.01, 0.02, 0.03])
    q = ac_head.inverse(tip, [0.0, 0.0, -1.0], c_ref_rad=1.234)
    assert q[Axis.C] == pytest.approx(1.234, abs=0)
    assert q[Axis.A] == pytest.approx(0.0, abs=1e-15)
    t2, o2 = ac_head.forward(q)
    assert_allclose(t2, tip, atol=1e-12)
    assert_allclose(o2, [0.0, 0.0, -1.0], atol=1e-12)
    # Without a reference, C = c0 at the singularity.
    assert ac_head.inverse(tip, [0.0, 0.0, -1.0])[Axis.C] == 0.0


def test_path_through_singularity_keeps_c_and_flips_a(ac_head: AcHeadKinematics) -> None:
    # The tool swings through the vertical in the plane C = 0.3: A goes +0.2 .. -0.2 with C fixed.
    a = np.linspace(0.2, -0.2, 401)
    q = np.zeros((a.size, 5))
    q[:, Axis.A] = a
    q[:, Axis.C] = 0.3
    tips, oris = ac_head.forward_many(q)
    back = ac_head.inverse_many(tips, oris, c_ref_rad=0.3)
    assert_allclose(back, q, atol=1e-9)


def test_branch_nearest_reference(ac_head: AcHeadKinematics) -> None:
    q = np.array([0.0, 0.0, 0.0, 0.5, 0.2])
    tip, ori = ac_head.forward(q)
    # Reference near C + pi: the other branch (A negative) is nearer.
    q2 = ac_head.inverse(tip, ori, c_ref_rad=0.2 + math.pi - 0.1)
    assert q2[Axis.A] == pytest.approx(-0.5)
    assert q2[Axis.C] == pytest.approx(0.2 + math.pi)
    # Reference one turn on: same tilt, C one turn on.
    q3 = ac_head.inverse(tip, ori, c_ref_rad=0.2 + 2 * math.pi)
    assert_allclose(q3, q + np.array([0, 0, 0, 0, 2 * math.pi]), atol=1e-12)


def test_only_positive_tilt_when_travel_forbids_negative() -> None:
    kin = AcHeadKinematics(
        tool_length_m=0.075,
        travel_min=(-1, -1, -1, 0.0, -20),
        travel_max=(1, 1, 1, 2.0, 20),
    )
    tip, ori = kin.forward([0, 0, 0, 0.5, 0.2])
    q = kin.inverse(tip, ori, c_ref_rad=0.2 + math.pi - 0.1)
    assert q[Axis.A] == pytest.approx(0.5)
    assert q[Axis.C] == pytest.approx(0.2)


def test_jacobian_against_finite_differences(ac_head: AcHeadKinematics) -> None:
    rng = np.random.default_rng(7)
    q = random_poses(rng, 50)
    jac = ac_head.jacobian_many(q)
    eps = 1e-7
    for k in range(q.shape[0]):
        num = np.empty((6, 5))
        for j in range(5):
            dq = np.zeros(5)
            dq[j] = eps
            tp, op = ac_head.forward(q[k] + dq)
            tm, om = ac_head.forward(q[k] - dq)
            num[:, j] = np.concatenate([tp - tm, op - om]) / (2 * eps)
        assert_allclose(jac[k], num, atol=1e-8)
    assert_allclose(ac_head.jacobian(q[0]), jac[0])


def test_fast_paths_match_batch(ac_head: AcHeadKinematics) -> None:
    rng = np.random.default_rng(3)
    q = random_poses(rng, 100)
    tips, oris = ac_head.forward_many(q)
    out6 = [0.0] * 6
    out5 = [0.0] * 5
    for k in range(q.shape[0]):
        ac_head.forward_into(q[k].tolist(), out6)
        assert_allclose(out6, np.concatenate([tips[k], oris[k]]), atol=1e-15)
        ac_head.inverse_into(out6, q[k, Axis.C] + 0.3, out5)
        assert_allclose(out5, q[k], atol=1e-9)


def test_one_forward_kinematics_on_every_path(ac_head: AcHeadKinematics) -> None:
    # forward_many (compiled), forward_into (plain Python) and the compiled kernel the MPCC
    # recursion calls are one function, tool_pose_into (bit-identical on the development machine;
    # the tolerance leaves room for a compiler that fuses a multiply-add).
    q = random_poses(np.random.default_rng(11), 200)
    tips, oris = ac_head.forward_many(q)
    kernel = jit_tool_pose_into()
    geometry = np.asarray(ac_head.geometry)
    plain = [0.0] * 6
    compiled = np.empty(6)
    for k in range(q.shape[0]):
        ac_head.forward_into(q[k].tolist(), plain)
        kernel(q[k], geometry, compiled)
        assert_allclose(plain, np.concatenate([tips[k], oris[k]]), rtol=0, atol=1e-15)
        assert_allclose(compiled, plain, rtol=0, atol=1e-15)


def test_geometry_follows_the_fields(ac_head: AcHeadKinematics) -> None:
    assert ac_head.geometry == (0.075, 0.012, -0.003, 0.1, 0.0, 0.0)
    longer = dataclasses.replace(ac_head, tool_length_m=0.1, c0_rad=0.5)
    assert longer.geometry == (0.1, 0.012, -0.003, 0.1, 0.0, 0.5)
    tip, _ = longer.forward([0.0, 0.0, 0.0, 0.0, 0.0])
    assert_allclose(tip, [-0.012, 0.003, 0.0], atol=1e-15)


@pytest.mark.e2e
def test_the_2ms_path_never_loads_numba() -> None:
    # The rt_controller's loop calls the plain function; numba is for the twin's batch paths.
    code = (
        "import sys\n"
        "import rt_controller.loop, rt_controller.main, rt_controller.rt_process\n"
        "from shared.kinematics import AcHeadKinematics\n"
        "out = [0.0] * 6\n"
        "AcHeadKinematics(0.075).forward_into([0.1, 0.2, 0.3, 0.4, 0.5], out)\n"
        "assert out[5] != 0.0\n"
        "assert 'numba' not in sys.modules, 'numba was imported'\n"
    )
    subprocess.run([sys.executable, "-c", code], cwd=ROOT, check=True, timeout=120)


@pytest.mark.parametrize(
    ("call", "error", "message"),
    [
        (
            lambda k: k.forward([0, 0, float("nan"), 0, 0]),
            NonFiniteError,
            r"q: non-finite value nan at index \(2,\)",
        ),
        (lambda k: k.forward([0, 0, 0, 0]), ShapeError, r"q: expected shape \(5\), got \(4,\)"),
        (lambda k: k.forward_many(np.zeros((3, 6))), ShapeError, r"expected shape \(n, 5\)"),
        (
            lambda k: k.inverse([0, 0, 0], [0, 0, 0]),
            KinematicsError,
            r"orientations\[0\]: zero orientation vector",
        ),
        (lambda k: k.inverse([0, 0, 0], [0, 0, float("inf")]), NonFiniteError, "orientation"),
        (
            lambda k: k.inverse([0, 0, 0], [0, 0, 1.0]),
            KinematicsError,
            r"axis A = 3.14159265 outside travel",
        ),
        (
            lambda k: k.inverse([0.9, 0, 0], [0, 0, -1.0]),
            KinematicsError,
            r"axis X = 0.912 outside travel",
        ),
        (
            lambda k: k.inverse_many(np.zeros((2, 3)), np.ones((3, 3))),
            KinematicsError,
            "2 rows but orientations has 3",
        ),
    ],
)
def test_bad_inputs_raise_domain_errors(ac_head: AcHeadKinematics, call, error, message) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(error, match=message):
        call(ac_head)


def test_bad_geometry_rejected() -> None:
    with pytest.raises(KinematicsError, match="tool_length_m"):
        AcHeadKinematics(tool_length_m=0.0)
    with pytest.raises(KinematicsError, match="travel of axis A"):
        AcHeadKinematics(tool_length_m=0.1, travel_min=(0, 0, 0, 1, 0), travel_max=(1, 1, 1, 1, 1))

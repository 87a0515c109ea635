from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose

from shared.axes import N_AXES
from shared.machine import Machine
from shared.servo import machine_state_space
from twin_server.compensation.mpcc import Mpcc, MpccError, MpccSettings, prediction_matrices


def swaying_circle(machine: Machine, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Axis commands (n, 5) and poses (n, 6) of a 20 mm circle with a swaying tool, soft start."""
    dt = machine.cycle_time_s
    t = np.arange(n) * dt
    speed = 0.05 * 0.5 * (1 - np.cos(np.pi * np.clip(t / 0.5, 0, 1)))
    theta = np.cumsum(speed * dt) / 0.02
    tips = np.stack([0.02 * np.cos(theta), 0.02 * np.sin(theta), np.zeros(n)], axis=1)
    tilt = 0.3 + 0.1 * np.sin(theta)
    az = 0.2 * np.sin(theta)
    oris = np.stack([np.sin(tilt) * np.cos(az), np.sin(tilt) * np.sin(az), -np.cos(tilt)], axis=1)
    return machine.kinematics.inverse_many(tips, oris), np.hstack([tips, oris])


def test_prediction_matrices_agree_with_direct_simulation(damped_machine: Machine) -> None:
    """Eq. 20: Y_m = H y(k) + A_Fy Δx(k) + B_Fy ΔU equals simulating the model, to 1e-9."""
    a_m, b_m, c_m = machine_state_space(damped_machine.discrete_servos())
    n_h = 10
    a_fy, b_fy = prediction_matrices(a_m, b_m, c_m, n_h)
    rng = np.random.default_rng(11)
    # A consistent history: x(k-1) and x(k) = A x(k-1) + B u(k-1).
    x_km1 = rng.normal(0, 1e-3, 15)
    u_km1 = rng.normal(0, 1e-3, 5)
    x_k = a_m @ x_km1 + b_m @ u_km1
    du = rng.normal(0, 1e-4, (n_h, 5))  # Δu(k) .. Δu(k+N-1) relative to u(k-1)
    xs, u, y_direct = x_k.copy(), u_km1.copy(), []
    for step in range(n_h):
        u = u + du[step]
        xs = a_m @ xs + b_m @ u
        y_direct.append(c_m @ xs)
    # Δx(k+1) = A Δx(k) + B (u(k) - u(k-1)) holds because x(k) = A x(k-1) + B u(k-1).
    y_pred = np.tile(c_m @ x_k, n_h) + a_fy @ (x_k - x_km1) + b_fy @ du.ravel()
    assert_allclose(y_pred, np.concatenate(y_direct), rtol=0, atol=1e-9 * np.abs(y_pred).max())


def reference_mpcc(
    machine: Machine, settings: MpccSettings, u_m: np.ndarray, pose: np.ndarray
) -> np.ndarray:
    """Eq. 20-25 per cycle, written out plainly: the batch implementation must equal this."""
    a_m, b_m, c_m = machine_state_space(machine.discrete_servos())
    n_h = settings.horizon
    a_fy, b_fy = prediction_matrices(a_m, b_m, c_m, n_h)
    s_ax = np.array([settings.length_scale] * 3 + [1.0] * 2)
    s_tl = np.array([settings.length_scale] * 3 + [1.0] * 3)
    qm = np.diag(np.tile(np.asarray(settings.q_axis) * s_ax**2, n_h))
    qt = np.diag(np.tile(np.asarray(settings.q_tool) * s_tl**2, n_h))
    qu = np.diag(np.tile(np.asarray(settings.q_increment) * s_ax**2, n_h))
    n = u_m.shape[0]
    idx = lambda k: min(k, n - 1)  # noqa: E731 - padding past the end
    x = np.zeros(15)
    x[0::3] = u_m[0]
    x_prev = x.copy()
    u_prev = u_m[0].copy()
    out = np.empty_like(u_m)
    kin = machine.kinematics
    for k in range(n):
        ct = kin.jacobian(u_m[k])
        big_ct = np.kron(np.eye(n_h), ct)
        a_ft, b_ft = big_ct @ a_fy, big_ct @ b_fy
        y_m = c_m @ x
        tip, ori = kin.forward(y_m)
        y_t = np.concatenate([tip, ori])
        du = np.array(
            [
                u_m[idx(k + i)] - u_m[idx(k + i - 1)] if k + i > 0 else np.zeros(5)
                for i in range(n_h)
            ]
        )
        y_mr = np.concatenate([u_m[idx(k + j)] for j in range(1, n_h + 1)])
        y_tr = np.concatenate([pose[idx(k + j)] for j in range(1, n_h + 1)])
        dx = x - x_prev
        e_m = y_mr - np.tile(y_m, n_h) - a_fy @ dx - b_fy @ du.ravel()
        e_t = y_tr - np.tile(y_t, n_h) - a_ft @ dx - b_ft @ du.ravel()
        mat = b_fy.T @ qm @ b_fy + b_ft.T @ qt @ b_ft + qu
        v = np.linalg.solve(mat, b_fy.T @ qm @ e_m + b_ft.T @ qt @ e_t)[:N_AXES]
        u = u_prev + du[0] + v
        out[k] = u
        x_prev = x
        x = a_m @ x + b_m @ u
        u_prev = u
    return out


def test_batch_mpcc_equals_plain_per_cycle_method(damped_machine: Machine) -> None:
    q, pose = swaying_circle(damped_machine, 400)
    settings = MpccSettings(gain_tolerance_rad=0.0, chunk_cycles=128)  # exact gain every cycle
    fast = Mpcc(damped_machine, settings).compensate(q, pose)
    slow = reference_mpcc(damped_machine, settings, q, pose)
    assert_allclose(fast, slow, rtol=0, atol=1e-10)


def test_schur_gains_equal_direct_solve(paper_machine: Machine) -> None:
    mp = Mpcc(paper_machine, MpccSettings(q_tool=(5, 4, 3, 2, 1, 0.5)))  # unequal weights too
    rng = np.random.default_rng(2)
    q = np.zeros((40, 5))
    q[:, 3] = rng.uniform(-1.5, 1.5, 40)
    q[:, 4] = rng.uniform(-6, 6, 40)
    k_m, k_t, _ = mp._node_gains(q)
    d_m, d_t, _ = mp._node_gains_direct(q)
    assert_allclose(k_m, d_m, rtol=1e-9, atol=1e-9 * np.abs(d_m).max())
    assert_allclose(k_t, d_t, rtol=1e-9, atol=1e-9 * np.abs(d_t).max())


def test_chunked_stream_equals_single_chunk(damped_machine: Machine) -> None:
    q, pose = swaying_circle(damped_machine, 1000)
    exact = MpccSettings(gain_tolerance_rad=0.0, chunk_cycles=1000)
    whole = Mpcc(damped_machine, exact).compensate(q, pose)
    chunked = Mpcc(damped_machine, MpccSettings(gain_tolerance_rad=0.0, chunk_cycles=97))
    parts = list(chunked.compensate_chunks(q, pose))
    assert [p[0] for p in parts] == list(range(0, 1000, 97))
    assert_allclose(np.concatenate([p[1] for p in parts]), whole, rtol=0, atol=1e-12)


def test_interpolated_gains_close_to_exact(damped_machine: Machine) -> None:
    q, pose = swaying_circle(damped_machine, 1500)
    exact = Mpcc(damped_machine, MpccSettings(gain_tolerance_rad=0.0)).compensate(q, pose)
    fast = Mpcc(damped_machine, MpccSettings()).compensate(q, pose)
    comp = np.abs(exact - q).max(axis=0)
    # The interpolated gain changes the compensation by < 2 % of its size on every axis.
    assert np.all(np.abs(fast - exact).max(axis=0) <= 0.02 * comp + 1e-12)


def test_mpcc_cuts_contour_error_on_the_model(damped_machine: Machine) -> None:
    from shared.contour import contour_errors

    q, pose = swaying_circle(damped_machine, 2000)
    u_r = Mpcc(damped_machine).compensate(q, pose)
    plant = damped_machine.model_plant(friction=False)
    errs = []
    for u in (q, u_r):
        tips, oris = damped_machine.kinematics.forward_many(plant.simulate(u).position)
        errs.append(contour_errors(pose[:, :3], pose[:, 3:], tips, oris).ttp_error_m.max())
    assert errs[1] < 0.05 * errs[0]


def test_settings_validated() -> None:
    with pytest.raises(MpccError, match="horizon"):
        MpccSettings(horizon=0)
    with pytest.raises(MpccError, match="q_tool: expected 6"):
        MpccSettings(q_tool=(1.0,))
    with pytest.raises(MpccError, match="q_increment: weights must be > 0"):
        MpccSettings(q_increment=(0.0,) * 5)


def test_bad_inputs(damped_machine: Machine) -> None:
    mp = Mpcc(damped_machine)
    with pytest.raises(MpccError, match="u_m has 3 cycles but pose_ref has 2"):
        mp.compensate(np.zeros((3, 5)), np.zeros((2, 6)))

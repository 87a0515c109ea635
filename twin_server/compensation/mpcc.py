"""Model predictive pre-compensation control (paper Eq. 9-25, with the errata's corrections).

Per cycle k the twin predicts the next N axis positions and tool poses of its own model from
the current state, assuming the interpolated command increments, and picks the compensation
increments V = [v(k) .. v(k+N-1)] that minimise

    J = |Y_mr - Y_m|²_Qm + |Y_tr - Y_t|²_Qt + |V|²_Qu                       (Eq. 22, with V)

with Y_m = H_m y_m(k) + A_Fy Δx(k) + B_Fy (ΔU_m + V)                         (Eq. 20/21)
     Y_t = H_t y_t(k) + (I_N ⊗ C_t)(Y_m - H_m y_m(k))                        (Eq. 14, 18)

closed form V = (B_Fy'Qm B_Fy + B_Ft'Qt B_Ft + Qu)^-1 (B_Fy'Qm E_m + B_Ft'Qt E_t)  (Eq. 24)
and applies u_r(k) = u_r(k-1) + Δu_m(k) + v(k)                              (Eq. 25, errata).

The gain depends only on the path geometry (C_t at the reference pose, i.e. on A and C), so it
is computed in batch, exactly at node cycles placed wherever the reference A/C has moved by
``gain_tolerance_rad`` (and at least every ``gain_stride`` cycles), and linearly interpolated in
between; the state-dependent rest is a small time-varying recurrence, compiled with numba.
Work is done in chunks of ``chunk_cycles`` so long paths stream with memory bounded by the chunk.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass, field

import numba
import numpy as np
from numpy.typing import ArrayLike, NDArray
from threadpoolctl import ThreadpoolController

from shared.axes import N_AXES
from shared.errors import ContourTwinError
from shared.kinematics import jit_tool_pose_into
from shared.machine import Machine
from shared.servo import machine_state_space
from shared.validate import as_float_array

Array = NDArray[np.float64]
N_POSE = 6

# The model's forward kinematics in the recursion. _recursion's numba cache does not see changes
# to shared/kinematics.py; test_mpcc's per-cycle reference (plain kinematics) would disagree.
_tool_pose_into = jit_tool_pose_into()


class MpccError(ContourTwinError, ValueError):
    """Invalid MPCC settings or inputs."""


@dataclass(frozen=True, slots=True)
class MpccSettings:
    """Weights and horizon of the MPCC cost (paper: N = 10, Qm = 5 I, Qt = 5 I, Qu = I).

    Attributes
    ----------
    horizon : int
        Prediction horizon N in cycles (errata: the horizon "M" is N).
    q_axis : tuple of 5 floats
        Diagonal of each 5x5 block of Qm (axis tracking error X, Y, Z, A, C).
    q_tool : tuple of 6 floats
        Diagonal of each 6x6 block of Qt (tool tip x, y, z; orientation i, j, k).
    q_increment : tuple of 5 floats
        Diagonal of each 5x5 block of Qu (compensation increments).
    length_scale : float
        Lengths enter the cost in metres times this factor. 1000 (default) evaluates the cost in
        mm and rad, the units of the paper's controller, for which its weights were chosen.
    gain_tolerance_rad : float
        The gain is solved exactly at node cycles and linearly interpolated in between; a new
        node is placed once the reference A and C have moved by this much (sum of absolute
        increments) since the last node. 0 solves it at every cycle.
    gain_stride : int
        At most this many cycles between nodes, whatever the rotary motion.
    chunk_cycles : int
        Cycles processed per chunk (bounds working memory).
    """

    horizon: int = 10
    q_axis: tuple[float, ...] = (5.0,) * N_AXES
    q_tool: tuple[float, ...] = (5.0,) * N_POSE
    q_increment: tuple[float, ...] = (1.0,) * N_AXES
    length_scale: float = 1000.0
    gain_tolerance_rad: float = 0.05
    gain_stride: int = 64
    chunk_cycles: int = 4096

    def __post_init__(self) -> None:
        if not 1 <= self.horizon <= 200:
            raise MpccError(f"horizon: expected 1..200 cycles, got {self.horizon}")
        for name, values, n in (
            ("q_axis", self.q_axis, N_AXES),
            ("q_tool", self.q_tool, N_POSE),
            ("q_increment", self.q_increment, N_AXES),
        ):
            if len(values) != n or not all(math.isfinite(v) and v >= 0 for v in values):
                raise MpccError(f"{name}: expected {n} finite weights >= 0, got {list(values)}")
        if not all(v > 0 for v in self.q_increment):
            raise MpccError("q_increment: weights must be > 0 (they keep the problem well posed)")
        if not (math.isfinite(self.length_scale) and self.length_scale > 0):
            raise MpccError(f"length_scale: expected > 0, got {self.length_scale}")
        if not (math.isfinite(self.gain_tolerance_rad) and self.gain_tolerance_rad >= 0):
            raise MpccError(f"gain_tolerance_rad: expected >= 0, got {self.gain_tolerance_rad}")
        if not 1 <= self.gain_stride <= 1000:
            raise MpccError(f"gain_stride: expected 1..1000, got {self.gain_stride}")
        if self.chunk_cycles < max(self.gain_stride, 16):
            raise MpccError(
                f"chunk_cycles: expected >= max(gain_stride, 16), got {self.chunk_cycles}"
            )


def prediction_matrices(a_m: Array, b_m: Array, c_m: Array, horizon: int) -> tuple[Array, Array]:
    """``A_Fy (5N, 15)``, ``B_Fy (5N, 5N)`` of the prediction, Eq. 16-20 (sums from i = 0, errata).

    Row block j (1..N) predicts y(k+j) - y(k): ``A_Fy[j] = sum_{i=1..j} C A^i`` and
    ``B_Fy[j, l] = sum_{m=0..j-1-l} C A^m B`` for the increment applied in cycle k+l.
    """
    n_out, n_state = c_m.shape
    n_in = b_m.shape[1]
    powers = [np.eye(n_state)]
    for _ in range(horizon):
        powers.append(a_m @ powers[-1])
    cab = [c_m @ powers[m] @ b_m for m in range(horizon)]  # C A^m B
    cab_cum = np.cumsum(np.stack(cab), axis=0)  # sum_{m=0..i} C A^m B
    a_fy = np.zeros((horizon * n_out, n_state))
    b_fy = np.zeros((horizon * n_out, horizon * n_in))
    acc = np.zeros((n_out, n_state))
    for j in range(1, horizon + 1):
        acc = acc + c_m @ powers[j]
        a_fy[(j - 1) * n_out : j * n_out] = acc
        for col in range(j):
            b_fy[(j - 1) * n_out : j * n_out, col * n_in : (col + 1) * n_in] = cab_cum[j - 1 - col]
    return a_fy, b_fy


@dataclass(frozen=True)
class _Model:
    a_m: Array
    b_m: Array
    c_m: Array
    a_fy: Array
    b_fy: Array
    qm: Array  # (5N,) SI diagonal
    qt: Array  # (6N,)
    qu: Array  # (5N,)
    const_m: Array = field(repr=False)  # B_Fy' Qm B_Fy + Qu


@dataclass
class MpccState:
    """Where the recursion stands between chunks: model state and last applied command."""

    x: Array  # (5, 3)
    x_prev: Array  # (5, 3)
    u_prev: Array  # (5,)
    u_m_prev: Array  # (5,)


class Mpcc:
    """MPCC for one machine model.

    Parameters
    ----------
    machine : Machine
        The twin's model (servo parameters, kinematics, cycle time).
    settings : MpccSettings, optional
    """

    def __init__(self, machine: Machine, settings: MpccSettings | None = None) -> None:
        self.machine = machine
        self.settings = settings or MpccSettings()
        s = self.settings
        servos = machine.discrete_servos()
        a_m, b_m, c_m = machine_state_space(servos)
        a_fy, b_fy = prediction_matrices(a_m, b_m, c_m, s.horizon)
        scale_axis = np.array([s.length_scale] * 3 + [1.0] * 2)
        scale_tool = np.array([s.length_scale] * 3 + [1.0] * 3)
        qm = np.tile(np.asarray(s.q_axis) * scale_axis**2, s.horizon)
        qt = np.tile(np.asarray(s.q_tool) * scale_tool**2, s.horizon)
        qu = np.tile(np.asarray(s.q_increment) * scale_axis**2, s.horizon)
        const_m = b_fy.T @ (qm[:, None] * b_fy) + np.diag(qu)
        self._model = _Model(a_m, b_m, c_m, a_fy, b_fy, qm, qt, qu, const_m)
        self._qt6 = qt[:N_POSE].copy()
        # P_ab = sum_j B_j[a]' B_j[b] (rows a, b of horizon block j of B_Fy): M_t = sum W_ab P_ab.
        blocks = b_fy.reshape(s.horizon, N_AXES, s.horizon * N_AXES)
        self._p_ab = np.einsum("jai,jbk->abik", blocks, blocks).reshape(
            N_AXES * N_AXES, (s.horizon * N_AXES) ** 2
        )
        self._e5 = np.zeros((s.horizon * N_AXES, N_AXES))
        self._e5[:N_AXES] = np.eye(N_AXES)
        # Axis-major order of the 5N variables: perm[q N + j] = j 5 + q.
        self._perm = np.array([j * N_AXES + q for q in range(N_AXES) for j in range(s.horizon)])
        self._schur = _schur_parts(const_m, self._p_ab, self._qt6, self._perm, s.horizon)
        self._a_axes = np.stack([sv.a for sv in servos])  # (5, 3, 3)
        self._b_axes = np.stack([sv.b for sv in servos])  # (5, 3)
        self._kin = np.array(machine.kinematics.geometry)

    # ------------------------------------------------------------------ gains
    def gains(self, q_ref: ArrayLike) -> tuple[Array, Array]:
        """Exact gains of the closed form (Eq. 21-24) at reference axis poses ``q_ref (m, 5)``.

        ``V = (B_Fy'Qm B_Fy + B_Ft'Qt B_Ft + Qu)^-1 (B_Fy'Qm E_m + B_Ft'Qt E_t)`` minimises the
        cost of Eq. 22 with ``Y_m`` of Eq. 21; its first block is ``v(k)``. Returns
        ``K_m (m, 5, 5N)`` and ``K_t (m, 5, 6N)`` with ``v(k) = K_m E_m + K_t E_t``.
        """
        q = as_float_array("q_ref", q_ref, (None, N_AXES))
        k_m, k_t, _ = self._node_gains(q)
        return k_m, k_t

    def _weights_w(self, ct: Array) -> Array:
        """``W = C_t' Qt6 C_t (m, 5, 5)``: the tool-pose weight seen by the axes."""
        return np.asarray(np.swapaxes(ct, 1, 2) @ (self._qt6[None, :, None] * ct))

    def _node_gains(self, q: Array) -> tuple[Array, Array, Array]:
        """``K_m``, ``K_t`` and ``C_t`` at poses ``q (m, 5)`` (trusted input).

        Solves ``M Y = E5`` through the Schur complement on the rotary axes: with the variables
        ordered axis by axis, the blocks of the linear axes (X, Y, Z) neither couple with each
        other nor change along the path (their tool weight is constant), so they are inverted
        once; only a 20x20 system (A, C) remains per node. :meth:`_node_gains_direct` is the
        plain 50x50 solve it is tested against.
        """
        m = q.shape[0]
        ct = self.machine.kinematics.jacobian_many(q)  # (m, 6, 5)
        w = self._weights_w(ct)
        sc = self._schur
        n_h = self.settings.horizon
        coef = np.empty((m, len(sc.terms)))
        for i, (kind, a, b, c) in enumerate(sc.terms):
            coef[:, i] = w[:, a, b] if kind == 0 else -w[:, a, b] * w[:, a, c]
        s_mat = (sc.s_const + coef @ sc.s_basis).reshape(m, 2 * n_h, 2 * n_h)
        rhs = np.zeros((m, 2 * n_h, N_AXES))
        for qi in range(3):
            for ri in range(2):
                rhs[:, ri * n_h : (ri + 1) * n_h, qi] = -w[:, qi, 3 + ri, None] * sc.h[qi][ri]
        rhs[:, 0, 3] = 1.0
        rhs[:, n_h, 4] = 1.0
        z_r = np.linalg.solve(s_mat, rhs)  # (m, 2N, 5)
        y_perm = np.empty((m, N_AXES * n_h, N_AXES))
        y_perm[:, 3 * n_h :] = z_r
        for qi in range(3):
            block = np.zeros((m, n_h, N_AXES))
            block[:, :, qi] = sc.dinv_col0[qi]
            for ri in range(2):
                block -= w[:, qi, 3 + ri, None, None] * (
                    sc.g[qi][ri] @ z_r[:, ri * n_h : (ri + 1) * n_h]
                )
            y_perm[:, qi * n_h : (qi + 1) * n_h] = block
        y = np.empty_like(y_perm)
        y[:, self._perm] = y_perm
        return (*self._gains_from_y(y, ct), ct)

    def _node_gains_direct(self, q: Array) -> tuple[Array, Array, Array]:
        """Reference: the gains of :meth:`gains` by a plain 50x50 solve of its matrix."""
        mdl = self._model
        n_h = self.settings.horizon
        m = q.shape[0]
        ct = self.machine.kinematics.jacobian_many(q)
        w = self._weights_w(ct)
        mats = (w.reshape(m, N_AXES * N_AXES) @ self._p_ab).reshape(m, n_h * N_AXES, n_h * N_AXES)
        mats += mdl.const_m[None]
        y = np.linalg.solve(mats, np.broadcast_to(self._e5, (m, *self._e5.shape)))
        return (*self._gains_from_y(y, ct), ct)

    def _gains_from_y(self, y: Array, ct: Array) -> tuple[Array, Array]:
        """``K_m = Y' B_Fy' Qm`` and ``K_t = Y' B_Ft' Qt`` from ``Y = M^-1 E5 (m, 5N, 5)``.

        The tool-pose prediction enters as ``B_Ft = (I_N ⊗ C_t) B_Fy``.
        """
        mdl = self._model
        n_h = self.settings.horizon
        m = y.shape[0]
        yt = np.swapaxes(y, 1, 2)  # first 5 rows of M^-1 (M symmetric)
        yb = (yt.reshape(m * N_AXES, n_h * N_AXES) @ mdl.b_fy.T).reshape(m, N_AXES, n_h * N_AXES)
        k_m = yb * mdl.qm[None, None, :]
        # B_Ft = (I_N ⊗ C_t) B_Fy: per horizon block, (Y' B_j') C_t' Qt6.
        k_t = (yb.reshape(m, N_AXES * n_h, N_AXES) @ (np.swapaxes(ct, 1, 2) * self._qt6)).reshape(
            m, N_AXES, n_h * N_POSE
        )
        return k_m, k_t

    # ------------------------------------------------------------------ main entry
    def initial_state(self, u_m0: ArrayLike) -> MpccState:
        """The model at rest at ``u_m0 (5,)``."""
        u0 = as_float_array("u_m0", u_m0, (N_AXES,))
        x = np.zeros((N_AXES, 3))
        x[:, 0] = u0
        return MpccState(x=x, x_prev=x.copy(), u_prev=u0.copy(), u_m_prev=u0.copy())

    def compensate(self, u_m: ArrayLike, pose_ref: ArrayLike) -> Array:
        """Pre-compensated commands ``u_r (n, 5)`` for interpolated commands ``u_m (n, 5)``.

        ``pose_ref (n, 6)`` holds the interpolated tool tip (m) and unit orientation per cycle.
        """
        um = as_float_array("u_m", u_m, (None, N_AXES))
        out = np.empty_like(um)
        for start, chunk in self.compensate_chunks(um, pose_ref):
            out[start : start + chunk.shape[0]] = chunk
        return out

    def compensate_chunks(self, u_m: ArrayLike, pose_ref: ArrayLike) -> Iterator[tuple[int, Array]]:
        """Yield ``(first_cycle, u_r chunk)`` in order; working memory bounded by the chunk.

        The references are padded past the path's end with their last value (a standstill), so
        the last cycles see a full N-step preview (errata).
        """
        um = as_float_array("u_m", u_m, (None, N_AXES))
        pr = as_float_array("pose_ref", pose_ref, (None, N_POSE))
        n = um.shape[0]
        if pr.shape[0] != n:
            raise MpccError(f"u_m has {n} cycles but pose_ref has {pr.shape[0]}")
        if n == 0:
            return
        state = self.initial_state(um[0])
        chunk = self.settings.chunk_cycles
        for start in range(0, n, chunk):
            stop = min(start + chunk, n)
            # The products here are small (50x50 at most): BLAS threads only contend with each
            # other and with the rest of the machine (measured 2.5 ms vs 2-34 ms per chunk).
            with _blas_controller().limit(limits=1, user_api="blas"):
                u_r = self._chunk(um, pr, start, stop, state)
            yield start, u_r

    # ------------------------------------------------------------------ one chunk
    def _window(self, arr: Array, start: int, stop: int) -> Array:
        """Rows ``start .. stop + N`` of ``arr``, padded with its last row past the end."""
        n_h = self.settings.horizon
        n = arr.shape[0]
        idx = np.minimum(np.arange(start, stop + n_h + 1), n - 1)
        return arr[idx]

    def _chunk(self, um: Array, pr: Array, start: int, stop: int, state: MpccState) -> Array:
        s = self.settings
        mdl = self._model
        n_h = s.horizon
        m = stop - start
        u_win = self._window(um, start, stop)  # rows k = start .. stop + N
        p_win = self._window(pr, start, stop)
        # Interpolated command increments Δu_m(k) for k = start .. stop + N - 1.
        du = np.empty((m + n_h, N_AXES))
        du[0] = u_win[0] - state.u_m_prev
        du[1:] = np.diff(u_win[: m + n_h], axis=0)
        # Stacked previews per cycle: [Y_mr(k); Y_tr(k); B_Fy ΔU_m(k)] with Y_mr = u_m(k+1..k+N),
        # Y_tr = pose(k+1..k+N), ΔU_m = Δu_m(k..k+N-1), each flattened step-major.
        y_mr = _stack_preview(u_win[1:], n_h, m)
        y_tr = _stack_preview(p_win[1:], n_h, m)
        b_du = _stack_preview(du, n_h, m) @ mdl.b_fy.T
        r = np.concatenate([y_mr, y_tr, b_du], axis=1)  # (m, 16N)
        # Gains exactly at nodes every gain_stride cycles (chunk-local, last cycle included),
        # as one row [K_m, K_t, -(K_m + K_t (I ⊗ C_t))] per node, plus the state gains L.
        nodes = _gain_nodes(u_win[:m], s.gain_tolerance_rad, s.gain_stride)
        k_m, k_t, ct = self._node_gains(u_win[nodes])
        n_nodes = nodes.size
        k_tc = (k_t.reshape(n_nodes, N_AXES * n_h, N_POSE) @ ct).reshape(
            n_nodes, N_AXES, n_h * N_AXES
        )
        k_sum = k_m + k_tc
        big = np.concatenate([k_m, k_t, -k_sum], axis=2)  # (nodes, 5, 16N)
        l_y = k_m.reshape(n_nodes, N_AXES, n_h, N_AXES).sum(axis=2)
        l_t = k_t.reshape(n_nodes, N_AXES, n_h, N_POSE).sum(axis=2)
        l_x = k_sum @ mdl.a_fy  # (nodes, 5, 15)
        l_nodes = np.concatenate(
            [l_y.reshape(n_nodes, -1), l_t.reshape(n_nodes, -1), l_x.reshape(n_nodes, -1)], axis=1
        )
        u_r = np.empty((m, N_AXES))
        _recursion(
            np.ascontiguousarray(big), r, l_nodes, nodes, np.ascontiguousarray(du[:m]),
            self._a_axes, self._b_axes, self._kin, state.x, state.x_prev, state.u_prev, u_r,
        )  # fmt: skip
        state.u_m_prev = u_win[m - 1].copy()
        return u_r


def _stack_preview(rows: Array, n_h: int, m: int) -> Array:
    """``out[k] = rows[k : k + n_h].ravel()`` for k < m: ``(m, n_h * rows.shape[1])``."""
    win = np.lib.stride_tricks.sliding_window_view(rows, n_h, axis=0)[:m]  # (m, d, n_h)
    return np.swapaxes(win, 1, 2).reshape(m, n_h * rows.shape[1])


@dataclass(frozen=True)
class _SchurParts:
    """Constant pieces of the Schur-complement solve (see :meth:`Mpcc._node_gains`)."""

    s_const: Array  # (4N^2,) constant part of the rotary 2N x 2N complement, flattened
    s_basis: Array  # (terms, 4N^2)
    terms: tuple[tuple[int, int, int, int], ...]  # (0, r, r', -): W_rr'; (1, q, r, r'): -W_qr W_qr'
    h: tuple[tuple[Array, Array], ...]  # h[q][r] = P_qr' D_q^-1 e_0 (N,)
    g: tuple[tuple[Array, Array], ...]  # g[q][r] = D_q^-1 P_qr (N, N)
    dinv_col0: tuple[Array, ...]  # D_q^-1 e_0 (N,)


def _schur_parts(
    const_m: Array, p_ab: Array, qt6: Array, perm: NDArray[np.int64], n_h: int
) -> _SchurParts:
    n_v = n_h * N_AXES
    c_p = const_m[np.ix_(perm, perm)]
    p_blocks = p_ab.reshape(N_AXES, N_AXES, n_v, n_v)

    def pt(a: int, b: int) -> Array:  # 10x10 block (a, b) of P_ab in axis-major order
        full = p_blocks[a, b][np.ix_(perm, perm)]
        return full[a * n_h : (a + 1) * n_h, b * n_h : (b + 1) * n_h]

    def place(r: int, rr: int, block: Array) -> Array:
        out = np.zeros((2 * n_h, 2 * n_h))
        out[r * n_h : (r + 1) * n_h, rr * n_h : (rr + 1) * n_h] = block
        return out.ravel()

    rot = (3, 4)
    s_const = c_p[3 * n_h :, 3 * n_h :].ravel().copy()
    terms: list[tuple[int, int, int, int]] = []
    basis: list[Array] = []
    for ri, r in enumerate(rot):
        for rri, rr in enumerate(rot):
            terms.append((0, r, rr, -1))
            basis.append(place(ri, rri, pt(r, rr)))
    h: list[tuple[Array, Array]] = []
    g: list[tuple[Array, Array]] = []
    d0: list[Array] = []
    for q in range(3):
        d_q = c_p[q * n_h : (q + 1) * n_h, q * n_h : (q + 1) * n_h] + qt6[q] * pt(q, q)
        d_inv = np.linalg.inv(d_q)
        d0.append(d_inv[:, 0].copy())
        h.append((pt(q, 3).T @ d_inv[:, 0], pt(q, 4).T @ d_inv[:, 0]))
        g.append((d_inv @ pt(q, 3), d_inv @ pt(q, 4)))
        for ri, r in enumerate(rot):
            for rri, rr in enumerate(rot):
                terms.append((1, q, r, rr))
                basis.append(place(ri, rri, pt(q, r).T @ d_inv @ pt(q, rr)))
    return _SchurParts(s_const, np.stack(basis), tuple(terms), tuple(h), tuple(g), tuple(d0))


_CONTROLLER: list[ThreadpoolController] = []


def _blas_controller() -> ThreadpoolController:
    """One ThreadpoolController per process: building one scans the loaded libraries (~1 ms)."""
    if not _CONTROLLER:
        _CONTROLLER.append(ThreadpoolController())
    return _CONTROLLER[0]


def _gain_nodes(q: Array, tolerance_rad: float, stride: int) -> NDArray[np.int64]:
    """Node cycles of a chunk: 0, the last, every ``stride``-th, and wherever the summed
    absolute A and C increments since the last node reach ``tolerance_rad``."""
    m = q.shape[0]
    fixed = np.arange(0, m, stride)
    if tolerance_rad == 0.0:
        return np.arange(m)
    rot = np.concatenate([[0.0], np.cumsum(np.abs(np.diff(q[:, 3:5], axis=0)).sum(axis=1))])
    level = np.floor(rot / tolerance_rad)
    moved = np.nonzero(np.diff(level) > 0)[0] + 1
    return np.unique(np.concatenate([fixed, moved, [m - 1]]))


@numba.njit(cache=True, fastmath=True, nogil=True)
def _recursion(big, r_pre, l_nodes, nodes, du, a_axes, b_axes, kin, x, x_prev, u_prev, u_r):  # type: ignore[no-untyped-def]  # pragma: no cover - compiled
    """The per-cycle MPCC recurrence, in place on x, x_prev, u_prev; fills ``u_r``.

    ``v = G r - L_y y_m - L_t y_t - L_x Δx``, the applied command ``u_r = u_r(k-1) + Δu_m + v``
    (Eq. 25, errata), ``x(k+1) = A x + B u_r``; ``y_t`` is the model's exact tool pose.
    ``G = big`` and ``L = [L_y (5x5), L_t (5x6), L_x (5x15)]`` (row-major) are given at
    ``nodes`` and interpolated linearly in between; ``r_pre[k]`` is the stacked preview
    ``[Y_mr; Y_tr; B_Fy ΔU_m]`` of cycle k.
    """
    n = r_pre.shape[0]
    n_r = r_pre.shape[1]
    y_t = np.empty(6)
    dx = np.empty(15)
    lk = np.empty(l_nodes.shape[1])
    g = np.empty(5)
    seg = 0
    n_nodes = nodes.shape[0]
    for k in range(n):
        lo = 0
        hi = 0
        t = 0.0
        if n_nodes > 1:
            while seg < n_nodes - 2 and k >= nodes[seg + 1]:
                seg += 1
            lo = seg
            hi = seg + 1
            t = (k - nodes[seg]) / (nodes[seg + 1] - nodes[seg])
        for i in range(lk.shape[0]):
            lk[i] = l_nodes[lo, i] * (1.0 - t) + l_nodes[hi, i] * t
        for rr in range(5):
            acc_lo = 0.0
            acc_hi = 0.0
            for i in range(n_r):
                acc_lo += big[lo, rr, i] * r_pre[k, i]
                acc_hi += big[hi, rr, i] * r_pre[k, i]
            g[rr] = acc_lo * (1.0 - t) + acc_hi * t
        _tool_pose_into(x[:, 0], kin, y_t)
        for q in range(5):
            for i in range(3):
                dx[3 * q + i] = x[q, i] - x_prev[q, i]
        for r in range(5):
            v = g[r]
            for q in range(5):
                v -= lk[5 * r + q] * x[q, 0]
            for i in range(6):
                v -= lk[25 + 6 * r + i] * y_t[i]
            for i in range(15):
                v -= lk[55 + 15 * r + i] * dx[i]
            u = u_prev[r] + du[k, r] + v
            u_r[k, r] = u
            u_prev[r] = u
        for q in range(5):
            p0 = x[q, 0]
            p1 = x[q, 1]
            p2 = x[q, 2]
            x_prev[q, 0] = p0
            x_prev[q, 1] = p1
            x_prev[q, 2] = p2
            uq = u_prev[q]
            for i in range(3):
                x[q, i] = (
                    a_axes[q, i, 0] * p0 + a_axes[q, i, 1] * p1 + a_axes[q, i, 2] * p2
                    + b_axes[q, i] * uq
                )  # fmt: skip

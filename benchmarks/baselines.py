"""Non-JAX performance baselines for the jaxfish ODE-sweep benchmark.

The system (see ``shared/CONTRACT.md``, "The model") has 17 states per trajectory::

    state = [s1, s2, rh1, rh2, th, x(6), xi(6)],  x = [z11, z12, z21, z22, v1, v2]

* ``s``   -- stimulus exosystem ``s1' = s2, s2' = -w0^2 s1`` (no sin/cos in the vector field),
  ``r1 = s1``, ``r2 = s2``;
* ``rh``, ``th`` -- adaptive identifier (estimated stimulus and ``theta_hat``);
  ``omega_hat^2 = w2 = max(-th, 0)``, ``omega_hat = w = sqrt(w2)``;
* ``x``   -- closed loop driven by ``rh1`` with the estimated frequency ``(w2, w)``;
* ``xi``  -- ideal closed loop driven by ``r1`` with the true frequency ``(w0^2, w0)``.

Integration runs over ``t in [0, T_FINAL]`` with ``T_FINAL = 30`` s, in float64.

Competitors, all taking the problem dict of :func:`sample_problem` and returning ``(n, 17)``
final states (deterministic):

* :func:`reference_final` -- scipy ``solve_ivp`` DOP853, tight tolerances (the "truth");
* :func:`scipy_final` -- the plain per-trajectory Python loop a scipy user writes;
* :func:`numba_rk4_final` -- ``@njit(parallel=True)`` fixed-step classic RK4, ``prange`` over
  trajectories;
* :func:`numba_dopri5_final` -- ``@njit(parallel=True)`` adaptive Dormand--Prince 5(4) per
  trajectory (FSAL, RMS error norm, integral/PI controller, Hairer's initial step), lands
  exactly on ``T_FINAL``; also returns step statistics;
* :func:`torchode_final` -- torchode batched Dopri5/Tsit5 on CPU with per-sample step sizes
  (``IntegralController``), evaluated only at ``T_FINAL``.

numba and torch are imported lazily, so this module imports with numpy + scipy only.

Notes from measuring on the 2-core benchmark machine (details in the baseline report):

* numba: ``prange`` with 2 threads (OpenMP layer) keeps both cores busy (CPU/wall ~1.95).
  The first call of each kernel compiles it (~8-15 s); time warm calls.
* torchode: ``torch.compile(solver)`` as in torchode's README compiles only ``forward``, which
  ``solve`` does not go through, so it is a no-op; compiling ``solver.solve`` works on CPU
  (inductor, needs a C++ compiler), costs ~30-60 s on the first call per setting and batch
  shape, then runs ~2x faster than eager. Intra-op threading barely helps on (4096, 17)
  tensors: 1 and 2 torch threads give about the same wall time.
* scipy: the vector field unpacks ``y`` to Python floats; a numpy matrix-form vector field is
  ~4x slower under CPython for this 17-state system.
"""

from __future__ import annotations

import math
import time

import numpy as np
import scipy.integrate
import scipy.linalg

__all__ = [
    "T_FINAL",
    "N_STATES",
    "STATE_NAMES",
    "X_SLICE",
    "sample_problem",
    "subset_problem",
    "initial_state",
    "reference_final",
    "scipy_final",
    "scipy_matrix_final",
    "numba_rk4_final",
    "numba_dopri5_final",
    "torchode_final",
    "numba_threads_report",
]

T_FINAL = 30.0
N_STATES = 17
STATE_NAMES = (
    ["s1", "s2", "rh1", "rh2", "th"]
    + [f"x_{k}" for k in ("z11", "z12", "z21", "z22", "v1", "v2")]
    + [f"xi_{k}" for k in ("z11", "z12", "z21", "z22", "v1", "v2")]
)
#: Slice of the closed-loop states ``x`` (indices 5..10) in the 17-state vector.
X_SLICE = slice(5, 11)

# Uniform ranges, in the column order in which they are drawn for each candidate.
_RANGES = (
    ("f_hz", 0.1, 2.05),
    ("phase", 0.0, 2.0 * math.pi),
    ("k1", 2.5, 3.8),
    ("k2", 0.4, 4.6),
    ("k3", 1.5, 4.1),
    ("tau", 0.078, 0.149),
    ("k4", 0.5, 6.0),
    ("zeta", 0.05, 1.0),
    ("gamma", 100.0, 300.0),
)
_BLOCK = 1024  # candidates drawn per rng call (fixed, so smaller n gives a prefix of larger n)
_ABSCISSA_MAX = -0.05
_AM = np.array([[-4.0, 1.0], [-4.0, -4.0]])
_THETA0 = -((2.0 * math.pi * 0.1) ** 2)


# --------------------------------------------------------------------------------------------
# Problem
# --------------------------------------------------------------------------------------------


def _ideal_closed_loop(w0, k1, k2, k3, k4, tau, zeta):
    """Batched 6x6 ideal closed-loop matrices ``A + D F - B C`` at the true frequency ``w0``."""
    m = w0.shape[0]
    A = np.zeros((m, 6, 6))
    A[:, 0, 1] = 1.0
    A[:, 1, 1] = -k3
    A[:, 2, 3] = 1.0
    A[:, 3, 2] = -(w0**2)
    A[:, 3, 3] = -2.0 * zeta * w0
    A[:, 4, 5] = 1.0
    A[:, 5, 4] = -12.0 / tau**2
    A[:, 5, 5] = -6.0 / tau
    F = np.stack([k2, k1, k4, 0 * k1, 0 * k1, 0 * k1], axis=1)  # (m, 6)
    C = F.copy()
    C[:, 5] = -12.0 * tau
    B = np.array([0.0, 1.0, 0.0, 1.0, 0.0, 0.0])
    D = np.zeros((m, 6))
    D[:, 5] = 1.0 / tau**2
    return A + D[:, :, None] * F[:, None, :] - B[None, :, None] * C[:, None, :]


def sample_problem(n: int, seed: int = 0) -> dict[str, np.ndarray]:
    """Draw ``n`` benchmark trajectories (parameters only), rejecting unstable ideal loops.

    Candidates are drawn in blocks of 1024 with ``numpy.random.default_rng(seed).random``,
    one row of 9 uniforms per candidate in the order ``f_hz, phase, k1, k2, k3, tau, k4, zeta,
    gamma`` (ranges in ``_RANGES``); a candidate is kept iff the spectral abscissa of its
    ideal 6x6 closed-loop matrix ``A + D F - B C`` (at ``w0``) is ``< -0.05``. Accepted
    candidates are kept in draw order, so ``sample_problem(m, s)`` is a prefix of
    ``sample_problem(n, s)`` for ``m <= n``.

    Returns a dict of float64 arrays of shape ``(n,)``: ``f_hz, w0, amplitude, phase, k1, k2,
    k3, k4, tau, zeta, gamma, a11, a12, a21, a22, P00, P01, P11, theta0, abscissa``. ``Am =
    [[-4, 1], [-4, -4]]``; ``P`` solves ``Am^T P + P Am = -I``; ``theta0 = -(2 pi 0.1)^2``.
    """
    rng = np.random.default_rng(seed)
    kept: list[np.ndarray] = []
    absc: list[np.ndarray] = []
    count = 0
    lo = np.array([r[1] for r in _RANGES])
    hi = np.array([r[2] for r in _RANGES])
    while count < n:
        cand = lo + (hi - lo) * rng.random((_BLOCK, len(_RANGES)))
        f_hz, _, k1, k2, k3, tau, k4, zeta, _ = cand.T
        w0 = 2.0 * math.pi * f_hz
        mats = _ideal_closed_loop(w0, k1, k2, k3, k4, tau, zeta)
        sa = np.linalg.eigvals(mats).real.max(axis=1)
        ok = sa < _ABSCISSA_MAX
        kept.append(cand[ok])
        absc.append(sa[ok])
        count += int(ok.sum())
    cand = np.concatenate(kept)[:n]
    sa = np.concatenate(absc)[:n]
    prob = {name: np.ascontiguousarray(cand[:, j]) for j, (name, _, _) in enumerate(_RANGES)}
    prob["w0"] = 2.0 * math.pi * prob["f_hz"]
    prob["amplitude"] = np.ones(n)
    P = scipy.linalg.solve_continuous_lyapunov(_AM.T, -np.eye(2))
    for name, val in (
        ("a11", _AM[0, 0]),
        ("a12", _AM[0, 1]),
        ("a21", _AM[1, 0]),
        ("a22", _AM[1, 1]),
        ("P00", P[0, 0]),
        ("P01", P[0, 1]),
        ("P11", P[1, 1]),
        ("theta0", _THETA0),
    ):
        prob[name] = np.full(n, float(val))
    prob["abscissa"] = sa
    return prob


def initial_state(problem: dict[str, np.ndarray]) -> np.ndarray:
    """Initial states ``(n, 17)``: ``s(0) = [A sin(phi), A w0 cos(phi)]``, ``rh = 0``,
    ``th = theta0``, ``x = xi = 0``."""
    A, w0, phi = problem["amplitude"], problem["w0"], problem["phase"]
    y0 = np.zeros((A.shape[0], N_STATES))
    y0[:, 0] = A * np.sin(phi)
    y0[:, 1] = A * w0 * np.cos(phi)
    y0[:, 4] = problem["theta0"]
    return y0


def subset_problem(problem: dict[str, np.ndarray], idx) -> dict[str, np.ndarray]:
    """The problem restricted to trajectories ``idx`` (same keys)."""
    idx = np.asarray(idx)
    return {k: v[idx] for k, v in problem.items()}


# Per-trajectory constants used by the compiled (numba) vector field, precomputed once.
_C_W0SQ, _C_W0, _C_K1, _C_K2, _C_K3, _C_K4 = 0, 1, 2, 3, 4, 5
_C_12TAU, _C_12TAU2, _C_6TAU, _C_1TAU2, _C_2ZETA, _C_GAMMA = 6, 7, 8, 9, 10, 11
_C_A11, _C_A12M1, _C_A21, _C_A22, _C_P01, _C_P11 = 12, 13, 14, 15, 16, 17
_N_CONST = 18


def _constants(problem: dict[str, np.ndarray]) -> np.ndarray:
    """``(n, 18)`` float64 table of derived per-trajectory constants (see ``_C_*``)."""
    p = problem
    tau = p["tau"]
    cols = [
        p["w0"] ** 2,
        p["w0"],
        p["k1"],
        p["k2"],
        p["k3"],
        p["k4"],
        12.0 * tau,
        12.0 / tau**2,
        6.0 / tau,
        1.0 / tau**2,
        2.0 * p["zeta"],
        p["gamma"],
        p["a11"],
        p["a12"] - 1.0,
        p["a21"],
        p["a22"],
        p["P01"],
        p["P11"],
    ]
    return np.ascontiguousarray(np.stack(cols, axis=1), dtype=np.float64)


# --------------------------------------------------------------------------------------------
# scipy (plain Python vector field)
# --------------------------------------------------------------------------------------------


def _make_python_rhs(c: np.ndarray):
    """Plain-Python vector field ``f(t, y)`` for one trajectory (``c``: a row of constants).

    Unpacks ``y`` to Python floats and does scalar arithmetic: for a 17-state system this is
    several times faster under CPython than numpy slicing on tiny arrays.
    """
    (w0sq, w0, k1, k2, k3, k4, t12, t12s, t6, t1s, z2, gamma,
     a11, a12m1, a21, a22, P01, P11) = (float(v) for v in c)  # fmt: skip

    def loop(z11, z12, z21, z22, v1, v2, ref, w2, w):
        u = k2 * z11 + k1 * z12 + k4 * z21
        e = ref - (u - t12 * v2)
        return (
            z12,
            -k3 * z12 + e,
            z22,
            -w2 * z21 - z2 * w * z22 + e,
            v2,
            -t12s * v1 - t6 * v2 + t1s * u,
        )

    def rhs(t, y):
        (s1, s2, rh1, rh2, th,
         x0, x1, x2, x3, x4, x5,
         q0, q1, q2, q3, q4, q5) = y.tolist()  # fmt: skip
        d1 = rh1 - s1
        d2 = rh2 - s2
        w2 = -th if th < 0.0 else 0.0
        w = math.sqrt(w2)
        return np.array(
            (
                s2,
                -w0sq * s1,
                rh2 + a11 * d1 + a12m1 * d2,
                th * s1 + a21 * d1 + a22 * d2,
                -gamma * s1 * (P01 * d1 + P11 * d2),
                *loop(x0, x1, x2, x3, x4, x5, rh1, w2, w),
                *loop(q0, q1, q2, q3, q4, q5, s1, w0sq, w0),
            )
        )

    return rhs


def _make_matrix_rhs(p: dict, j: int):
    """The paper's matrix form, as a user transcribing its equations writes it with numpy:
    `r' = S r`, identifier with `M`, `Am`, `P`, and `x' = (A(t) + D F - B C) x + B r_hat1`."""
    w0, k1, k2, k3, k4, tau, zeta, gamma = (
        float(p[k][j]) for k in ("w0", "k1", "k2", "k3", "k4", "tau", "zeta", "gamma")
    )
    S = np.array([[0.0, 1.0], [-w0 * w0, 0.0]])
    M = np.array([[0.0, 0.0], [1.0, 0.0]])
    Am = np.array([[p["a11"][j], p["a12"][j]], [p["a21"][j], p["a22"][j]]])
    P = scipy.linalg.solve_continuous_lyapunov(Am.T, -np.eye(2))
    B = np.array([0.0, 1.0, 0.0, 1.0, 0.0, 0.0])
    D = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 1.0 / tau**2])
    F = np.array([k2, k1, k4, 0.0, 0.0, 0.0])
    C = np.array([k2, k1, k4, 0.0, 0.0, -12.0 * tau])

    def A(w):
        a = np.zeros((6, 6))
        a[0, 1], a[1, 1] = 1.0, -k3
        a[2, 3], a[3, 2], a[3, 3] = 1.0, -w * w, -2.0 * zeta * w
        a[4, 5], a[5, 4], a[5, 5] = 1.0, -12.0 / tau**2, -6.0 / tau
        return a + np.outer(D, F) - np.outer(B, C)

    H_ideal = A(w0)

    def rhs(t, y):
        r, r_hat, th, x, xi = y[0:2], y[2:4], y[4], y[5:11], y[11:17]
        dr = r_hat - r
        dr_hat = M.T @ r_hat + th * (M @ r) + (Am - M.T) @ dr
        dth = -gamma * dr @ P @ (M @ r)
        w = np.sqrt(max(-th, 0.0))
        return np.concatenate(
            [S @ r, dr_hat, [dth], A(w) @ x + B * r_hat[0], H_ideal @ xi + B * r[0]]
        )

    return rhs


def scipy_matrix_final(
    problem: dict[str, np.ndarray],
    idx=None,
    method: str = "RK45",
    rtol: float = 1e-6,
    atol: float = 1e-6,
) -> np.ndarray:
    """Like `scipy_final`, with the matrix-form vector field of `_make_matrix_rhs`."""
    idx = np.arange(problem["w0"].shape[0]) if idx is None else np.asarray(idx)
    y0 = initial_state(problem)[idx]
    out = np.empty((idx.shape[0], N_STATES))
    for j, i in enumerate(idx):
        sol = scipy.integrate.solve_ivp(
            _make_matrix_rhs(problem, i), (0.0, T_FINAL), y0[j], method=method, rtol=rtol, atol=atol
        )
        if sol.status != 0:
            raise RuntimeError(f"solve_ivp failed for trajectory {i}: {sol.message}")
        out[j] = sol.y[:, -1]
    return out


def scipy_final(
    problem: dict[str, np.ndarray],
    idx=None,
    method: str = "RK45",
    rtol: float = 1e-6,
    atol: float = 1e-6,
    return_stats: bool = False,
):
    """Final states ``(len(idx), 17)`` from ``scipy.integrate.solve_ivp``, one call per
    trajectory (``idx=None``: all). With ``return_stats`` also returns a dict with per-
    trajectory ``nfev`` and ``n_steps`` (accepted steps, ``len(sol.t) - 1``)."""
    if idx is None:
        idx = np.arange(problem["w0"].shape[0])
    idx = np.asarray(idx)
    y0 = initial_state(problem)[idx]
    consts = _constants(problem)[idx]
    out = np.empty((idx.shape[0], N_STATES))
    nfev = np.zeros(idx.shape[0], dtype=np.int64)
    nacc = np.zeros(idx.shape[0], dtype=np.int64)
    for j in range(idx.shape[0]):
        sol = scipy.integrate.solve_ivp(
            _make_python_rhs(consts[j]), (0.0, T_FINAL), y0[j], method=method,
            rtol=rtol, atol=atol,
        )  # fmt: skip
        if sol.status != 0:
            raise RuntimeError(f"solve_ivp failed for trajectory {idx[j]}: {sol.message}")
        out[j] = sol.y[:, -1]
        nfev[j] = sol.nfev
        nacc[j] = sol.t.shape[0] - 1
    if return_stats:
        return out, {"nfev": nfev, "n_accepted": nacc}
    return out


def reference_final(problem: dict[str, np.ndarray], idx, rtol: float = 1e-12,
                    atol: float = 1e-12) -> np.ndarray:  # fmt: skip
    """Reference final states ``(len(idx), 17)``: scipy DOP853 per trajectory."""
    return scipy_final(problem, idx, method="DOP853", rtol=rtol, atol=atol)


# --------------------------------------------------------------------------------------------
# numba
# --------------------------------------------------------------------------------------------

_NUMBA = {}
_NUMBA_THREADS = 2


def _numba_kernels():
    """Compile (lazily, once per process) and return the numba kernels."""
    if _NUMBA:
        return _NUMBA
    import numba
    from numba import njit, prange

    numba.set_num_threads(min(_NUMBA_THREADS, numba.config.NUMBA_NUM_THREADS))

    @njit(inline="always", fastmath=False, cache=False)
    def loop(y, off, ref, w2, w, c, dy):
        z11 = y[off]
        z12 = y[off + 1]
        z21 = y[off + 2]
        z22 = y[off + 3]
        v1 = y[off + 4]
        v2 = y[off + 5]
        u = c[_C_K2] * z11 + c[_C_K1] * z12 + c[_C_K4] * z21
        e = ref - (u - c[_C_12TAU] * v2)
        dy[off] = z12
        dy[off + 1] = -c[_C_K3] * z12 + e
        dy[off + 2] = z22
        dy[off + 3] = -w2 * z21 - c[_C_2ZETA] * w * z22 + e
        dy[off + 4] = v2
        dy[off + 5] = -c[_C_12TAU2] * v1 - c[_C_6TAU] * v2 + c[_C_1TAU2] * u

    @njit(inline="always", fastmath=False, cache=False)
    def rhs(y, c, dy):
        s1 = y[0]
        s2 = y[1]
        rh1 = y[2]
        rh2 = y[3]
        th = y[4]
        d1 = rh1 - s1
        d2 = rh2 - s2
        w2 = -th if th < 0.0 else 0.0
        w = math.sqrt(w2)
        dy[0] = s2
        dy[1] = -c[_C_W0SQ] * s1
        dy[2] = rh2 + c[_C_A11] * d1 + c[_C_A12M1] * d2
        dy[3] = th * s1 + c[_C_A21] * d1 + c[_C_A22] * d2
        dy[4] = -c[_C_GAMMA] * s1 * (c[_C_P01] * d1 + c[_C_P11] * d2)
        loop(y, 5, rh1, w2, w, c, dy)
        loop(y, 11, s1, c[_C_W0SQ], c[_C_W0], c, dy)

    @njit(parallel=True, fastmath=False, cache=False)
    def rk4_kernel(y0s, consts, t1, n_steps, out):
        n = y0s.shape[0]
        m = y0s.shape[1]
        h = t1 / n_steps
        for i in prange(n):
            c = consts[i]
            y = y0s[i].copy()
            k1 = np.empty(m)
            k2 = np.empty(m)
            k3 = np.empty(m)
            k4 = np.empty(m)
            yt = np.empty(m)
            for _ in range(n_steps):
                rhs(y, c, k1)
                for j in range(m):
                    yt[j] = y[j] + 0.5 * h * k1[j]
                rhs(yt, c, k2)
                for j in range(m):
                    yt[j] = y[j] + 0.5 * h * k2[j]
                rhs(yt, c, k3)
                for j in range(m):
                    yt[j] = y[j] + h * k3[j]
                rhs(yt, c, k4)
                for j in range(m):
                    y[j] += (h / 6.0) * (k1[j] + 2.0 * (k2[j] + k3[j]) + k4[j])
            out[i] = y

    # Dormand-Prince 5(4) tableau (Dormand & Prince 1980; Hairer-Norsett-Wanner I, II.5).
    a21 = 1.0 / 5.0
    a31, a32 = 3.0 / 40.0, 9.0 / 40.0
    a41, a42, a43 = 44.0 / 45.0, -56.0 / 15.0, 32.0 / 9.0
    a51, a52, a53, a54 = 19372.0 / 6561.0, -25360.0 / 2187.0, 64448.0 / 6561.0, -212.0 / 729.0
    a61, a62, a63 = 9017.0 / 3168.0, -355.0 / 33.0, 46732.0 / 5247.0
    a64, a65 = 49.0 / 176.0, -5103.0 / 18656.0
    b1, b3, b4, b5, b6 = 35.0 / 384.0, 500.0 / 1113.0, 125.0 / 192.0, -2187.0 / 6784.0, 11.0 / 84.0
    # e = b(5th) - b(4th), applied to k1..k7
    e1, e3, e4 = 71.0 / 57600.0, -71.0 / 16695.0, 71.0 / 1920.0
    e5, e6, e7 = -17253.0 / 339200.0, 22.0 / 525.0, -1.0 / 40.0

    @njit(parallel=True, fastmath=False, cache=False)
    def dopri5_kernel(y0s, consts, t1, rtol, atol, h_init, beta, safety, fac_min, fac_max,
                      max_steps, out, n_steps_out, n_acc_out, status_out):  # fmt: skip
        n = y0s.shape[0]
        m = y0s.shape[1]
        expo1 = 0.2 - 0.75 * beta  # PI controller exponents (Hairer's DOPRI5; beta=0 -> I)
        for i in prange(n):
            c = consts[i]
            y = y0s[i].copy()
            k1 = np.empty(m)
            k2 = np.empty(m)
            k3 = np.empty(m)
            k4 = np.empty(m)
            k5 = np.empty(m)
            k6 = np.empty(m)
            k7 = np.empty(m)
            yt = np.empty(m)
            yn = np.empty(m)
            rhs(y, c, k1)
            # ---- initial step (Hairer-Norsett-Wanner I, II.4, with RMS norms) ----
            if h_init > 0.0:
                h = h_init
            else:
                d0 = 0.0
                d1 = 0.0
                for j in range(m):
                    sk = atol + rtol * abs(y[j])
                    d0 += (y[j] / sk) ** 2
                    d1 += (k1[j] / sk) ** 2
                d0 = math.sqrt(d0 / m)
                d1 = math.sqrt(d1 / m)
                if d0 < 1e-5 or d1 < 1e-5:
                    h0 = 1e-6
                else:
                    h0 = 0.01 * d0 / d1
                h0 = min(h0, t1)
                for j in range(m):
                    yt[j] = y[j] + h0 * k1[j]
                rhs(yt, c, k2)
                d2 = 0.0
                for j in range(m):
                    sk = atol + rtol * abs(y[j])
                    d2 += ((k2[j] - k1[j]) / sk) ** 2
                d2 = math.sqrt(d2 / m) / h0
                dm = max(d1, d2)
                if dm <= 1e-15:
                    h1 = max(1e-6, h0 * 1e-3)
                else:
                    h1 = (0.01 / dm) ** 0.2
                h = min(100.0 * h0, h1, t1)
            t = 0.0
            err_old = 1e-4
            n_steps = 0
            n_acc = 0
            rejected = False
            status = 0
            while t < t1:
                if n_steps >= max_steps:
                    status = 1
                    break
                last = False
                if t + h >= t1:
                    h = t1 - t
                    last = True
                for j in range(m):
                    yt[j] = y[j] + h * a21 * k1[j]
                rhs(yt, c, k2)
                for j in range(m):
                    yt[j] = y[j] + h * (a31 * k1[j] + a32 * k2[j])
                rhs(yt, c, k3)
                for j in range(m):
                    yt[j] = y[j] + h * (a41 * k1[j] + a42 * k2[j] + a43 * k3[j])
                rhs(yt, c, k4)
                for j in range(m):
                    yt[j] = y[j] + h * (a51 * k1[j] + a52 * k2[j] + a53 * k3[j] + a54 * k4[j])
                rhs(yt, c, k5)
                for j in range(m):
                    yt[j] = y[j] + h * (a61 * k1[j] + a62 * k2[j] + a63 * k3[j]
                                        + a64 * k4[j] + a65 * k5[j])  # fmt: skip
                rhs(yt, c, k6)
                for j in range(m):
                    yn[j] = y[j] + h * (b1 * k1[j] + b3 * k3[j] + b4 * k4[j]
                                        + b5 * k5[j] + b6 * k6[j])  # fmt: skip
                rhs(yn, c, k7)
                err = 0.0
                for j in range(m):
                    ej = h * (e1 * k1[j] + e3 * k3[j] + e4 * k4[j] + e5 * k5[j]
                              + e6 * k6[j] + e7 * k7[j])  # fmt: skip
                    sk = atol + rtol * max(abs(y[j]), abs(yn[j]))
                    err += (ej / sk) ** 2
                err = math.sqrt(err / m)
                n_steps += 1
                if not math.isfinite(err):
                    status = 2
                    break
                if err <= 1.0:
                    n_acc += 1
                    t = t1 if last else t + h
                    for j in range(m):
                        y[j] = yn[j]
                        k1[j] = k7[j]  # FSAL
                    if err == 0.0:
                        fac = fac_max
                    else:
                        fac = safety * err ** (-expo1) * max(err_old, 1e-4) ** beta
                        fac = min(fac_max, max(fac_min, fac))
                    if rejected:
                        fac = min(fac, 1.0)
                    err_old = err
                    rejected = False
                else:
                    fac = max(fac_min, safety * err ** (-expo1))
                    rejected = True
                h = h * fac
            out[i] = y
            n_steps_out[i] = n_steps
            n_acc_out[i] = n_acc
            status_out[i] = status

    _NUMBA.update(rhs=rhs, rk4=rk4_kernel, dopri5=dopri5_kernel, numba=numba)
    return _NUMBA


def numba_rk4_final(problem: dict[str, np.ndarray], dt: float = 0.0025) -> np.ndarray:
    """Classic fixed-step RK4 with ``n = round(T_FINAL/dt)`` steps of ``T_FINAL/n`` (numba,
    ``parallel=True``, ``prange`` over trajectories, 2 threads). Returns ``(n, 17)``."""
    k = _numba_kernels()
    y0 = initial_state(problem)
    consts = _constants(problem)
    out = np.empty_like(y0)
    k["rk4"](y0, consts, T_FINAL, int(round(T_FINAL / dt)), out)
    return out


def numba_dopri5_final(
    problem: dict[str, np.ndarray],
    rtol: float = 1e-8,
    atol: float = 1e-8,
    *,
    beta: float = 0.0,
    h0: float | None = None,
    max_steps: int = 10_000_000,
):
    """Adaptive Dormand--Prince 5(4) per trajectory (numba, ``prange`` over trajectories).

    FSAL; error norm ``RMS_j(err_j / (atol + rtol max(|y_j|, |y_new_j|)))``; step controller
    ``fac = 0.9 err^-(1/5 - 0.75 beta) err_old^beta`` clipped to ``[0.2, 10]`` (``beta=0``:
    the standard integral controller as in scipy RK45 / torchode IntegralController;
    ``beta=0.04``: Hairer's PI), no growth directly after a rejection. Initial step from
    Hairer's heuristic unless ``h0`` is given. The last step is shortened to land exactly
    on ``T_FINAL``.

    Returns ``(y_final (n, 17), stats)`` with ``stats`` a dict: per-trajectory arrays
    ``n_steps`` (accepted + rejected) and ``n_accepted``, and scalars ``mean_steps``,
    ``max_steps``, ``mean_accepted``, ``mean_rejected``, ``mean_nfev`` (``6 n_steps + 1``
    plus 1 for the initial-step heuristic).
    """
    k = _numba_kernels()
    y0 = initial_state(problem)
    consts = _constants(problem)
    n = y0.shape[0]
    out = np.empty_like(y0)
    n_steps = np.zeros(n, dtype=np.int64)
    n_acc = np.zeros(n, dtype=np.int64)
    status = np.zeros(n, dtype=np.int64)
    h_init = -1.0 if h0 is None else float(h0)
    k["dopri5"](y0, consts, T_FINAL, float(rtol), float(atol), h_init, float(beta), 0.9, 0.2,
                10.0, int(max_steps), out, n_steps, n_acc, status)  # fmt: skip
    if np.any(status != 0):
        bad = np.flatnonzero(status)
        raise RuntimeError(f"numba dopri5 failed for {bad.size} trajectories, e.g. {bad[:5]}")
    stats = {
        "n_steps": n_steps,
        "n_accepted": n_acc,
        "mean_steps": float(n_steps.mean()),
        "max_steps": int(n_steps.max()),
        "mean_accepted": float(n_acc.mean()),
        "mean_rejected": float((n_steps - n_acc).mean()),
        "mean_nfev": float(6 * n_steps.mean() + 1 + (0 if h0 is not None else 1)),
    }
    return out, stats


def numba_threads_report() -> dict:
    """Threading info for the numba kernels (layer and thread count actually in use)."""
    k = _numba_kernels()
    numba = k["numba"]
    return {
        "threading_layer": numba.threading_layer(),
        "num_threads": numba.get_num_threads(),
        "NUMBA_NUM_THREADS": numba.config.NUMBA_NUM_THREADS,
    }


# --------------------------------------------------------------------------------------------
# torchode
# --------------------------------------------------------------------------------------------


def _torch_vector_field():
    import torch

    def loop(z11, z12, z21, z22, v1, v2, ref, w2, w, p):
        u = p["k2"] * z11 + p["k1"] * z12 + p["k4"] * z21
        e = ref - (u - p["t12"] * v2)
        return [
            z12,
            e - p["k3"] * z12,
            z22,
            e - w2 * z21 - p["z2"] * w * z22,
            v2,
            p["t1s"] * u - p["t12s"] * v1 - p["t6"] * v2,
        ]

    def f(t, y, p):
        s1, s2, rh1, rh2, th = y[:, 0], y[:, 1], y[:, 2], y[:, 3], y[:, 4]
        d1 = rh1 - s1
        d2 = rh2 - s2
        w2 = torch.clamp(-th, min=0.0)
        w = torch.sqrt(w2)
        cols = [
            s2,
            -p["w0sq"] * s1,
            rh2 + p["a11"] * d1 + p["a12m1"] * d2,
            th * s1 + p["a21"] * d1 + p["a22"] * d2,
            -p["gamma"] * s1 * (p["P01"] * d1 + p["P11"] * d2),
        ]
        cols += loop(*y[:, 5:11].unbind(1), rh1, w2, w, p)
        cols += loop(*y[:, 11:17].unbind(1), s1, p["w0sq"], p["w0"], p)
        return torch.stack(cols, dim=1)

    return f


_TORCHODE_CACHE: dict = {}


def _torchode_solver(method: str, rtol: float, atol: float, compile: str):
    """Build (once per setting, cached so compiled code is reused) the torchode solve fn."""
    key = (method, float(rtol), float(atol), compile)
    if key in _TORCHODE_CACHE:
        return _TORCHODE_CACHE[key]
    import torch
    import torchode as to

    f = _torch_vector_field()
    if compile == "vf":
        f = torch.compile(f, dynamic=False)
    term = to.ODETerm(f, with_args=True)
    step = {"dopri5": to.Dopri5, "tsit5": to.Tsit5}[method](term=term)
    ctrl = to.IntegralController(atol=atol, rtol=rtol, term=term)
    solver = to.AutoDiffAdjoint(step, ctrl)
    solve = solver.solve
    if compile == "solve":
        # NB: torch.compile(solver) as in torchode's README only compiles forward(), which
        # the solver does not use; .solve then runs eagerly. Compiling the bound method works.
        solve = torch.compile(solver.solve)
    elif compile not in ("none", "vf"):
        raise ValueError(f"unknown compile mode {compile!r}")
    _TORCHODE_CACHE[key] = solve
    return solve


def torchode_final(
    problem: dict[str, np.ndarray],
    rtol: float = 1e-8,
    atol: float = 1e-8,
    *,
    method: str = "dopri5",
    compile: str = "solve",
    num_threads: int = 2,
    return_stats: bool = False,
):
    """Batched torchode solve on CPU (float64) with torchode's per-sample
    ``IntegralController`` (each sample has its own step size; the batch loop runs until the
    slowest sample is done), ``t_eval = [0, T_FINAL]`` per sample.

    ``method``: ``"dopri5"`` or ``"tsit5"``. ``compile``: ``"solve"`` (default,
    ``torch.compile(solver.solve)``; the first call per setting and batch shape compiles,
    which takes ~1 min), ``"vf"`` (``torch.compile`` of the vector field only) or ``"none"``
    (eager). Solvers are cached per ``(method, rtol, atol, compile)``.
    Returns ``(n, 17)`` final states (and a dict of numpy stats with ``return_stats``).
    """
    import torch
    import torchode as to

    torch.set_num_threads(num_threads)
    dtype = torch.float64
    c = _constants(problem)
    names = ["w0sq", "w0", "k1", "k2", "k3", "k4", "t12", "t12s", "t6", "t1s", "z2", "gamma",
             "a11", "a12m1", "a21", "a22", "P01", "P11"]  # fmt: skip
    p = {name: torch.as_tensor(c[:, j].copy(), dtype=dtype) for j, name in enumerate(names)}
    y0 = torch.as_tensor(initial_state(problem), dtype=dtype)
    n = y0.shape[0]
    t_eval = torch.tensor([0.0, T_FINAL], dtype=dtype).expand(n, 2).contiguous()
    solve = _torchode_solver(method, rtol, atol, compile)
    with torch.no_grad():
        sol = solve(to.InitialValueProblem(y0=y0, t_eval=t_eval), args=p)
    status = sol.status.cpu().numpy()
    if np.any(status != 0):
        raise RuntimeError(f"torchode failed: status codes {np.unique(status)}")
    out = sol.ys[:, -1].cpu().numpy().copy()
    if return_stats:
        st = {k: v.cpu().numpy() for k, v in sol.stats.items()}
        st["wall_iterations"] = int(st["n_steps"].max())
        return out, st
    return out


def _timeit(fn, repeats: int = 3):
    """Run ``fn`` ``repeats`` times; return ``(min, median, all)`` wall-clock seconds."""
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return min(ts), float(np.median(ts)), ts

"""Independent numpy/scipy reference for the jaxfish tracking model.

This module is the test suite's independent check of ``jaxfish``: it is written straight from the
model description in ``shared/CONTRACT.md`` and deliberately shares no code (and no formulation
choices) with the JAX implementation:

* the stimulus is evaluated directly as a sum of sines (not integrated as an exosystem),
* the ODE is integrated with ``scipy.integrate.solve_ivp`` (DOP853 by default, tight tolerances),
* the closed-loop matrix is assembled from the paper's block matrices ``A + D F - B C``,
* transfer functions are evaluated from their rational closed form,
* Pade coefficients come both from ``control.pade`` and from the classical factorial formula.

Conventions: time in seconds, frequencies in Hz at the interface and rad/s inside.

Parameter dicts (``params``) have the keys

``k1, k2, k3, k4, zeta, tau`` (closed loop), ``Am`` (2x2), ``Q`` (2x2), ``gamma`` (identifier),
``freqs_hz, amplitudes, phases`` (sequences; phases in radians), ``theta0``, ``r_hat0`` (2,),
and optionally ``x0`` (6,), ``x_ideal0`` (6,) (default zeros), ``omega_min`` (None = no projection
floor) and ``ideal_freq_hz`` (default ``freqs_hz[0]``; the frequency the ideal loop's oscillator is
tuned to).
"""

from __future__ import annotations

import math

import control
import numpy as np
from scipy.integrate import solve_ivp
from scipy.linalg import block_diag, solve_continuous_lyapunov

__all__ = [
    "pade_coefficients",
    "random_stable_params",
    "reference_P",
    "reference_closed_loop_matrix",
    "reference_closed_loop_tf",
    "reference_closed_loop_tf_fixed",
    "reference_pade",
    "reference_spectral_abscissa",
    "reference_trajectory",
]

# Indices of the 15-state ODE vector [r_hat (2), theta_hat, x (6), x_ideal (6)].
_R_HAT = slice(0, 2)
_THETA = 2
_X = slice(3, 9)
_X_IDEAL = slice(9, 15)


# --------------------------------------------------------------------------------------------------
# Adaptive identifier
# --------------------------------------------------------------------------------------------------


def reference_P(Am, Q) -> np.ndarray:
    """Solve ``Am^T P + P Am = -Q`` for ``P`` (2x2).

    scipy's ``solve_continuous_lyapunov(a, q)`` solves ``a X + X a^H = q``, hence ``a = Am^T`` and
    ``q = -Q``.
    """
    Am = np.asarray(Am, dtype=float)
    Q = np.asarray(Q, dtype=float)
    return solve_continuous_lyapunov(Am.T, -Q)


def _omega_hat(theta_hat, omega_min):
    """Frequency estimate (rad/s) from ``theta_hat`` (elementwise), honouring the floor."""
    theta_hat = np.asarray(theta_hat, dtype=float)
    floor = 0.0 if omega_min is None else float(omega_min) ** 2
    return np.sqrt(np.maximum(-theta_hat, floor))


# --------------------------------------------------------------------------------------------------
# Stimulus, evaluated directly (no exosystem)
# --------------------------------------------------------------------------------------------------


def _stimulus_arrays(params):
    """Return ``(w, A, phi)`` as float arrays; ``w`` in rad/s."""
    w = 2.0 * np.pi * np.atleast_1d(np.asarray(params["freqs_hz"], dtype=float))
    A = np.atleast_1d(np.asarray(params["amplitudes"], dtype=float))
    phi = np.atleast_1d(np.asarray(params["phases"], dtype=float))
    if not (w.shape == A.shape == phi.shape) or w.ndim != 1:
        raise ValueError("freqs_hz, amplitudes and phases must be 1-D sequences of equal length")
    return w, A, phi


def _stimulus(t, w, A, phi):
    """``r = [r1, dr1/dt]`` at time(s) ``t``; returns shape ``t.shape + (2,)``."""
    arg = np.multiply.outer(np.asarray(t, dtype=float), w) + phi
    r1 = np.sum(A * np.sin(arg), axis=-1)
    r2 = np.sum(A * w * np.cos(arg), axis=-1)
    return np.stack([r1, r2], axis=-1)


# --------------------------------------------------------------------------------------------------
# Closed loop (written out component by component, independent of the block-matrix form below)
# --------------------------------------------------------------------------------------------------


def _loop_output(x, k1, k2, k4, tau):
    """Controller output ``u`` and fish position ``y`` for state(s) ``x`` (last axis of size 6)."""
    x = np.asarray(x, dtype=float)
    u = k2 * x[..., 0] + k1 * x[..., 1] + k4 * x[..., 2]
    y = -12.0 * tau * x[..., 5] + u
    return u, y


def _loop_rhs(x, ref1, omega, k1, k2, k3, k4, zeta, tau):
    """Time derivative of the 6 loop states driven by the reference ``ref1`` (r_hat1 or r1)."""
    z11, z12, z21, z22, v1, v2 = x
    u = k2 * z11 + k1 * z12 + k4 * z21
    y = -12.0 * tau * v2 + u
    e = ref1 - y
    return np.array(
        [
            z12,
            -k3 * z12 + e,
            z22,
            -omega * omega * z21 - 2.0 * zeta * omega * z22 + e,
            v2,
            -(12.0 / tau**2) * v1 - (6.0 / tau) * v2 + u / tau**2,
        ]
    )


def reference_trajectory(
    params: dict, t_eval, *, rtol: float = 1e-10, atol: float = 1e-12, method: str = "DOP853"
) -> dict:
    """Integrate identifier + estimated loop + ideal loop (15 states) and sample at ``t_eval``.

    Integration runs from ``t = 0`` to ``t_eval[-1]``. The projection floor (``omega_min``) makes
    the right-hand side discontinuous; the adaptive step size copes with that, which is accurate
    enough for a reference. Returns a dict of numpy arrays: ``t`` (n,), ``r``, ``r_hat`` (n,2),
    ``theta_hat``, ``omega_hat`` (n,), ``x``, ``x_ideal`` (n,6), ``y``, ``y_ideal``, ``e``,
    ``e_ideal`` (n,). Raises ``RuntimeError`` if ``solve_ivp`` fails.
    """
    t_eval = np.asarray(t_eval, dtype=float)
    if t_eval.ndim != 1 or t_eval.size == 0:
        raise ValueError("t_eval must be a non-empty 1-D array")
    k1, k2, k3, k4 = (float(params[k]) for k in ("k1", "k2", "k3", "k4"))
    zeta, tau, gamma = float(params["zeta"]), float(params["tau"]), float(params["gamma"])
    Am = np.asarray(params["Am"], dtype=float)
    P = reference_P(Am, params["Q"])
    w, A, phi = _stimulus_arrays(params)
    w_ideal = 2.0 * np.pi * float(params.get("ideal_freq_hz", params["freqs_hz"][0]))
    omega_min = params.get("omega_min")
    theta_max = None if omega_min is None else -(float(omega_min) ** 2)

    # (Am - M^T) with M^T = [[0, 1], [0, 0]].
    Am_minus_MT = Am - np.array([[0.0, 1.0], [0.0, 0.0]])

    theta0 = float(params["theta0"])
    if theta_max is not None:
        theta0 = min(theta0, theta_max)
    y0 = np.concatenate(
        [
            np.asarray(params["r_hat0"], dtype=float).reshape(2),
            [theta0],
            np.asarray(params.get("x0", np.zeros(6)), dtype=float).reshape(6),
            np.asarray(params.get("x_ideal0", np.zeros(6)), dtype=float).reshape(6),
        ]
    )

    def rhs(t, s):
        r1, r2 = _stimulus(t, w, A, phi)
        r_hat = s[_R_HAT]
        theta_hat = s[_THETA]
        err = r_hat - np.array([r1, r2])
        # M^T r_hat = [r_hat2, 0]; theta_hat M r = [0, theta_hat r1].
        dr_hat = np.array([r_hat[1], theta_hat * r1]) + Am_minus_MT @ err
        # (r_hat - r)^T P M r with M r = [0, r1].
        dtheta = -gamma * (err @ P[:, 1]) * r1
        if theta_max is not None and theta_hat >= theta_max and dtheta > 0.0:
            dtheta = 0.0
        omega = float(_omega_hat(theta_hat, omega_min))
        dx = _loop_rhs(s[_X], r_hat[0], omega, k1, k2, k3, k4, zeta, tau)
        dx_ideal = _loop_rhs(s[_X_IDEAL], r1, w_ideal, k1, k2, k3, k4, zeta, tau)
        return np.concatenate([dr_hat, [dtheta], dx, dx_ideal])

    sol = solve_ivp(
        rhs, (0.0, float(t_eval[-1])), y0, method=method, t_eval=t_eval, rtol=rtol, atol=atol
    )
    if not sol.success:
        raise RuntimeError(f"solve_ivp failed: {sol.message}")

    states = sol.y.T
    r = _stimulus(sol.t, w, A, phi)
    r_hat = states[:, _R_HAT]
    theta_hat = states[:, _THETA]
    x = states[:, _X]
    x_ideal = states[:, _X_IDEAL]
    _, y = _loop_output(x, k1, k2, k4, tau)
    _, y_ideal = _loop_output(x_ideal, k1, k2, k4, tau)
    return {
        "t": sol.t,
        "r": r,
        "r_hat": r_hat,
        "theta_hat": theta_hat,
        "omega_hat": _omega_hat(theta_hat, omega_min),
        "x": x,
        "x_ideal": x_ideal,
        "y": y,
        "y_ideal": y_ideal,
        "e": r_hat[:, 0] - y,
        "e_ideal": r[:, 0] - y_ideal,
    }


# --------------------------------------------------------------------------------------------------
# Frequency domain
# --------------------------------------------------------------------------------------------------


def _tf_at(params, s, w_osc):
    """Closed-loop ``T = L / (1 + L)`` at complex ``s`` with the oscillator tuned to ``w_osc``."""
    k1, k2, k3, k4 = (float(params[k]) for k in ("k1", "k2", "k3", "k4"))
    zeta, tau = float(params["zeta"]), float(params["tau"])
    controller = (k1 * s + k2) / (s**2 + k3 * s) + k4 / (s**2 + 2.0 * zeta * w_osc * s + w_osc**2)
    delay = (s**2 - 6.0 * s / tau + 12.0 / tau**2) / (s**2 + 6.0 * s / tau + 12.0 / tau**2)
    L = controller * delay
    return L / (1.0 + L)


def reference_closed_loop_tf(params: dict, freq_hz) -> np.ndarray:
    """Ideal-loop response r1 -> y at ``s = j 2 pi f``, the oscillator tuned to each ``f`` itself.

    Vectorised over ``freq_hz``; returns a complex array of the same shape.
    """
    w = 2.0 * np.pi * np.asarray(freq_hz, dtype=float)
    return _tf_at(params, 1j * w, w)


def reference_closed_loop_tf_fixed(params: dict, freq_hz, osc_freq_hz) -> np.ndarray:
    """Ideal-loop response r1 -> y at ``s = j 2 pi freq_hz`` with the oscillator fixed at
    ``osc_freq_hz`` (the LTI response a sum of sines sees). Broadcasts both arguments."""
    w = 2.0 * np.pi * np.asarray(freq_hz, dtype=float)
    w_osc = 2.0 * np.pi * np.asarray(osc_freq_hz, dtype=float)
    return _tf_at(params, 1j * w, w_osc)


def reference_closed_loop_matrix(params: dict, omega: float) -> np.ndarray:
    """The 6x6 closed-loop matrix ``A + D F - B C`` at oscillator frequency ``omega`` (rad/s)."""
    k1, k2, k3, k4 = (float(params[k]) for k in ("k1", "k2", "k3", "k4"))
    zeta, tau = float(params["zeta"]), float(params["tau"])
    w = float(omega)
    A = block_diag(
        [[0.0, 1.0], [0.0, -k3]],
        [[0.0, 1.0], [-(w**2), -2.0 * zeta * w]],
        [[0.0, 1.0], [-12.0 / tau**2, -6.0 / tau]],
    )
    B = np.array([[0.0], [1.0], [0.0], [1.0], [0.0], [0.0]])
    D = np.array([[0.0], [0.0], [0.0], [0.0], [0.0], [1.0 / tau**2]])
    F = np.array([[k2, k1, k4, 0.0, 0.0, 0.0]])
    C = np.array([[k2, k1, k4, 0.0, 0.0, -12.0 * tau]])
    return A + D @ F - B @ C


def reference_spectral_abscissa(params: dict, omega: float) -> float:
    """Largest real part of the eigenvalues of :func:`reference_closed_loop_matrix`."""
    return float(np.max(np.linalg.eigvals(reference_closed_loop_matrix(params, omega)).real))


# --------------------------------------------------------------------------------------------------
# Pade approximation of exp(-tau s)
# --------------------------------------------------------------------------------------------------


def reference_pade(tau: float, order: int) -> tuple[np.ndarray, np.ndarray]:
    """``control.pade(tau, order)`` as float arrays, coefficients in descending powers of ``s``.

    Normalisation used by python-control (checked for 0.10.x): the denominator is monic
    (``den[0] == 1``), the numerator's leading coefficient is ``(-1)**order``, and
    ``num[-1] == den[-1]`` so the DC gain is exactly 1 (e.g. order 2:
    ``num = [1, -6/tau, 12/tau**2]``, ``den = [1, 6/tau, 12/tau**2]``).
    """
    num, den = control.pade(tau, order)
    return np.asarray(num, dtype=float), np.asarray(den, dtype=float)


def pade_coefficients(tau: float, order: int) -> tuple[np.ndarray, np.ndarray]:
    """Closed-form ``[n/n]`` Pade approximant of ``exp(-tau s)``, normalised like ``control.pade``.

    Classical formula: ``c_k = (2n-k)! n! / ((2n)! k! (n-k)!)``,
    ``N(s) = sum_k (-1)^k c_k (tau s)^k``, ``D(s) = sum_k c_k (tau s)^k``; both are divided by
    the leading denominator coefficient ``c_n tau^n`` (monic ``D``) and returned highest power
    first.
    """
    n = int(order)
    if n < 1 or tau <= 0:
        raise ValueError("pade_coefficients needs order >= 1 and tau > 0")
    c = np.array(
        [
            math.factorial(2 * n - k)
            * math.factorial(n)
            / (math.factorial(2 * n) * math.factorial(k) * math.factorial(n - k))
            for k in range(n + 1)
        ]
    )
    k = np.arange(n + 1)
    den_asc = c * tau**k
    num_asc = (-1.0) ** k * den_asc
    lead = den_asc[-1]
    return num_asc[::-1] / lead, den_asc[::-1] / lead


# --------------------------------------------------------------------------------------------------
# Random parameter draws
# --------------------------------------------------------------------------------------------------


def random_stable_params(
    rng: np.random.Generator, n: int, freq_range_hz: tuple[float, float] = (0.1, 2.05)
) -> list[dict]:
    """Draw ``n`` single-sine parameter dicts whose ideal loop is stable with margin.

    Draws with spectral abscissa at the stimulus frequency ``>= -0.05`` are rejected and redrawn,
    so every returned loop decays at least as fast as ``exp(-0.05 t)``.
    """
    out = []
    while len(out) < n:
        f = float(rng.uniform(*freq_range_hz))
        params = {
            "k1": float(rng.uniform(2.5, 3.8)),
            "k2": float(rng.uniform(0.4, 4.6)),
            "k3": float(rng.uniform(1.5, 4.1)),
            "tau": float(rng.uniform(0.078, 0.149)),
            "k4": float(rng.uniform(0.5, 6.0)),
            "zeta": float(rng.uniform(0.05, 1.0)),
            "freqs_hz": [f],
            "amplitudes": [float(rng.uniform(0.5, 2.0))],
            "phases": [float(rng.uniform(0.0, 2.0 * np.pi))],
            "Am": np.array([[-4.0, 1.0], [-4.0, -4.0]]),
            "Q": np.eye(2),
            "gamma": float(rng.uniform(100.0, 300.0)),
            "theta0": -((2.0 * np.pi * 0.1) ** 2),
            "r_hat0": np.zeros(2),
            "x0": np.zeros(6),
            "x_ideal0": np.zeros(6),
            "omega_min": None,
            "ideal_freq_hz": f,
        }
        if reference_spectral_abscissa(params, 2.0 * np.pi * f) < -0.05:
            out.append(params)
    return out

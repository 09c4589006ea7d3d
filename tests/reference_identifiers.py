"""Independent scipy implementations of the normalised and the n-frequency identifiers.

Written from the equations in the docstrings of ``jaxfish.NormalizedIdentifier`` and
``jaxfish.MultiSineIdentifier`` with numpy/scipy only: the refuge is the analytic
``sum_k A_k sin(w_k t + phi_k)`` (no exosystem), the Lyapunov matrix comes from
``scipy.linalg.solve_continuous_lyapunov``, the filter from ``numpy.poly``, the frequencies
from ``numpy.roots``, and the ODE is solved by ``solve_ivp(DOP853)``. Nothing here imports
``jaxfish``.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg
from scipy.integrate import solve_ivp

DEFAULT_THETA0 = -((2.0 * np.pi * 0.1) ** 2)


def refuge(t, freqs_hz, amplitudes, phases=None):
    """``(r1, r2)`` of ``sum_k A_k sin(2 pi f_k t + phi_k)`` and its derivative."""
    w = 2.0 * np.pi * np.atleast_1d(np.asarray(freqs_hz, float))
    a = np.atleast_1d(np.asarray(amplitudes, float))
    phi = np.zeros_like(w) if phases is None else np.atleast_1d(np.asarray(phases, float))
    arg = w * t + phi
    return np.array([np.sum(a * np.sin(arg)), np.sum(a * w * np.cos(arg))])


def normalized_trajectory(
    freqs_hz,
    amplitudes,
    t_eval,
    *,
    phases=None,
    Am=((-4.0, 1.0), (-4.0, -4.0)),
    Q=((1.0, 0.0), (0.0, 1.0)),
    gamma=1000.0,
    lambda_m=1.0,
    floor=1e-12,
    theta0=DEFAULT_THETA0,
    r_hat0=(0.0, 0.0),
    normalize=True,
    rtol=1e-10,
    atol=1e-12,
):
    """The normalised identifier: the paper's observer, ``theta_hat' = -gamma e^T P M r / m``,
    ``m' = -lambda_m (m - |r|^2 - floor)``, ``m(0) = |r(0)|^2 + floor``; with
    ``normalize=False`` the division by ``m`` is dropped (the paper's law).

    Returns a dict of ``t``, ``r`` (T, 2), ``r_hat`` (T, 2), ``theta_hat``, ``m``,
    ``omega_hat`` (rad/s) and ``P``.
    """
    Am, Q = np.asarray(Am, float), np.asarray(Q, float)
    P = scipy.linalg.solve_continuous_lyapunov(Am.T, -Q)
    mt = np.array([[0.0, 1.0], [0.0, 0.0]])  # M^T with M = [[0, 0], [1, 0]]

    def rhs(t, y):
        r_hat, theta, m = y[:2], y[2], y[3]
        r = refuge(t, freqs_hz, amplitudes, phases)
        e = r_hat - r
        dr_hat = mt @ r_hat + theta * np.array([0.0, r[0]]) + (Am - mt) @ e
        dtheta = -gamma * e @ P @ np.array([0.0, r[0]])
        if normalize:
            dtheta = dtheta / m
        dm = -lambda_m * (m - r @ r - floor)
        return np.concatenate([dr_hat, [dtheta, dm]])

    r0 = refuge(0.0, freqs_hz, amplitudes, phases)
    y0 = np.concatenate([np.asarray(r_hat0, float), [theta0, r0 @ r0 + floor]])
    t_eval = np.asarray(t_eval, float)
    sol = solve_ivp(
        rhs, (0.0, t_eval[-1]), y0, method="DOP853", rtol=rtol, atol=atol, t_eval=t_eval
    )
    if not sol.success:
        raise RuntimeError(sol.message)
    r = np.array([refuge(t, freqs_hz, amplitudes, phases) for t in t_eval])
    theta = sol.y[2]
    return {
        "t": t_eval,
        "r": r,
        "r_hat": sol.y[:2].T,
        "theta_hat": theta,
        "m": sol.y[3],
        "omega_hat": np.sqrt(np.maximum(-theta, 0.0)),
        "P": P,
    }


def multisine_frequencies(a):
    """Ascending ``sqrt(max(-Re p, 0))`` over the roots ``p`` of
    ``p^n + a_{n-1} p^{n-1} + ... + a_0``."""
    roots = np.roots(np.concatenate([[1.0], np.asarray(a, float)[::-1]]))
    return np.sort(np.sqrt(np.maximum(-roots.real, 0.0)))


def multisine_trajectory(
    freqs_hz,
    amplitudes,
    t_eval,
    *,
    phases=None,
    freqs0_hz=None,
    filter_rate=2.0,
    forgetting=0.2,
    p0=100.0,
    floor=1e-24,
    rtol=1e-10,
    atol=1e-12,
):
    """The n-frequency identifier: ``xi = r1 / (s + filter_rate)^{2n}`` in controllable
    form, ``z = xi^{(2n)}``, ``phi = -(xi_0, xi_2, ..)``, normalised least squares with
    forgetting on ``z = a^T phi``, normalised by ``m^2 = floor + phi^T phi + z^2``.

    Returns a dict of ``t``, ``xi`` (T, 2n), ``a_hat`` (T, n), ``cov`` (T, n, n) and
    ``omega_hat`` (T, n, rad/s, ascending).
    """
    n = len(np.atleast_1d(freqs_hz))
    lam = np.poly(-filter_rate * np.ones(2 * n))[::-1]  # Lambda(s) coefficients, lowest first
    c = lam[: 2 * n]
    if freqs0_hz is None:
        freqs0_hz = 0.1 * np.arange(1, n + 1)
    a0 = np.poly(-((2.0 * np.pi * np.asarray(freqs0_hz, float)) ** 2))[::-1][:n]

    def rhs(t, y):
        xi, a, cov = y[: 2 * n], y[2 * n : 3 * n], y[3 * n :].reshape(n, n)
        # Symmetrise: the covariance ODE amplifies a round-off antisymmetric part at the
        # forgetting rate (only its symmetric part is damped by the data term).
        cov = 0.5 * (cov + cov.T)
        r1 = refuge(t, freqs_hz, amplitudes, phases)[0]
        z = r1 - c @ xi
        phi = -xi[0::2]
        m2 = floor + phi @ phi + z * z
        eps = (z - a @ phi) / m2
        da = cov @ phi * eps
        dcov = forgetting * cov - np.outer(cov @ phi, cov @ phi) / m2
        return np.concatenate([np.append(xi[1:], z), da, dcov.ravel()])

    y0 = np.concatenate([np.zeros(2 * n), a0, (p0 * np.eye(n)).ravel()])
    t_eval = np.asarray(t_eval, float)
    sol = solve_ivp(
        rhs, (0.0, t_eval[-1]), y0, method="DOP853", rtol=rtol, atol=atol, t_eval=t_eval
    )
    if not sol.success:
        raise RuntimeError(sol.message)
    a_hat = sol.y[2 * n : 3 * n].T
    return {
        "t": t_eval,
        "xi": sol.y[: 2 * n].T,
        "a_hat": a_hat,
        "cov": sol.y[3 * n :].T.reshape(-1, n, n),
        "omega_hat": np.array([multisine_frequencies(a) for a in a_hat]),
    }


def lock_time(t, omega_hat, omega_ref, band):
    """First time from which all estimates stay within ``band`` (relative) of ``omega_ref``."""
    err = np.abs(np.asarray(omega_hat) - omega_ref) / omega_ref
    outside = err > band if err.ndim == 1 else np.any(err > band, axis=-1)
    idx = np.nonzero(outside)[0]
    if idx.size == 0:
        return float(t[0])
    return np.inf if idx[-1] == len(t) - 1 else float(t[idx[-1] + 1])

"""The paper's Propositions 1 and 2, checked numerically."""

import functools

import numpy as np
import pytest
from helpers import log_linear_rate

import jaxfish as jf

T1 = 40.0
# (frequency Hz, theta0): the default start, theta0 = 0, theta0 > 0 and far above/below w0^2.
CASES = [(0.55, -((2 * np.pi * 0.1) ** 2)), (0.55, 0.0), (0.55, 5.0), (1.45, 20.0), (0.25, -200.0)]


@functools.cache
def _run(freq_hz, theta0):
    model, ident = jf.TrackingModel(), jf.AdaptiveIdentifier()
    traj = jf.simulate(
        model,
        ident,
        jf.Sine(freq_hz, 1.0, 0.3),
        t1=T1,
        initial=jf.InitialState(theta0=theta0, r_hat0=(0.5, -1.0)),
        rtol=1e-11,
        atol=1e-13,
    )
    return model, ident, traj


def _identifier_error(ident, traj, w0):
    dr = np.asarray(traj.r_hat - traj.r)
    dtheta = np.asarray(traj.theta_hat) + w0**2
    return dr, dtheta


@pytest.mark.parametrize("freq_hz,theta0", CASES)
def test_proposition_1_identifier_converges_exponentially(freq_hz, theta0):
    model, ident, traj = _run(freq_hz, theta0)
    w0 = 2 * np.pi * freq_hz
    dr, dtheta = _identifier_error(ident, traj, w0)
    t = np.asarray(traj.ts)
    norm = np.sqrt(np.sum(dr**2, axis=1) + dtheta**2)
    nu = -log_linear_rate(t[t > 3], norm[t > 3])
    assert nu > 0.1, nu
    assert abs(dtheta[-1]) < 1e-6
    # The Lyapunov function of the proof, V = (dr^T P dr + dtheta^2 / gamma) / 2, never grows.
    p = np.asarray(ident.P)
    v = 0.5 * (np.einsum("ni,ij,nj->n", dr, p, dr) + dtheta**2 / float(ident.gamma))
    assert np.all(np.diff(v) <= 1e-12 * v[0]), np.max(np.diff(v))


@pytest.mark.parametrize("freq_hz,theta0", CASES)
def test_proposition_2_loop_converges_to_ideal_loop(freq_hz, theta0):
    model, ident, traj = _run(freq_hz, theta0)
    w0 = 2 * np.pi * freq_hz
    t = np.asarray(traj.ts)
    dr, dtheta = _identifier_error(ident, traj, w0)
    norm = np.sqrt(np.sum(dr**2, axis=1) + dtheta**2)
    nu = -log_linear_rate(t[t > 3], norm[t > 3])
    lam = -float(jf.spectral_abscissa(model, w0))
    assert lam > 0
    l_norm = np.linalg.norm(np.asarray(traj.l), axis=1)
    rate = -log_linear_rate(t[t > 5], l_norm[t > 5], floor=1e-10)
    assert rate >= 0.9 * min(lam, nu), (rate, lam, nu)
    assert l_norm[-1] < 1e-3 * l_norm.max()

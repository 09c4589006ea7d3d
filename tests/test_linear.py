"""Blocks and linear analysis against control.pade, scipy and analytic transfer functions."""

import control
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import assert_allclose
from helpers import default_params, modules
from reference import (
    pade_coefficients,
    random_stable_params,
    reference_closed_loop_matrix,
    reference_closed_loop_tf,
    reference_P,
    reference_spectral_abscissa,
)

import jaxfish as jf


@pytest.mark.parametrize("order", [1, 2, 3, 4, 5, 6])
@pytest.mark.parametrize("tau", [0.0918, 0.149, 1.0])
def test_pade_matches_control(order, tau):
    num_ref, den_ref = control.pade(tau, order)
    num, den = jf.PadeDelay(tau, order).polynomials()
    assert_allclose(
        np.array(num)[::-1], np.pad(num_ref, (order + 1 - len(num_ref), 0)), rtol=1e-12, atol=0
    )
    assert_allclose(np.array(den)[::-1], den_ref, rtol=1e-12, atol=0)
    # The factorial formula of the reference agrees too.
    assert_allclose(np.array(den)[::-1], pade_coefficients(tau, order)[1], rtol=1e-12, atol=0)


@pytest.mark.parametrize("order", [1, 2, 3, 6])
def test_pade_state_space_realises_transfer(order):
    delay = jf.PadeDelay(0.1, order)
    a, b, c, d = delay.state_space()
    s = 1j * 2 * np.pi * np.array([0.1, 0.55, 2.05, 7.0])
    ss = np.array(
        [
            np.asarray(c) @ np.linalg.solve(si * np.eye(order) - np.asarray(a), np.asarray(b)) + d
            for si in s
        ]
    )
    sys = control.tf(*control.pade(0.1, order))
    assert_allclose(ss, sys(s), rtol=1e-10, atol=1e-12)
    assert_allclose(delay.transfer(s), sys(s), rtol=1e-10, atol=1e-12)


def test_pade_order2_is_the_contract_form():
    tau = 0.0918
    a, b, c, d = jf.PadeDelay(tau, 2).state_space()
    assert_allclose(a, [[0, 1], [-12 / tau**2, -6 / tau]], rtol=1e-14, atol=0)
    assert_allclose(b, [0, 1 / tau**2], rtol=1e-14, atol=0)
    assert_allclose(c, [0, -12 * tau], rtol=1e-14, atol=1e-15)
    assert d == 1.0


def test_lyapunov_matches_scipy():
    rng = np.random.default_rng(0)
    for _ in range(20):
        am = rng.normal(size=(2, 2))
        am -= (np.max(np.linalg.eigvals(am).real) + rng.uniform(0.1, 3)) * np.eye(2)
        g = rng.normal(size=(2, 2))
        q = g @ g.T + 0.1 * np.eye(2)
        p = jf.AdaptiveIdentifier(am, q, 100.0).P
        assert_allclose(p, reference_P(am, q), rtol=1e-10, atol=1e-12)
        assert_allclose(am.T @ p + p @ am, -q, rtol=0, atol=1e-10)


def test_lyapunov_is_differentiable():
    am = jnp.array([[-4.0, 1.0], [-4.0, -4.0]])

    def f(a):
        return jnp.sum(jf.AdaptiveIdentifier(a, jnp.eye(2), 1.0).P ** 2)

    g = jax.grad(f)(am)
    h = 1e-6
    fd = np.zeros((2, 2))
    for i in range(2):
        for j in range(2):
            e = np.zeros((2, 2))
            e[i, j] = h
            fd[i, j] = (f(am + e) - f(am - e)) / (2 * h)
    assert_allclose(g, fd, rtol=1e-6, atol=1e-10)


@pytest.fixture(scope="module")
def params():
    return random_stable_params(np.random.default_rng(7), 8)


def test_closed_loop_matrix_and_abscissa(params):
    for p in params:
        model = modules(p)[0]
        for w in (0.5, 3.0, 12.0):
            assert_allclose(
                jf.closed_loop_matrix(model, w),
                reference_closed_loop_matrix(p, w),
                rtol=1e-13,
                atol=1e-12,
            )
            assert_allclose(
                jf.spectral_abscissa(model, w),
                reference_spectral_abscissa(p, w),
                rtol=1e-10,
                atol=1e-12,
            )


def test_frequency_response_is_analytic(params):
    freqs = np.array([0.1, 0.25, 0.55, 0.95, 1.45, 2.05])
    for p in params:
        model = modules(p)[0]
        h = jf.frequency_response(model, freqs)
        assert_allclose(h, reference_closed_loop_tf(p, freqs), rtol=1e-12, atol=0)
        # and equals C (jw I - H)^-1 B of the state space built from the blocks.
        for f, hf in zip(freqs, np.asarray(h)):
            w = 2 * np.pi * f
            a, b, c, _, _ = model.matrices(w)
            cl = np.asarray(jf.closed_loop_matrix(model, w))
            ss = np.asarray(c) @ np.linalg.solve(1j * w * np.eye(6) - cl, np.asarray(b))
            assert_allclose(ss, hf, rtol=1e-10, atol=0)


def test_batched_linear_functions_match_loops(params):
    models = [modules(p)[0] for p in params]
    stacked = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *models)
    w = jnp.linspace(0.5, 12.0, len(models))
    sa = jf.spectral_abscissa(stacked, w)
    fr = jf.frequency_response(stacked, w / (2 * np.pi))
    for i, m in enumerate(models):
        assert_allclose(sa[i], jf.spectral_abscissa(m, w[i]), rtol=1e-12, atol=1e-14)
        assert_allclose(fr[i], jf.frequency_response(m, w[i] / (2 * np.pi)), rtol=1e-13, atol=0)
    grid = jf.spectral_abscissa(models[0], jnp.array([[1.0, 2.0], [3.0, 4.0]]))
    assert grid.shape == (2, 2)


@pytest.mark.parametrize("freq_hz", [0.55, 1.45])
def test_steady_state_of_long_simulation_matches_frequency_response(freq_hz):
    model, ident, _ = modules(default_params())
    traj = jf.simulate(model, ident, jf.Sine(freq_hz, 0.7, 0.4), t1=120.0, rtol=1e-10, atol=1e-12)
    ss = traj.steady_state()
    h = complex(jf.frequency_response(model, freq_hz))
    for suffix in ("", "_ideal"):
        measured = float(ss["gain" + suffix]) * np.exp(
            1j * np.radians(float(ss["phase_deg" + suffix]))
        )
        assert abs(measured - h) / abs(h) < 1e-4, (suffix, measured, h)


# Valid inputs at the edges of the parameter space (zeta = 0, k4 = 0, omega = 0, long delays,
# batches) give numbers, checked against the analytic transfer function and the reference.


@pytest.mark.parametrize("order", [1, 2, 3, 5])
def test_undamped_oscillator_tracks_perfectly(order):
    # zeta = 0: the loop gain is infinite at the tuned frequency, so T = L / (1 + L) -> 1.
    freqs = np.array([0.05, 0.1, 0.55, 2.05, 7.0])
    h = np.asarray(jf.frequency_response(jf.TrackingModel(zeta=0.0, pade_order=order), freqs))
    assert np.all(np.isfinite(h))
    assert_allclose(h, np.ones_like(h), rtol=0, atol=1e-14)
    # and it is the limit of a vanishing damping (independent formula, Pade order 2).
    if order == 2:
        near = reference_closed_loop_tf(default_params(zeta=1e-13), freqs)
        assert_allclose(h, near, rtol=0, atol=1e-8)


@pytest.mark.parametrize("zeta", [0.0, 0.3])
def test_no_oscillator_is_the_pathway_loop(zeta):
    # k4 = 0 removes the oscillator, even undamped (whose 0 denominator is then no pole).
    freqs = np.array([0.1, 0.55, 2.05])
    h = jf.frequency_response(jf.TrackingModel(k4=0.0, zeta=zeta), freqs)
    assert_allclose(h, reference_closed_loop_tf(default_params(k4=0.0), freqs), rtol=1e-12, atol=0)


@pytest.mark.parametrize(
    "overrides", [dict(tau=20.0), dict(tau=1e-4), dict(k3=0.0), dict(k1=0.0, k2=0.0)]
)
def test_frequency_response_edges_match_reference(overrides):
    freqs = np.array([0.02, 0.1, 0.55, 2.05])
    p = default_params(**overrides)
    h = jf.frequency_response(modules(p)[0], freqs)
    assert_allclose(h, reference_closed_loop_tf(p, freqs), rtol=1e-9, atol=1e-12)


def test_frequency_response_broadcasts_batches():
    k4 = np.array([[0.0], [2.0], [9.0]])
    zeta = np.array([0.0, 0.1, 0.5, 1.0])
    freqs = np.array([0.1, 0.55, 1.45, 2.05])
    h = np.asarray(jf.frequency_response(jf.TrackingModel(k4=k4, zeta=zeta), freqs))
    assert h.shape == (3, 4)
    for i in range(3):
        for j in range(4):
            # Without an oscillator its damping is irrelevant (the reference's 0/0 is not).
            p = default_params(k4=float(k4[i, 0]), zeta=float(zeta[j]) if k4[i, 0] else 0.1)
            want = (
                1.0 if (zeta[j] == 0 and k4[i, 0] != 0) else reference_closed_loop_tf(p, freqs[j])
            )
            assert_allclose(h[i, j], want, rtol=1e-12, atol=1e-14)


@pytest.mark.parametrize(
    "overrides", [dict(zeta=0.0), dict(k4=0.0), dict(zeta=0.0, k4=0.0), dict(tau=20.0)]
)
@pytest.mark.parametrize("omega", [0.0, 2 * np.pi * 0.1, 2 * np.pi * 1.45])
def test_abscissa_edges_match_reference(overrides, omega):
    p = default_params(**overrides)
    model = modules(p)[0]
    want = reference_spectral_abscissa(p, omega)
    mat = jf.closed_loop_matrix(model, omega)
    assert_allclose(mat, reference_closed_loop_matrix(p, omega), rtol=1e-13, atol=1e-12)
    assert_allclose(jf.spectral_abscissa(model, omega), want, rtol=1e-8, atol=1e-8)
    fast = jf.spectral_abscissa_batched(model, jnp.array([omega, omega]))
    assert_allclose(fast, [want, want], rtol=1e-8, atol=1e-8)


def test_mismatched_batch_is_an_error_naming_the_argument():
    model = jf.TrackingModel(k4=np.array([1.0, 2.0, 3.0]))
    with pytest.raises(ValueError, match="freq_hz"):
        jf.frequency_response(model, np.array([0.1, 0.2]))
    with pytest.raises(ValueError, match="omega"):
        jf.closed_loop_matrix(model, np.array([1.0, 2.0]))

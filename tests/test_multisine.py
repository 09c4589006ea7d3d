"""The n-frequency identifier and the n-oscillator internal model."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import reference_identifiers as ref
from conftest import assert_allclose

import jaxfish as jf

TWO = (0.25, 0.85)
THREE = (0.15, 0.55, 1.15)


@functools.cache
def _run(freqs, t1, amplitude=1.0, phases=None):
    n = len(freqs)
    stim = jf.SumOfSines(freqs, amplitude * np.ones(n), phases)
    return jf.simulate_identifier(jf.MultiSineIdentifier(n), stim, t1)


@pytest.mark.parametrize("freqs,phases", [(TWO, (0.3, -1.0)), (THREE, (0.0, 0.7, 2.0))])
def test_matches_scipy_reference(freqs, phases):
    n = len(freqs)
    traj = _run(freqs, 40.0, phases=phases)
    want = ref.multisine_trajectory(freqs, np.ones(n), np.asarray(traj.ts), phases=phases)
    states = np.asarray(traj.states)
    assert_allclose(states[:, : 2 * n], want["xi"], rtol=0, atol=1e-8)
    a_scale = np.max(np.abs(want["a_hat"]), axis=0)
    assert_allclose(states[:, 2 * n : 3 * n] / a_scale, want["a_hat"] / a_scale, rtol=0, atol=1e-7)
    iu = np.triu_indices(n)
    assert_allclose(states[:, 3 * n :], want["cov"][:, iu[0], iu[1]], rtol=1e-7, atol=1e-7)
    assert_allclose(traj.omega_hat, want["omega_hat"], rtol=1e-7, atol=1e-9)


@pytest.mark.parametrize("freqs,t1,band", [(TWO, 120.0, 0.01), (THREE, 300.0, 0.02)])
def test_locks_on(freqs, t1, band):
    traj = _run(freqs, t1)
    w = 2 * np.pi * np.asarray(freqs)
    assert float(traj.lock_time(w, band)) < t1 / 2
    assert_allclose(traj.omega_hat[-1], w, rtol=1e-6, atol=0)
    assert np.all(np.diff(np.asarray(traj.omega_hat), axis=1) >= 0)  # ascending


@pytest.mark.slow
@pytest.mark.parametrize("freqs,t1,band", [(TWO, 120.0, 0.01), (THREE, 300.0, 0.02)])
def test_lock_time_matches_scipy_reference(freqs, t1, band):
    traj = _run(freqs, t1)
    w = 2 * np.pi * np.asarray(freqs)
    want = ref.multisine_trajectory(freqs, np.ones(len(freqs)), np.asarray(traj.ts))
    assert float(traj.lock_time(w, band)) == ref.lock_time(want["t"], want["omega_hat"], w, band)
    assert_allclose(traj.omega_hat, want["omega_hat"], rtol=1e-6, atol=1e-8)


def test_estimates_do_not_depend_on_the_amplitude():
    # Phases with r1(0) != 0, so that m^2 >> floor from t = 0 on.
    om = [
        np.asarray(_run(TWO, 40.0, amplitude=a, phases=(0.3, -1.0)).omega_hat)
        for a in (0.01, 1.0, 100.0)
    ]
    assert_allclose(om[0], om[1], rtol=1e-6, atol=1e-9)
    assert_allclose(om[2], om[1], rtol=1e-6, atol=1e-9)


def test_n1_is_its_scalar_formula():
    ident = jf.MultiSineIdentifier(1, filter_rate=1.5, forgetting=0.3)
    lam, beta, floor = 1.5, 0.3, float(ident.floor)
    rng = np.random.default_rng(1)
    for _ in range(5):
        xi0, xi1, a, p, r1, r2 = rng.normal(size=6)
        p = abs(p)
        (dxi, da, dcov) = ident.derivative((xi0, xi1), (a,), (p,), (r1, r2))
        # Lambda = (s + lam)^2; z = r1 - lam^2 xi0 - 2 lam xi1; phi = -xi0.
        z = r1 - lam**2 * xi0 - 2 * lam * xi1
        m2 = floor + xi0**2 + z**2
        eps = (z + a * xi0) / m2
        want = (xi1, z, -p * xi0 * eps, beta * p - p**2 * xi0**2 / m2)
        assert_allclose(np.stack(dxi + da + dcov), want, rtol=1e-12, atol=1e-14)
    assert_allclose(ident.omega((4.0,)), [2.0], rtol=1e-15, atol=0)
    assert_allclose(ident.omega((-4.0,)), [0.0], rtol=0, atol=0)
    traj = jf.simulate_identifier(ident, jf.Sine(0.55), 60.0)
    assert_allclose(traj.omega_hat[-1], [2 * np.pi * 0.55], rtol=1e-5, atol=0)


@pytest.mark.parametrize("n", [1, 2, 3, 4])
def test_omega_are_the_sorted_roots(n):
    rng = np.random.default_rng(n)
    ident = jf.MultiSineIdentifier(n)
    for _ in range(4):
        a = rng.normal(size=n) * 5
        assert_allclose(ident.omega(a), ref.multisine_frequencies(a), rtol=1e-10, atol=1e-10)
    w = np.sort(rng.uniform(0.5, 8.0, size=n))
    a = np.asarray(ident.coefficients(w))
    assert_allclose(a, np.poly(-(w**2))[::-1][:n], rtol=1e-12, atol=0)
    assert_allclose(ident.omega(a), w, rtol=1e-8, atol=0)
    # A batch of coefficient vectors.
    assert_allclose(ident.omega(np.stack([a, a])), np.stack([w, w]), rtol=1e-8, atol=0)


def test_oscillator_n1_is_damped_oscillator():
    one = jf.MultiOscillator(1, k4=2.5, zeta=0.3)
    ref_osc = jf.DampedOscillator(2.5, 0.3)
    z, e, w = (0.4, -1.2), 0.7, 3.1
    assert np.array_equal(
        np.stack(one.derivative(z, e, (w,))), np.stack(ref_osc.derivative(z, e, w))
    )
    assert np.array_equal(one.output(z), ref_osc.output(z))
    for got, want in zip(one.state_space([w]), ref_osc.state_space(w)):
        assert np.array_equal(got, want)
    s = 1j * np.linspace(0.1, 10, 7)
    assert np.array_equal(one.transfer(s, np.full((7, 1), w)), ref_osc.transfer(s, np.full(7, w)))


def test_oscillator_state_space_matches_derivative_and_transfer():
    osc = jf.MultiOscillator(3, k4=(1.0, 2.0, -0.5), zeta=0.2)
    w = np.array([1.0, 3.0, 7.0])
    a, b, c = (np.asarray(x) for x in osc.state_space(w))
    rng = np.random.default_rng(2)
    z, e = rng.normal(size=6), 0.8
    assert_allclose(np.stack(osc.derivative(tuple(z), e, w)), a @ z + b * e, rtol=1e-14, atol=0)
    assert_allclose(osc.output(tuple(z)), c @ z, rtol=1e-14, atol=0)
    s = 1j * np.array([0.3, 2.0, 5.0])
    want = [c @ np.linalg.solve(si * np.eye(6) - a, b) for si in s]
    assert_allclose(osc.transfer(s, w), want, rtol=1e-12, atol=0)
    assert_allclose(osc.zeta, [0.2] * 3, rtol=0, atol=0)


@pytest.mark.parametrize(
    "kwargs,err,name",
    [
        ({"n": 0}, ValueError, "n"),
        ({"n": 2.0}, TypeError, "n"),
        ({"n": True}, TypeError, "n"),
        ({"n": 2, "filter_rate": 0.0}, ValueError, "filter_rate"),
        ({"n": 2, "forgetting": -1.0}, ValueError, "forgetting"),
        ({"n": 2, "p0": np.nan}, ValueError, "p0"),
        ({"n": 2, "floor": 0.0}, ValueError, "floor"),
    ],
)
def test_identifier_bad_inputs_name_the_argument(kwargs, err, name):
    with pytest.raises(err, match=name):
        jf.MultiSineIdentifier(**kwargs)


def test_bad_initial_guesses_and_oscillator_inputs():
    ident = jf.MultiSineIdentifier(2)
    with pytest.raises(ValueError, match="theta0"):
        ident.initial_state((0.0, 1.0), theta0=(0.1,))
    with pytest.raises(ValueError, match="theta0"):
        ident.initial_state((0.0, 1.0), theta0=(0.1, -0.2))
    with pytest.raises(ValueError, match="omegas"):
        ident.coefficients([1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="a_hat"):
        ident.omega([1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="k4"):
        jf.MultiOscillator(2, k4=(1.0, 2.0, 3.0), zeta=0.1)
    with pytest.raises(ValueError, match="zeta"):
        jf.MultiOscillator(2, k4=1.0, zeta=-0.1)
    with pytest.raises(TypeError, match="k4"):
        jf.MultiOscillator(2, k4="a", zeta=0.1)
    with pytest.raises(ValueError, match="n"):
        jf.MultiOscillator(0, k4=1.0, zeta=0.1)


@pytest.mark.slow
def test_identifiers_script_json():
    import json
    import os
    import pathlib
    import subprocess
    import sys

    root = pathlib.Path(__file__).resolve().parents[1]
    env = dict(os.environ, PYTHONPATH=str(root))
    out = subprocess.run(
        [sys.executable, str(root / "scripts" / "identifiers.py"), "--json"],
        capture_output=True,
        text=True,
        env=env,
        check=True,
    )
    got = json.loads(out.stdout)
    assert got["normalized"]["max_relative_spread_t_ge_t0"] < 0.05
    assert got["normalized"]["lock_time_2pct_s"]["1.0"] <= 2.5
    assert got["n2"]["lock_time_s"] < 120 and got["n2"]["final_relative_error"] < 0.01
    assert got["n3"]["lock_time_s"] < 300 and got["n3"]["final_relative_error"] < 0.02
    for case in ("n2", "n3"):
        assert got[case]["max_abs_diff_vs_scipy_omega_hat"] < 1e-6


def test_omega_gradients_match_finite_differences():
    for n, a in (
        (2, np.array([9.0, 7.0])),
        (2, np.array([9.0, 1.0])),
        (3, np.array([5.0, 9.0, 6.0])),
        # w^2 = 1, 2, 3: the depressed cubic has q = 0 (equally spaced roots), where the
        # closed form once took a cube root at 0 and returned a NaN gradient.
        (3, np.poly(-np.array([1.0, 2.0, 3.0]))[1:][::-1].copy()),
        # p = 0: one real root and a complex pair (only one w > 0).
        (3, np.array([2.0, 0.0, 0.0])),
    ):
        ident = jf.MultiSineIdentifier(n)
        f = lambda v: jnp.sum(ident.omega(v) * jnp.arange(1.0, n + 1.0))  # noqa: E731
        g = np.asarray(jax.grad(f)(jnp.asarray(a)))
        h = 1e-6
        fd = [(f(a + h * np.eye(n)[i]) - f(a - h * np.eye(n)[i])) / (2 * h) for i in range(n)]
        assert_allclose(g, fd, rtol=1e-6, atol=1e-8)


def test_derivative_is_elementwise_over_lanes():
    ident = jf.MultiSineIdentifier(3)
    rng = np.random.default_rng(3)
    xi, a, cov, r = (rng.normal(size=(k, 4)) for k in (6, 3, 6, 2))
    batch = np.stack(sum(ident.derivative(tuple(xi), tuple(a), tuple(cov), tuple(r)), ()))
    for i in range(4):
        parts = (tuple(v[:, i]) for v in (xi, a, cov, r))
        one = np.stack(sum(ident.derivative(*parts), ()))
        assert_allclose(batch[:, i], one, rtol=1e-14, atol=1e-14)
    osc = jf.MultiOscillator(3, k4=jnp.ones((4, 3)), zeta=rng.uniform(0, 1, (4, 3)))
    w = rng.uniform(1, 5, (4, 3))
    z = rng.normal(size=(6, 4))
    got = np.stack(osc.derivative(tuple(z), r[0], w))
    for i in range(4):
        single = jf.MultiOscillator(3, k4=osc.k4[i], zeta=osc.zeta[i])
        want = np.stack(single.derivative(tuple(z[:, i]), r[0, i], w[i]))
        assert_allclose(got[:, i], want, rtol=1e-14, atol=1e-14)


@pytest.mark.parametrize("n", [1, 2, 3])
def test_divergence_bound_covers_the_converged_coefficients(n):
    """The sweep's divergence bound (relative factor 1) is at least the size of the states
    an n-frequency identifier converges to: the coefficients of prod_i (p + w_i^2)
    (numpy's `np.poly` of the roots -w_i^2), up to 8 Hz, where `w0^2` alone is not."""
    from jaxfish._sweep.kernel import _divergence_bound

    rng = np.random.default_rng(n)
    f = np.sort(rng.uniform(2.0, 8.0, (16, n)), axis=-1)
    stim = jf.SumOfSines(jnp.asarray(f), jnp.ones((16, n)))
    y0 = jnp.zeros((16, 4))
    bound = np.asarray(_divergence_bound(stim, y0, 1.0, n))
    coefficients = np.array([np.abs(np.poly(-((2 * np.pi * row) ** 2))).max() for row in f])
    assert np.all(bound >= coefficients)
    if n == 3:
        assert np.any(coefficients > 1e6 * (2 * np.pi * f.max(axis=-1)) ** 2)


def test_estimates_are_sorted_as_jnp_sort_sorts():
    """The identifier's compare-and-swap network (whose tangents the native kernel
    generates) gives exactly `jnp.sort`'s values: ties, NaN last, any few frequencies."""
    from jaxfish._multisine import _ascending

    rng = np.random.default_rng(0)
    for n in (1, 2, 3, 5):
        x = rng.standard_normal((500, n))
        x[rng.random((500, n)) < 0.1] = np.nan
        x[::7, 0] = x[::7, -1]
        np.testing.assert_array_equal(
            np.asarray(_ascending(jnp.asarray(x))), np.asarray(jnp.sort(jnp.asarray(x), axis=-1))
        )

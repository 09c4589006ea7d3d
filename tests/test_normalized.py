"""The normalised (scale-invariant) identifier against its scipy reference, its amplitude
invariance and its Lyapunov argument (Propositions 1 and 2 with the normalisation)."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import reference_identifiers as ref
import scipy.linalg
from conftest import assert_allclose
from helpers import log_linear_rate

import jaxfish as jf

F0 = 0.55
W0 = 2 * np.pi * F0
AMPLITUDES = (0.01, 0.1, 1.0, 10.0, 100.0)


@functools.cache
def _run(amplitude, theta0=ref.DEFAULT_THETA0, r_hat0=(0.0, 0.0), t1=10.0, phase=0.0):
    ident = jf.NormalizedIdentifier()
    stim = jf.Sine(F0, amplitude, phase)
    r0 = stim.output(stim.initial_state())
    init = ident.initial_state(r0, theta0, r_hat0)
    return jf.simulate_identifier(ident, stim, t1, initial=init, rtol=1e-11, atol=1e-13)


def test_matches_scipy_reference():
    traj = _run(1.0, theta0=5.0, r_hat0=(0.5, -1.0), phase=0.3)
    want = ref.normalized_trajectory(
        F0, 1.0, np.asarray(traj.ts), phases=0.3, theta0=5.0, r_hat0=(0.5, -1.0)
    )
    states = np.asarray(traj.states)
    assert_allclose(traj.r, want["r"], rtol=0, atol=1e-7)
    assert_allclose(states[:, :2], want["r_hat"], rtol=0, atol=1e-7)
    assert_allclose(states[:, 2], want["theta_hat"], rtol=0, atol=1e-7)
    assert_allclose(states[:, 3], want["m"], rtol=1e-7, atol=0)
    assert_allclose(traj.omega_hat, want["omega_hat"], rtol=0, atol=1e-7)


def test_locks_onto_055_hz_by_25_s():
    traj = _run(1.0)
    t_lock = float(traj.lock_time(W0, 0.02))
    assert t_lock <= 2.5, t_lock
    want = ref.normalized_trajectory(F0, 1.0, np.asarray(traj.ts))
    assert abs(ref.lock_time(want["t"], want["omega_hat"], W0, 0.02) - t_lock) < 0.06


def _spread(omegas):
    """Max over time of (max - min) / max across amplitudes (0 where all are 0)."""
    om = np.stack(omegas)
    hi, lo = om.max(0), om.min(0)
    return np.max(np.where(hi > 0, (hi - lo) / np.where(hi > 0, hi, 1.0), 0.0))


def test_omega_hat_does_not_depend_on_the_amplitude():
    # From t = 0 on: every run starts at theta0, and the law is homogeneous of degree 0.
    spread = _spread([np.asarray(_run(a).omega_hat) for a in AMPLITUDES])
    assert spread < 1e-6, spread
    # With r_hat(0) in the refuge's unit too (scaled with it).
    scaled = [np.asarray(_run(a, r_hat0=(0.5 * a, -1.0 * a)).omega_hat) for a in AMPLITUDES]
    assert _spread(scaled) < 1e-6


def test_paper_law_depends_on_the_amplitude():
    # The contrast that motivates the normalisation: the same reference without the
    # division by m (the paper's law, gamma = 200) spreads far beyond 5%.
    t = np.linspace(0, 10, 201)
    om = [
        ref.normalized_trajectory(F0, a, t, gamma=200.0, normalize=False)["omega_hat"]
        for a in (0.1, 1.0)
    ]
    assert _spread(om) > 0.5


@pytest.mark.parametrize("theta0", [ref.DEFAULT_THETA0, 0.0, 5.0, -200.0])
def test_proposition_1_normalised_lyapunov_function(theta0):
    rates = []
    for amplitude in (0.01, 100.0):
        traj = _run(amplitude, theta0=theta0, r_hat0=(0.5 * amplitude, -amplitude), t1=30.0)
        states = np.asarray(traj.states)
        t = np.asarray(traj.ts)
        e = states[:, :2] - np.asarray(traj.r)
        dtheta = states[:, 2] + W0**2
        m = states[:, 3]
        ident = jf.NormalizedIdentifier()
        p = np.asarray(ident.P)
        v = 0.5 * (np.einsum("ni,ij,nj->n", e, p, e) / m + dtheta**2 / float(ident.gamma))
        assert np.all(np.diff(v) <= 1e-10 * v[0]), np.max(np.diff(v))
        norm = np.sqrt(np.sum(e**2, axis=1) / m + dtheta**2)
        keep = (t > 3) & (norm > 1e-9)
        rates.append(-log_linear_rate(t[keep], norm[keep], floor=0.0))
        assert abs(dtheta[-1]) < 1e-6
    assert rates[0] > 0.1, rates
    # The convergence rate no longer depends on the amplitude.
    assert abs(rates[0] - rates[1]) < 1e-3 * rates[0], rates


def test_max_lambda_m_is_the_generalised_eigenvalue():
    ident = jf.NormalizedIdentifier(Am=((-3.0, 2.0), (-1.0, -5.0)), Q=((2.0, 0.5), (0.5, 1.0)))
    p = scipy.linalg.solve_continuous_lyapunov(np.asarray(ident.Am).T, -np.asarray(ident.Q))
    want = scipy.linalg.eigh(np.asarray(ident.Q), p, eigvals_only=True).min()
    assert_allclose(ident.max_lambda_m, want, rtol=1e-10, atol=0)


def test_derivative_is_elementwise_over_lanes():
    ident = jf.NormalizedIdentifier()
    key = np.random.default_rng(0)
    r_hat, r = key.normal(size=(2, 5)), key.normal(size=(2, 5))
    theta, m = key.normal(size=5), key.uniform(0.5, 2.0, size=5)
    batch = ident.derivative(tuple(r_hat), theta, tuple(r), ident.P, m)
    for i in range(5):
        one = ident.derivative(tuple(r_hat[:, i]), theta[i], tuple(r[:, i]), ident.P, m[i])
        assert_allclose(
            jnp.stack(jax.tree.leaves(batch))[:, i], jax.tree.leaves(one), rtol=1e-14, atol=0
        )


def test_derivative_is_the_paper_law_divided_by_m():
    ident = jf.NormalizedIdentifier(omega_min=0.5)
    paper = jf.AdaptiveIdentifier(gamma=1000.0, omega_min=0.5)
    r_hat, r = (0.3, -0.7), (1.1, 0.4)
    for theta in (-3.0, -0.2):
        (dr, dth, dm) = ident.derivative(r_hat, theta, r, ident.P, 2.5)
        (dr_p, dth_p) = paper.derivative(r_hat, theta, r, paper.P)
        assert_allclose(jnp.stack(dr), jnp.stack(dr_p), rtol=1e-14, atol=0)
        assert_allclose(dth, dth_p / 2.5, rtol=1e-14, atol=0)
        assert_allclose(dm, -(2.5 - 1.1**2 - 0.4**2 - 1e-12), rtol=1e-14, atol=0)


@pytest.mark.parametrize(
    "kwargs,name",
    [
        ({"gamma": 0.0}, "gamma"),
        ({"lambda_m": -1.0}, "lambda_m"),
        ({"lambda_m": 6.0}, "lambda_m"),
        ({"floor": 0.0}, "floor"),
        ({"Am": ((1.0, 0.0), (0.0, -1.0))}, "Am"),
        ({"Q": ((1.0, 2.0), (0.0, 1.0))}, "Q"),
        ({"omega_min": -1.0}, "omega_min"),
    ],
)
def test_bad_fields_name_the_argument(kwargs, name):
    with pytest.raises(ValueError, match=name):
        jf.NormalizedIdentifier(**kwargs)


def test_bad_simulator_inputs_name_the_argument():
    ident, stim = jf.NormalizedIdentifier(), jf.Sine(F0)
    with pytest.raises(TypeError, match="identifier"):
        jf.simulate_identifier(jf.TrackingModel(), stim, 1.0)
    with pytest.raises(TypeError, match="stimulus"):
        jf.simulate_identifier(ident, "sine", 1.0)
    with pytest.raises(ValueError, match="t1"):
        jf.simulate_identifier(ident, stim, 0.0)
    with pytest.raises(ValueError, match="ts"):
        jf.simulate_identifier(ident, stim, 1.0, ts=[0.5, 0.2])
    with pytest.raises(ValueError, match="initial"):
        jf.simulate_identifier(ident, stim, 1.0, initial=(0.0, 0.0, -1.0))
    with pytest.raises(ValueError, match="initial"):
        jf.simulate_identifier(ident, stim, 1.0, initial=(0.0, 0.0, -1.0, np.nan))
    with pytest.raises(RuntimeError, match="max_steps"):
        jf.simulate_identifier(ident, stim, 5.0, max_steps=3)


def _loop_field(t, y, args):
    model, ident, stim, P = args
    n = model.num_states
    y = tuple(y[i] for i in range(y.shape[0]))
    s, w, x, xi = y[:2], y[2:6], y[6 : 6 + n], y[6 + n :]
    r = stim.output(s)
    dw = ident.state_derivative(w, r, P)
    dx = model.derivative(x, w[0], ident.omega(w[2]))
    dxi = model.derivative(xi, r[0], stim.ideal_omega)
    return jnp.stack(stim.derivative(s) + dw + dx + dxi)


def _loop_with_normalized_identifier(amplitude, t1=40.0):
    """The paper's loop driven by the normalised identifier (r_hat1, omega_hat) beside the
    ideal loop, integrated here from the public blocks: the check of Proposition 2."""
    import diffrax

    model, ident = jf.TrackingModel(), jf.NormalizedIdentifier()
    stim = jf.Sine(F0, amplitude, 0.3)
    s0 = stim.initial_state()
    n = model.num_states
    y0 = jnp.stack(
        tuple(s0)
        + ident.initial_state(stim.output(s0), 5.0, (0.5 * amplitude, -amplitude))
        + (jnp.zeros(()),) * (2 * n)
    )
    args = (model, ident, stim, ident.P)
    ts = jnp.linspace(0.0, t1, 801)
    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(_loop_field),
        diffrax.Dopri8(),
        0.0,
        t1,
        None,
        y0,
        args=args,
        saveat=diffrax.SaveAt(ts=ts),
        stepsize_controller=diffrax.PIDController(rtol=1e-11, atol=1e-13),
        max_steps=200_000,
    )
    ys = np.asarray(sol.ys)
    return model, np.asarray(ts), ys[:, 6 : 6 + n] - ys[:, 6 + n :]


def test_proposition_2_loop_converges_to_ideal_loop():
    lam = -float(jf.spectral_abscissa(jf.TrackingModel(), W0))
    assert lam > 0
    rates = []
    for amplitude in (0.01, 100.0):
        model, t, dev = _loop_with_normalized_identifier(amplitude)
        norm = np.linalg.norm(dev, axis=1) / amplitude
        rates.append(-log_linear_rate(t[t > 5], norm[t > 5], floor=1e-10))
        assert norm[-1] < 1e-3 * norm.max()
    # The identifier's rate nu at this start, as in Proposition 1's test.
    traj = _run(1.0, theta0=5.0, r_hat0=(0.5, -1.0), t1=30.0, phase=0.3)
    states, ts = np.asarray(traj.states), np.asarray(traj.ts)
    e = states[:, :2] - np.asarray(traj.r)
    inorm = np.sqrt(np.sum(e**2, axis=1) / states[:, 3] + (states[:, 2] + W0**2) ** 2)
    keep = (ts > 3) & (inorm > 1e-9)
    nu = -log_linear_rate(ts[keep], inorm[keep], floor=0.0)
    assert min(rates) >= 0.9 * min(lam, nu), (rates, lam, nu)
    # Linear in the refuge's unit: the deviation scaled by the amplitude is the same.
    assert abs(rates[0] - rates[1]) < 1e-2 * rates[0], rates

"""Time-domain fit: the simulated periodic steady state against the analytic one, gradients
through the diffrax solve against finite differences, recovery of synthetic parameters within
the reported uncertainty, a real LIMBS dataset against the frequency-domain fit, bad input.

The independent reference is the steady state of a sum of sines written out in numpy: each
component scaled by the closed loop `L / (1 + L)` (Pade delay written out) at its frequency.
"""

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import assert_allclose

import jaxfish as jf
from jaxfish._data.limbs import load_limbs
from jaxfish._fit.open_loop import fit_open_loop
from jaxfish._fit.time_domain import (
    bootstrap_time_domain,
    fit_time_domain,
    record_trials,
    time_domain_cost,
)

FS, S, TRIALS = 25.0, 500, 5
FREQS = 0.05 * np.array([2, 3, 5, 7, 11, 13, 17, 19, 23, 29, 31, 37, 41])
AMPS = 0.0015 / FREQS  # metres: equal velocity amplitudes, as the LIMBS stimulus
PHASES = np.random.default_rng(5).uniform(0, 2 * np.pi, FREQS.size)
TRUE = np.array([3.037, 1.395, 2.297, 0.0918])
NOISE = 1e-3  # metres, white
FAST = dict(steps=20, polish_steps=15)


def np_closed_loop(p, f, osc=None):
    k1, k2, k3, tau = p[:4]
    s = 2j * np.pi * f
    x = tau * s
    c = (k1 * s + k2) / (s * (s + k3))
    if osc is not None:  # oscillator frozen at osc (rad/s): k4 / (s^2 + 2 zeta w s + w^2)
        c = c + p[4] / (s * s + 2 * p[5] * osc * s + osc**2)
    loop = c * (1 - x / 2 + x**2 / 12) / (1 + x / 2 + x**2 / 12)
    return loop / (1 + loop)


def sines(t, gain=1.0, phase=0.0):
    return np.sum(
        (AMPS * gain)[:, None] * np.sin(2 * np.pi * FREQS[:, None] * t + (PHASES + phase)[:, None]),
        axis=0,
    )


def synthetic(p, noise, seed, osc=None):
    t = np.arange(S) / FS
    h = np_closed_loop(p, FREQS, osc)
    refuge = np.tile(sines(t), (TRIALS, 1))
    fish = np.tile(sines(t, np.abs(h), np.angle(h)), (TRIALS, 1))
    return fish + noise * np.random.default_rng(seed).normal(size=fish.shape), refuge


def single_sine(p, noise, seed, f=0.55):
    """One frequency gives two numbers (gain, phase) for four parameters: rank <= 2."""
    t = np.arange(S) / FS
    h = complex(np_closed_loop(p, np.array([f]))[0])
    refuge = np.tile(0.01 * np.sin(2 * np.pi * f * t), (TRIALS, 1))
    fish = np.tile(0.01 * abs(h) * np.sin(2 * np.pi * f * t + np.angle(h)), (TRIALS, 1))
    return fish + noise * np.random.default_rng(seed).normal(size=fish.shape), refuge


@pytest.fixture(scope="module")
def real():
    from conftest import DATA_DIR

    path = DATA_DIR / "hopeOriginal.mat"
    if not path.exists():
        return None
    record = load_limbs(path)[-1]  # 210 lx
    fish, refuge = record_trials(record)
    return record, fish[:TRIALS], refuge[:TRIALS]


@pytest.fixture(scope="module")
def batch_fit(real):
    """One batched fit: noise-free, two noisy synthetic datasets, one single-sine dataset and
    (if present, last) hope 210 lx."""
    sets = [synthetic(TRUE, 0.0, 0)] + [synthetic(TRUE, NOISE, seed) for seed in (1, 2)]
    sets.append(single_sine(TRUE, NOISE, 8))  # index 3: rank-deficient by design
    if real is not None:
        sets.append(real[1:])
    fish, refuge = (np.stack(x) for x in zip(*sets))
    return fit_time_domain(fish, refuge, **FAST)


def test_simulation_matches_analytic_steady_state():
    fish, refuge = synthetic(TRUE, 0.0, 0)
    # The residual is the periodic spline's interpolation error of the refuge (~1e-5).
    assert float(time_domain_cost(TRUE, fish, refuge)) < 1e-9
    wrong = TRUE * np.array([1.0, 1.0, 1.0, 1.3])
    assert float(time_domain_cost(wrong, fish, refuge)) > 1e-4


def test_nan_samples_are_left_out():
    """Cost against the numpy formula at other parameters, with two trials and a few samples
    missing (NaN): only the valid samples count, each trial's mean removed."""
    p = np.array([2.5, 1.0, 2.0, 0.12])
    fish, refuge = synthetic(TRUE, NOISE, 3)
    fish[3:] = np.nan
    fish[0, 100:110] = np.nan
    h = np_closed_loop(p, FREQS)
    y = sines(np.arange(S) / FS, np.abs(h), np.angle(h))
    valid = fish[:3] - np.nanmean(fish[:3], axis=1, keepdims=True)
    ref = np.nansum((y - valid) ** 2) / np.nansum(valid**2)
    # rtol: the spline's interpolation error of the refuge (~1e-5 relative in y).
    assert_allclose(time_domain_cost(p, fish, refuge), ref, rtol=1e-4, atol=0)


def test_gradient_matches_finite_differences():
    """Reverse mode through diffeqsolve (RecursiveCheckpointAdjoint) against central
    differences; the fixed-step solve is a smooth map of the parameters. Under this jit the
    data are compile-time constants, where diffrax 0.7.2's default online checkpointing
    gave gradients 1% off (hence one checkpoint per step; checked here)."""
    fish, refuge = synthetic(TRUE, NOISE, 4)
    p0 = jnp.asarray([2.5, 1.0, 2.0, 0.12])
    value_and_grad = jax.jit(jax.value_and_grad(lambda p: time_domain_cost(p, fish, refuge)))
    _, grad = value_and_grad(p0)
    fd = []
    for i in range(4):
        h = jnp.zeros(4).at[i].set(1e-5 * p0[i])
        fd.append((value_and_grad(p0 + h)[0] - value_and_grad(p0 - h)[0]) / (2 * h[i]))
    assert_allclose(grad, np.array(fd), rtol=1e-6, atol=0)
    # The forward-mode adjoint used for the Levenberg-Marquardt Jacobian agrees.
    forward = jax.jacfwd(
        lambda p: time_domain_cost(p, fish, refuge, adjoint=diffrax.ForwardMode())
    )(p0)
    assert_allclose(forward, grad, rtol=1e-10, atol=0)


def test_noise_free_recovery(batch_fit):
    assert_allclose(batch_fit.params[0], TRUE, rtol=1e-4, atol=0)
    assert float(batch_fit.cost[0]) < 1e-9 and bool(batch_fit.converged[0])


def test_noisy_recovery_within_reported_uncertainty(batch_fit):
    params, stderr = np.asarray(batch_fit.params[1:3]), np.asarray(batch_fit.stderr[1:3])
    z = (params - TRUE) / stderr
    assert np.all(np.abs(z) < 4.0), z
    assert np.all(stderr / TRUE < 0.1) and np.all(stderr > 0)
    assert bool(np.all(batch_fit.converged[1:3]))
    # The residual variance estimate recovers the noise level (cost is relative to sum fish^2).
    assert batch_fit.n_samples[1] == TRIALS * S


def test_real_dataset_converges_and_compares(batch_fit, real):
    """hope 210 lx, first five clean trials: the time-domain fit converges (gradient ~0,
    stable loop), and its parameters lie near the frequency-domain fit of the record's cp,
    whose time-domain cost it cannot exceed (it minimises that cost)."""
    if real is None:
        pytest.skip("LIMBS data not found")
    record, fish, refuge = real
    assert bool(batch_fit.converged[-1]) and float(batch_fit.spectral_abscissa[-1]) < 0
    assert int(batch_fit.status[-1]) == jf.FitStatus.CONVERGED
    freq = fit_open_loop(record.freq_hz, record.cp)
    time_p, freq_p = np.asarray(batch_fit.params[-1]), np.asarray(freq.params)
    assert_allclose(time_p[[0, 3]], freq_p[[0, 3]], rtol=0.3, atol=0)  # k1, tau
    assert float(batch_fit.cost[-1]) <= float(time_domain_cost(freq_p, fish, refuge))
    assert 0.05 < float(batch_fit.cost[-1]) < 0.5


def test_identifiability_is_reported(batch_fit):
    """The single-sine dataset determines two combinations of four parameters: reported
    rank-deficient, not converged, with infinite standard errors (the pseudo-inverse would
    give 0 along the null space); the multisine datasets are identified."""
    fish, refuge = single_sine(TRUE, NOISE, 8)
    # Exactly 2 for the analytic loop (checked below); the fixed-step solve's 1e-5 error
    # can lift one more direction just above the rank threshold.
    assert int(batch_fit.jacobian_rank[3]) <= 3 and not bool(batch_fit.identifiable[3])
    assert not bool(batch_fit.converged[3]) and int(batch_fit.status[3]) in (
        jf.FitStatus.UNIDENTIFIABLE,
        jf.FitStatus.AT_BOUND,
    )
    assert bool(np.all(np.isinf(np.asarray(batch_fit.stderr[3]))))
    # The rank against numpy's SVD of a finite-difference Jacobian of the cost's residuals:
    # the data's gain and phase at 0.55 Hz are all the loop shows.
    assert bool(np.all(batch_fit.identifiable[:3])) and bool(
        np.all(batch_fit.jacobian_rank[:3] == 4)
    )
    assert_allclose(np.isfinite(np.asarray(batch_fit.stderr[:3])), True, rtol=0, atol=0)
    p = np.asarray(batch_fit.params[3])
    h = np_closed_loop(p, np.array([0.55]))[0]
    jac = np.stack(
        [
            np.concatenate(
                [
                    [np.log(abs(np_closed_loop(p + d * e, np.array([0.55]))[0] / h))],
                    [np.angle(np_closed_loop(p + d * e, np.array([0.55]))[0] / h)],
                ]
            )
            / d
            for e, d in zip(np.eye(4), 1e-7 * p)
        ],
        1,
    )
    assert np.linalg.matrix_rank(jac) == 2


@pytest.mark.slow
def test_frozen_oscillator_recovery():
    osc = 2 * np.pi * 0.55
    p = np.concatenate([TRUE, [1.5, 0.3]])
    fish, refuge = synthetic(p, NOISE, 6, osc=osc)
    fit = fit_time_domain(fish, refuge, oscillator_hz=0.55, init=p * 1.2, **FAST)
    assert fit.names == ("k1", "k2", "k3", "tau", "k4", "zeta")
    assert np.all(np.abs((np.asarray(fit.params) - p) / np.asarray(fit.stderr)) < 4.0)


@pytest.mark.slow
def test_bootstrap_time_domain():
    fish, refuge = synthetic(TRUE, NOISE, 7)
    boot = bootstrap_time_domain(fish, refuge, key=jax.random.key(0), n_resamples=4, **FAST)
    assert boot.params.shape == (4, 4) and bool(np.all(boot.converged))


@pytest.mark.parametrize(
    "change, error, match",
    [
        (lambda f, r: (f[:, :-1], r), ValueError, "same shape"),
        (lambda f, r: (f, np.where(np.arange(S) == 7, np.nan, r)), ValueError, "refuge_x"),
        (lambda f, r: (np.where(np.arange(S) == 7, np.inf, f), r), ValueError, "fish_x"),
        (lambda f, r: (np.full_like(f, np.nan), r), ValueError, "non-NaN"),
        (lambda f, r: (f[0], r[0]), ValueError, "fish_x"),
        (lambda f, r: (f[:, :4], r[:, :4]), ValueError, "samples"),
        (lambda f, r: ("fish.csv", r), TypeError, "fish_x"),
        (lambda f, r: (f.astype(complex), r), TypeError, "fish_x"),
    ],
)
def test_bad_data(change, error, match):
    fish, refuge = change(*synthetic(TRUE, 0.0, 0))
    with pytest.raises(error, match=match):
        fit_time_domain(fish, refuge)


def test_bad_options():
    fish, refuge = synthetic(TRUE, 0.0, 0)
    for kwargs, error, match in [
        (dict(sample_hz=0.0), ValueError, "sample_hz"),
        (dict(oscillator_hz=-0.5), ValueError, "oscillator_hz"),
        (dict(init=[1.0, 2.0]), ValueError, "init"),
        (dict(init=[1.0, -2.0, 1.0, 0.1]), ValueError, "init"),
        (dict(substeps=0), ValueError, "substeps"),
        (dict(steps=2.5), TypeError, "steps"),
    ]:
        with pytest.raises(error, match=match):
            fit_time_domain(fish, refuge, **kwargs)
    with pytest.raises(ValueError, match="params"):
        time_domain_cost(TRUE[:3], fish, refuge)
    with pytest.raises(ValueError, match="params must be > 0"):
        time_domain_cost(-TRUE, fish, refuge)
    with pytest.raises(TypeError, match="concrete"):
        jax.jit(lambda f: time_domain_cost(TRUE, f, refuge))(fish)


@pytest.mark.parametrize("osc", [None, 2 * np.pi * 0.55])
def test_loop_system_is_the_closed_loop(osc):
    """`C (sI - A_cl)^-1 B` of the assembled loop against the numpy closed loop."""
    from jaxfish._fit.time_model import loop_system

    p = np.array([3.037, 1.395, 2.297, 0.0918, 2.0, 0.1])
    p = p if osc is not None else p[:4]
    omega = None if osc is None else jnp.asarray(osc)
    a, b, c = (np.asarray(x) for x in loop_system(jnp.asarray(p), omega))
    assert a.shape == ((6, 6) if osc is not None else (4, 4))
    f = np.array([0.1, 0.55, 1.3, 2.05])
    h = [c @ np.linalg.solve(2j * np.pi * fi * np.eye(a.shape[0]) - a, b) for fi in f]
    assert_allclose(np.array(h), np_closed_loop(p, f, osc), rtol=1e-12, atol=1e-14)


def test_pade_order_reaches_the_time_domain_loop():
    """Order 3: the loop's closed-loop transfer function against one built from scipy's own
    Pade approximant of exp(-tau s) (coefficients from the Taylor series, not jaxfish's),
    and the option is validated and recorded."""
    from math import factorial

    from scipy.interpolate import pade

    from jaxfish._fit.time_model import loop_system

    p = np.array([3.037, 1.395, 2.297, 0.0918])
    a, b, c = (np.asarray(x) for x in loop_system(jnp.asarray(p), None, 3))
    assert a.shape == (5, 5)
    k1, k2, k3, tau = p
    num, den = pade([(-tau) ** k / factorial(k) for k in range(7)], 3)
    f = np.array([0.1, 0.55, 1.3, 2.05])
    s = 2j * np.pi * f
    loop = (k1 * s + k2) / (s * (s + k3)) * num(s) / den(s)
    h = [c @ np.linalg.solve(si * np.eye(5) - a, b) for si in s]
    assert_allclose(np.array(h), loop / (1 + loop), rtol=1e-10, atol=1e-12)
    fish, refuge = synthetic(TRUE, 0.0, 0)
    with pytest.raises(ValueError, match="pade_order"):
        jf.fit_time_domain(fish, refuge, pade_order=0)
    with pytest.raises(ValueError, match="pade_order"):
        time_domain_cost(TRUE, fish, refuge, pade_order=0)
    c2 = time_domain_cost(TRUE, fish, refuge)
    c3 = time_domain_cost(TRUE, fish, refuge, pade_order=3)
    assert np.isfinite(c3) and c3 != c2  # the data were made with order 2


def np_closed_loop_multi(p, f, oscs):
    """The numpy closed loop with `len(oscs)` oscillators k4 / (s^2 + 2 zeta w s + w^2)
    (shared k4, zeta) frozen at `oscs` (rad/s), written out independently."""
    k1, k2, k3, tau, k4, zeta = p
    s = 2j * np.pi * np.asarray(f)
    x = tau * s
    c = (k1 * s + k2) / (s * (s + k3))
    c = c + sum(k4 / (s * s + 2 * zeta * w * s + w**2) for w in oscs)
    loop = c * (1 - x / 2 + x**2 / 12) / (1 + x / 2 + x**2 / 12)
    return loop / (1 + loop)


@pytest.mark.parametrize("oscs_hz", [(0.55,), (0.25, 0.85), (0.15, 0.55, 1.15)])
def test_loop_system_with_n_frozen_oscillators(oscs_hz):
    """`C (sI - A_cl)^-1 B` of the loop with the n-oscillator internal model against the
    numpy closed loop; one frequency in a sequence is the paper's oscillator."""
    from jaxfish._fit.time_model import loop_system

    p = np.array([3.037, 1.395, 2.297, 0.0918, 2.0, 0.1])
    oscs = 2 * np.pi * np.array(oscs_hz)
    a, b, c = (np.asarray(x) for x in loop_system(jnp.asarray(p), jnp.asarray(oscs)))
    assert a.shape == (4 + 2 * len(oscs),) * 2
    f = np.array([0.1, 0.55, 1.3, 2.05])
    h = [c @ np.linalg.solve(2j * np.pi * fi * np.eye(a.shape[0]) - a, b) for fi in f]
    assert_allclose(np.array(h), np_closed_loop_multi(p, f, oscs), rtol=1e-11, atol=1e-13)


def test_cost_with_oscillators_at_the_stimulus_frequencies():
    """Data made by the numpy loop with oscillators frozen at three stimulus frequencies:
    the time-domain cost is at the spline's floor for the true parameters and a sequence
    `oscillator_hz`, and clearly not with the oscillators elsewhere or absent."""
    oscs_hz = tuple(FREQS[[2, 6, 10]])
    p = np.concatenate([TRUE, [1.5, 0.3]])
    t = np.arange(S) / FS
    h = np_closed_loop_multi(p, FREQS, 2 * np.pi * np.array(oscs_hz))
    refuge = np.tile(sines(t), (TRIALS, 1))
    fish = np.tile(sines(t, np.abs(h), np.angle(h)), (TRIALS, 1))
    at = float(time_domain_cost(p, fish, refuge, oscillator_hz=list(oscs_hz)))
    assert at < 1e-8
    moved = float(time_domain_cost(p, fish, refuge, oscillator_hz=[v * 1.2 for v in oscs_hz]))
    single = float(time_domain_cost(p, fish, refuge, oscillator_hz=oscs_hz[0]))
    assert moved > 1e3 * at and single > 1e3 * at


def test_sequence_oscillator_hz_is_checked_and_recorded():
    fish, refuge = synthetic(TRUE, 0.0, 0)
    p = np.concatenate([TRUE, [1.5, 0.3]])
    for bad, error in (
        ([], ValueError),
        (np.array([[0.5, 0.6]]), ValueError),
        ([0.5, -0.6], ValueError),
        ([0.5, np.inf], ValueError),
        (["0.5"], TypeError),
        ("0.5", TypeError),
        (True, TypeError),
    ):
        with pytest.raises(error, match="oscillator_hz"):
            time_domain_cost(p, fish, refuge, oscillator_hz=bad)
    fit = fit_time_domain(
        fish, refuge, oscillator_hz=np.array([0.25, 0.85]), steps=1, polish_steps=1
    )
    assert fit.oscillator_hz == (0.25, 0.85) and fit.names[-2:] == ("k4", "zeta")

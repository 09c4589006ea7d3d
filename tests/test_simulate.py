"""`jf.simulate` against an independent scipy DOP853 reference driven by sin/cos."""

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import assert_allclose
from helpers import default_params, modules
from reference import random_stable_params, reference_trajectory

import jaxfish as jf

T1 = 20.0


@pytest.fixture(scope="module")
def random_sets():
    """Ten random stable parameter sets (0.1-2.05 Hz) and their reference trajectories."""
    params = random_stable_params(np.random.default_rng(20261213), 10)
    ts = np.linspace(0.0, T1, 401)
    return [(p, reference_trajectory(p, ts, rtol=1e-10, atol=1e-12)) for p in params]


def _simulate(p, ts, **kw):
    return jf.simulate(
        *modules(p), t1=ts[-1], ts=ts, initial=jf.InitialState(theta0=p["theta0"]), **kw
    )


def test_matches_reference_on_random_sets(random_sets):
    worst = {"theta_hat": 0.0, "y": 0.0, "y_ideal": 0.0}
    for p, ref in random_sets:
        traj = _simulate(p, ref["t"], rtol=1e-10, atol=1e-12)
        for name in worst:
            err = np.max(np.abs(np.asarray(getattr(traj, name)) - ref[name]))
            worst[name] = max(worst[name], err)
        assert_allclose(traj.r, ref["r"], rtol=1e-8, atol=1e-8)
        assert_allclose(traj.x, ref["x"], rtol=0, atol=1e-6)
    print("max abs error vs DOP853:", worst)
    assert max(worst.values()) < 1e-6, worst


# Tolerance on y over 20 s, set by each solver's order at the chosen step control.
SOLVERS = [
    (diffrax.Tsit5(), dict(rtol=1e-10, atol=1e-12), 1e-6),
    (diffrax.Dopri5(), dict(rtol=1e-10, atol=1e-12), 1e-6),
    (diffrax.Dopri8(), dict(rtol=1e-11, atol=1e-13), 1e-7),
    (diffrax.Bosh3(), dict(rtol=1e-9, atol=1e-11), 1e-5),
    (diffrax.Tsit5(), dict(stepsize_controller=diffrax.ConstantStepSize(), dt0=0.002), 1e-7),
    (diffrax.Dopri8(), dict(stepsize_controller=diffrax.ConstantStepSize(), dt0=0.01), 1e-6),
]


@pytest.mark.parametrize("solver,kw,atol", SOLVERS, ids=lambda v: type(v).__name__)
def test_solvers(random_sets, solver, kw, atol):
    p, ref = random_sets[0]
    traj = _simulate(p, ref["t"], solver=solver, **kw)
    for name in ("theta_hat", "y", "y_ideal", "e"):
        assert_allclose(getattr(traj, name), ref[name], rtol=atol, atol=atol, err_msg=name)


@pytest.mark.parametrize("dtype,atol", [(jnp.float64, 1e-6), (jnp.float32, 2e-3)])
def test_dtypes(random_sets, dtype, atol):
    p, ref = random_sets[1]
    rtol = 1e-10 if dtype == jnp.float64 else 1e-5
    traj = _simulate(p, ref["t"], rtol=rtol, atol=rtol * 1e-2, dtype=dtype)
    assert traj.y.dtype == dtype
    assert_allclose(traj.y, ref["y"], rtol=0, atol=atol)
    assert_allclose(traj.theta_hat, ref["theta_hat"], rtol=0, atol=atol * 10)


def test_sum_of_sines_and_projection_floor():
    p = default_params(
        freqs_hz=[0.15, 0.55, 1.15],
        amplitudes=[0.6, 1.0, 0.3],
        phases=[0.2, 1.0, -0.5],
        ideal_freq_hz=0.55,
        omega_min=2 * np.pi * 0.3,
    )
    ts = np.linspace(0.0, 15.0, 301)
    ref = reference_trajectory(p, ts)
    traj = _simulate(p, ts, rtol=1e-10, atol=1e-12)
    # The switched update can overshoot the floor within one step; omega_hat cannot.
    assert float(jnp.max(traj.theta_hat)) <= -(p["omega_min"] ** 2) + 1e-6
    assert float(jnp.min(traj.omega_hat)) >= p["omega_min"] * (1 - 1e-15)
    for name in ("r", "theta_hat", "omega_hat", "y", "y_ideal"):
        assert_allclose(getattr(traj, name), ref[name], rtol=0, atol=1e-6, err_msg=name)


def test_vmap_matches_python_loop():
    """A vmapped simulate over frequencies and gains equals one call per system."""
    model, ident, _ = modules(default_params())
    freqs = jnp.array([0.25, 0.55, 1.45])
    k4s = jnp.array([1.0, 2.0, 3.0])

    def run(f, k4):
        m = jf.TrackingModel(model.k1, model.k2, model.k3, k4, model.zeta, model.tau)
        return jf.simulate(m, ident, jf.Sine(f), t1=5.0, ts=jnp.linspace(0, 5.0, 51)).y

    batched = jax.vmap(run)(freqs, k4s)
    for i in range(3):
        # Equal up to the solver tolerance (vectorised and scalar code round differently).
        assert_allclose(batched[i], run(freqs[i], k4s[i]), rtol=1e-7, atol=1e-8)


def test_jit_and_trajectory_fields():
    model, ident, stim = modules(default_params())
    traj = jax.jit(lambda m: jf.simulate(m, ident, stim, t1=3.0))(model)
    n = 301
    assert traj.ts.shape == (n,) and traj.x.shape == (n, 6) and traj.r_hat.shape == (n, 2)
    assert bool(traj.success)
    # The signals are consistent with each other.
    assert_allclose(traj.e, traj.r_hat[:, 0] - traj.y, rtol=0, atol=1e-12)
    assert_allclose(traj.e_ideal, traj.r[:, 0] - traj.y_ideal, rtol=0, atol=1e-12)
    assert_allclose(traj.omega_hat, np.sqrt(np.maximum(-traj.theta_hat, 0)), rtol=0, atol=1e-12)
    assert_allclose(traj.r, stim.signal(traj.ts), rtol=0, atol=1e-8)


def test_failure_is_reported():
    model, ident, stim = modules(default_params())
    with pytest.raises(RuntimeError, match="max_steps"):
        jf.simulate(model, ident, stim, t1=30.0, run=jf.RunSettings(max_steps=10))


def test_steady_state_window_from_first_sample_and_nan_on_failure():
    """A `ts` starting at 25 s: the window holds whole periods of the sampled span (it used
    to reach back before the first sample and fit 8.25 periods); a failed solve gives NaN."""
    model, ident, stim = jf.TrackingModel(), jf.AdaptiveIdentifier(), jf.Sine(0.55)
    traj = jf.simulate(model, ident, stim, t1=40.0, ts=jnp.linspace(25.0, 40.0, 1501))
    h = complex(jf.frequency_response(model, 0.55))
    ss = traj.steady_state()
    assert float(ss["gain_ideal"]) == pytest.approx(abs(h), rel=1e-4)
    assert float(ss["phase_deg_ideal"]) == pytest.approx(np.degrees(np.angle(h)), abs=0.02)
    failed = jax.jit(
        lambda m: jf.simulate(m, ident, stim, t1=30.0, run=jf.RunSettings(max_steps=10))
    )(model)
    assert not bool(failed.success)
    with pytest.warns(RuntimeWarning, match="solve failed"):
        assert np.isnan(float(failed.steady_state()["gain"]))
    with pytest.warns(RuntimeWarning, match="solve failed"):
        assert np.isnan(float(failed.convergence_time()))

"""The phase-locked-loop member of the family (`jf.PLLIdentifier`, the enhanced PLL of
Karimi-Ghartemani & Iravani 2004): against the independent scipy implementation of
`reference_identifiers.py`, its documented lock-on, amplitude (unit) invariance of the
normalised law, `jf.sweep` on both engines against `jf.simulate`, the native code
generator's C for its field against JAX, and its input checks."""

import functools
import shutil
import warnings

import diffrax
import numpy as np
import pytest
import reference_identifiers as ref
from conftest import assert_allclose

import jaxfish as jf

F_LOCK = 0.55
W_LOCK = 2 * np.pi * F_LOCK
has_cc = shutil.which("gcc") is not None or shutil.which("cc") is not None


@functools.cache
def _loop(amplitude=1.0, t1=20.0, **options):
    ts = np.linspace(0.0, t1, 201)
    traj = jf.simulate(
        jf.TrackingModel(),
        jf.PLLIdentifier(**options),
        jf.Sine(F_LOCK, amplitude),
        t1=t1,
        ts=tuple(ts),
        solver=diffrax.Dopri8(),
        rtol=1e-12,
        atol=1e-14,
    )
    return traj, ts


@pytest.mark.parametrize(
    "amplitude,options",
    [(1.0, {}), (3.0, dict(normalized=True)), (1.0, dict(track_estimate=True, mu2=20.0))],
)
def test_pll_loop_matches_scipy_reference(amplitude, options):
    traj, ts = _loop(amplitude, **options)
    want = ref.full_loop_trajectory("pll", F_LOCK, amplitude, ts, rtol=1e-12, atol=1e-14, **options)
    n = 4 if options.get("normalized") else 3
    assert traj.identifier_state.shape == (201, n)
    # The states (A, omega, phi), the loop and the ideal loop, to ~1e-7 (phi grows to
    # about 70 rad by t1, so its error is the solvers' relative error times 70).
    assert_allclose(traj.omega_hat, want["omega_hat"], rtol=0, atol=1e-8)
    assert_allclose(traj.x, want["x"], rtol=0, atol=1e-8 * amplitude)
    assert_allclose(traj.x_ideal, want["x_ideal"], rtol=0, atol=1e-8 * amplitude)
    alone = ref.pll_trajectory(F_LOCK, amplitude, ts, **options_of(options))
    for i, key in enumerate(("A", "w", "phi")):
        assert_allclose(traj.identifier_state[:, i], alone[key], rtol=0, atol=1e-7 * max(1, i))
    # r_hat is the PLL's sinusoid and its derivative at lock; no theta_hat in this design.
    a, w, phi = (alone[k] for k in ("A", "w", "phi"))
    assert_allclose(traj.r_hat[:, 0], a * np.sin(phi), rtol=0, atol=1e-7 * amplitude)
    assert_allclose(traj.r_hat[:, 1], a * w * np.cos(phi), rtol=0, atol=1e-6 * amplitude)
    assert np.all(np.isnan(traj.theta_hat))


def options_of(options):
    """The identifier-alone reference's options (it has no loop to track anything)."""
    return {k: v for k, v in options.items() if k != "track_estimate"}


def test_defaults_lock_onto_0p55_hz_in_a_few_seconds():
    traj, _ = _loop(1.0, t1=20.0)
    t_lock = float(traj.convergence_time(0.02))
    assert 0.5 < t_lock <= 5.0, t_lock
    assert abs(float(traj.omega_hat[-1]) - W_LOCK) < 1e-6 * W_LOCK
    # At lock y = u exactly (e = 0): the amplitude estimate is the stimulus amplitude.
    assert abs(float(traj.identifier_state[-1, 0]) - 1.0) < 1e-6
    # The loop converges onto its ideal loop (at the loop's own, slower, rate).
    late = np.max(np.abs(np.asarray(traj.l)[-20:]))
    assert late < 0.01 * np.max(np.abs(traj.x_ideal)) and late < 0.05 * np.max(np.abs(traj.l))
    # The same lock-on from the scipy reference alone (not a property of jaxfish's solve).
    alone = ref.pll_trajectory(F_LOCK, 1.0, np.linspace(0, 20, 2001))
    t_ref = ref.lock_time(alone["t"], alone["omega_hat"], W_LOCK, 0.02)
    assert abs(t_ref - t_lock) <= 0.11, (t_ref, t_lock)
    ident = jf.PLLIdentifier()
    assert_allclose(ident.natural_frequency, 2.5, rtol=1e-15, atol=0)
    assert_allclose(ident.damping, 1.25, rtol=1e-15, atol=0)


def test_normalized_law_is_unit_invariant_and_the_published_law_is_not():
    norm = [_loop(a, normalized=True)[0] for a in (0.01, 1.0, 100.0)]
    for t in norm:
        # omega and phi do not depend on the unit; A and s scale with it.
        assert_allclose(t.identifier_state[:, 1:3], norm[1].identifier_state[:, 1:3], rtol=1e-7,
                        atol=1e-7)  # fmt: skip
    a = [float(t.identifier_state[0, 3]) for t in norm]
    assert_allclose(a, np.array([0.01, 1.0, 100.0]) * 5.5, rtol=1e-12, atol=0)
    assert float(norm[0].convergence_time(0.02)) <= 5.0
    # The published law at a tenth of the amplitude is a loop sqrt(10) slower, and its
    # lock-on differs; with mu2 scaled by 1 / amplitude it is the unit-amplitude run.
    small = _loop(0.1)[0]
    assert np.max(np.abs(small.omega_hat - _loop(1.0)[0].omega_hat)) > 0.1
    scaled = _loop(0.1, mu2=125.0)[0]
    assert_allclose(scaled.omega_hat, _loop(1.0)[0].omega_hat, rtol=0, atol=1e-7)


def _sweep_against_simulate(engine_name, identifier):
    freqs = np.array([0.35, 0.55, 0.95, 1.55])
    t1 = 40.0
    res = jf.sweep(
        jf.TrackingModel(), identifier, jf.Sine(freqs), t1=t1, progress=False, rtol=1e-10,
        atol=1e-12, engine=engine_name, method="dopri8",
    )  # fmt: skip
    assert res.engine == engine_name
    assert np.all(np.asarray(res.status) == int(jf.SweepStatus.OK)), res.status
    for i, f in enumerate(freqs):
        one = jf.simulate(
            jf.TrackingModel(), identifier, jf.Sine(f), t1=t1, ts=tuple(np.linspace(0, t1, 4001)),
            solver=diffrax.Dopri8(), rtol=1e-12, atol=1e-14,
        )  # fmt: skip
        assert_allclose(res.omega_hat_final[i], one.omega_hat[-1], rtol=1e-8, atol=0)
        assert_allclose(res.x_final[i], one.x[-1], rtol=0, atol=1e-7)
        assert_allclose(res.r_hat_final[i], one.r_hat[-1], rtol=0, atol=1e-6)
        g = one.steady_state(0.5)
        assert_allclose(res.gain[i], g["gain"], rtol=1e-5, atol=0)
        assert_allclose(res.phase_deg[i], g["phase_deg"], rtol=0, atol=1e-3)
        assert res.convergence_time[i] <= 15.0
    assert np.all(np.isnan(np.asarray(res.theta_hat_final)))
    return res


def test_sweep_xla_matches_simulate():
    _sweep_against_simulate("xla", jf.PLLIdentifier())


@pytest.mark.skipif(not has_cc, reason="no C compiler")
def test_sweep_native_matches_simulate_and_xla():
    ident = jf.PLLIdentifier(normalized=True)
    # The native code generator has C for every primitive of the PLL: a fallback to XLA
    # (a RuntimeWarning naming the primitive) fails the test.
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        res = _sweep_against_simulate("native", ident)
    assert res.engine == "native"


def test_inputs_are_checked_naming_them():
    for name in ("mu1", "mu2", "mu3"):
        with pytest.raises(ValueError, match=name):
            jf.PLLIdentifier(**{name: 0.0})
        with pytest.raises(ValueError, match=name):
            jf.PLLIdentifier(**{name: np.nan})
        with pytest.raises(TypeError, match=name):
            jf.PLLIdentifier(**{name: "fast"})
    with pytest.raises(ValueError, match="floor"):
        jf.PLLIdentifier(floor=0.1)  # only with the normalised law
    with pytest.raises(ValueError, match="floor"):
        jf.PLLIdentifier(normalized=True, floor=-1.0)
    for name in ("normalized", "track_estimate"):
        with pytest.raises(TypeError, match=name):
            jf.PLLIdentifier(**{name: 1})
    with pytest.raises(ValueError, match="PLLIdentifier"):
        jf.PLLIdentifier(mu1=np.ones(2), mu2=np.ones(3))
    model, stim = jf.TrackingModel(), jf.Sine(F_LOCK)
    with pytest.raises(ValueError, match="theta0"):
        jf.simulate(model, jf.PLLIdentifier(), stim, t1=1.0, initial=jf.InitialState(theta0=-0.1))
    with pytest.raises(ValueError, match="theta0"):
        jf.simulate(
            model, jf.PLLIdentifier(), stim, t1=1.0, initial=jf.InitialState(theta0=(0.1, 0.2))
        )
    with pytest.raises(ValueError, match="r_hat0"):
        jf.simulate(
            model, jf.PLLIdentifier(), stim, t1=1.0, initial=jf.InitialState(r_hat0=(1.0, 0.0))
        )
    # The Monte Carlo tools measure the paper's identifier error (r_hat, theta_hat):
    # refused, naming the identifier, not run with a meaningless error.
    import jax

    with pytest.raises(ValueError, match="PLLIdentifier"):
        jf.monte_carlo_stability(
            2,
            key=jax.random.key(0),
            box=jf.ParameterBox(identifier=jf.PLLIdentifier()),
            run=jf.RunSettings(progress=False),
        )
    assert jf.PLLIdentifier(normalized=True).floor is not None
    assert jf.PLLIdentifier() == jf.PLLIdentifier(1.5, 12.5, 1.0)


def test_identifier_alone_matches_scipy_reference():
    ts = np.linspace(0.0, 10.0, 101)
    got = jf.simulate_identifier(jf.PLLIdentifier(), jf.Sine(F_LOCK, 1.0), 10.0, ts=ts)
    want = ref.pll_trajectory(F_LOCK, 1.0, ts)
    assert got.states.shape == (101, 3)
    assert_allclose(got.states, np.stack([want[k] for k in ("A", "w", "phi")], 1), rtol=0,
                    atol=1e-7)  # fmt: skip
    assert_allclose(got.omega_hat, want["omega_hat"], rtol=0, atol=1e-7)


def test_gradient_through_simulate_matches_central_differences():
    import jax

    def omega_final(mu2):
        traj = jf.simulate(
            jf.TrackingModel(), jf.PLLIdentifier(mu2=mu2), jf.Sine(F_LOCK), t1=6.0, ts=(6.0,),
            solver=diffrax.Dopri8(), rtol=1e-12, atol=1e-14,
        )  # fmt: skip
        return traj.omega_hat[-1]

    h = 1e-4
    fd = (omega_final(12.5 + h) - omega_final(12.5 - h)) / (2 * h)
    assert_allclose(jax.grad(omega_final)(12.5), fd, rtol=1e-6, atol=0)

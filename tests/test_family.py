"""The composable loop: every identifier and internal model through the same simulate,
sweep and linear-analysis code, checked against independent numpy/scipy references."""

import functools

import numpy as np
import pytest
import reference_identifiers as ref
from conftest import assert_allclose
from reference import reference_pade

import jaxfish as jf
from jaxfish._batching import batch_shape, broadcast_module

F2 = (0.25, 0.85)
F3 = (0.15, 0.55, 1.15)


@functools.cache
def _multisine(freqs, t1, **kw):
    stim = jf.SumOfSines(freqs, np.ones(len(freqs)))
    return jf.simulate(jf.TrackingModel(), jf.MultiSineIdentifier(n=len(freqs)), stim, t1=t1, **kw)


def test_multisine_loop_matches_scipy_reference():
    ts = np.linspace(0.0, 40.0, 81)
    traj = _multisine(F2, 40.0, ts=tuple(ts), rtol=1e-11, atol=1e-13)
    want = ref.full_loop_trajectory("multisine", F2, (1.0, 1.0), ts)
    assert traj.omega_hat.shape == (81, 2) and traj.x.shape == (81, 8)
    assert_allclose(traj.omega_hat, want["omega_hat"], rtol=0, atol=1e-6)
    assert_allclose(traj.x, want["x"], rtol=0, atol=1e-6)
    assert_allclose(traj.x_ideal, want["x_ideal"], rtol=0, atol=1e-6)
    # No state estimate in this design: r_hat and theta_hat are NaN by definition.
    assert np.all(np.isnan(traj.r_hat)) and np.all(np.isnan(traj.theta_hat))
    assert traj.identifier_state.shape == (81, jf.MultiSineIdentifier(n=2).num_states)


@pytest.mark.parametrize("freqs,t1,band", [(F2, 120.0, 0.01), (F3, 300.0, 0.02)])
def test_multisine_defaults_lock_and_loop_converges_to_ideal(freqs, t1, band):
    traj = _multisine(freqs, t1)
    w = 2 * np.pi * np.asarray(freqs)
    assert_allclose(traj.omega_ref, w, rtol=1e-15, atol=0)
    assert bool(jnp_all_sorted(traj.omega_hat))
    t_lock = float(traj.convergence_time(band))
    assert t_lock <= t1 - 2 * np.pi / w.min(), t_lock
    # The adaptive loop has converged onto its ideal loop.
    late = np.asarray(traj.ts) > t1 - 10.0
    assert np.max(np.abs(np.asarray(traj.l)[late])) < 1e-4 * np.max(np.abs(traj.x_ideal))
    assert np.max(np.abs(np.asarray(traj.e_ideal)[late])) > 1e-3  # a real signal, not zeros


def jnp_all_sorted(om):
    om = np.asarray(om)
    return np.all(np.diff(om, axis=-1) >= 0)


@functools.cache
def _normalized(amplitude, t1=10.0):
    stim = jf.Sine(0.55, amplitude)
    ident = jf.AdaptiveIdentifier(normalized=True)
    return jf.simulate(
        jf.TrackingModel(),
        ident,
        stim,
        t1=t1,
        ts=tuple(np.linspace(0, t1, 201)),
        rtol=1e-10,
        atol=1e-12,
    )


def test_normalized_loop_matches_scipy_reference():
    traj = _normalized(1.0)
    want = ref.full_loop_trajectory("normalized", 0.55, 1.0, np.asarray(traj.ts))
    assert_allclose(traj.omega_hat, want["omega_hat"], rtol=0, atol=1e-6)
    assert_allclose(traj.x, want["x"], rtol=0, atol=1e-6)
    assert_allclose(traj.x_ideal, want["x_ideal"], rtol=0, atol=1e-6)
    assert traj.identifier_state.shape == (201, 4)


def test_normalized_loop_is_amplitude_invariant_and_locks_by_25_s():
    om = np.stack([np.asarray(_normalized(a).omega_hat) for a in (0.01, 1.0, 100.0)])
    hi, lo = om.max(0), om.min(0)
    # Where every run has omega_hat = 0 (theta_hat > 0 in the transient) they agree.
    spread = np.where(hi > 0, (hi - lo) / np.where(hi > 0, hi, 1.0), 0.0)
    assert np.max(spread) < 0.05
    assert float(_normalized(1.0).convergence_time(0.02)) <= 2.5
    # The paper's law, for contrast, is not: the same run at 0.1 and 1.0 differs.
    paper = [
        jf.simulate(jf.TrackingModel(), jf.AdaptiveIdentifier(), jf.Sine(0.55, a), t1=5.0)
        for a in (0.1, 1.0)
    ]
    p = np.stack([np.asarray(t.omega_hat) for t in paper])
    assert np.max(np.abs(p[0] - p[1]) / np.maximum(p.max(0), 1e-9)) > 0.05


def test_compositions_are_validated_naming_both_sides():
    model3 = jf.TrackingModel(internal_model=jf.MultiOscillator(3, k4=2.0, zeta=0.1))
    stim2 = jf.SumOfSines(F2, (1.0, 1.0))
    with pytest.raises(ValueError, match="internal_model.*identifier"):
        jf.simulate(model3, jf.MultiSineIdentifier(n=2), stim2, t1=1.0)
    with pytest.raises(ValueError, match="identifier.*stimulus"):
        jf.simulate(jf.TrackingModel(), jf.MultiSineIdentifier(n=3), stim2, t1=1.0)
    with pytest.raises(ValueError, match="theta0"):
        jf.simulate(
            jf.TrackingModel(),
            jf.MultiSineIdentifier(n=2),
            stim2,
            t1=1.0,
            initial=jf.InitialState(theta0=0.1),
        )
    with pytest.raises(ValueError, match="r_hat0"):
        jf.simulate(
            jf.TrackingModel(),
            jf.MultiSineIdentifier(n=2),
            stim2,
            t1=1.0,
            initial=jf.InitialState(r_hat0=(1.0, 0.0)),
        )
    with pytest.raises(TypeError, match="internal_model"):
        jf.TrackingModel(internal_model="oscillator")
    with pytest.raises(ValueError, match="lambda_m"):
        jf.AdaptiveIdentifier(lambda_m=1.0)
    with pytest.raises(TypeError, match="normalized"):
        jf.AdaptiveIdentifier(normalized=1)


def test_normalized_defaults_are_defined_once():
    assert float(jf.AdaptiveIdentifier().gamma) == 200.0
    ident = jf.AdaptiveIdentifier(normalized=True)
    assert float(ident.gamma) == 1000.0 and float(ident.lambda_m) == 1.0
    assert jf.NormalizedIdentifier() == ident


def _poly(coeffs_high_first):
    return np.asarray(coeffs_high_first, float)


def test_n_oscillator_loop_linear_analysis_against_numpy():
    k4, zeta, tau = (2.0, 1.5), (0.0, 0.2), 0.0918
    internal = jf.MultiOscillator(2, k4=k4, zeta=zeta)
    model = jf.TrackingModel(tau=tau, internal_model=internal)
    w = 2 * np.pi * np.array(F2)
    # Poles of the closed loop: roots of d1 d2a d2b dP + (n1 d2a d2b + k4a d1 d2b +
    # k4b d1 d2a) nP, multiplied out with numpy (highest power first).
    n1, d1 = _poly([model.k1, model.k2]), _poly([1.0, model.k3, 0.0])
    da = _poly([1.0, 2 * zeta[0] * w[0], w[0] ** 2])
    db = _poly([1.0, 2 * zeta[1] * w[1], w[1] ** 2])
    num_p, den_p = reference_pade(tau, 2)
    m = np.polymul
    loop_num = np.polyadd(np.polyadd(m(n1, m(da, db)), k4[0] * m(d1, db)), k4[1] * m(d1, da))
    char = np.polyadd(m(m(d1, m(da, db)), den_p), m(loop_num, num_p))
    want = np.sort_complex(np.roots(char))
    mats = jf.closed_loop_matrix(model, w)
    assert mats.shape == (8, 8)
    got = np.sort_complex(np.linalg.eigvals(np.asarray(mats)))
    assert_allclose(got, want, rtol=1e-8, atol=1e-10)
    assert_allclose(jf.spectral_abscissa(model, w), np.max(want.real), rtol=1e-8, atol=1e-12)
    # Batched omegas (last axis n) give one matrix each.
    assert jf.closed_loop_matrix(model, np.stack([w, 1.1 * w])).shape == (2, 8, 8)
    # The loop's response from the blocks: exactly 1 at the undamped oscillator's own
    # frequency, and L / (1 + L) elsewhere.
    loop = model.loop(2)
    s = 1j * np.array([w[0], 0.7, 3.0])
    h = np.asarray(loop.closed_loop_response(s, w))
    assert abs(h[0] - 1.0) < 1e-15  # N / (D + N) with D = 0: no inf / inf
    s_other = s[1:]
    lval = (
        (
            np.polyval(n1, s_other) / np.polyval(d1, s_other)
            + k4[0] / np.polyval(da, s_other)
            + k4[1] / np.polyval(db, s_other)
        )
        * np.polyval(num_p, s_other)
        / np.polyval(den_p, s_other)
    )
    assert_allclose(h[1:], lval / (1 + lval), rtol=1e-12, atol=0)
    with pytest.raises(ValueError, match="omega"):
        jf.closed_loop_matrix(model, w[0])
    with pytest.raises(ValueError, match="internal_model"):
        jf.frequency_response(model, 0.5)


def test_batching_reads_field_metadata_of_nested_modules():
    internal = jf.MultiOscillator(3, k4=np.ones((5, 3)), zeta=0.1)
    model = jf.TrackingModel(internal_model=internal)
    assert batch_shape(model) == (5,)
    wide = broadcast_module(jf.TrackingModel(k1=np.ones(5)), (5,))
    assert wide.k4.shape == (5,)
    stim = jf.SumOfSines(np.array([F3, F3]), np.ones((2, 3)))
    assert batch_shape(stim) == (2,)


def test_sweep_runs_the_n_frequency_member_like_simulate():
    freqs = np.array([F2, (0.3, 0.9)])
    stim = jf.SumOfSines(freqs, np.ones_like(freqs))
    ident = jf.MultiSineIdentifier(n=2)
    res = jf.sweep(jf.TrackingModel(), ident, stim, t1=60.0, progress=False, rtol=1e-9, atol=1e-9)
    assert res.omega_hat_final.shape == (2, 2) and res.x_final.shape == (2, 8)
    assert np.all(np.asarray(res.status) == int(jf.SweepStatus.OK)), res.status
    for i in range(2):
        one = jf.simulate(
            jf.TrackingModel(),
            ident,
            jf.SumOfSines(freqs[i], (1.0, 1.0)),
            t1=60.0,
            ts=(60.0,),
            rtol=1e-10,
            atol=1e-12,
        )
        assert_allclose(res.omega_hat_final[i], one.omega_hat[-1], rtol=1e-5, atol=0)
        assert_allclose(res.x_final[i], one.x[-1], rtol=0, atol=1e-5)
    # Convergence of every estimate; no single-sine gain; no theta_hat in this design.
    assert np.all(np.isfinite(res.convergence_time))
    assert np.all(np.isnan(res.gain)) and np.all(np.isnan(res.theta_hat_final))
    frame = res.to_dataframe()
    assert_allclose(frame["freqs_hz_1"], freqs[:, 1], rtol=0, atol=0)
    assert {"theta0_0", "theta0_1", "omega_hat_final_1"} <= set(frame.columns)
    with pytest.raises(ValueError, match="theta0"):
        jf.sweep(
            jf.TrackingModel(),
            ident,
            stim,
            t1=60.0,
            progress=False,
            initial=jf.InitialState(theta0=0.1),
        )


def test_ideal_loop_of_n_estimates_takes_the_n_largest_components():
    # Three components, two estimated: the ideal loop is tuned to the two of largest
    # amplitude (0.3 and 0.9 Hz, not the weak 0.5 Hz one), in ascending order.
    stim = jf.SumOfSines((0.9, 0.5, 0.3), (1.0, 0.05, 0.8))
    traj = jf.simulate(jf.TrackingModel(), jf.MultiSineIdentifier(n=2), stim, t1=1.0)
    assert_allclose(traj.omega_ref, 2 * np.pi * np.array([0.3, 0.9]), rtol=1e-15, atol=0)
    # As many components as estimates: all of them, sorted.
    stim2 = jf.SumOfSines((0.9, 0.3), (0.1, 1.0))
    traj2 = jf.simulate(jf.TrackingModel(), jf.MultiSineIdentifier(n=2), stim2, t1=1.0)
    assert_allclose(traj2.omega_ref, 2 * np.pi * np.array([0.3, 0.9]), rtol=1e-15, atol=0)

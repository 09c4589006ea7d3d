"""Per-component sum-of-sines responses of a sweep, against the closed-form ideal loop and
the DFT of `jf.simulate` (`jf.sum_of_sines_response`), on both engines."""

import warnings

import diffrax
import numpy as np
import pytest
from conftest import assert_allclose
from helpers import default_params
from reference import reference_closed_loop_tf_fixed

import jaxfish as jf

FREQS = np.array([0.15, 0.55, 1.25])  # multiples of 0.05 Hz: whole periods in 20 s
T1, FRACTION = 80.0, 0.25  # the last 20 s, after the slowest transients
XLA = jf.RunSettings(engine="xla", progress=False)


def _stimulus(n):
    rng = np.random.default_rng(3)
    return jf.SumOfSines(
        np.broadcast_to(FREQS, (n, 3)),
        rng.uniform(0.05, 0.5, (n, 3)),
        rng.uniform(0, 2 * np.pi, (n, 3)),
        ideal_freq_hz=0.55,
    )


@pytest.mark.parametrize("engine", ["xla", "auto"])  # auto: native where a compiler is
def test_component_responses_match_closed_form_and_simulate(engine):
    n = 3
    stim = _stimulus(n)
    model = jf.TrackingModel(k4=np.array([0.0, 1.0, 2.0]))
    ident = jf.AdaptiveIdentifier()
    res = jf.sweep(
        model, ident, stim, t1=T1, metrics=jf.MetricSettings(window_fraction=FRACTION),
        stepsize_controller=diffrax.PIDController(rtol=1e-10, atol=1e-12),
        run=jf.RunSettings(engine=engine, progress=False),
    )  # fmt: skip
    assert res.component_gain.shape == (n, 3)
    assert np.all(np.asarray(res.status) == int(jf.SweepStatus.OK))
    # The ideal loop is linear (oscillator fixed at 0.55 Hz): its transfer function.
    for i, k4 in enumerate([0.0, 1.0, 2.0]):
        want = reference_closed_loop_tf_fixed(default_params(k4=k4), FREQS, 0.55)
        assert_allclose(res.component_gain_ideal[i], np.abs(want), rtol=1e-6, atol=0)
        phase = np.degrees(np.unwrap(np.angle(want)))
        assert_allclose(res.component_phase_deg_ideal[i], phase, rtol=0, atol=1e-4)
    # Gain and phase against r1 are for single sines only.
    assert np.all(np.isnan(np.asarray(res.gain)))
    # The adaptive loop (nonlinear): the DFT of the simulated output over the same window.
    for i in range(n):
        one = jf.SumOfSines(FREQS, stim.amplitudes[i], stim.phases[i], ideal_freq_hz=0.55)
        m = jf.TrackingModel(k4=[0.0, 1.0, 2.0][i])
        ref = jf.sum_of_sines_response(
            m,
            ident,
            one,
            t1=T1,
            window=20.0,
            sample_hz=200.0,
            stepsize_controller=diffrax.PIDController(rtol=1e-10, atol=1e-12),
        )
        assert_allclose(res.component_gain[i], ref["gain"], rtol=2e-4, atol=0)
        assert_allclose(res.component_phase_deg[i], ref["phase_deg"], rtol=0, atol=2e-2)


def test_sine_components_are_its_gain_and_phase():
    res = jf.sweep(
        jf.TrackingModel(), jf.AdaptiveIdentifier(), jf.Sine(np.array([0.3, 0.55, 1.1])),
        t1=60.0, run=XLA,
    )  # fmt: skip
    assert res.component_gain.shape == (3, 1)
    assert np.array_equal(np.asarray(res.component_gain[:, 0]), np.asarray(res.gain))
    assert np.array_equal(np.asarray(res.component_phase_deg[:, 0]), np.asarray(res.phase_deg))
    assert np.all(np.isfinite(np.asarray(res.gain)))


def test_zero_amplitude_component_is_nan_and_the_lane_ok():
    stim = jf.SumOfSines(FREQS, np.array([0.3, 0.0, 0.2]), np.zeros(3), ideal_freq_hz=0.55)
    res = jf.sweep(
        jf.TrackingModel(),
        jf.AdaptiveIdentifier(),
        stim,
        t1=T1,
        metrics=jf.MetricSettings(window_fraction=FRACTION),
        run=XLA,
    )
    assert int(res.status[0]) == int(jf.SweepStatus.OK)
    g = np.asarray(res.component_gain[0])
    assert np.isnan(g[1]) and np.all(np.isfinite(g[[0, 2]]))


def test_window_that_is_not_whole_periods_warns():
    stim = jf.SumOfSines(FREQS, np.full(3, 0.2), np.zeros(3), ideal_freq_hz=0.55)
    with pytest.warns(RuntimeWarning, match="whole number of periods"):
        jf.sweep(jf.TrackingModel(), jf.AdaptiveIdentifier(), stim, t1=41.0, run=XLA)
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        jf.sweep(
            jf.TrackingModel(),
            jf.AdaptiveIdentifier(),
            stim,
            t1=T1,
            metrics=jf.MetricSettings(window_fraction=FRACTION),
            run=XLA,
        )

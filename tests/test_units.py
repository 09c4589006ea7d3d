"""Results do not depend on the refuge's unit, and a window that still holds the ideal
loop's transient is not reported as a steady state.

Each state's absolute tolerance follows its own scale (`jaxfish._tolerance`), so a law
homogeneous in the refuge's unit is solved alike at amplitudes 1e-3, 1 and 1e3 by both
sweep engines and by `jf.simulate`. The paper's (unnormalised) law is not homogeneous:
its adaptation rate grows with `gamma A^2`, so it is checked at a fixed `gamma A^2`
(the law's documented dependence), and at its default `gamma` against `jf.simulate` at
the same amplitude. The reference is `jf.simulate` at tight tolerance (diffrax Dopri8).
"""

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxfish as jf
from jaxfish import SweepStatus as S

T1 = 30.0
F0 = 0.3
AMPLITUDES = np.array([1e-3, 1.0, 1e3])


def _sine(a):
    return jf.Sine(np.full(np.shape(a), F0), a)


def _two_sines(a):
    a = np.asarray(a)
    return jf.SumOfSines(np.broadcast_to([F0, 0.9], (*a.shape, 2)), a[..., None] * [1.0, 0.5])


CASES = {
    # gamma A^2 = 200 at every amplitude: the paper's law at its default rate.
    "paper": (jf.AdaptiveIdentifier(gamma=200.0 / AMPLITUDES**2), _sine),
    "normalized": (jf.AdaptiveIdentifier(normalized=True), _sine),
    "multisine1": (jf.MultiSineIdentifier(n=1), _sine),
    "multisine2": (jf.MultiSineIdentifier(n=2), _two_sines),
}
# The default suite runs the two homogeneous laws on the default engine (the paper's law
# at its default gamma in `test_a_refuge_in_mm_with_the_papers_law`); the rest is slow.
SLOW = ("paper", "multisine2")


def _names():
    return [pytest.param(n, marks=pytest.mark.slow) if n in SLOW else n for n in CASES]


def _lane(tree, i):
    return jax.tree_util.tree_map(lambda x: x[i] if jnp.ndim(x) and x.shape[0] == 3 else x, tree)


def _reference(identifier, stimulus):
    """omega_hat at t1 (Hz), convergence time and gain of one system by `jf.simulate`."""
    traj = jf.simulate(
        jf.TrackingModel(), identifier, stimulus, t1=T1, rtol=1e-11, atol=1e-12,
        solver=diffrax.Dopri8(), run=jf.RunSettings(max_steps=2_000_000)
    )  # fmt: skip
    single = stimulus.num_components == 1
    numbers = dict(
        omega=np.asarray(traj.omega_hat[-1]) / (2 * np.pi),
        conv=float(traj.convergence_time()),
        gain=float(traj.steady_state()["gain"]) if single else np.nan,
    )
    return numbers, traj


_REFERENCES: dict = {}


def _references(name):
    """The tight simulate at each amplitude, once per case."""
    if name not in _REFERENCES:
        identifier, stim = CASES[name]
        _REFERENCES[name] = [
            _reference(_lane(identifier, i), stim(a)) for i, a in enumerate(AMPLITUDES)
        ]
    return _REFERENCES[name]


def _rel(a, b):
    return float(np.max(np.abs(np.asarray(a) - b) / np.abs(b)))


@pytest.mark.parametrize("engine", ["auto", pytest.param("xla", marks=pytest.mark.slow)])
@pytest.mark.parametrize("name", _names())
def test_sweep_is_invariant_to_the_refuge_unit(name, engine):
    identifier, stim = CASES[name]
    res = jf.sweep(jf.TrackingModel(), identifier, stim(AMPLITUDES), t1=T1, progress=False,
                   engine=engine)  # fmt: skip
    assert list(np.asarray(res.status)) == [S.OK] * 3
    omega = np.asarray(res.omega_hat_final).reshape(3, -1) / (2 * np.pi)
    conv = np.asarray(res.convergence_time)
    gain = np.asarray(res.gain)
    mean_step = T1 / np.asarray(res.num_steps)
    for i, (ref, _) in enumerate(_references(name)):
        # The same law in another unit: the same numbers to the tolerance (rounding, which
        # a not yet converged estimate amplifies, can move a step, and the convergence
        # time, a step end, with it).
        assert _rel(omega[i], omega[1]) < 1e-6, (name, AMPLITUDES[i])
        if np.isfinite(conv[1]):
            assert abs(conv[i] - conv[1]) <= mean_step[i], (name, AMPLITUDES[i])
        else:
            assert np.isinf(conv[i])
        # Against the tight simulate at the same amplitude.
        assert _rel(omega[i], ref["omega"]) < 1e-4, (name, AMPLITUDES[i])
        if np.isfinite(ref["gain"]):
            assert _rel(gain[i], ref["gain"]) < 1e-4, (name, AMPLITUDES[i])
        # Convergence times are the end of the sweep's first step (of simulate's first
        # sample, every 0.01 s) in the band: they agree to within a step.
        assert (np.isinf(conv[i]) and np.isinf(ref["conv"])) or (
            ref["conv"] - 0.011 <= conv[i] <= ref["conv"] + 0.1
        ), (name, AMPLITUDES[i], conv[i], ref["conv"])


@pytest.mark.parametrize("name", _names())
def test_simulate_is_invariant_to_the_refuge_unit(name):
    unit = _references(name)[1][1]
    for a, (_, traj) in zip(AMPLITUDES, _references(name)):
        # To the normalised law's floor (1e-12 against m ~ A^2: 1e-6 at A = 1e-3).
        np.testing.assert_allclose(traj.omega_hat, unit.omega_hat, rtol=1e-5, atol=0)
        np.testing.assert_allclose(traj.y / a, unit.y, rtol=0, atol=1e-7)


def test_a_refuge_in_mm_with_the_papers_law():
    """The issue's case: Sine(0.3, 1e3) at the default gamma (gamma A^2 = 2e8 /s: a stiff
    law, solved at the explicit methods' stability limit) and default settings."""
    stim = jf.Sine(F0, 1e3)
    ref, _ = _reference(jf.AdaptiveIdentifier(), stim)
    res = jf.sweep(jf.TrackingModel(), jf.AdaptiveIdentifier(), stim, t1=T1, progress=False)
    assert int(res.status[0]) == S.OK
    # Before each state's tolerance followed its scale: 0.3083 Hz, never converged.
    assert _rel(res.omega_hat_final[0] / (2 * np.pi), ref["omega"]) < 3e-4
    assert abs(float(res.convergence_time[0]) - ref["conv"]) < 0.05
    assert _rel(res.gain[0], ref["gain"]) < 1e-5


# k4 = 29.2 puts the ideal loop's spectral abscissa at 0.55 Hz near -0.01 /s.
K4_SLOW = 29.217


def test_a_window_that_holds_the_transient_is_flagged_not_ok():
    model = jf.TrackingModel(k4=np.array([2.0, K4_SLOW]))
    stim = jf.Sine(0.55)
    abscissa = np.asarray(jf.spectral_abscissa(model, 2 * np.pi * 0.55))
    assert -0.011 < abscissa[1] < -0.009
    with pytest.warns(RuntimeWarning, match="TRANSIENT.*t1 >="):
        short = jf.sweep(model, jf.AdaptiveIdentifier(), stim, t1=30.0, progress=False)
    assert list(np.asarray(short.status)) == [S.OK, S.TRANSIENT]
    assert np.isnan(np.asarray(short.gain)[1]) and not bool(short.finite[1])
    s = short.summary()
    assert s["counts"]["transient"] == 1 and s["n_finite"] == 1
    assert s["mean_gain"] == float(short.gain[0])
    h = np.asarray(jf.frequency_response(model, 0.55))
    # Long enough (exp(a t_w) = exp(-0.01 * 500) < 0.01): OK, and the closed form's gain.
    long = jf.sweep(model, jf.AdaptiveIdentifier(), stim, t1=1000.0, progress=False)
    assert list(np.asarray(long.status)) == [S.OK, S.OK]
    gain = np.asarray(long.gain_ideal) * np.exp(1j * np.radians(np.asarray(long.phase_deg_ideal)))
    np.testing.assert_allclose(gain, h, rtol=1e-3, atol=0)
    np.testing.assert_allclose(np.asarray(long.gain), np.abs(h), rtol=1e-3, atol=0)

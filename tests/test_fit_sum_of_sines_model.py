"""`jf.fit_sum_of_sines_model`: the joint fit of an adaptive model recovers known parameters
from simulated responses (an independent simulation, `jf.sum_of_sines_response`), keeps
its bounds and says when one is active, and refuses bad input naming it."""

import diffrax
import numpy as np
import pytest
from conftest import assert_allclose

import jaxfish as jf

F = np.array([0.15, 0.55, 1.25])  # whole periods in the 20 s window
STIM = jf.SumOfSines(F, np.array([0.3, 0.2, 0.1]), np.array([0.0, 1.0, 2.0]), ideal_freq_hz=0.55)
TRUE = np.array([[3.0, 1.4, 2.3, 0.09, 2.0, 0.1], [2.0, 1.0, 1.5, 0.12, 0.5, 2.5]])


def _data(params):
    """The responses of the true models by `jf.simulate` and DFT (not the sweep)."""
    out = []
    for k1, k2, k3, tau, k4, zeta in params:
        model = jf.TrackingModel(k1, k2, k3, k4, zeta, tau)
        r = jf.sum_of_sines_response(
            model, jf.AdaptiveIdentifier(), STIM, t1=40.0, sample_hz=200.0,
            stepsize_controller=diffrax.PIDController(rtol=1e-10, atol=1e-12),
        )  # fmt: skip
        out.append(np.asarray(r["response"]))
    return np.array(out)


@pytest.fixture(scope="module")
def fits():
    data = _data(TRUE)
    starts = np.stack([TRUE * 1.2, TRUE * 0.8], axis=1)
    starts[..., 3] = np.minimum(starts[..., 3], 0.45)
    starts[..., 5] = np.minimum(starts[..., 5], 1.9)
    kw = dict(starts=starts, optimizer=jf.OptimizerSettings(polish_steps=12))
    bounded = jf.fit_sum_of_sines_model(F, data, jf.AdaptiveIdentifier(), STIM, **kw)
    free = jf.fit_sum_of_sines_model(F, data, jf.AdaptiveIdentifier(), STIM, bounded=False, **kw)
    return data, bounded, free


def test_recovers_the_parameters_and_reports_active_bounds(fits):
    data, bounded, free = fits
    assert bounded.names == ("k1", "k2", "k3", "tau", "k4", "zeta")
    # Unbounded: both datasets' six parameters, to the DFT reference's accuracy.
    assert_allclose(free.params, TRUE, rtol=2e-3, atol=0)
    assert np.all(np.asarray(free.cost) < 1e-5)
    assert_allclose(free.response, data, rtol=2e-3, atol=0)
    # Bounded: the first truth is inside the ranges and recovered; the second has
    # zeta = 2.5 > 2, so zeta ends on its bound, flagged, with an infinite stderr.
    assert_allclose(bounded.params[0], TRUE[0], rtol=2e-3, atol=0)
    assert int(bounded.status[1]) == int(jf.FitStatus.AT_BOUND)
    assert bool(bounded.at_bound[1, 5]) and not np.any(np.asarray(bounded.at_bound[0]))
    assert float(bounded.param("zeta")[1]) == pytest.approx(2.0, abs=1e-3)
    assert np.isinf(float(bounded.stderr[1, 5]))
    assert float(bounded.cost[1]) > 10 * float(free.cost[1])
    # The winning start's cost is the reported one, and no start ended below it.
    assert_allclose(
        np.min(np.asarray(bounded.start_costs), axis=1), bounded.cost, rtol=1e-12, atol=0
    )
    # 3 frequencies give 6 residuals for 6 parameters: no residual variance, so no
    # standard error (NaN, not a number made up).
    assert np.all(np.isnan(np.asarray(free.stderr)))
    assert np.all(np.asarray(free.jacobian_rank) == 6)


def test_inputs_are_checked_naming_them():
    data = np.ones((1, 3), complex)
    ident = jf.AdaptiveIdentifier()
    fit = jf.fit_sum_of_sines_model
    with pytest.raises(ValueError, match="freq_hz"):
        fit(np.array([0.15, 0.55, 0.6]), data, ident, STIM)
    with pytest.raises(TypeError, match="response"):
        fit(F, np.ones((1, 3)), ident, STIM)
    with pytest.raises(ValueError, match="response must have shape"):
        fit(F, np.ones((1, 2), complex), ident, STIM)
    with pytest.raises(ValueError, match="response must be nonzero"):
        fit(F, np.zeros((1, 3), complex), ident, STIM)
    with pytest.raises(ValueError, match="parameters"):
        fit(F, data, ident, STIM, parameters=("k1", "kk"))
    with pytest.raises(TypeError, match="parameters"):
        fit(F, data, ident, STIM, parameters="k1")
    with pytest.raises(ValueError, match="gamma"):
        fit(F, data, jf.PLLIdentifier(), STIM, parameters=("k1", "gamma"))
    with pytest.raises(ValueError, match="starts must have shape"):
        fit(F, data, ident, STIM, starts=np.ones((2, 6)))
    with pytest.raises(ValueError, match="starts must lie"):
        fit(F, data, ident, STIM, starts=np.array([[3.0, 1.4, 2.3, 0.7, 2.0, 0.1]]))  # tau > 0.5
    with pytest.raises(ValueError, match="t1"):
        fit(F, data, ident, STIM, t1=20.0)
    with pytest.raises(TypeError, match="stimulus"):
        fit(F, data, ident, jf.Sine(0.55))
    with pytest.raises(TypeError, match="bounded"):
        fit(F, data, ident, STIM, bounded=1)  # pyright: ignore[reportArgumentType]
    with pytest.raises(ValueError, match="polish_steps"):
        fit(F, data, ident, STIM, optimizer=jf.OptimizerSettings(polish_steps=-1))
    with pytest.raises(ValueError, match="optimizer.steps"):
        fit(F, data, ident, STIM, optimizer=jf.OptimizerSettings(steps=10))
    with pytest.raises(ValueError, match="run.chunk_size"):
        fit(F, data, ident, STIM, run=jf.RunSettings(chunk_size=8))

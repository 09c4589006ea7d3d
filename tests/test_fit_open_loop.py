"""`jf.fit_open_loop`: recovery of known parameters, batching, the cost formula, bad input.

References are independent of the fitter: the model and cost are recomputed here in numpy, and
noisy fits are checked against `scipy.optimize.least_squares` started at the true parameters.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.optimize
from conftest import assert_allclose

import jaxfish as jf
from jaxfish._fit.diagnostics import RANK_RTOL

FREQ_HZ = 0.05 * np.array([2, 3, 5, 7, 11, 13, 19, 23, 29, 31, 37, 41], dtype=np.float64)
TRUE = np.array(
    [
        [3.037, 1.395, 2.297, 0.0918],  # hope, 210 lx (the lab's fit)
        [3.124, 3.984, 2.579, 0.124],  # hope, 0.1 lx
        [1.5, 0.6, 0.7, 0.15],
        [2.0, 3.5, 3.0, 0.07],
        [1.2, 2.1, 2.1, 0.135],
    ]
)


def np_open_loop(params, freq_hz):
    """Written out independently of jaxfish: (k1 s + k2) / (s (s + k3)) e^{-tau s}."""
    k1, k2, k3, tau = np.moveaxis(np.asarray(params), -1, 0)[..., None]
    s = 2j * np.pi * np.asarray(freq_hz)
    return (k1 * s + k2) / (s * (s + k3)) * np.exp(-tau * s)


def np_cost(params, cp):
    return np.sum(np.abs(np.log(np_open_loop(params, FREQ_HZ) / cp)) ** 2, axis=-1)


def noisy(cp, scale, seed):
    rng = np.random.default_rng(seed)
    eps = scale * (rng.normal(size=cp.shape) + 1j * rng.normal(size=cp.shape))
    return cp * np.exp(eps)


@pytest.fixture(scope="module")
def clean_and_noisy():
    """One batched fit of the five clean and five noisy datasets."""
    cp_clean = np_open_loop(TRUE, FREQ_HZ)
    cp = np.concatenate([cp_clean, noisy(cp_clean, 0.02, seed=1)])
    return cp, jf.fit_open_loop(FREQ_HZ, cp)


def test_result_type(clean_and_noisy):
    cp, fit = clean_and_noisy
    assert isinstance(fit, jf.OpenLoopFit) and isinstance(fit, eqx.Module)
    assert fit.params.shape == (10, 4)
    assert fit.cost.shape == fit.grad_norm.shape == fit.converged.shape == (10,)
    assert fit.start_index.shape == (10,) and fit.n_starts == 16
    assert bool(np.all(fit.converged))


def test_recovers_noise_free_parameters(clean_and_noisy):
    _, fit = clean_and_noisy
    assert_allclose(fit.params[:5], TRUE, rtol=1e-6, atol=0)
    assert np.all(np.asarray(fit.cost[:5]) < 1e-20)


def test_noisy_fit_matches_scipy_from_the_truth(clean_and_noisy):
    cp, fit = clean_and_noisy
    for i in range(5):
        data = cp[5 + i]

        def res(p, data=data):
            r = np.log(np_open_loop(p, FREQ_HZ) / data)
            return np.concatenate([r.real, r.imag])

        ref = scipy.optimize.least_squares(
            res, TRUE[i], bounds=(0, np.inf), xtol=1e-14, ftol=1e-14, gtol=1e-14
        )
        assert float(fit.cost[5 + i]) <= np_cost(ref.x, data) * (1 + 1e-9)
        assert_allclose(fit.params[5 + i], ref.x, rtol=1e-5, atol=1e-8)
        assert_allclose(fit.params[5 + i], TRUE[i], rtol=0.25, atol=0)


def test_cost_matches_numpy_formula(clean_and_noisy):
    cp, fit = clean_and_noisy
    assert_allclose(fit.cost, np_cost(np.asarray(fit.params), cp), rtol=1e-10, atol=1e-28)
    assert_allclose(
        jf.open_loop_response(TRUE, FREQ_HZ), np_open_loop(TRUE, FREQ_HZ), rtol=1e-14, atol=0
    )
    assert_allclose(
        fit.response(FREQ_HZ), np_open_loop(np.asarray(fit.params), FREQ_HZ), rtol=1e-14, atol=0
    )


def test_batch_equals_each_alone(clean_and_noisy):
    cp, batch = clean_and_noisy
    for i in (0, 6, 9):
        alone = jf.fit_open_loop(FREQ_HZ, cp[i])
        assert alone.params.shape == (4,) and alone.cost.shape == ()
        assert_allclose(alone.params, batch.params[i], rtol=1e-8, atol=1e-12)
        assert_allclose(alone.cost, batch.cost[i], rtol=1e-8, atol=1e-24)


def test_phase_wrapping_needs_the_spread_of_starts():
    """A long delay winds the high-frequency phase past -pi several times; the wrapped log
    then has local minima (here tau = 0.683 s from a single start). The spread of starts must
    still find the global optimum."""
    p = np.array([2.0, 1.0, 1.5, 0.7])
    cp = np_open_loop(p, FREQ_HZ)
    fit = jf.fit_open_loop(FREQ_HZ, cp)
    assert_allclose(fit.params, p, rtol=1e-6, atol=0)
    single = jf.fit_open_loop(FREQ_HZ, cp, n_starts=1)
    # A stationary point of the cost (small gradient), but on the bound k1 = 0 with the
    # other gains running off: no model, and the fit says so.
    assert float(single.cost) > 1.0 and float(single.grad_norm) < 1e-6 * (1 + float(single.cost))
    assert not bool(single.converged) and int(single.status) == jf.FitStatus.AT_BOUND


@pytest.mark.parametrize("upper", [np.inf, 5.0])
def test_internal_jacobian_matches_autodiff(upper):
    """The fitter's hand-written Jacobian against jax.jacfwd of its own residuals."""
    from jaxfish._fit.open_loop import _residuals_and_jacobian, _to_params

    w = jnp.asarray(2 * np.pi * FREQ_HZ)
    cp = noisy(np_open_loop(TRUE[2], FREQ_HZ), 0.3, seed=3)
    data = jnp.asarray(np.concatenate([np.log(np.abs(cp)), np.angle(cp)]))
    lower, upper = jnp.asarray([0.0, 0.1, 0.0, 0.0]), jnp.full(4, upper)
    res = jax.jit(lambda z: _residuals_and_jacobian(z, data, (w, lower, upper)))
    auto = jax.jit(jax.jacfwd(lambda z: res(z)[0]))
    for z in np.random.default_rng(4).normal(size=(5, 4)):
        r, jac = (np.asarray(x) for x in res(jnp.asarray(z)))
        assert_allclose(jac, auto(jnp.asarray(z)), rtol=1e-10, atol=1e-12)
        params = np.asarray(_to_params(jnp.asarray(z), lower, upper)[0])
        expected = np.log(np_open_loop(params, FREQ_HZ) / cp)
        assert_allclose(r[:12] + 1j * r[12:], expected, rtol=1e-12, atol=1e-12)


def test_bounds_are_respected():
    cp = noisy(np_open_loop(TRUE[0], FREQ_HZ), 0.01, seed=2)
    lower, upper = (0.5, 0.0, 0.0, 0.0), (10.0, np.inf, np.inf, 0.08)
    fit = jf.fit_open_loop(FREQ_HZ, cp, bounds=(lower, upper))
    params = np.asarray(fit.params)
    assert np.all(params >= np.array(lower)) and np.all(params <= np.array(upper))
    assert params[3] == pytest.approx(0.08, rel=1e-4)  # the unbounded optimum is ~0.092
    assert float(fit.cost) > np_cost(TRUE[0], cp)


def test_float32():
    cp = np_open_loop(TRUE[0], FREQ_HZ).astype(np.complex64)
    fit = jf.fit_open_loop(FREQ_HZ.astype(np.float32), cp)
    assert fit.params.dtype == np.float32
    assert_allclose(fit.params, TRUE[0], rtol=1e-3, atol=0)


def test_real_data_delays_match_the_literature(data_dir):
    """Published second-order fits for hope put tau in 0.078-0.149 s (REFERENCES.md)."""
    batch = jf.stack_limbs([data_dir / "hopeOriginal.mat"])
    fit = jf.fit_open_loop(batch.freq_hz, batch.cp)
    assert bool(np.all(fit.converged))
    tau = np.asarray(fit.params[:, 3])
    assert np.all((0.078 <= tau) & (tau <= 0.149))
    assert_allclose(fit.cost, np_cost(np.asarray(fit.params), batch.cp), rtol=1e-10, atol=0)


GOOD_CP = np_open_loop(TRUE[:2], FREQ_HZ)


@pytest.mark.parametrize(
    "freq, cp, kwargs, error, name",
    [
        (FREQ_HZ, np.where(np.arange(12) == 3, np.nan, GOOD_CP), {}, ValueError, "cp"),
        (FREQ_HZ, np.where(np.arange(12) == 3, np.inf + 0j, GOOD_CP), {}, ValueError, "cp"),
        (FREQ_HZ, np.where(np.arange(12) == 3, 0j, GOOD_CP), {}, ValueError, "cp"),
        (np.where(np.arange(12) == 0, np.nan, FREQ_HZ), GOOD_CP, {}, ValueError, "freq_hz"),
        (np.where(np.arange(12) == 0, np.inf, FREQ_HZ), GOOD_CP, {}, ValueError, "freq_hz"),
        (np.where(np.arange(12) == 0, 0.0, FREQ_HZ), GOOD_CP, {}, ValueError, "freq_hz"),
        (-FREQ_HZ, GOOD_CP, {}, ValueError, "freq_hz"),
        (FREQ_HZ[:11], GOOD_CP, {}, ValueError, "freq_hz"),
        (FREQ_HZ, GOOD_CP.real, {}, TypeError, "cp"),
        (FREQ_HZ.astype(complex), GOOD_CP, {}, TypeError, "freq_hz"),
        (np.zeros(0), np.zeros(0, complex), {}, ValueError, "freq_hz"),
        (FREQ_HZ, np.zeros((0, 12), complex), {}, ValueError, "cp"),
        (FREQ_HZ, GOOD_CP[None], {}, ValueError, "cp"),
        (FREQ_HZ, GOOD_CP, {"n_starts": 0}, ValueError, "n_starts"),
        (FREQ_HZ, GOOD_CP, {"steps": 1.5}, TypeError, "steps"),
        (FREQ_HZ, GOOD_CP, {"learning_rate": -1.0}, ValueError, "learning_rate"),
        (FREQ_HZ, GOOD_CP, {"bounds": ((0, 0, 0, 0), (1, 1, 1, -1))}, ValueError, "bounds"),
        (FREQ_HZ, GOOD_CP, {"bounds": ((0, 0, 0), (1, 1, 1))}, ValueError, "bounds"),
    ],
)
def test_bad_input(freq, cp, kwargs, error, name):
    with pytest.raises(error, match=name):
        jf.fit_open_loop(freq, cp, **kwargs)


def test_open_loop_response_bad_input():
    with pytest.raises(ValueError, match="params"):
        jf.open_loop_response(np.ones(3), FREQ_HZ)
    with pytest.raises(ValueError, match="freq_hz"):
        jf.open_loop_response(TRUE[0], -FREQ_HZ)


# Fits that find no model say so (issue 10 item 6): status, identifiability, inf stderr.


def test_well_posed_fit_is_identified_with_independent_stderr(clean_and_noisy):
    cp, fit = clean_and_noisy
    assert bool(np.all(fit.identifiable)) and bool(np.all(fit.jacobian_rank == 4))
    assert bool(np.all(fit.status == jf.FitStatus.CONVERGED)) and not bool(np.any(fit.at_bound))
    # The Jacobian in natural parameters, by central finite differences of the numpy model.
    for i in range(5, 10):
        p = np.asarray(fit.params[i], dtype=np.float64)

        def res(q):
            d = np.log(np_open_loop(q, FREQ_HZ) / cp[i])
            return np.concatenate([d.real, d.imag])

        jac = np.stack(
            [(res(p + h * e) - res(p - h * e)) / (2 * h) for e, h in zip(np.eye(4), 1e-6 * p)], 1
        )
        r = res(p)
        cov = r @ r / (r.size - 4) * np.linalg.inv(jac.T @ jac)
        assert_allclose(fit.stderr[i], np.sqrt(np.diag(cov)), rtol=1e-4, atol=0)
        s = np.linalg.svd(jac @ np.diag(p), compute_uv=False)  # log-parameter Jacobian
        assert_allclose(fit.condition_number[i], s[0] / s[-1], rtol=1e-3, atol=0)


def test_unidentifiable_limit_is_not_converged():
    """Data of the limit k3 -> inf with k1 / k3, k2 / k3 fixed, `(a s + b) / s e^{-tau s}`:
    the gains run off along a flat valley, which the fit must flag."""
    a, b, tau = 0.6, 0.9, 0.12
    s = 2j * np.pi * FREQ_HZ
    cp = (a * s + b) / s * np.exp(-tau * s)
    fit = jf.fit_open_loop(FREQ_HZ, np.stack([cp, np_open_loop(TRUE[0], FREQ_HZ)]))
    assert float(fit.cost[0]) < 1e-6  # the data are fitted...
    assert float(fit.params[0, 2]) > 1e3  # ...by running gains
    assert not bool(fit.converged[0]) and not bool(fit.identifiable[0])
    assert int(fit.status[0]) in (jf.FitStatus.UNIDENTIFIABLE, jf.FitStatus.AT_BOUND)
    assert int(fit.jacobian_rank[0]) < 4 and float(fit.condition_number[0]) > 1 / RANK_RTOL
    assert bool(np.all(np.isinf(fit.stderr[0, :3])))
    assert bool(fit.converged[1]) and bool(np.all(np.isfinite(fit.stderr[1])))


def test_parameter_at_bound_is_flagged():
    p = np.array([0.0, 1.4, 2.3, 0.09])  # no proportional term: k1's optimum is its bound 0
    cp = np_open_loop(p, FREQ_HZ)
    fit = jf.fit_open_loop(FREQ_HZ, cp)
    assert_allclose(fit.params[1:], p[1:], rtol=1e-5, atol=0)  # k1 -> 0 only as exp(z) -> 0
    assert np.asarray(fit.at_bound).tolist() == [True, False, False, False]
    assert int(fit.status) == jf.FitStatus.AT_BOUND and not bool(fit.converged)
    assert np.isinf(float(fit.stderr[0]))


def test_real_data_fits_that_find_no_model_are_flagged(data_dir):
    """Across the 52 LIMBS datasets: a fit says converged only if its parameters are
    inside the domain and identified; gains that ran above 1e4 are never converged."""
    fish = ("hope", "doris", "finn", "len", "ruby")
    batch = jf.stack_limbs([data_dir / f"{f}Original.mat" for f in fish])
    fit = jf.fit_open_loop(batch.freq_hz, batch.cp)
    params = np.asarray(fit.params)
    ran_off = np.any(params[:, :3] > 1e4, axis=1)
    finn = (batch.fish == "finn") & (batch.lux == 4.1)
    assert bool(ran_off[finn][0]) and ran_off.sum() >= 3
    conv = np.asarray(fit.converged)
    assert not np.any(conv & ran_off) and not np.any(conv & np.any(np.asarray(fit.at_bound), 1))
    assert np.all(conv == (np.asarray(fit.status) == jf.FitStatus.CONVERGED))
    assert np.all(np.isinf(np.asarray(fit.stderr)[ran_off][:, :3]))
    assert np.all(np.isfinite(np.asarray(fit.stderr)[conv]))
    # Natural-parameter stderr agree with the independent forward-mode computation.
    se, _ = jf.open_loop_uncertainty(fit, batch.freq_hz, batch.cp)
    assert_allclose(np.asarray(fit.stderr)[conv], np.asarray(se)[conv], rtol=1e-6, atol=0)

"""The least-squares engine (`jaxfish/_fit/engine.py`) against scipy and a plain Python loop."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.optimize

import jaxfish as jf
from jaxfish._fit.engine import INITIAL_DAMPING, least_squares, levenberg_marquardt

T = np.linspace(0.0, 3.0, 15)


def _decay(z, data, args):
    """r = a exp(-b t) + c - y, with a, b, c = z (P = 3)."""
    (t,) = args
    return z[0] * jnp.exp(-z[1] * t) + z[2] - data


def _data(n=3, seed=0):
    rng = np.random.default_rng(seed)
    truth = np.stack([rng.uniform(1, 3, n), rng.uniform(0.5, 2, n), rng.uniform(-1, 1, n)], 1)
    y = truth[:, :1] * np.exp(-truth[:, 1:2] * T) + truth[:, 2:] + 0.01 * rng.normal(size=(n, 15))
    return truth, y


def _starts(truth, s=4, seed=1):
    rng = np.random.default_rng(seed)
    return truth[:, None, :] * rng.uniform(0.5, 1.5, (truth.shape[0], s, 3))


def _scipy(y):
    sol = scipy.optimize.least_squares(
        lambda z: z[0] * np.exp(-z[1] * T) + z[2] - y,
        np.array([1.0, 1.0, 0.0]),
        xtol=1e-15,
        ftol=1e-15,
        gtol=1e-15,
    )
    return sol.x, float(np.sum(sol.fun**2))


def _fit(z0, y, **kw):
    options = dict(steps=50, polish_steps=40, learning_rate=0.02, gtol=1e-6)
    return least_squares(
        _decay, jnp.asarray(z0), data=jnp.asarray(y), args=(jnp.asarray(T),), **options | kw
    )


def test_matches_scipy_per_dataset():
    truth, y = _data()
    fit = _fit(_starts(truth), y)
    assert fit.z.shape == (3, 3) and fit.start_costs.shape == (3, 4)
    for i in range(3):
        x, cost = _scipy(y[i])
        np.testing.assert_allclose(np.asarray(fit.z[i]), x, rtol=1e-7)
        np.testing.assert_allclose(float(fit.cost[i]), cost, rtol=1e-10)
        assert int(fit.start_index[i]) == int(np.argmin(np.asarray(fit.start_costs[i])))
    assert np.all(np.asarray(fit.status) == jf.FitStatus.CONVERGED)
    assert np.all(np.asarray(fit.rank) == 3)
    # The covariance is sigma2 (J^T J)^-1 at full rank (numpy reference).
    jac = np.asarray(fit.jacobian[0])
    sigma2 = float(fit.cost[0]) / (15 - 3)
    np.testing.assert_allclose(float(fit.sigma2[0]), sigma2, rtol=1e-12)
    np.testing.assert_allclose(
        np.asarray(fit.covariance[0]), sigma2 * np.linalg.inv(jac.T @ jac), rtol=1e-8
    )


def test_vectorised_and_custom_gradient_agree_with_vmapped():
    truth, y = _data(seed=2)
    z0 = _starts(truth, seed=3)
    vmapped = _fit(z0, y)

    def batch(z, data, args):  # z (N, S, P) -> (N, S, M)
        (t,) = args
        return z[..., :1] * jnp.exp(-z[..., 1:2] * t) + z[..., 2:] - data[:, None, :]

    def cost_and_gradient(z, data, args):
        def total(v):
            c = jnp.sum(batch(v, data, args) ** 2, -1)
            return jnp.sum(c), c

        (_, c), g = jax.value_and_grad(total, has_aux=True)(z)
        return c, g

    for kw in (dict(vectorised=True), dict(vectorised=True, cost_and_gradient=cost_and_gradient)):
        other = least_squares(
            batch,
            jnp.asarray(z0),
            data=jnp.asarray(y),
            args=(jnp.asarray(T),),
            steps=50,
            polish_steps=40,
            learning_rate=0.02,
            gtol=1e-6,
            **kw,
        )
        np.testing.assert_allclose(np.asarray(other.z), np.asarray(vmapped.z), rtol=1e-10)
        np.testing.assert_allclose(
            np.asarray(other.start_costs), np.asarray(vmapped.start_costs), rtol=1e-9
        )


def test_levenberg_marquardt_matches_a_python_loop():
    """The documented rule, written out with numpy, one problem at a time."""
    truth, y = _data(n=2, seed=4)
    z0 = truth * 1.4

    def res_jac(z):
        r = jax.vmap(_decay, in_axes=(0, 0, None))(z, jnp.asarray(y), (jnp.asarray(T),))
        jac = jax.vmap(jax.jacfwd(_decay), in_axes=(0, 0, None))(
            z, jnp.asarray(y), (jnp.asarray(T),)
        )
        return r, jac

    z, r, _ = levenberg_marquardt(res_jac, jnp.asarray(z0), 6)
    for i in range(2):
        x, lam = z0[i].copy(), INITIAL_DAMPING

        def rj(v, i=i):
            e = np.exp(-v[1] * T)
            return v[0] * e + v[2] - y[i], np.stack([e, -v[0] * T * e, np.ones_like(T)], 1)

        ri, ji = rj(x)
        for _ in range(6):
            h = ji.T @ ji
            d = np.diag(h)
            step = np.linalg.solve(
                h + np.diag(lam * (d + 1e-12 * d.max() + np.finfo(float).tiny)), ji.T @ ri
            )
            rn, jn = rj(x - step)
            if rn @ rn < ri @ ri:
                x, ri, ji, lam = x - step, rn, jn, max(lam / 3, 1e-12)
            else:
                lam = min(lam * 4, 1e12)
        np.testing.assert_allclose(np.asarray(z[i]), x, rtol=1e-9, atol=1e-10)
        np.testing.assert_allclose(np.asarray(r[i]), ri, rtol=1e-8, atol=1e-13)


def test_unidentifiable_and_options():
    truth, y = _data(n=2, seed=5)

    def sum_only(z, data, args):  # a and b enter only as a + b: rank 2 of 3
        (t,) = args
        return (z[0] + z[1]) * jnp.exp(-t) + z[2] - data

    fit = least_squares(
        sum_only,
        jnp.asarray(_starts(truth, s=2)),
        data=jnp.asarray(y),
        args=(jnp.asarray(T),),
        steps=20,
        polish_steps=20,
        learning_rate=0.02,
        gtol=1e-6,
        absolute_sigma=True,
    )
    assert np.all(np.asarray(fit.rank) == 2)
    assert np.all(np.asarray(fit.status) == jf.FitStatus.UNIDENTIFIABLE)
    assert np.all(np.asarray(fit.sigma2) == 1.0)
    with_counts = _fit(_starts(truth, s=2), y, n_residuals=jnp.asarray([10, 12]))
    np.testing.assert_allclose(
        np.asarray(with_counts.sigma2), np.asarray(with_counts.cost) / np.array([7.0, 9.0])
    )


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_a_start_with_non_finite_cost_never_wins(bad):
    truth, y = _data(n=1, seed=6)
    z0 = _starts(truth, s=3)
    z0[0, 1] = bad
    fit = _fit(z0, y)
    assert np.isinf(np.asarray(fit.start_costs)[0, 1])
    assert int(fit.start_index[0]) != 1 and np.isfinite(float(fit.cost[0]))


def test_bad_input_names_the_argument():
    truth, y = _data(n=1)
    # The annotation refuses it under the test suite's type checker, the check without it.
    with pytest.raises((ValueError, TypeError), match="z0"):
        _fit(truth, y)  # (N, P): no starts axis
    with pytest.raises(TypeError, match="polish_steps"):
        _fit(_starts(truth), y, polish_steps=2.0)

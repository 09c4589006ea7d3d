"""Reverse-mode gradients through the simulation against central finite differences."""

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import assert_allclose

import jaxfish as jf

P0 = jnp.array([3.037, 1.395, 2.297, 2.0, 0.1, 0.0918, 200.0])  # k1..k4, zeta, tau, gamma


def _loss(p, kw):
    model = jf.TrackingModel(*p[:6])
    ident = jf.AdaptiveIdentifier(gamma=p[6])
    traj = jf.simulate(model, ident, jf.Sine(0.55), t1=8.0, **kw)
    return jnp.mean(traj.e**2) + 1e-3 * jnp.mean(traj.theta_hat)


# (solver settings, relative FD step, rtol): a fixed-step solve is a smooth map of the
# parameters, so FD agrees to rounding; adaptive steps need tight tolerances.
CASES = [
    (
        dict(solver=diffrax.Tsit5(), stepsize_controller=diffrax.ConstantStepSize(), dt0=0.004),
        1e-5,
        1e-8,
    ),
    (dict(rtol=1e-12, atol=1e-14), 1e-4, 1e-4),
]


@pytest.mark.parametrize("kw,h_rel,rtol", CASES, ids=["fixed-step", "adaptive"])
def test_grad_matches_finite_differences(kw, h_rel, rtol):
    loss = jax.jit(lambda p: _loss(p, kw))
    grad = jax.jit(jax.grad(lambda p: _loss(p, kw)))(P0)
    fd = []
    for i in range(P0.shape[0]):
        step = jnp.zeros_like(P0).at[i].set(h_rel * abs(float(P0[i])))
        fd.append((loss(P0 + step) - loss(P0 - step)) / (2 * step[i]))
    assert_allclose(grad, np.array(fd), rtol=rtol, atol=0)

"""The scale-invariant (normalised) variant of the paper's adaptive identifier."""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from ._identifier import AdaptiveIdentifier
from ._validation import as_float_array, check_positive, is_concrete


class NormalizedIdentifier(eqx.Module):
    """The paper's identifier with its adaptation normalised by a filtered signal power.

    `dr_hat/dt = M^T r_hat + theta_hat M r + (Am - M^T)(r_hat - r)` (the paper's observer),
    `dtheta_hat/dt = -gamma (r_hat - r)^T P M r / m`,
    `dm/dt = -lambda_m (m - |r|^2 - floor)`, `m(0) = |r(0)|^2 + floor`,

    with `|r|^2 = r1^2 + r2^2`. This is the normalised adaptive law of Ioannou & Sun,
    "Robust Adaptive Control" (Prentice Hall, 1996), Section 4.3 (normalisation by a
    signal `m` with `dm/dt = -delta_0 m + |r|^2`-type dynamics bounding the regressor):
    the update is divided by a filtered power of the regressor, so it is homogeneous of
    degree zero in the refuge's unit. Scaling `r`, `r_hat(0)` by `c` scales `m` by `c^2`
    and leaves `theta_hat(t)`, so `omega_hat(t)`, unchanged at every `t >= 0`, up to the
    `floor` (a guard against division by zero, negligible when `floor << |r|^2`).

    **What becomes of the paper's propositions.** With `e = r_hat - r`,
    `theta_tilde = theta_hat - theta`,

    - Proposition 1 holds with the normalised Lyapunov function
      `V_n = e^T P e / (2 m) + theta_tilde^2 / (2 gamma)`:
      `dV_n/dt = -e^T (Q - lambda_m P + lambda_m (|r|^2 + floor) P / m) e / (2 m)
      <= -e^T (Q - lambda_m P) e / (2 m)`, so `V_n` is non-increasing whenever
      `lambda_m P <= Q` (`lambda_m <= max_lambda_m`, checked at construction); with
      `omega_min`, the usual projection argument keeps this when the true `theta` obeys
      the floor.
      Under the same persistent excitation as the paper (a sine), `(e / sqrt(m),
      theta_tilde)` converges exponentially; as the normalised equations only involve
      `r / sqrt(m)`, the rate no longer depends on the amplitude (with the paper's law
      it grows with `gamma * amplitude^2`).
    - Proposition 2 is unchanged in form: the loop with the estimates converges to the
      ideal loop at a rate `>= min(lambda, nu)`, `lambda` the ideal loop's stability
      margin and `nu` the identifier's rate, now amplitude-independent.

    **Arguments:**

    - `Am`, `Q`, `omega_min`: as in `jf.AdaptiveIdentifier`.
    - `gamma`: normalised adaptive gain (> 0, dimensionless in the refuge unit); the
      default 1000 is chosen for the paper's lock-on within 2% of 0.55 Hz by about 2.5 s
      (Fig. 3A), now at any amplitude.
    - `lambda_m`: rate (1/s, > 0) of the power filter; default 1.
    - `floor`: the small positive floor of `m` (squared refuge unit); default `1e-12`.

    The identifier has one state more than the paper's, `m`, after `theta_hat`; its
    initial value is `initial_power(r(0))`.
    """

    Am: Float[Array, "*#batch 2 2"] = eqx.field(
        default=((-4.0, 1.0), (-4.0, -4.0)), converter=as_float_array("Am")
    )
    Q: Float[Array, "*#batch 2 2"] = eqx.field(
        default=((1.0, 0.0), (0.0, 1.0)), converter=as_float_array("Q")
    )
    gamma: Float[Array, "*#batch"] = eqx.field(default=1000.0, converter=as_float_array("gamma"))
    lambda_m: Float[Array, "*#batch"] = eqx.field(default=1.0, converter=as_float_array("lambda_m"))
    floor: Float[Array, "*#batch"] = eqx.field(default=1e-12, converter=as_float_array("floor"))
    omega_min: Float[Array, "*#batch"] | None = eqx.field(
        default=None, converter=lambda x: None if x is None else as_float_array("omega_min")(x)
    )

    def __check_init__(self):
        check_positive("lambda_m", self.lambda_m)
        check_positive("floor", self.floor)
        paper = self.paper  # validates Am, Q, gamma and omega_min with the paper's messages
        if is_concrete(self.lambda_m) and is_concrete(paper.Am) and is_concrete(paper.Q):
            limit = np.asarray(self.max_lambda_m)
            if np.any(np.asarray(self.lambda_m) > limit * (1 + 1e-12)):
                raise ValueError(
                    f"lambda_m must be <= {float(np.min(limit)):.6g} (the largest rate with "
                    "lambda_m P <= Q, for which the normalised Lyapunov function cannot grow)"
                )

    @property
    def num_states(self) -> int:
        """Identifier states: `r_hat` (2), `theta_hat`, `m`."""
        return 4

    @property
    def paper(self) -> AdaptiveIdentifier:
        """The paper's identifier with the same `Am`, `Q`, `gamma`, `omega_min`."""
        return AdaptiveIdentifier(self.Am, self.Q, self.gamma, self.omega_min)

    @property
    def P(self) -> Float[Array, "*#batch 2 2"]:
        """The Lyapunov matrix `P` solving `Am^T P + P Am = -Q`."""
        return self.paper.P

    @property
    def max_lambda_m(self) -> Float[Array, "*#batch"]:
        """The largest `lambda_m` with `lambda_m P <= Q`: the smallest eigenvalue of
        `P^{-1} Q` (real and positive, as both are symmetric positive definite)."""
        ev = jnp.linalg.eigvals(jnp.linalg.solve(self.P, self.Q)).real
        return jnp.min(ev, axis=-1)

    def project(self, theta: Float[ArrayLike, ...]) -> Float[Array, ...]:
        return self.paper.project(theta)

    def omega(self, theta_hat: Float[ArrayLike, ...]) -> Float[Array, ...]:
        """`omega_hat` in rad/s from `theta_hat` (as the paper's identifier)."""
        return self.paper.omega(theta_hat)

    def initial_power(self, r) -> Array:
        """`m(0) = r1(0)^2 + r2(0)^2 + floor` for `r = (r1, r2)` at `t = 0`."""
        return r[0] * r[0] + r[1] * r[1] + self.floor

    def derivative(self, r_hat, theta_hat, m, r, P):
        """`(dr_hat/dt, dtheta_hat/dt, dm/dt)`, elementwise on tuples as
        `jf.AdaptiveIdentifier.derivative`, with the extra state `m`."""
        dr_hat, dtheta = self.paper.derivative(r_hat, theta_hat, r, P)
        return dr_hat, normalize_update(dtheta, m), power_derivative(self, m, r)

    # The identifier-only simulator's interface: a flat tuple of states.
    def initial_state(self, r0, theta0=None, r_hat0=(0.0, 0.0)) -> tuple[Array, ...]:
        """`(r_hat1, r_hat2, theta_hat, m)` at `t = 0`; `theta0` defaults to
        `-(2 pi 0.1)^2` and is projected onto the floor."""
        theta0 = -((2.0 * np.pi * 0.1) ** 2) if theta0 is None else theta0
        dtype = jnp.result_type(r0[0])
        r_hat0 = tuple(jnp.asarray(v, dtype) for v in r_hat0)
        return r_hat0 + (self.project(jnp.asarray(theta0, dtype)), self.initial_power(r0))

    def state_derivative(self, y, r, P):
        dr_hat, dtheta, dm = self.derivative(y[:2], y[2], y[3], r, P)
        return tuple(dr_hat) + (dtheta, dm)

    def state_omega(self, y) -> Array:
        return self.omega(y[2])


def normalize_update(dtheta: ArrayLike, m: ArrayLike) -> Array:
    """The normalised update `dtheta / m`. Dividing by `m > 0` keeps the sign, so the
    paper's projection (applied before) needs no change: `AdaptiveIdentifier(normalized=True)`
    is its derivative with `dtheta = normalize_update(dtheta, m)`."""
    return jnp.divide(dtheta, m)


def power_derivative(identifier: NormalizedIdentifier, m: ArrayLike, r) -> Array:
    """`dm/dt = -lambda_m (m - r1^2 - r2^2 - floor)`."""
    return -identifier.lambda_m * (m - r[0] * r[0] - r[1] * r[1] - identifier.floor)

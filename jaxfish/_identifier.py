"""The adaptive identifier of the refuge state and frequency."""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from ._types import AnyArray
from ._validation import (
    as_float_array,
    check_broadcast,
    check_core_shape,
    check_finite,
    check_positive,
    is_concrete,
)


def solve_lyapunov(a: Float[AnyArray, "n n"], q: Float[AnyArray, "n n"]) -> Float[Array, "n n"]:
    """Solve `a^T P + P a = -q` for `P` (differentiable; small `n`).

    Uses the Kronecker form `(I kron a^T + a^T kron I) vec(P) = -vec(q)`, which for
    the 2x2 identifier is a 4x4 dense solve.
    """
    n = a.shape[-1]
    eye = jnp.eye(n, dtype=a.dtype)
    big = jnp.kron(eye, a.T) + jnp.kron(a.T, eye)
    p = jnp.linalg.solve(big, -q.reshape(n * n)).reshape(n, n)
    return 0.5 * (p + p.T)


def safe_sqrt(x: ArrayLike) -> Array:
    """`sqrt(x)` for `x >= 0` with a finite (zero) gradient at `x = 0`."""
    x = jnp.asarray(x)
    positive = x > 0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, x, 1.0)), 0.0)


class AdaptiveIdentifier(eqx.Module):
    """Adaptive estimator of the refuge state `r` and frequency parameter `theta = -w0^2`.

    `dr_hat/dt = M^T r_hat + theta_hat M r + (Am - M^T)(r_hat - r)`,
    `dtheta_hat/dt = -gamma (r_hat - r)^T P M r`, with `M = [[0, 0], [1, 0]]` and `P`
    the solution of `Am^T P + P Am = -Q`.

    The frequency estimate is `omega_hat = sqrt(max(-theta_hat, 0))`. During transients
    `theta_hat` often becomes positive (the estimate overshoots through zero frequency);
    `omega_hat` is then 0, which turns the internal-model oscillator into a double
    integrator `k4/s^2` until `theta_hat` returns below zero. With `omega_min` set, a
    projection instead keeps `theta_hat <= -omega_min^2`: the update is switched off
    whenever it would push `theta_hat` above the floor, and `omega_hat >= omega_min`.

    **Arguments:**

    - `Am`: 2x2 Hurwitz matrix of the state-estimation error dynamics. Default
      `[[-4, 1], [-4, -4]]` (eigenvalues `-4 +- 2j`).
    - `Q`: 2x2 symmetric positive-definite weight. Default the identity.
    - `gamma`: adaptive gain (> 0). Default 200, with which omega_hat stays within 2% of
      0.55 Hz from t = 1.4 s on (unit amplitude, theta0 = -(2 pi 0.1)^2), against
      "about 2.5 s" in the paper's Fig. 3A.
    - `omega_min`: optional projection floor in rad/s (> 0), or `None` (no projection).
    """

    Am: Float[Array, "*#batch 2 2"] = eqx.field(
        default=((-4.0, 1.0), (-4.0, -4.0)), converter=as_float_array("Am")
    )
    Q: Float[Array, "*#batch 2 2"] = eqx.field(
        default=((1.0, 0.0), (0.0, 1.0)), converter=as_float_array("Q")
    )
    gamma: Float[Array, "*#batch"] = eqx.field(default=200.0, converter=as_float_array("gamma"))
    omega_min: Float[Array, "*#batch"] | None = eqx.field(
        default=None, converter=lambda x: None if x is None else as_float_array("omega_min")(x)
    )

    def __check_init__(self):
        check_core_shape("Am", self.Am, (2, 2))
        check_core_shape("Q", self.Q, (2, 2))
        check_finite("Am", self.Am)
        check_finite("Q", self.Q)
        check_positive("gamma", self.gamma)
        if self.omega_min is not None:
            check_positive("omega_min", self.omega_min)
        batch = dict(Am=self.Am[..., 0, 0], Q=self.Q[..., 0, 0], gamma=self.gamma)
        if self.omega_min is not None:
            batch["omega_min"] = self.omega_min
        check_broadcast("AdaptiveIdentifier", **batch)
        if is_concrete(self.Am):
            re = np.linalg.eigvals(np.asarray(self.Am)).real
            if not np.all(re < 0):
                raise ValueError(
                    f"Am must be Hurwitz (all eigenvalues with negative real part); "
                    f"largest real part is {re.max():.6g}"
                )
        if is_concrete(self.Q):
            q = np.asarray(self.Q)
            if not np.allclose(q, np.swapaxes(q, -1, -2), rtol=1e-12, atol=1e-12):
                raise ValueError("Q must be symmetric")
            if not np.all(np.linalg.eigvalsh(q) > 0):
                raise ValueError("Q must be positive definite")

    @property
    def P(self) -> Float[Array, "*#batch 2 2"]:
        """The Lyapunov matrix `P` solving `Am^T P + P Am = -Q` (batched if the fields are)."""
        solve = jnp.vectorize(solve_lyapunov, signature="(n,n),(n,n)->(n,n)")
        return solve(self.Am, self.Q)

    def project(self, theta: Float[ArrayLike, ...]) -> Float[Array, ...]:
        """Map an initial `theta_hat` into the admissible set (`<= -omega_min^2`)."""
        if self.omega_min is None:
            return jnp.asarray(theta)
        return jnp.minimum(theta, -(self.omega_min**2))

    def omega(self, theta_hat: Float[ArrayLike, ...]) -> Float[Array, ...]:
        """`omega_hat` in rad/s from `theta_hat`."""
        floor = 0.0 if self.omega_min is None else self.omega_min**2
        return safe_sqrt(jnp.maximum(jnp.negative(theta_hat), floor))

    def derivative(self, r_hat, theta_hat, r, P):
        """`(dr_hat/dt, dtheta_hat/dt)`, elementwise in tuples `r_hat = (r_hat1, r_hat2)`
        and `r = (r1, r2)`; `P` is passed in so it is computed once per solve."""
        d1 = r_hat[0] - r[0]
        d2 = r_hat[1] - r[1]
        a = self.Am
        # (Am - M^T) only differs from Am in its (0, 1) entry.
        dr1 = r_hat[1] + a[..., 0, 0] * d1 + (a[..., 0, 1] - 1.0) * d2
        dr2 = theta_hat * r[0] + a[..., 1, 0] * d1 + a[..., 1, 1] * d2
        dtheta = -self.gamma * r[0] * (P[..., 0, 1] * d1 + P[..., 1, 1] * d2)
        if self.omega_min is not None:
            at_floor = (theta_hat >= -(self.omega_min**2)) & (dtheta > 0)
            dtheta = jnp.where(at_floor, 0.0, dtheta)
        return (dr1, dr2), dtheta

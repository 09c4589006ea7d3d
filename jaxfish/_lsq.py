"""The Levenberg-Marquardt step shared by every least-squares fit of jaxfish.

`fit_open_loop`, `fit_time_domain` and `fit_imp` (through
`_gauss_newton.adam_then_levenberg_marquardt`) polish their Adam result with the same
Levenberg-Marquardt iteration: Marquardt's diagonal scaling of the damping, floored so that
a vanishing column (a parameter at a bound) still gives a solvable system, a Cholesky solve
of the damped normal equations, and the damping divided by 3 after an accepted step and
multiplied by 4 after a rejected one. The rule is written once, here.
"""

from __future__ import annotations

import jax.numpy as jnp
from jax.scipy.linalg import cho_factor, cho_solve
from jaxtyping import Array, Bool, Float

from ._types import AnyArray

#: Initial damping, and the range the damping is kept in.
INITIAL_DAMPING = 1e-3
_DAMPING_RANGE = (1e-12, 1e12)


def damped_step(
    jac: Float[AnyArray, "M P"], r: Float[AnyArray, " M"], lam: Float[AnyArray, ""]
) -> Float[Array, " P"]:
    """The Levenberg-Marquardt step `(J^T J + lam D)^-1 J^T r` (to be subtracted).

    `D` is the diagonal of `J^T J` (Marquardt's scaling) plus `1e-12` of its largest entry
    and the smallest normal float. The damped matrix is symmetric positive definite, and
    Cholesky compiles much faster than a pivoted LU on CPU; a failed factorisation gives
    NaN, whose step the caller rejects (its cost is not lower).
    """
    hess, grad = jac.T @ jac, jac.T @ r
    d = jnp.diag(hess)
    damping = lam * (d + 1e-12 * jnp.max(d) + jnp.finfo(d.dtype).tiny)
    return cho_solve(cho_factor(hess + jnp.diag(damping), lower=True), grad)


def next_damping(lam: Float[AnyArray, "*N"], accepted: Bool[AnyArray, "*N"]) -> Float[Array, "*N"]:
    """The damping after a step: `lam / 3` if it was accepted, `4 lam` if not, clipped."""
    return jnp.clip(jnp.where(accepted, lam / 3, lam * 4), *_DAMPING_RANGE)

"""The least-squares engine of every jaxfish fit: multistart Adam, then Levenberg-Marquardt,
then the best start per dataset with its Jacobian diagnostics.

`fit_open_loop`, `fit_imp` and `fit_time_domain` (and their bootstraps) all minimise
`|r(z)|^2` over unconstrained internal parameters `z` with [`least_squares`][]:

1. `steps` Adam steps (optax) from every start, keeping the best iterate evaluated;
2. `polish_steps` Levenberg-Marquardt steps from it: Marquardt's diagonal scaling of the
   damping, floored so that a vanishing column (a parameter at a bound) still gives a
   solvable system, a Cholesky solve of the damped normal equations, only steps that lower
   the cost accepted, the damping divided by 3 after an accepted step and multiplied by 4
   after a rejected one;
3. the start with the lowest cost per dataset, its residual Jacobian's singular values, rank
   and condition number, the Gauss-Newton covariance and the [`jaxfish.FitStatus`][].

The two phases are separate scans, so an Adam iteration pays for no Cholesky solve and a
Levenberg-Marquardt iteration for no Adam update. Every array carries leading batch axes
(datasets, starts) and every operation is elementwise over them, so the problems are solved
as if one at a time, in one compiled program.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import optax
from jax.scipy.linalg import cho_factor, cho_solve
from jaxtyping import Array, Bool, Float, Int

from .._limits import MAX_ITERATIONS, MAX_STARTS
from .._types import AnyArray
from .._validation import check_int, check_positive
from .diagnostics import at_bound, covariance, fit_status, residual_variance, summarise

#: Initial damping, and the range the damping is kept in.
INITIAL_DAMPING = 1e-3
_DAMPING_RANGE = (1e-12, 1e12)


def check_options(*, steps, polish_steps, learning_rate, gtol, n_starts=1) -> None:
    """The engine's options, checked where a fit takes them (errors name the option)."""
    for name, value, least, most in (
        ("n_starts", n_starts, 1, MAX_STARTS),
        ("steps", steps, 0, MAX_ITERATIONS),
        ("polish_steps", polish_steps, 0, MAX_ITERATIONS),
    ):
        check_int(name, value, least, most)
    check_positive("learning_rate", learning_rate)
    check_positive("gtol", gtol)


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


def _expand(mask, like):
    """`mask` (*B,) broadcast against `like` (*B, ...)."""
    return mask.reshape(mask.shape + (1,) * (like.ndim - mask.ndim))


def adam_update(
    optimiser: optax.GradientTransformation, z: Float[Array, "*B P"], state, grad
) -> tuple[Float[Array, "*B P"], Any]:
    """One Adam update of `z` (every optimiser of jaxfish steps through here: the fits'
    `adam` scan and the worst-case search's host loop). A non-finite gradient entry is taken
    as 0, so one bad iterate does not poison Adam's moments."""
    grad = jnp.asarray(grad)
    # optax mixes its int32 step count with floats, which strict promotion would reject.
    with jax.numpy_dtype_promotion("standard"):
        updates, state = optimiser.update(jnp.where(jnp.isfinite(grad), grad, 0.0), state)
    # optax types apply_updates' result as a generic pytree; z is an array.
    return jnp.asarray(optax.apply_updates(z, updates)), state


def adam(
    value_and_grad: Callable, z0: Float[Array, "*B P"], learning_rate, steps: int
) -> Float[Array, "*B P"]:
    """`steps` Adam steps on every problem of the batch at once; returns each problem's best
    evaluated iterate (of `z0` and the first `steps - 1` updates: the last update is never
    evaluated, which saves a residual evaluation and keeps the fits as they were).

    `value_and_grad(z)` gives the costs (*B,) and their gradients (*B, P). Adam is
    elementwise, so the problems move as if run separately; a non-finite gradient entry is
    taken as 0, so one bad iterate does not poison Adam's moments.
    """
    optimiser = optax.adam(learning_rate)

    def step(carry, _):
        z, state, z_best, c_best = carry
        c, g = value_and_grad(z)
        better = c < c_best  # False for NaN
        z_best, c_best = jnp.where(_expand(better, z), z, z_best), jnp.where(better, c, c_best)
        z, state = adam_update(optimiser, z, state, g)
        return (z, state, z_best, c_best), None

    init = (z0, optimiser.init(z0), z0, jnp.full(z0.shape[:-1], jnp.inf, z0.dtype))
    (_, _, z_best, _), _ = jax.lax.scan(step, init, length=steps)
    return z_best


def levenberg_marquardt(
    residuals_and_jacobian: Callable, z0: Float[Array, "*B P"], steps: int
) -> tuple[Float[Array, "*B P"], Float[Array, "*B M"], Float[Array, "*B M P"]]:
    """`steps` Levenberg-Marquardt steps on every problem of the batch, each with its own
    damping and accept/reject decision; returns the accepted `(z, r, J)`.

    `residuals_and_jacobian(z)` gives the residuals (*B, M) and their Jacobian (*B, M, P).
    """
    step_of = jnp.vectorize(damped_step, signature="(m,p),(m),()->(p)")

    # Candidate first: each iteration evaluates a candidate, then proposes the next one, so
    # the residuals and their Jacobian are traced and compiled once (inside the scan). The
    # first candidate is `z0` itself, accepted whatever its cost.
    def step(carry, i):
        candidate, z, r, jac, lam = carry
        r_new, jac_new = residuals_and_jacobian(candidate)
        first = i == 0
        ok = first | (jnp.sum(r_new**2, -1) < jnp.sum(r**2, -1))  # False for NaN
        z, r, jac = (
            jnp.where(_expand(ok, n), n, o) for n, o in ((candidate, z), (r_new, r), (jac_new, jac))
        )
        lam = jnp.where(first, lam, next_damping(lam, ok))
        return (z - step_of(jac, r, lam), z, r, jac, lam), None

    shapes = jax.eval_shape(residuals_and_jacobian, z0)
    r0, jac0 = (jnp.zeros(x.shape, z0.dtype) for x in shapes)
    init = (z0, z0, r0, jac0, jnp.full(z0.shape[:-1], INITIAL_DAMPING, z0.dtype))
    (_, z, r, jac, _), _ = jax.lax.scan(step, init, jnp.arange(steps + 1))
    return z, r, jac


class LeastSquaresResult(eqx.Module):
    """Result of [`least_squares`][] for N datasets (the best of S starts each).

    **Fields:**

    - `z`: (N, P) internal parameters of the best start.
    - `residuals`: (N, M) and `jacobian`: (N, M, P) there.
    - `cost`: (N,) `|r|^2` there; `start_costs`: (N, S) of every start (inf if not finite).
    - `start_index`: (N,) which start won.
    - `grad_norm`: (N,) `|2 J^T r|`.
    - `singular_values` (N, P), `rank` (N,), `condition_number` (N,): of `jacobian`
        (`jaxfish._fit.diagnostics.summarise`).
    - `sigma2`: (N,) residual variance `cost / (n_residuals - rank)`, or 1 with
        `absolute_sigma`.
    - `covariance`: (N, P, P) `sigma2 (J^T J)^+`; `null_space`: (N, P, P) the orthonormal
        projector on the Jacobian's null space (for `derived_stderr`).
    - `at_bound`: (N, P) `jaxfish._fit.diagnostics.at_bound`.
    - `status`: (N,) the [`jaxfish.FitStatus`][] code (without a stability test).
    """

    z: Float[Array, "*N P"]
    residuals: Float[Array, "*N M"]
    jacobian: Float[Array, "*N M P"]
    cost: Float[Array, "*N"]
    start_costs: Float[Array, "*N S"]
    start_index: Int[Array, "*N"]
    grad_norm: Float[Array, "*N"]
    singular_values: Float[Array, "*N P"]
    rank: Int[Array, "*N"]
    condition_number: Float[Array, "*N"]
    sigma2: Float[Array, "*N"]
    covariance: Float[Array, "*N P P"]
    null_space: Float[Array, "*N P P"]
    at_bound: Bool[Array, "*N P"]
    status: Int[Array, "*N"]


@eqx.filter_jit
def least_squares(
    residuals: Callable,
    z0: Float[Array, "N S P"],
    *,
    data,
    args=None,
    steps: int,
    polish_steps: int,
    learning_rate: Float[AnyArray, ""] | float,
    gtol: Float[AnyArray, ""] | float,
    with_jacobian: Callable | None = None,
    cost_and_gradient: Callable | None = None,
    vectorised: bool = False,
    absolute_sigma: bool = False,
    n_residuals: Int[AnyArray, " N"] | None = None,
) -> LeastSquaresResult:
    """Minimise `|r(z)|^2` for N datasets from S starts each; keep each dataset's best start.

    **Arguments:**

    - `residuals`: `residuals(z, data_n, args) -> r` with `z` (P,), `data_n` one dataset's
        slice of `data`, `r` (M,); with `vectorised=True` it takes and returns the whole
        batch instead, `z` (N, S, P) and `data` -> (N, S, M) (problems must not interact).
    - `z0`: (N, S, P) starts.
    - `data`: a pytree of arrays with a leading dataset axis N.
    - `args`: a pytree shared by all datasets.
    - `steps`, `polish_steps`: Adam steps, then Levenberg-Marquardt steps.
    - `learning_rate`: Adam's learning rate; `gtol`: the gradient test
        `grad_norm <= gtol (1 + cost)` of `status`.
    - `with_jacobian`: `(z, data_n, args) -> (r, J)` (same batching as `residuals`), e.g. a
        hand-written Jacobian; default forward mode (`jax.jacfwd`; for `vectorised`, one
        tangent shared by the batch, which gives every problem its own columns).
    - `cost_and_gradient`: `(z, data, args) -> (cost, grad)` for the Adam phase, always on the
        whole batch ((N, S), (N, S, P)), e.g. reverse mode through an ODE solve; default
        `|r|^2` and `2 J^T r` from `with_jacobian`.
    - `absolute_sigma`: `sigma2 = 1` (the residuals are already scaled by their noise).
    - `n_residuals`: (N,) residuals that count per dataset (e.g. without masked samples) for
        `sigma2`; default M.

    **Returns:**

    A `LeastSquaresResult`.
    """
    if z0.ndim != 3:
        raise ValueError(f"z0 must have shape (datasets, starts, parameters), got {z0.shape}")
    for name, value in (("steps", steps), ("polish_steps", polish_steps)):
        check_int(name, value, 0)
    if with_jacobian is None:
        with_jacobian = _forward_jacobian(residuals, vectorised)
    per_start = jax.vmap(with_jacobian, in_axes=(0, None, None))
    over_data = jax.vmap(per_start, in_axes=(0, 0, None))

    def res_jac(z):
        return with_jacobian(z, data, args) if vectorised else over_data(z, data, args)

    def value_and_grad(z):
        if cost_and_gradient is not None:
            return cost_and_gradient(z, data, args)
        r, jac = res_jac(z)
        return jnp.sum(r**2, -1), 2 * jnp.einsum("...mp,...m->...p", jac, r)

    z = adam(value_and_grad, z0, jnp.asarray(learning_rate, z0.dtype), steps)
    z, r, jac = levenberg_marquardt(res_jac, z, polish_steps)
    costs = jnp.sum(r**2, -1)
    costs = jnp.where(jnp.isfinite(costs), costs, jnp.inf)
    best = jnp.argmin(costs, axis=1)
    pick = jnp.arange(best.shape[0]), best
    z, r, jac = z[pick], r[pick], jac[pick]
    m = jnp.full(best.shape, r.shape[-1]) if n_residuals is None else jnp.asarray(n_residuals)
    diagnose = functools.partial(_diagnose, gtol=gtol, absolute_sigma=absolute_sigma)
    return jax.vmap(diagnose)(z, r, jac, m, costs, best)


def _forward_jacobian(residuals, vectorised):
    # The residuals come out of the Jacobian's own evaluation (`has_aux`), not from a
    # second call: where they are a sweep, that is one solve per iteration, not two.
    def with_value(res):
        def both(z):
            r = res(z)
            return r, r

        return both

    if not vectorised:

        def one(z, data, args):
            res = functools.partial(residuals, data=data, args=args)
            jac, r = jax.jacfwd(with_value(res), has_aux=True)(z)
            return r, jac

        return one

    def batch(z, data, args):
        def shifted(dz):
            return residuals(z + dz, data, args)

        zero = jnp.zeros(z.shape[-1], z.dtype)
        jac, r = jax.jacfwd(with_value(shifted), has_aux=True)(zero)
        return r, jac

    return batch


def _diagnose(z, r, jac, n_residuals, start_costs, start_index, *, gtol, absolute_sigma):
    cost = r @ r
    grad_norm = jnp.linalg.norm(2 * jac.T @ r)
    summary = summarise(jac)
    if absolute_sigma:
        sigma2 = jnp.ones_like(cost)
    else:
        sigma2 = residual_variance(cost, n_residuals, summary.rank)
    cov, null = covariance(jac, sigma2)
    bound = at_bound(z, jac)
    identifiable = summary.rank == z.shape[-1]
    status = fit_status(cost, grad_norm <= gtol * (1 + cost), identifiable, jnp.any(bound))
    return LeastSquaresResult(
        z=z,
        residuals=r,
        jacobian=jac,
        cost=cost,
        start_costs=start_costs,
        start_index=start_index,
        grad_norm=grad_norm,
        singular_values=summary.singular_values,
        rank=summary.rank,
        condition_number=summary.condition_number,
        sigma2=sigma2,
        covariance=cov,
        null_space=null,
        at_bound=bound,
        status=status,
    )

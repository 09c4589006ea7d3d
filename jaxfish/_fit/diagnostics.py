"""Diagnostics of every least-squares fit (JAX): fit status, identifiability and uncertainty
from the residual Jacobian (the minimiser is `engine.least_squares`).

Everything works on one problem and runs under `jit`/`vmap`: singular values, numerical rank
and condition number of the Jacobian, the Gauss-Newton covariance `sigma^2 (J^T J)^+` (a
pseudo-inverse, so it also exists for rank-deficient fits) and the standard errors of derived
quantities, reported as `inf` when the quantity moves along the Jacobian's null space (it is
then not identified by the data).
"""

from __future__ import annotations

import enum

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from .._config import require_x64 as require_x64
from .._types import AnyArray

#: Singular values below `RANK_RTOL * s_max` count as zero (the fits' Jacobians are taken in
#: logarithmic or similarly scaled parameters, so this compares relative sensitivities): a
#: combination of parameters the residuals see a million times more weakly than the best
#: determined one is, at any realistic noise, not determined by the data. Well-posed fits
#: of these models have condition numbers of 1-1e3; gains running off along a flat valley
#: grow theirs without bound.
RANK_RTOL = 1e-6
#: An internal (unconstrained) parameter this far out has its natural parameter within
#: `exp(-28)` (7e-13) of a bound, relative to the span (or absolutely, for a `lower +
#: exp(z)` map): the optimum is on the bound, not inside the domain.
AT_BOUND_Z = 28.0


def at_bound(z: Float[AnyArray, " P"], jac: Float[AnyArray, "M P"]) -> Bool[Array, " P"]:
    """Which parameters sit on a bound of their domain: their internal value `z` is within
    `AT_BOUND_Z` of the map's end, or their Jacobian column (in `z`, whose slope vanishes
    at the bound) is below `RANK_RTOL` of the largest singular value, so the data cannot
    tell the fitted value from the bound itself."""
    s_max = jnp.linalg.norm(jac, ord=2)
    column = jnp.linalg.norm(jac, axis=0)
    return (jnp.abs(z) >= AT_BOUND_Z) | (column <= RANK_RTOL * s_max)


def require_precision(name: str, x) -> None:
    """Refuse float64 (or complex128) data while JAX's 64-bit mode is off, where JAX would
    silently fit them in float32. Data already in float32 (or JAX arrays) pass."""
    if isinstance(x, jax.Array) or jax.config.read("jax_enable_x64"):
        return
    try:
        dtype = np.asarray(x).dtype
    except (TypeError, ValueError):
        return  # not array-like: the argument's own check reports it
    if dtype in (np.dtype(np.float64), np.dtype(np.complex128)):
        require_x64(f"{name} ({dtype} data)", alternative=f"pass {name} as float32/complex64")


class FitStatus(enum.IntEnum):
    """Outcome of a least-squares fit, one per dataset (the fits' `status` field).

    - `CONVERGED`: finite cost, gradient test passed, every parameter identified.
    - `NOT_CONVERGED`: the gradient test failed (more steps or starts may help).
    - `UNIDENTIFIABLE`: the residual Jacobian is rank-deficient (condition number above
      `1 / RANK_RTOL`): some combination of parameters is not determined by the data
      (e.g. gains running to 1e5-1e6 along a flat valley); their standard errors are inf.
    - `AT_BOUND`: some parameter sits on a bound of its domain (`at_bound`).
    - `NOT_FINITE`: the cost is NaN or inf.
    - `UNSTABLE`: the fitted closed loop is not Hurwitz (time-domain fits).
    """

    CONVERGED = 0
    NOT_CONVERGED = 1
    UNIDENTIFIABLE = 2
    AT_BOUND = 3
    NOT_FINITE = 4
    UNSTABLE = 5


def fit_status(
    cost: Float[AnyArray, "*N"],
    grad_ok: Bool[AnyArray, "*N"],
    identifiable: Bool[AnyArray, "*N"],
    at_bound: Bool[AnyArray, "*N"],
    stable: Bool[AnyArray, "*N"] | bool = True,
) -> Int[Array, "*N"]:
    """The [`jaxfish.FitStatus`][] code per dataset; the first failing test wins, in the
    order not finite, unstable, at a bound, unidentifiable, not converged."""
    code = {s: jnp.asarray(int(s), jnp.int32) for s in FitStatus}
    status = jnp.where(grad_ok, code[FitStatus.CONVERGED], code[FitStatus.NOT_CONVERGED])
    status = jnp.where(identifiable, status, code[FitStatus.UNIDENTIFIABLE])
    status = jnp.where(at_bound, code[FitStatus.AT_BOUND], status)
    status = jnp.where(stable, status, code[FitStatus.UNSTABLE])
    return jnp.where(jnp.isfinite(cost), status, code[FitStatus.NOT_FINITE])


class JacobianSummary(eqx.Module):
    """Rank diagnostics of an (M, P) residual Jacobian `J` (with respect to the fit's internal,
    logarithmic parameters, so the numbers compare relative sensitivities).

    **Fields:**

    - `singular_values`: (P,) in decreasing order; zeros pad them when P > M.
    - `rank`: number of singular values above `RANK_RTOL * s_max` (and numpy's
        `max(M, P) * eps * s_max`).
    - `condition_number`: `s_max / s_min` over all P (`inf` if some `s` is exactly 0).
    """

    singular_values: Float[Array, "*N P"]
    rank: Int[Array, "*N"]
    condition_number: Float[Array, "*N"]


def _svd(jac):
    m, p = jac.shape
    _, s, vt = jnp.linalg.svd(jac, full_matrices=True)
    s = jnp.concatenate([s, jnp.zeros(max(p - m, 0), s.dtype)])
    tol = max(max(m, p) * float(jnp.finfo(jac.dtype).eps), RANK_RTOL) * s[0]
    # An all-zero or non-finite Jacobian has rank 0: nothing is determined.
    return s, vt, (s > tol) & jnp.isfinite(s[0]) & (s[0] > 0)


def summarise(jac: Float[AnyArray, "M P"]) -> JacobianSummary:
    """Singular values, numerical rank and condition number of `jac`."""
    s, _, keep = _svd(jac)
    cond = jnp.where(s[-1] > 0, s[0] / jnp.where(s[-1] > 0, s[-1], 1.0), jnp.inf)
    cond = jnp.where(jnp.isfinite(s[0]), cond, jnp.nan)
    return JacobianSummary(s, jnp.sum(keep), cond)


def covariance(
    jac: Float[AnyArray, "M P"], sigma2: Float[ArrayLike, ""]
) -> tuple[Float[Array, "P P"], Float[Array, "P P"]]:
    """`sigma2 (J^T J)^+` and an orthonormal null-space projector of `J` (P, P).

    The pseudo-inverse drops the directions the data do not determine, so on its own it would
    understate their uncertainty (as zero); [`derived_stderr`][] uses the projector to report
    those as `inf` instead.
    """
    s, vt, keep = _svd(jac)
    inv_s2 = jnp.where(keep, 1.0 / jnp.where(keep, s, 1.0) ** 2, 0.0)
    cov = jnp.asarray(sigma2) * (vt.T * inv_s2) @ vt
    null = (vt.T * (~keep).astype(vt.dtype)) @ vt
    return cov, null


def derived_stderr(
    grad: Float[AnyArray, "K P"], cov: Float[AnyArray, "P P"], null: Float[AnyArray, "P P"]
) -> Float[Array, " K"]:
    """Delta-method standard errors `sqrt(diag(G C G^T))` of K derived quantities with gradient
    `G` (K, P); `inf` where a row of `G` has a null-space component above 1e-6 of its norm (the
    data do not determine the quantity), NaN where the row is zero (the quantity is pinned at
    the floor of a reparametrisation, e.g. a gain fitted to 0, where no local error exists)."""
    var = jnp.einsum("kp,pq,kq->k", grad, cov, grad)
    size = jnp.linalg.norm(grad, axis=1)
    unidentified = jnp.linalg.norm(grad @ null, axis=1) > 1e-6 * size
    se = jnp.where(unidentified, jnp.inf, jnp.sqrt(jnp.maximum(var, 0.0)))
    return jnp.where(size > 0, se, jnp.nan)


def residual_variance(
    cost: Float[AnyArray, ""], n_residuals: int | Array, rank: Int[AnyArray, ""]
) -> Float[Array, ""]:
    """`cost / (M - rank)`, the residual variance estimate (NaN without degrees of freedom)."""
    dof = n_residuals - rank
    return jnp.where(dof > 0, cost / jnp.maximum(dof, 1).astype(cost.dtype), jnp.nan)


def open_loop_uncertainty(fit, freq_hz, cp) -> tuple[Float[Array, "*N 4"], Float[Array, "*N 4 4"]]:
    """Gauss-Newton standard errors of a [`jaxfish.fit_open_loop`][] result.

    Linearises the residuals `log(CP_model / cp)` (real and imaginary parts, JAX forward mode)
    in the natural parameters k1, k2, k3, tau at `fit.params`; `sigma^2 = cost / (2F - rank)`.

    **Arguments:**

    - `fit`: the [`jaxfish.OpenLoopFit`][] of `cp`.
    - `freq_hz`, `cp`: the data it was fitted to ((F,), and (F,) or (N, F)).

    **Returns:**

    `(stderr, cov)` of shapes (N, 4) and (N, 4, 4) (no N for one dataset); `inf` entries mark
    parameters the data do not determine.
    """
    from .open_loop import OpenLoopFit

    if not isinstance(fit, OpenLoopFit):
        raise TypeError(f"fit must be a jf.OpenLoopFit, got {type(fit).__name__}")
    cp = jnp.asarray(cp)
    if cp.shape != fit.params.shape[:-1] + (jnp.shape(freq_hz)[0],):
        raise ValueError(
            f"cp {cp.shape} does not match fit.params {fit.params.shape} and "
            f"freq_hz {jnp.shape(freq_hz)}"
        )
    w = 2 * jnp.pi * jnp.asarray(freq_hz, fit.params.dtype)
    flat_p, flat_cp = fit.params.reshape(-1, 4), cp.reshape(-1, cp.shape[-1])
    stderr, cov = _open_loop_uncertainty(flat_p, flat_cp, w)
    return stderr.reshape(fit.params.shape), cov.reshape(fit.params.shape + (4,))


@jax.jit
def _open_loop_uncertainty(params, cp, w):
    from .open_loop import _response

    def one(p, data):
        def res(q):
            d = jnp.log(_response(q, w) / data)
            return jnp.concatenate([d.real, d.imag])

        r, jac = res(p), jax.jacfwd(res)(p)
        summary = summarise(jac)
        cov, null = covariance(jac, residual_variance(r @ r, r.shape[0], summary.rank))
        return derived_stderr(jnp.eye(4, dtype=p.dtype), cov, null), cov

    return jax.vmap(one)(params, cp)

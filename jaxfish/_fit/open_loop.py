"""Batched fit of the second-order open loop `(k1 s + k2) / (s (s + k3)) exp(-tau s)`.

Every (dataset, start) pair is an independent 4-parameter problem; all of them run in one
jit-compiled program of the least-squares engine (`engine.least_squares`): Adam from a
deterministic set of starts, then a short Levenberg-Marquardt polish, then the best start per
dataset is kept.
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Complex, Float, Int

from .._options import (
    OPEN_LOOP_OPTIMIZER,
    OptimizerSettings,
    optimizer_settings,
    refuse_unknown,
)
from .._scaling import power_of_two
from .._types import ArrayInput
from .._validation import as_float_array, check_finite, check_positive, is_concrete
from .diagnostics import FitStatus, derived_stderr, require_precision
from .engine import check_options, least_squares

__all__ = ["OpenLoopFit", "fit_open_loop", "open_loop_response"]

_Z_CLIP = 40.0  # keeps exp(z) finite while Adam explores; far beyond any sensible parameter


class OpenLoopFit(eqx.Module):
    """Result of [`jaxfish.fit_open_loop`][]; fields carry the batch shape of `cp` (N or none).

    **Fields:**

    - `params`: (N, 4) best parameters, in the order k1, k2, k3, tau (tau in seconds).
    - `cost`: (N,) `sum_f |log(CP_model(j w_f) / cp_f)|^2` at `params` (principal log).
    - `grad_norm`: (N,) norm of the cost's gradient with respect to the unconstrained (internal)
        parameters at `params`.
    - `converged`: (N,) `status == FitStatus.CONVERGED`: the cost is finite,
        `grad_norm <= gtol * (1 + cost)`, no parameter is at a bound and every parameter is
        identified. A fit that is not converged found no (unique) model.
    - `status`: (N,) a [`jaxfish.FitStatus`][] code saying which test failed.
    - `stderr`: (N, 4) Gauss-Newton standard errors of `params`, `sigma^2 (J^T J)^+` with
        `sigma^2 = cost / (2F - rank)`; `inf` for parameters at a bound or moving along an
        unidentified direction.
    - `identifiable`: (N,) the residual Jacobian (in the internal parameters) has full rank.
    - `jacobian_rank`, `condition_number`: (N,) of that Jacobian (rank rule: singular
        values above `RANK_RTOL` times the largest).
    - `at_bound`: (N, 4) which parameters sit on a bound (including a lower bound of 0):
        within reach of the reparametrisation's end, or so close that the residuals cannot
        tell the value from the bound (Jacobian column below `RANK_RTOL` of the largest
        singular value).
    - `start_index`: (N,) which start gave `params`.
    - `steps`, `polish_steps`, `n_starts`: the Adam steps, Levenberg-Marquardt steps and starts
        used (static).
    """

    params: Float[Array, "*N 4"]
    cost: Float[Array, "*N"]
    grad_norm: Float[Array, "*N"]
    converged: Bool[Array, "*N"]
    start_index: Int[Array, "*N"]
    status: Int[Array, "*N"]
    stderr: Float[Array, "*N 4"]
    identifiable: Bool[Array, "*N"]
    jacobian_rank: Int[Array, "*N"]
    condition_number: Float[Array, "*N"]
    at_bound: Bool[Array, "*N 4"]
    steps: int = eqx.field(static=True)
    polish_steps: int = eqx.field(static=True)
    n_starts: int = eqx.field(static=True)

    def response(self, freq_hz: ArrayInput) -> Complex[Array, "*N F"]:
        """The fitted open loop at `freq_hz` (Hz); see [`jaxfish.open_loop_response`][]."""
        return open_loop_response(self.params, freq_hz)


def open_loop_response(params: ArrayInput, freq_hz: ArrayInput) -> Complex[Array, "*N F"]:
    """Open loop `CP(s) = (k1 s + k2) / (s (s + k3)) exp(-tau s)` at `s = 2 pi j freq_hz`.

    **Arguments:**

    - `params`: (..., 4) parameters k1, k2, k3, tau (tau in seconds).
    - `freq_hz`: (F,) frequencies in Hz, > 0.

    **Returns:**

    Complex array of shape (..., F).
    """
    params = as_float_array("params")(params)
    freq_hz = as_float_array("freq_hz")(freq_hz)
    if params.ndim < 1 or params.shape[-1] != 4:
        raise ValueError(f"params must have shape (..., 4), got {params.shape}")
    if freq_hz.ndim != 1 or freq_hz.shape[0] == 0:
        raise ValueError(f"freq_hz must be a non-empty 1-D array, got shape {freq_hz.shape}")
    check_finite("params", params)
    check_positive("freq_hz", freq_hz)
    return _response(params, 2 * jnp.pi * freq_hz.astype(params.dtype))


def fit_open_loop(
    freq_hz: ArrayInput,
    cp: ArrayInput,
    *,
    n_starts: int = 16,
    bounds: tuple = ((0.0, 0.0, 0.0, 0.0), (np.inf, np.inf, np.inf, np.inf)),
    optimizer: OptimizerSettings | None = None,
    **deprecated_keywords,
) -> OpenLoopFit:
    """Fit `(k1 s + k2) / (s (s + k3)) exp(-tau s)` to open-loop responses, all datasets at once.

    Minimises `cost = sum_f |log(CP_model(j w_f) / cp_f)|^2` (principal complex log, so gain
    errors count in log ratio and phase errors in radians, wrapped to (-pi, pi]). The wrap makes
    the cost multimodal in tau: a delay off by more than about pi / w_max lands in another
    basin. The starts therefore spread tau over [0, 2 pi / w_max) and k3 over
    [0.1 w_min, 10 w_max] (a Halton set); k1, k2 of each start solve a linear least-squares
    problem for that (k3, tau); delays beyond about 1 / max(freq_hz) (0.49 s for the LIMBS
    frequencies) may need more starts. Each start runs `steps` Adam steps, then `polish_steps`
    Levenberg-Marquardt steps; the best start per dataset wins.

    A parameter whose optimum is a lower bound of 0 comes out as about 4e-18 (the floor of the
    reparametrisation). Some data prefer the limit k3 -> inf with k1 / k3 and k2 / k3 fixed (a
    PI-like open loop): the cost converges, k1, k2, k3 grow to 1e5-1e7 and are not
    identifiable. Such fits, and fits with a parameter at a bound, are reported with
    `converged=False`, their `status`, `identifiable`, `at_bound` and infinite `stderr`;
    finite upper `bounds` keep the gains in range.

    **Arguments:**

    - `freq_hz`: (F,) frequencies in Hz, > 0.
    - `cp`: (N, F) or (F,) complex open-loop responses, finite and nonzero.
    - `n_starts`: starts per dataset.
    - `bounds`: `(lower, upper)`, each four numbers for k1, k2, k3, tau, with
        `0 <= lower < upper`; `upper` may be `inf`. Kept by reparametrisation
        (`lower + exp(z)`, or a scaled sigmoid when `upper` is finite).
    - `optimizer`: a [`jaxfish.OptimizerSettings`][]; its `None` fields default to
        `steps=200` Adam steps per start (learning rate `learning_rate=0.05`, on the
        unconstrained parameters), then `polish_steps=30` Levenberg-Marquardt steps,
        and `gtol=1e-6`, the gradient tolerance of `converged`. The keywords `steps=`,
        `polish_steps=`, `learning_rate=`, `gtol=` are deprecated (one release).

    **Returns:**

    An [`jaxfish.OpenLoopFit`][] whose fields have cp's batch shape (none for a 1-D `cp`).
    """
    steps, polish_steps, learning_rate, gtol = optimizer_settings(
        "jf.fit_open_loop", optimizer, deprecated_keywords, **OPEN_LOOP_OPTIMIZER
    )
    refuse_unknown("jf.fit_open_loop", deprecated_keywords, ())
    freq_hz, cp, lower, upper = _check_inputs(freq_hz, cp, bounds)
    check_options(
        n_starts=n_starts,
        steps=steps,
        polish_steps=polish_steps,
        learning_rate=learning_rate,
        gtol=gtol,
    )
    batched = cp.ndim == 2
    # The model's gains k1, k2 scale with cp and the cost is a log ratio, so the fit is
    # scale invariant: fit each dataset's cp over a power of two of its geometric mean
    # (exact), so that a response of 1e-300 or 1e300 neither underflows nor overflows,
    # and scale the gains back. Bounds on the gains (other than 0 and inf) fix their
    # scale, and then the data are fitted as given.
    cp2 = cp if batched else cp[None]
    free = jnp.all(lower[:2] == 0) & jnp.all(jnp.isinf(upper[:2]))
    unit = jnp.where(free, power_of_two(jnp.exp(jnp.mean(jnp.log(jnp.abs(cp2)), axis=-1))), 1.0)
    per = jnp.where(jnp.arange(4) < 2, unit[:, None], 1.0)  # (N, 4): k1, k2 scale
    cp2 = cp2 / unit[:, None].astype(cp2.dtype)
    lr = jnp.asarray(learning_rate, dtype=freq_hz.dtype)
    fit, params, cost, stderr = _fit(
        freq_hz,
        cp2,
        lower,
        upper,
        lr,
        jnp.asarray(gtol, dtype=freq_hz.dtype),
        n_starts=n_starts,
        steps=steps,
        polish_steps=polish_steps,
    )
    params, stderr = params * per, stderr * per
    stderr = jnp.where(fit.at_bound, jnp.inf, stderr)
    identifiable = fit.rank == 4
    converged = fit.status == FitStatus.CONVERGED
    out = (params, cost, fit.grad_norm, converged, fit.start_index, fit.status, stderr)
    out = out + (identifiable, fit.rank, fit.condition_number, fit.at_bound)
    if not batched:
        out = tuple(x[0] for x in out)
    return OpenLoopFit(*out, steps=steps, polish_steps=polish_steps, n_starts=n_starts)


def _check_inputs(freq_hz, cp, bounds):
    require_precision("freq_hz", freq_hz)
    require_precision("cp", cp)
    freq_hz = as_float_array("freq_hz")(freq_hz)
    if freq_hz.ndim != 1 or freq_hz.shape[0] == 0:
        raise ValueError(f"freq_hz must be a non-empty 1-D array, got shape {freq_hz.shape}")
    check_positive("freq_hz", freq_hz)
    if isinstance(cp, (str, bytes)) or not jnp.iscomplexobj(cp):
        raise TypeError(f"cp must be a complex array, got {getattr(cp, 'dtype', type(cp))}")
    cp = jnp.asarray(cp)
    if cp.ndim not in (1, 2) or cp.size == 0:
        raise ValueError(f"cp must be a non-empty (F,) or (N, F) array, got shape {cp.shape}")
    if cp.shape[-1] != freq_hz.shape[0]:
        raise ValueError(
            f"cp's last axis ({cp.shape[-1]}) must match freq_hz's length ({freq_hz.shape[0]})"
        )
    check_finite("cp", cp)
    if is_concrete(cp) and np.any(np.asarray(cp) == 0):
        raise ValueError("cp must be nonzero (its log enters the cost)")
    real = jnp.real(cp).dtype
    try:
        lower, upper = (jnp.asarray(b, dtype=real) for b in bounds)
    except (TypeError, ValueError) as err:
        raise TypeError(f"bounds must be (lower, upper) of 4 real numbers each: {err}") from err
    if lower.shape != (4,) or upper.shape != (4,):
        raise ValueError(f"bounds must be (lower, upper) of 4 numbers, got {bounds!r}")
    check_finite("bounds lower", lower)
    if is_concrete(upper) and not (np.all(lower >= 0) and np.all(upper > lower)):
        raise ValueError(f"bounds must satisfy 0 <= lower < upper, got {bounds!r}")
    return freq_hz.astype(real), cp, lower, upper


@eqx.filter_jit
def _fit(freq_hz, cp, lower, upper, lr, gtol, *, n_starts, steps, polish_steps):
    w = 2 * jnp.pi * freq_hz
    data = jnp.concatenate([jnp.log(jnp.abs(cp)), jnp.angle(cp)], axis=-1)
    unit = jnp.asarray(_halton(n_starts), dtype=w.dtype)
    z0 = jax.vmap(lambda c: _starts(w, c, unit, lower, upper))(cp)
    fit = least_squares(
        _residuals,
        z0,
        data=data,
        args=(w, lower, upper),
        with_jacobian=_residuals_and_jacobian,
        steps=steps,
        polish_steps=polish_steps,
        learning_rate=lr,
        gtol=gtol,
    )
    params, slope = _to_params(fit.z, lower, upper)
    # Report the contract's cost (complex principal log) rather than the internal residuals.
    cost = jnp.sum(jnp.abs(jnp.log(_response(params, w) / cp)) ** 2, axis=-1)
    stderr = jax.vmap(derived_stderr)(jax.vmap(jnp.diag)(slope), fit.covariance, fit.null_space)
    return fit, params, jnp.where(jnp.isfinite(cost), cost, jnp.inf), stderr


def _response(params, w):
    s = _imag(w)
    k1, k2, k3, tau = (_real(params[..., i, None]) for i in range(4))
    return (k1 * s + k2) / (s * (s + k3)) * jnp.exp(-tau * s)


# Explicit real -> complex casts keep the code valid under strict dtype promotion.
def _imag(x):
    return jax.lax.complex(jnp.zeros_like(x), x)


def _real(x):
    return jax.lax.complex(x, jnp.zeros_like(x))


def _to_params(z, lower, upper):
    """Parameters from unconstrained `z`, and their slopes dp/dz."""
    zc = jnp.clip(z, -_Z_CLIP, _Z_CLIP)
    finite = jnp.isfinite(upper)
    # A finite stand-in span where upper is inf keeps the unused branch free of inf * 0.
    span = jnp.where(finite, upper - lower, 1.0)
    sig, ez = jax.nn.sigmoid(zc), jnp.exp(zc)
    p = jnp.where(finite, lower + span * sig, lower + ez)
    slope = jnp.where(finite, span * sig * (1 - sig), ez)
    return p, jnp.where(jnp.abs(z) < _Z_CLIP, slope, 0.0)


def _from_params(p, lower, upper):
    finite = jnp.isfinite(upper)
    span = jnp.where(finite, upper - lower, 1.0)
    u = jnp.clip((p - lower) / span, 1e-6, 1 - 1e-6)
    return jnp.where(finite, jnp.log(u) - jnp.log1p(-u), jnp.log(p - lower))


def _residuals(z, data, args):
    """Real and imaginary parts of log(CP_model / cp) (phase wrapped to [-pi, pi)), (2F,)."""
    return _residuals_and_jacobian(z, data, args)[0]


def _residuals_and_jacobian(z, data, args):
    """`_residuals` and their Jacobian (2F, 4) with respect to `z`."""
    w, lower, upper = args
    (k1, k2, k3, tau), slope = _to_params(z, lower, upper)
    num, den = k2**2 + (k1 * w) ** 2, w**2 + k3**2
    log_mag = 0.5 * jnp.log(num) - jnp.log(w) - 0.5 * jnp.log(den)
    phase = jnp.arctan2(k1 * w, k2) - jnp.pi / 2 - jnp.arctan2(w, k3) - w * tau
    n = w.shape[0]
    d_phase = phase - data[n:]
    d_phase = d_phase - 2 * jnp.pi * jnp.round(d_phase / (2 * jnp.pi))
    r = jnp.concatenate([log_mag - data[:n], d_phase])
    # Written out rather than autodiffed: it halves compile time and the wrap's offset is
    # piecewise constant, so this is the exact derivative away from the branch cut.
    zero = jnp.zeros_like(w)
    d_mag = jnp.stack([k1 * w**2 / num, k2 / num, -k3 / den, zero], axis=1)
    d_arg = jnp.stack([k2 * w / num, -k1 * w / num, w / den, -w], axis=1)
    return r, jnp.concatenate([d_mag, d_arg]) * slope


def _starts(w, cp, unit, lower, upper):
    """Starts (S, 4), unconstrained: (tau, k3) spread by `unit`, (k1, k2) by least squares."""
    tau = unit[:, 0] * 2 * jnp.pi / jnp.max(w)
    lo, hi = jnp.log(0.1 * jnp.min(w)), jnp.log(10 * jnp.max(w))
    k3 = jnp.exp(lo + unit[:, 1] * (hi - lo))
    s = _imag(w)
    # cp s (s + k3) exp(tau s) = k1 s + k2 is linear in (k1, k2); weighting each term by
    # 1 / |lhs|^2 makes it a relative (log-like) error.
    lhs = cp * s * (s + _real(k3[:, None])) * jnp.exp(_real(tau[:, None]) * s)
    weight = 1 / jnp.abs(lhs) ** 2
    k2 = jnp.sum(weight * lhs.real, axis=1) / jnp.sum(weight, axis=1)
    k1 = jnp.sum(weight * w * lhs.imag, axis=1) / jnp.sum(weight * w**2, axis=1)
    p = jnp.stack([k1, k2, k3, tau], axis=1)
    finite = jnp.isfinite(upper)
    span = jnp.where(finite, upper - lower, 1 + lower)
    p = jnp.maximum(p, lower + 1e-3 * span)
    p = jnp.where(finite, jnp.minimum(p, upper - 1e-3 * span), p)
    return _from_params(p, lower, upper)


@functools.lru_cache(maxsize=16)
def _halton(n: int) -> np.ndarray:
    """First `n` points of the 2-D Halton sequence (bases 2, 3), offset to centre the cells."""

    def radical_inverse(i: int, base: int) -> float:
        f, x = 1.0, 0.0
        while i > 0:
            f /= base
            x += f * (i % base)
            i //= base
        return x

    pts = [(radical_inverse(i, 2), radical_inverse(i, 3)) for i in range(n)]
    return (np.array(pts) + 0.5 / max(n, 1)) % 1.0

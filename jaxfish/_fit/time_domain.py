"""Time-domain fit of the tracking loop to raw trials (fish_x driven by refuge_x).

The loss differentiates through `diffrax.diffeqsolve` (see `time_model.py`): Adam steps with
reverse-mode gradients through the checkpointed adjoint (`RecursiveCheckpointAdjoint`), then a
Levenberg-Marquardt polish whose residual Jacobian is taken in forward mode
(`diffrax.ForwardMode`, a handful of tangents for 4-6 parameters). All trials of all datasets
are one ODE on a (datasets, states, trials) array: batched without a vmap around the solver.
"""

from __future__ import annotations

import functools

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from .._limits import MAX_ITERATIONS, MAX_RESAMPLES
from .._options import (
    TIME_DOMAIN_OPTIMIZER,
    OptimizerSettings,
    optimizer_settings,
    refuse_unknown,
    renamed,
)
from .._pade import check_order
from .._types import ArrayInput
from .._validation import check_finite, check_int, check_key, check_positive
from .diagnostics import FitStatus, derived_stderr, fit_status, require_x64
from .engine import check_options, least_squares
from .time_data import TrialData, prepare_trials, record_trials
from .time_model import OSCILLATOR_NAMES, PATHWAY_NAMES, loop_system, periodic_response

__all__ = [
    "TimeDomainFit",
    "bootstrap_time_domain",
    "fit_time_domain",
    "record_trials",
    "time_domain_cost",
]

_Z_CLIP = 30.0
# A generic start, not taken from any fit: k1, k2, k3, tau, k4, zeta.
DEFAULT_INIT = (2.0, 2.0, 2.0, 0.1, 1.0, 0.5)


class TimeDomainFit(eqx.Module):
    """Result of [`jaxfish.fit_time_domain`][]; fields carry the dataset batch shape (N or none).

    **Fields:**

    - `params`: (N, P) fitted parameters, named by `names` (k1, k2, k3, tau[, k4, zeta]).
    - `stderr`: (N, P) Gauss-Newton standard errors `sqrt(diag(s^2 (J^T J)^+))`, `s^2 = cost /
        (M - rank)`; `inf` for a parameter that moves along a direction the data do not
        determine, or that sits at a bound. Valid for independent sample noise; the
        residuals of real trials are correlated in time, which makes these optimistic (use
        `bootstrap_time_domain`).
    - `cov`: (N, P, P) the corresponding covariance.
    - `cost`: (N,) `sum (y - fish_x)^2 / sum fish_x^2` over the valid samples (the fraction of
        the fish's variance the model leaves unexplained).
    - `grad_norm`: (N,) norm of the cost's gradient in the internal (log) parameters.
    - `spectral_abscissa`: (N,) largest real part of the closed-loop eigenvalues (< 0: stable).
    - `converged`: (N,) `status == FitStatus.CONVERGED`: finite cost, `grad_norm <= gtol *
        (1 + cost)`, a stable loop, every parameter identified and none at a bound.
    - `status`: (N,) the [`jaxfish.FitStatus`][] code.
    - `identifiable`, `jacobian_rank`, `condition_number`: (N,) of the residual Jacobian in
        the log parameters (see [`jaxfish.OpenLoopFit`][]).
    - `at_bound`: (N, P) parameters at the edge of the log parametrisation (0 or infinity
        for the data: the rule of `jaxfish._fit.diagnostics.at_bound`); their `stderr` is inf.
    - `n_samples`: (N,) valid (non-NaN) samples used.
    - `names`, `oscillator_hz`, `steps`, `polish_steps`, `substeps`, `pade_order`: static
      configuration.
    """

    params: Float[Array, "*N P"]
    stderr: Float[Array, "*N P"]
    cov: Float[Array, "*N P P"]
    cost: Float[Array, "*N"]
    grad_norm: Float[Array, "*N"]
    spectral_abscissa: Float[Array, "*N"]
    converged: Bool[Array, "*N"]
    n_samples: Int[Array, "*N"]
    status: Int[Array, "*N"]
    identifiable: Bool[Array, "*N"]
    jacobian_rank: Int[Array, "*N"]
    condition_number: Float[Array, "*N"]
    at_bound: Bool[Array, "*N P"]
    names: tuple[str, ...] = eqx.field(static=True)
    oscillator_hz: float | tuple[float, ...] | None = eqx.field(static=True)
    steps: int = eqx.field(static=True)
    polish_steps: int = eqx.field(static=True)
    substeps: int = eqx.field(static=True)
    pade_order: int = eqx.field(default=2, static=True)

    def as_dict(self) -> dict[str, Array]:
        """`{name: params[..., i]}`."""
        return {n: self.params[..., i] for i, n in enumerate(self.names)}


def fit_time_domain(
    fish_x: ArrayInput,
    refuge_x: ArrayInput,
    *,
    sample_hz: float = 25.0,
    oscillator_hz: ArrayInput | None = None,
    init=None,
    substeps: int = 2,
    pade_order: int = 2,
    optimizer: OptimizerSettings | None = None,
    **deprecated_keywords,
) -> TimeDomainFit:
    """Fit the loop to raw trials by differentiating through the diffrax simulation.

    Each trial is taken as one period of a periodic stimulus with the fish in steady state
    (true for the LIMBS trials: 20 s, all components multiples of 0.05 Hz). Each trial's mean is
    removed from `refuge_x` and `fish_x` (the fish's origin is arbitrary, and the loop passes a
    constant unchanged, so this is the least-squares offset); NaN samples of `fish_x` are left
    out of the cost. Positivity is kept by fitting the logarithms of the parameters.

    **Arguments:**

    - `fish_x`, `refuge_x`: (trials, S) or (N, trials, S) positions at `sample_hz`, same
        shape. `refuge_x` must be finite; a dataset batch may pad missing trials with all-NaN
        `fish_x` rows (and any finite `refuge_x`).
    - `sample_hz`: sampling rate (25 Hz for LIMBS; `sample_rate_hz=` is its deprecated
        name, one release).
    - `oscillator_hz`: `None` fits the second-order pathway + Pade delay (k1, k2, k3, tau; the
        identifier assumes a single sine, so the sum-of-sines trials are fitted without it);
        a frequency in Hz fits the full loop with the oscillator frozen there (adds k4, zeta);
        a sequence of `n` frequencies fits the loop with the model's internal model of `n`
        oscillators (`jf.MultiOscillator`, sharing k4 and zeta) frozen at them, e.g. at the
        stimulus's own frequencies.
    - `init`: starting parameters (P,), default the generic `DEFAULT_INIT`.
    - `substeps`: fixed Tsit5 steps per sample interval (2: 1e-5 relative error at 25 Hz).
    - `optimizer`: a [`jaxfish.OptimizerSettings`][]: `steps` Adam steps (reverse mode,
        checkpointed adjoint; default 40, `learning_rate=0.05`), then `polish_steps`
        Levenberg-Marquardt steps (forward-mode Jacobian; default 20); `gtol` (default
        1e-6), the gradient tolerance for `converged`. The keywords `steps=`,
        `polish_steps=`, `learning_rate=`, `gtol=` are deprecated (one release).
    - `pade_order`: order of the delay's Pade approximation (default 2, the paper's).

    **Returns:**

    A [`jaxfish.TimeDomainFit`][] with the batch shape of the inputs (none for 2-D inputs).
    """
    where = "jf.fit_time_domain"
    sample_hz = renamed(where, deprecated_keywords, "sample_rate_hz", "sample_hz", sample_hz, 25.0)
    steps, polish_steps, learning_rate, gtol = optimizer_settings(
        where, optimizer, deprecated_keywords, **TIME_DOMAIN_OPTIMIZER
    )
    refuse_unknown(where, deprecated_keywords, ())
    data = prepare_trials(fish_x, refuge_x, sample_hz)
    require_x64("fit_time_domain (it computes in float64)")
    oscillator_hz = _check_options(
        steps, polish_steps, substeps, learning_rate, gtol, oscillator_hz
    )
    names = PATHWAY_NAMES if oscillator_hz is None else OSCILLATOR_NAMES
    z0 = _initial(init, len(names))
    check_order("pade_order", pade_order)
    omega = _omega(oscillator_hz)
    fit, (params, stderr, cov, abscissa) = _fit(
        z0,
        data,
        omega,
        jnp.asarray(learning_rate),
        jnp.asarray(gtol, dtype=jnp.float64),
        steps=steps,
        polish_steps=polish_steps,
        substeps=substeps,
        pade_order=pade_order,
    )
    identifiable = fit.rank == len(names)
    grad_ok = fit.grad_norm <= gtol * (1 + fit.cost)
    bound = fit.at_bound
    status = fit_status(fit.cost, grad_ok, identifiable, jnp.any(bound, -1), abscissa < 0)
    converged = status == FitStatus.CONVERGED
    n = jnp.sum(data.mask, axis=(1, 2))
    out = (params, stderr, cov, fit.cost, fit.grad_norm, abscissa, converged, n, status)
    out = out + (identifiable, fit.rank, fit.condition_number, bound)
    if not data.batched:
        out = tuple(x[0] for x in out)
    return TimeDomainFit(
        *out,
        names=names,
        oscillator_hz=oscillator_hz,
        steps=steps,
        polish_steps=polish_steps,
        substeps=substeps,
        pade_order=pade_order,
    )


def time_domain_cost(
    params: ArrayInput,
    fish_x: ArrayInput,
    refuge_x: ArrayInput,
    *,
    sample_hz: float = 25.0,
    oscillator_hz: ArrayInput | None = None,
    substeps: int = 2,
    adjoint: diffrax.AbstractAdjoint | None = None,
    pade_order: int = 2,
    **deprecated_keywords,
) -> Float[Array, ""]:
    """The cost [`jaxfish.fit_time_domain`][] minimises, at `params` (differentiable in `params`;
    the data must be concrete). `adjoint` defaults to `RecursiveCheckpointAdjoint` with one
    checkpoint per solver step (`sample_rate_hz=` is the deprecated name of `sample_hz`)."""
    where = "jf.time_domain_cost"
    sample_hz = renamed(where, deprecated_keywords, "sample_rate_hz", "sample_hz", sample_hz, 25.0)
    refuse_unknown(where, deprecated_keywords, ())
    data = prepare_trials(fish_x, refuge_x, sample_hz)
    if data.batched:
        shape = np.shape(np.asarray(fish_x))
        raise ValueError(f"fish_x must have shape (trials, S) here, got {shape}")
    oscillator_hz = _check_options(0, 0, substeps, 1.0, 1.0, oscillator_hz)
    check_order("pade_order", pade_order)
    n = len(PATHWAY_NAMES if oscillator_hz is None else OSCILLATOR_NAMES)
    params = jnp.asarray(params)
    if jnp.shape(params) != (n,):
        raise ValueError(f"params must have shape ({n},), got {jnp.shape(params)}")
    check_positive("params", params)  # skipped for traced params, e.g. under jax.grad
    omega = _omega(oscillator_hz)
    z = jnp.log(jnp.asarray(params))[None]
    return _cost(z, data.arrays(), omega, substeps, adjoint, pade_order)


@eqx.filter_jit
def _cost(z, data, omega, substeps, adjoint, pade_order):
    # Compiled once per data shape (the arrays are arguments, not baked-in constants).
    r = _residuals(z, data, omega, substeps, adjoint, pade_order, clip=False)
    return jnp.sum(r**2)


def _initial(init, n):
    p = np.asarray(DEFAULT_INIT[:n] if init is None else init, dtype=np.float64)
    if p.shape != (n,):
        raise ValueError(f"init must have shape ({n},), got {p.shape}")
    check_positive("init", p)
    return jnp.log(jnp.asarray(p))


def _check_options(steps, polish_steps, substeps, learning_rate, gtol, oscillator_hz):
    """The options checked; returns `oscillator_hz` as None, a float or a tuple of floats
    (static configuration of the fit)."""
    check_options(steps=steps, polish_steps=polish_steps, learning_rate=learning_rate, gtol=gtol)
    check_int("substeps", substeps, 1, MAX_ITERATIONS)
    if oscillator_hz is None:
        return None
    if isinstance(oscillator_hz, (str, bytes, bool)):
        raise TypeError(
            f"oscillator_hz must be a number, a sequence of numbers or None, got {oscillator_hz!r}"
        )
    value = np.asarray(oscillator_hz)
    if value.dtype.kind not in "iuf":
        raise TypeError(
            f"oscillator_hz must be a number, a sequence of numbers or None, got {oscillator_hz!r}"
        )
    if value.ndim > 1 or value.size == 0:
        raise ValueError(
            "oscillator_hz must be a number or a non-empty 1-D sequence of frequencies (Hz), "
            f"got shape {value.shape}"
        )
    check_finite("oscillator_hz", value.astype(float))
    check_positive("oscillator_hz", value.astype(float))
    return float(value) if value.ndim == 0 else tuple(float(v) for v in value)


def _omega(oscillator_hz):
    """The frozen internal model's frequencies in rad/s (scalar or (n,)), or None."""
    return None if oscillator_hz is None else 2 * np.pi * jnp.asarray(oscillator_hz)


def _residuals(z, data, omega, substeps, adjoint, pade_order, clip=True):
    """(N, trials * S) residuals `(y - fish) / scale` (zero at NaN samples) for `z` (N, P)."""
    params = jnp.exp(jnp.clip(z, -_Z_CLIP, _Z_CLIP) if clip else z)
    ts, coeffs, fish, mask, scale = data
    y = periodic_response(
        params,
        ts,
        coeffs,
        omega=omega,
        substeps=substeps,
        solver=diffrax.Tsit5(),
        adjoint=adjoint,
        pade_order=pade_order,
    )
    r = jnp.where(mask, (y - fish) / scale[:, None, None], 0.0)
    return r.reshape(r.shape[0], -1)


def _batch_residuals(z, arrays, args, adjoint=None):
    """Residuals (N, 1, M) of the one start per dataset `z` (N, 1, P)."""
    omega, substeps, pade_order = args
    return _residuals(z[:, 0], arrays, omega, substeps, adjoint, pade_order)[:, None]


def _forward_residuals(z, arrays, args):
    # The Jacobian is taken in forward mode through the solve (a few tangents).
    return _batch_residuals(z, arrays, args, diffrax.ForwardMode())


def _costs_and_gradients(z, arrays, args):
    """Costs (N, 1) and their gradients (N, 1, P), reverse mode through the checkpointed
    solve. The datasets' costs are independent, so the gradient of their sum is each
    dataset's own gradient."""

    def total(v):
        c = jnp.sum(_batch_residuals(v, arrays, args) ** 2, axis=-1)
        return jnp.sum(c), c

    (_, c), g = jax.value_and_grad(total, has_aux=True)(z)
    return c, g


@eqx.filter_jit
def _fit(z0, data: TrialData, omega, lr, gtol, *, steps, polish_steps, substeps, pade_order):
    """All N datasets at once, as one ODE on a (datasets, states, trials) array: the engine
    runs vectorised (no vmap around the solve), and one forward-mode pass with the same
    tangent for every dataset gives each dataset's Jacobian column."""
    n = data.fish.shape[0]
    fit = least_squares(
        _forward_residuals,
        jnp.broadcast_to(z0, (n, 1) + z0.shape),
        data=data.arrays(),
        args=(omega, substeps, pade_order),
        vectorised=True,
        cost_and_gradient=_costs_and_gradients,
        steps=steps,
        polish_steps=polish_steps,
        learning_rate=lr,
        gtol=gtol,
        n_residuals=jnp.sum(data.mask, axis=(1, 2)),
    )
    report = functools.partial(_report, omega=omega, pade_order=pade_order)
    return fit, jax.vmap(report)(fit.z, fit.covariance, fit.null_space, fit.at_bound)


def _report(z, cov_z, null, bound, *, omega, pade_order):
    """Parameters, their covariance and standard errors, and stability, of one dataset."""
    p = jnp.exp(jnp.clip(z, -_Z_CLIP, _Z_CLIP))
    cov = cov_z * jnp.outer(p, p)  # z = log p
    acl, _, _ = loop_system(p, omega, pade_order)
    abscissa = jnp.max(jnp.linalg.eigvals(acl).real)
    # The pseudo-inverse alone would give 0 along the null space: report those as inf.
    stderr = jnp.where(bound, jnp.inf, derived_stderr(jnp.diag(p), cov_z, null))
    return p, stderr, cov, abscissa


def bootstrap_time_domain(fish_x, refuge_x, *, key, n_resamples: int = 20, **options):
    """Trial bootstrap: refit `n_resamples` data sets of trials drawn with replacement.

    Trials are the independent units of the experiment, so this keeps the within-trial
    correlation of the residuals that makes the Gauss-Newton errors optimistic. All resamples
    run as one dataset batch of [`jaxfish.fit_time_domain`][] (`options` are passed on).

    **Arguments:**

    - `fish_x`, `refuge_x`: (trials, S) arrays of one dataset.
    - `key`: a `jax.random` key (required).
    - `n_resamples`: number of resampled data sets (>= 2).

    **Returns:**

    The batched [`jaxfish.TimeDomainFit`][]; e.g. `boot.params.std(axis=0)`.
    """
    if isinstance(n_resamples, bool) or not isinstance(n_resamples, int) or n_resamples < 2:
        raise ValueError(f"n_resamples must be an int >= 2, got {n_resamples!r}")
    check_int("n_resamples", n_resamples, 2, MAX_RESAMPLES)
    fish, refuge = np.asarray(fish_x), np.asarray(refuge_x)
    if fish.ndim != 2 or fish.shape != refuge.shape:
        raise ValueError(
            f"fish_x and refuge_x must be (trials, S) of one dataset, got "
            f"{fish.shape} and {refuge.shape}"
        )
    rows = np.asarray(
        jax.random.randint(check_key("key", key), (n_resamples, fish.shape[0]), 0, fish.shape[0])
    )
    return fit_time_domain(fish[rows], refuge[rows], **options)

"""Joint fit of an adaptive tracking model to sum-of-sines responses, with exact gradients.

Every (dataset, start) pair is one lane of one `jf.sweep`: the model is simulated under the
stimulus, its response at each stimulus component comes from the sweep's window
quadratures (`SweepResult.component_gain`, `component_phase_deg`), and its Jacobian with
respect to the fitted parameters from the sweep's forward sensitivities (`jax.jacfwd`
through `jf.sweep`, all directions in one solve). Levenberg-Marquardt
(`engine.least_squares`) then moves every lane at once.
"""

from __future__ import annotations

from collections.abc import Sequence

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Complex, Float, Int

from .._identifier import AdaptiveIdentifier
from .._interfaces import AbstractIdentifier
from .._limits import MAX_STARTS
from .._model import TrackingModel
from .._options import (
    SUM_OF_SINES_OPTIMIZER,
    InitialState,
    MetricSettings,
    OptimizerSettings,
    RunSettings,
    optimizer_settings,
    run_fields,
)
from .._stimulus import SumOfSines
from .._sweep.runge_kutta import SweepStatus
from .._sweep.sweep import sweep
from .._types import ArrayInput
from .._validation import (
    as_float_array,
    check_devices,
    check_finite,
    check_int,
    check_positive,
)
from .diagnostics import derived_stderr
from .engine import check_options, least_squares
from .open_loop import _from_params, _to_params

__all__ = ["SumOfSinesFit", "fit_sum_of_sines_model", "SUM_OF_SINES_PARAMETERS"]

#: What [`jaxfish.fit_sum_of_sines_model`][] can fit, with its physical range when
#: `bounded=True` (lower, upper) and when `bounded=False`. `theta0` is the identifier's
#: initial estimate `-w0^2` (rad^2/s^2, <= 0), fitted as `-theta0`.
SUM_OF_SINES_PARAMETERS: dict[str, tuple[tuple[float, float], tuple[float, float]]] = {
    "k1": ((0.0, np.inf), (0.0, np.inf)),
    "k2": ((0.0, np.inf), (0.0, np.inf)),
    "k3": ((0.0, np.inf), (0.0, np.inf)),
    "tau": ((0.0, 0.5), (0.0, np.inf)),
    "k4": ((0.0, np.inf), (0.0, np.inf)),
    "zeta": ((0.0, 2.0), (0.0, np.inf)),
    "gamma": ((0.0, np.inf), (0.0, np.inf)),
    "theta0": ((0.0, np.inf), (0.0, np.inf)),
}
_MODEL_FIELDS = ("k1", "k2", "k3", "k4", "zeta", "tau")
DEFAULT_PARAMETERS = ("k1", "k2", "k3", "tau", "k4", "zeta")


class SumOfSinesFit(eqx.Module):
    """Result of [`jaxfish.fit_sum_of_sines_model`][] for N datasets.

    **Fields:**

    - `names`: the fitted parameters, in the order of `params` (static).
    - `params`: (N, P) the best start's parameters (physical units: gains, `tau` in s,
        `theta0` in rad^2/s^2); NaN where no start gave a finite cost.
    - `cost`: (N,) `sum_f |log(H_model(f) / H_data(f))|^2` (principal log) at `params`.
    - `response`: (N, F) the fitted model's complex response at the data frequencies.
    - `status`: (N,) a [`jaxfish.FitStatus`][] code: `CONVERGED`, or which test failed
        (`AT_BOUND`: some parameter on a bound of its range; `UNIDENTIFIABLE`: a
        rank-deficient Jacobian; `NOT_CONVERGED`: the gradient test failed;
        `NOT_FINITE`: every start's simulation failed).
    - `at_bound`: (N, P) which parameters sit on a bound (the active bounds).
    - `stderr`: (N, P) Gauss-Newton standard errors of `params`, `sigma^2 (J^T J)^+` with
        `sigma^2 = cost / (2F - rank)`: inf at a bound or along an unidentified direction,
        NaN without residual degrees of freedom (`2F <= P`).
    - `jacobian_rank`, `condition_number`: (N,) of the residual Jacobian in the internal
        parameters.
    - `grad_norm`: (N,) the cost's gradient norm there.
    - `start_costs`: (N, S) every start's final cost (inf where its simulation failed);
        `start_index`: (N,) the start that won.
    - `bounded`: whether the physical ranges were imposed (static).
    """

    names: tuple[str, ...] = eqx.field(static=True)
    params: Float[Array, "N P"]
    cost: Float[Array, " N"]
    response: Complex[Array, "N F"]
    status: Int[Array, " N"]
    at_bound: Bool[Array, "N P"]
    stderr: Float[Array, "N P"]
    jacobian_rank: Int[Array, " N"]
    condition_number: Float[Array, " N"]
    grad_norm: Float[Array, " N"]
    start_costs: Float[Array, "N S"]
    start_index: Int[Array, " N"]
    bounded: bool = eqx.field(static=True)

    def param(self, name: str) -> Float[Array, " N"]:
        """One fitted parameter by name, (N,)."""
        if name not in self.names:
            raise ValueError(f"{name!r} was not fitted; the fitted ones are {self.names}")
        return self.params[:, self.names.index(name)]


def _component_index(freq_hz: np.ndarray, stimulus: SumOfSines) -> np.ndarray:
    freqs = np.asarray(stimulus.freqs_hz, dtype=float)
    if freqs.ndim != 1:
        raise ValueError(
            "stimulus must be one SumOfSines for all datasets (freqs_hz of shape (K,))"
        )
    idx = np.array([int(np.argmin(np.abs(freqs - f))) for f in freq_hz])
    off = np.abs(freqs[idx] - freq_hz) > 1e-9 * np.maximum(freq_hz, 1.0)
    if np.any(off):
        raise ValueError(
            f"freq_hz {freq_hz[off].tolist()} are not components of the stimulus "
            f"({freqs.tolist()} Hz): the model's response is defined at those only"
        )
    return idx


def _check_names(parameters, identifier) -> tuple[str, ...]:
    if isinstance(parameters, str):
        raise TypeError("parameters must be a sequence of names, not one string")
    names = tuple(parameters)
    unknown = [p for p in names if p not in SUM_OF_SINES_PARAMETERS]
    if unknown or not names or len(set(names)) != len(names):
        raise ValueError(
            f"parameters must be distinct names from {tuple(SUM_OF_SINES_PARAMETERS)}, "
            f"got {list(names)}"
        )
    if "gamma" in names and not isinstance(identifier, AdaptiveIdentifier):
        raise ValueError(
            f"parameters: 'gamma' is the gain of jf.AdaptiveIdentifier, not of "
            f"{type(identifier).__name__}"
        )
    return names


def _starts(starts, names, model, n_data) -> Float[Array, "N S P"]:
    """Physical starts (N, S, P): given, or the model's own values as one start."""
    if starts is None:
        cols = []
        for name in names:
            if name not in _MODEL_FIELDS:
                raise ValueError(f"starts must be given when fitting {name!r}")
            cols.append(jnp.broadcast_to(jnp.asarray(getattr(model, name), float), (n_data,)))
        return jnp.stack(cols, -1)[:, None, :]
    starts = as_float_array("starts")(starts)
    if starts.ndim == 2:
        starts = starts[:, None, :]
    if starts.ndim != 3 or starts.shape[0] != n_data or starts.shape[2] != len(names):
        raise ValueError(
            f"starts must have shape (datasets, starts, parameters) = ({n_data}, S, "
            f"{len(names)}) or ({n_data}, {len(names)}), got {starts.shape}"
        )
    check_finite("starts", starts)
    return starts


def fit_sum_of_sines_model(
    freq_hz: ArrayInput,
    response: ArrayInput,
    identifier: AbstractIdentifier,
    stimulus: SumOfSines,
    *,
    model: TrackingModel | None = None,
    parameters: Sequence[str] = DEFAULT_PARAMETERS,
    starts: ArrayInput | None = None,
    bounded: bool = True,
    t1: float = 40.0,
    optimizer: OptimizerSettings | None = None,
    run: RunSettings | None = None,
) -> SumOfSinesFit:
    """Fit every parameter of an adaptive tracking model jointly to sum-of-sines responses.

    For each dataset `n` and start, the closed loop `model` + `identifier` is simulated
    under `stimulus` for `t1` seconds and its response `H_model(f) = Y(f) / R(f)` at each
    of `freq_hz` is read from the last 20 s ([`jaxfish.SweepResult`][]'s
    `component_gain`, `component_phase_deg`: the experiments' analysis, done by exact
    quadratures). The cost is that of [`jaxfish.log_complex_cost`][],
    `sum_f |log(H_model(f) / H_data(f))|^2`, minimised by Levenberg-Marquardt whose
    Jacobian is the sweep's forward sensitivity (exact derivatives of the solved
    equations, not finite differences). Every dataset and start is one lane of the same
    sweep, so one solve per iteration moves all of them.

    The parameters are kept in physical ranges by a smooth reparametrisation (as
    [`jaxfish.fit_open_loop`][]): with `bounded=True`, `k1, k2, k3, k4, gamma >= 0`,
    `tau` in `[0, 0.5]` s and `zeta` in `[0, 2]` (a lightly to critically-and-beyond
    damped oscillator; see `SUM_OF_SINES_PARAMETERS`); with `bounded=False` only their
    signs. A parameter that runs onto a bound is reported in `at_bound` and the fit as
    `AT_BOUND`.

    **Arguments:**

    - `freq_hz`: (F,) frequencies of the data (Hz), each a component of `stimulus`.
    - `response`: (N, F) complex closed-loop responses `r1 -> y` of N datasets.
    - `identifier`: the frequency estimator ([`jaxfish.AdaptiveIdentifier`][],
        [`jaxfish.PLLIdentifier`][], ...), shared by the datasets.
    - `stimulus`: the [`jaxfish.SumOfSines`][] the data were recorded under (in the unit
        the identifier is meant to see).
    - `model`: values of the model's parameters that are not fitted, and the start when
        `starts` is None (default [`jaxfish.TrackingModel`][]'s defaults); its fields may
        carry the dataset axis N.
    - `parameters`: the names to fit, from `k1, k2, k3, tau, k4, zeta, gamma, theta0`
        (`gamma`: the identifier's gain; `theta0`: its initial estimate).
    - `starts`: (N, S, P) or (N, P) physical starting values in the order of
        `parameters`; every start is one more lane. Default: `model`'s values.
    - `bounded`: impose the physical ranges above (default) or only the signs.
    - `t1`: simulated seconds (> 20; the last 20 s are analysed, which must be whole
        periods of every component: `jf.sweep` warns otherwise).
    - `optimizer`: a [`jaxfish.OptimizerSettings`][] with `polish_steps`, the
        Levenberg-Marquardt iterations (each one sensitivity sweep; default 20), and
        `gtol`, the gradient test of `status`, `grad_norm <= gtol (1 + cost)` (default
        1e-6); its other fields stay `None` (there is no Adam phase).
    - `run`: a [`jaxfish.RunSettings`][] with the sweep's `engine` (`"auto"`, `"xla"`,
        `"native"`) and `devices` (default: the first device, where the native kernel
        uses every core of the process; a fit's lanes are few); its other fields stay
        at their defaults.

    **Returns:**

    A [`jaxfish.SumOfSinesFit`][].
    """
    if not isinstance(stimulus, SumOfSines):
        raise TypeError(f"stimulus must be a jf.SumOfSines, got {type(stimulus).__name__}")
    if not isinstance(identifier, AbstractIdentifier):
        raise TypeError(f"identifier must be a jaxfish identifier, got {type(identifier).__name__}")
    model = TrackingModel() if model is None else model
    if not isinstance(model, TrackingModel):
        raise TypeError(f"model must be a jf.TrackingModel, got {type(model).__name__}")
    if not isinstance(bounded, (bool, np.bool_)):
        raise TypeError(f"bounded must be a bool, got {bounded!r}")
    freq = np.asarray(as_float_array("freq_hz")(freq_hz))
    if freq.ndim != 1 or freq.size == 0:
        raise ValueError(f"freq_hz must be a non-empty 1-D array, got shape {freq.shape}")
    check_positive("freq_hz", freq)
    if isinstance(response, (str, bytes)) or not jnp.iscomplexobj(response):
        raise TypeError(
            f"response must be a complex array, got {getattr(response, 'dtype', type(response))}"
        )
    data = jnp.asarray(response)
    if data.ndim == 1:
        data = data[None]
    if data.ndim != 2 or data.shape[0] == 0 or data.shape[1] != freq.size:
        raise ValueError(
            f"response must have shape (datasets >= 1, {freq.size}) to match freq_hz, got "
            f"{tuple(jnp.asarray(response).shape)}"
        )
    check_finite("response", data)
    if np.any(np.asarray(data) == 0):
        raise ValueError("response must be nonzero (its log enters the cost)")
    check_positive("t1", t1)
    if not t1 > 20.0:
        raise ValueError(f"t1 must exceed the 20 s analysis window, got {t1}")
    where = "jf.fit_sum_of_sines_model"
    polish_steps, gtol = optimizer_settings(where, optimizer, {}, **SUM_OF_SINES_OPTIMIZER)
    check_options(steps=0, polish_steps=polish_steps, learning_rate=1.0, gtol=gtol)
    settings = run_fields(where, run, engine="auto", devices=None)
    engine, devices = settings["engine"], settings["devices"]
    names = _check_names(parameters, identifier)
    idx = _component_index(freq, stimulus)
    n_data = data.shape[0]
    z_starts = _starts(starts, names, model, n_data)
    # The starts are lanes too: bounded before the sweep allocates them.
    check_int("starts' second axis (starts per dataset)", z_starts.shape[1], 1, MAX_STARTS)
    ranges = [SUM_OF_SINES_PARAMETERS[p][0 if bounded else 1] for p in names]
    lower = jnp.asarray([r[0] for r in ranges])
    upper = jnp.asarray([r[1] for r in ranges])
    signed = jnp.asarray([-1.0 if p == "theta0" else 1.0 for p in names])
    z0 = _from_params(z_starts * signed, lower, upper)
    lo_ok = np.asarray(z_starts * signed >= lower) & np.asarray(z_starts * signed <= upper)
    if not np.all(lo_ok):
        raise ValueError(
            "starts must lie in the parameters' ranges "
            f"({dict(zip(names, ranges, strict=True))}; theta0 <= 0)"
        )
    devices = check_devices(devices) or (jax.devices()[0],)
    args = _Problem(
        names=names,
        devices=devices,
        model=model,
        identifier=identifier,
        stimulus=stimulus,
        index=tuple(int(i) for i in idx),
        t1=float(t1),
        engine=engine,
        lower=lower,
        upper=upper,
        signed=signed,
    )
    target = jnp.concatenate([jnp.log(jnp.abs(data)), jnp.angle(data)], axis=-1)
    fit = least_squares(
        _residuals,
        z0,
        data=target,
        args=args,
        steps=0,
        polish_steps=polish_steps,
        learning_rate=1.0,
        gtol=gtol,
        vectorised=True,
    )
    params, slope = _to_params(fit.z, lower, upper)
    stderr = jax.vmap(derived_stderr)(jax.vmap(jnp.diag)(slope), fit.covariance, fit.null_space)
    stderr = jnp.where(fit.at_bound, jnp.inf, stderr)
    ok = jnp.isfinite(fit.cost)
    params = jnp.where(ok[:, None], params * signed, jnp.nan)
    f = freq.size
    log_h = fit.residuals[:, :f] + target[:, :f], fit.residuals[:, f:] + target[:, f:]
    h = jnp.exp(jax.lax.complex(*log_h))
    return SumOfSinesFit(
        names=names,
        params=params,
        cost=jnp.where(ok, fit.cost, jnp.nan),
        response=jnp.where(ok[:, None], h, jnp.nan),
        status=fit.status,
        at_bound=fit.at_bound,
        stderr=stderr,
        jacobian_rank=fit.rank,
        condition_number=fit.condition_number,
        grad_norm=fit.grad_norm,
        start_costs=fit.start_costs,
        start_index=fit.start_index,
        bounded=bool(bounded),
    )


class _Problem(eqx.Module):
    names: tuple[str, ...] = eqx.field(static=True)
    devices: tuple = eqx.field(static=True)
    model: TrackingModel
    identifier: AbstractIdentifier
    stimulus: SumOfSines
    index: tuple[int, ...] = eqx.field(static=True)
    t1: float = eqx.field(static=True)
    engine: str = eqx.field(static=True)
    lower: Float[Array, " P"]
    upper: Float[Array, " P"]
    signed: Float[Array, " P"]


def _residuals(z: Float[Array, "N S P"], target, args: _Problem) -> Float[Array, "N S M"]:
    """Log gain and wrapped phase errors of every lane's simulated response, (N, S, 2F)."""
    n, s, p = z.shape
    values, _ = _to_params(z.reshape(n * s, p), args.lower, args.upper)
    values = values * args.signed
    fields = {}
    for name in _MODEL_FIELDS:
        fixed = jnp.broadcast_to(jnp.asarray(getattr(args.model, name), float), (n,))
        fields[name] = jnp.repeat(fixed, s)
    for i, name in enumerate(args.names):
        if name in _MODEL_FIELDS:
            fields[name] = values[:, i]
    model = TrackingModel(**fields)
    identifier = args.identifier
    if "gamma" in args.names:
        gamma = values[:, args.names.index("gamma")]
        identifier = eqx.tree_at(lambda m: m.gamma, identifier, gamma)
    theta0 = values[:, args.names.index("theta0")] if "theta0" in args.names else None
    result = sweep(
        model,
        identifier,
        args.stimulus,
        t1=args.t1,
        initial=InitialState(theta0=theta0),
        # Tsit5, not the sweep's default Dopri8: the tangents are integrated at every
        # stage, which makes the stage the unit of cost, and at these tolerances
        # Tsit5's 7 stages per step took about half Dopri8's time per iteration on the
        # 52 datasets (benchmarks/compare_timing.py times the fits).
        solver=diffrax.Tsit5(),
        stepsize_controller=diffrax.PIDController(rtol=1e-7, atol=1e-9),
        metrics=MetricSettings(window_fraction=20.0 / args.t1),
        run=RunSettings(max_steps=20_000, engine=args.engine, devices=args.devices, progress=False),
    )
    idx = jnp.asarray(args.index)
    log_gain = jnp.log(result.component_gain[:, idx])
    phase = jnp.radians(result.component_phase_deg[:, idx])
    f = idx.shape[0]
    tgt = jnp.repeat(target, s, axis=0)
    d_phase = phase - tgt[:, f:]
    d_phase = d_phase - 2 * jnp.pi * jnp.round(jax.lax.stop_gradient(d_phase) / (2 * jnp.pi))
    r = jnp.concatenate([log_gain - tgt[:, :f], d_phase], axis=-1)
    ok = (result.status == int(SweepStatus.OK))[:, None]
    return jnp.where(ok, r, jnp.nan).reshape(n, s, 2 * f)

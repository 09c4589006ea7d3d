"""`sweep`: many trajectories at once, chunked, on every core, resumable."""

from __future__ import annotations

import dataclasses
import os
import pathlib
import sys
import warnings
from typing import Any, cast

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from .._batching import array_fields, batch_shape, broadcast_module
from .._config import require_dtype
from .._limits import check_points
from .._options import (
    FACTORMAX,
    FACTORMIN,
    RK4,
    SAFETY,
    SWEEP_ATOL,
    SWEEP_MAX_STEPS,
    SWEEP_RTOL,
    SWEEP_SOLVER,
    InitialState,
    MetricSettings,
    RunSettings,
    check_module,
    deprecated,
    initial_fields,
    lane_solve,
    old_fields,
    plain,
    refuse_both,
    refuse_unknown,
)
from .._simulate import _check_types, check_r_hat0, convergence_unknown, resolve_theta0
from .._system import check_composition, ideal_omegas
from .._types import ArrayInput
from .._validation import check_devices, check_int, is_concrete, real_number
from .devices import ShardedRunner, default_devices
from .kernel import STEADY_THRESHOLD, SweepSettings
from .native import engine as native_engine
from .native.build import BuildError, compiler
from .native.engine import cores, unavailable
from .runge_kutta import MAX_STEPS_LIMIT, METHODS, METHODS_MESSAGE, SweepStatus
from .sensitivity import run_traced
from .store import SweepStore, status_names, table_columns

_ENGINES = ("auto", "xla", "native")
# Means in `summary()`, over the OK trajectories only.
_MEANS = ("l_final", "gain", "phase_deg", "rms_error", "convergence_time", "num_steps")


class SweepResult(eqx.Module):
    """Per-trajectory results of `jf.sweep`, in input order (leading axis N).

    **Fields:**

    - `x_final`, `x_ideal_final` (N, s) (the loop's states, 6 for the paper's model),
      `theta_hat_final` (N,), `r_hat_final` (N, 2): the states at `t1` (the last two NaN
      for an identifier without them, e.g. `jf.MultiSineIdentifier`);
      `omega_hat_final`: the frequency estimates at `t1` (rad/s), (N,) for one frequency,
      (N, n) ascending for n; `l_final = |x - x_ideal|` at `t1`.
    - `gain`, `phase_deg` (and `*_ideal`): the steady-state response of `y` (`y_ideal`)
      to `r1`, from exact quadratures over the last whole stimulus periods (single-sine
      stimuli; NaN otherwise); `rms_error` (`rms_error_ideal`): the RMS of `e`
      (`e_ideal`) over the same window.
    - `component_gain`, `component_phase_deg` (and `*_ideal`), (N, K): the response of `y`
      (`y_ideal`) at each of the stimulus's K components, in the stimulus's order, from
      exact quadratures of `y` against the component's own sine and cosine over the
      window: `Y(f_k) / R(f_k)` as the experiments analyse a sum of sines (phase in
      degrees, negative = lag, unwrapped across frequency as `jf.unwrapped_phase_deg`).
      Exact when the window holds a whole number of periods of every component (the
      LIMBS refuge's 20 s window does; otherwise the components leak into each other and
      a warning says so). For a `jf.Sine`, K = 1 and they equal `gain`, `phase_deg`. A
      component of zero amplitude has NaN there.
    - `convergence_time`: what `Trajectory.convergence_time()` is, on the grid of the
      solver's accepted step ends: the end of the first step from which `omega_hat`
      stays within `metrics.band` of the stimulus frequency to `t1` (with n
      frequencies, every estimate within `band` of its ideal-loop frequency, the
      stimulus's components, sorted); inf if it is outside at `t1`; NaN where it has
      been inside for less than one period of the slowest of those frequencies at `t1`
      (not seen to stay: unknown, not a failure, so the status stays `OK`).
    - `ideal_abscissa`: the spectral abscissa of the ideal loop at the stimulus frequency
      (`jf.spectral_abscissa(model, w0)`); >= 0 means the model itself is unstable there.
    - `status`: a `jf.SweepStatus` code per trajectory (0 `OK`, 1 `NONFINITE`,
      2 `MAX_STEPS`, 3 `DIVERGED`, 4 `UNSTABLE`, 5 `TRANSIENT`); `finite` is
      `status == OK`. A trajectory that is not OK has NaN in every floating field above
      (not in `ideal_abscissa`): a failed solve, an ideal loop with no steady state, or a
      window that still holds the ideal loop's transient (`TRANSIENT`, with a warning
      naming a long enough `t1`) is never a number and never enters `summary()`'s means.
    - `num_steps`, `num_rejected`: step attempts (<= `max_steps`) and rejected steps.
    - `inputs`: each trajectory's inputs, one entry per batched field of the model,
      identifier and stimulus (by field name, e.g. `k4`, `Am`, `freq_hz`), plus `theta0`
      and `r_hat0`.
    - `engine`: the engine that computed them, `"native"` or `"xla"` (see `jf.sweep`).

    `to_dataframe()` is this as one table, the same as the sweep's Parquet files, with a
    `status_name` column (`"OK"`, ...) beside `status`; `status_names()` gives the names
    alone, and `print(result)` shows the counts per status name.
    """

    x_final: Float[Array, "N n"]
    x_ideal_final: Float[Array, "N n"]
    theta_hat_final: Float[Array, " N"]
    r_hat_final: Float[Array, "N 2"]
    omega_hat_final: Float[Array, "N ..."]
    l_final: Float[Array, " N"]
    gain: Float[Array, " N"]
    phase_deg: Float[Array, " N"]
    gain_ideal: Float[Array, " N"]
    phase_deg_ideal: Float[Array, " N"]
    component_gain: Float[Array, "N K"]
    component_phase_deg: Float[Array, "N K"]
    component_gain_ideal: Float[Array, "N K"]
    component_phase_deg_ideal: Float[Array, "N K"]
    rms_error: Float[Array, " N"]
    rms_error_ideal: Float[Array, " N"]
    convergence_time: Float[Array, " N"]
    ideal_abscissa: Float[Array, " N"]
    finite: Bool[Array, " N"]
    status: Int[Array, " N"]
    num_steps: Int[Array, " N"]
    num_rejected: Int[Array, " N"]
    inputs: dict
    engine: str = eqx.field(static=True, default="xla")

    def summary(self) -> dict:
        """`n`, `n_finite`, `counts` (trajectories per status name), `failures` (the
        counts of the statuses other than ok), `engine` and `mean_*` over the OK trajectories
        only (NaN if there is none). An OK trajectory's metrics are all finite, except
        `convergence_time`, which is inf where `omega_hat` is outside its band at `t1` and
        NaN where it entered it too late to be seen to stay: `mean_convergence_time` is
        over the converged ones, `n_not_converged` counts the inf ones and
        `n_convergence_unknown` the NaN ones. Gain and phase are NaN for sum-of-sines
        stimuli (no mean then)."""
        status = np.asarray(self.status)
        ok = status == SweepStatus.OK
        counts = {s.name.lower(): int(np.sum(status == s)) for s in SweepStatus}
        out = {
            "n": int(status.size),
            "n_finite": int(ok.sum()),
            "counts": counts,
            "failures": {k: v for k, v in counts.items() if k != "ok"},
            "engine": self.engine,
        }
        for key in _MEANS:
            v = np.asarray(getattr(self, key))[ok].astype(np.float64)
            v = v[np.isfinite(v)]
            out[f"mean_{key}"] = float(v.mean()) if v.size else float("nan")
        conv = np.asarray(self.convergence_time)[ok]
        out["n_not_converged"] = int(np.sum(np.isinf(conv)))
        out["n_convergence_unknown"] = int(np.sum(np.isnan(conv)))
        return out

    def to_dataframe(self):
        """A `pandas.DataFrame`, one row per trajectory in input order, with the columns
        of the sweep's Parquet files: `index`, every field (vectors split into `x_final_0`
        ...) and every input."""
        import pandas as pd

        fields = {k: np.asarray(getattr(self, k)) for k in result_fields()}
        n = fields["status"].shape[0]
        return pd.DataFrame(table_columns(np.arange(n), fields, self.inputs))

    def status_names(self) -> np.ndarray:
        """`status` as `jf.SweepStatus` names (`"OK"`, `"UNSTABLE"`, ...), a numpy array."""
        return status_names(self.status)

    def __repr__(self) -> str:
        s = self.summary()
        counts = ", ".join(f"{k.upper()} {v}" for k, v in s["counts"].items() if v)
        return (
            f"SweepResult(n={s['n']}, engine={self.engine!r}, status: {counts}; fields: "
            + ", ".join(result_fields())
            + ")"
        )


def result_fields() -> tuple[str, ...]:
    """The per-trajectory fields of `SweepResult`, in order (all but `inputs`, `engine`)."""
    skip = ("inputs", "engine")
    return tuple(f.name for f in dataclasses.fields(SweepResult) if f.name not in skip)


def _batch_size(model, identifier, stimulus, theta0) -> int:
    core = len(identifier.theta0_shape)
    theta0_batch = np.shape(theta0)[: np.ndim(theta0) - core]
    shapes = [batch_shape(m) for m in (model, identifier, stimulus)] + [theta0_batch]
    names = ("model", "identifier", "stimulus", "theta0")
    for name, shape in zip(names, shapes):
        if len(shape) > 1:
            raise ValueError(
                f"{name} must have at most one batch axis, got batch shape {shape}"
                " (flatten grids, e.g. with jf.grid)"
            )
    sizes = {s[0] for s in shapes if s}
    if len(sizes) > 1:
        raise ValueError(f"batch sizes differ: {dict(zip(names, shapes))}")
    n = sizes.pop() if sizes else 1
    if n == 0:
        empty = [name for name, shape in zip(names, shapes) if shape == (0,)]
        raise ValueError(
            f"the batch is empty: {', '.join(empty)} with a batch axis of length 0; "
            "a sweep needs at least one trajectory"
        )
    return n


def _difficulty(stimulus) -> np.ndarray | None:
    """Sort key: the adaptive step count grows about linearly with stimulus frequency
    (None where the frequencies are traced: their values are not known)."""
    w, _, _ = stimulus.components()
    return np.max(np.asarray(w), axis=-1) if is_concrete(w) else None


def _to_host(tree, dtype):
    """Array leaves as numpy arrays, floating ones cast to `dtype`: the preparation of a
    sweep then runs no eager JAX operation, each of which would compile anew for every
    new batch size."""

    def host(x):
        if not eqx.is_array(x):
            return x
        if is_concrete(x):  # a tracer (a differentiated sweep) stays one
            x = np.asarray(x)
        return x.astype(dtype) if np.issubdtype(x.dtype, np.floating) else x

    return jax.tree_util.tree_map(host, tree)


def _input_columns(modules, theta0, r_hat0, n) -> dict:
    """Every array field of the (broadcast) modules by its name (a sub-module's as
    `outer.inner`), leading axis N, plus `theta0` and `r_hat0`."""
    out = {}
    for module in modules:
        for field, value, _ in array_fields(module):
            xp = np if is_concrete(value) else jnp
            value = xp.asarray(value)
            if value.shape[:1] != (n,):
                value = xp.broadcast_to(value, (n, *value.shape))
            name = field if field not in out else f"{type(module).__name__}.{field}"
            out[name] = value
    out["theta0"], out["r_hat0"] = theta0, r_hat0
    return out


def _bool_option(name: str, value: Any) -> bool:
    """A Python or numpy bool; `TypeError` naming `name` otherwise."""
    if not isinstance(value, (bool, np.bool_)):
        raise TypeError(f"{name} must be a bool, got {value!r}")
    return bool(value)


def _real_array(name: str, value: Any) -> Any:
    """`value` as a finite real numpy array (integers allowed, not bools or strings);
    `TypeError`/`ValueError` naming `name` otherwise. Runs no JAX operation. A tracer
    (a differentiated sweep) is returned as it is once its dtype is checked (its values
    cannot be)."""
    if not is_concrete(value):
        if not jnp.issubdtype(value.dtype, jnp.floating):
            raise TypeError(f"{name} must be real floating when traced, got dtype {value.dtype}")
        return value
    if isinstance(value, (str, bytes)) or value is None:
        raise TypeError(f"{name} must be a real number or array, got {value!r}")
    try:
        v = np.asarray(value)
    except (TypeError, ValueError) as err:
        raise TypeError(f"{name} must be a real number or array, got {value!r}") from err
    if v.dtype == np.bool_ or not (
        np.issubdtype(v.dtype, np.floating) or np.issubdtype(v.dtype, np.integer)
    ):
        raise TypeError(f"{name} must be real-valued, got dtype {v.dtype}")
    if not np.all(np.isfinite(v)):
        bad = v[~np.isfinite(v)].ravel()[0]
        raise ValueError(f"{name} must be finite, got {bad!r} in shape {v.shape}")
    return v


def _check_window(stimulus, t1, fraction):
    w = stimulus.ideal_omega
    if not is_concrete(w):  # traced (a differentiated sweep): its values are not known
        return
    w = np.asarray(w)
    if np.any(2 * np.pi / w > fraction * t1):
        raise ValueError(
            f"t1 = {t1} s is too short: the steady-state window, the last window_fraction = "
            f"{fraction} of [0, t1], must hold at least one period of every stimulus, and "
            f"the lowest frequency is {w.min() / (2 * np.pi):.4g} Hz (period "
            f"{2 * np.pi / w.min():.4g} s)"
        )
    if stimulus.num_components > 1:
        # The components' quadratures are orthogonal only over whole periods of each.
        cycles = fraction * t1 * np.asarray(stimulus.components()[0]) / (2 * np.pi)
        if np.any(np.abs(cycles - np.round(cycles)) > 1e-6 * np.maximum(cycles, 1.0)):
            warnings.warn(
                f"the steady-state window ({fraction * t1:g} s, the last window_fraction of "
                "[0, t1]) is not a whole number of periods of every stimulus component: "
                "component_gain and component_phase_deg mix the components (choose t1 so "
                "that window_fraction * t1 is, e.g. 20 s for the LIMBS refuge)",
                RuntimeWarning,
                stacklevel=3,
            )


def _check_out(out):
    if out is None:
        return None
    if not isinstance(out, (str, os.PathLike)) or isinstance(out, bytes):
        raise TypeError(f"out must be a directory path (str or os.PathLike), got {out!r}")
    path = os.fspath(out)
    if isinstance(path, bytes) or not path:
        raise ValueError(f"out must be a non-empty directory path, got {out!r}")
    for p in (path, *map(str, pathlib.Path(path).parents)):
        if os.path.exists(p):  # the nearest existing ancestor must be a directory
            if not os.path.isdir(p):
                raise ValueError(f"out={path!r}: {p!r} exists and is not a directory")
            break
    return path


def _check_options(t1, rtol, atol, dt, method, max_steps, chunk_size, band, fraction, bound):
    """The sweep's scalar options, checked and normalised (floats, ints)."""
    t1 = real_number("t1", t1)
    if t1 <= 0:
        raise ValueError(f"t1 must be > 0, got {t1}")
    if not isinstance(method, str):
        raise TypeError(f"method must be a string, got {method!r}")
    if method not in METHODS:
        raise ValueError(f"{METHODS_MESSAGE}, got {method!r}")
    tol = {}
    for name, value in (("rtol", rtol), ("atol", atol)):
        tol[name] = real_number(name, value)
        if tol[name] <= 0:
            raise ValueError(f"{name} must be > 0, got {tol[name]}")
    if tol["rtol"] >= 1:  # a relative error of 100% or more controls nothing
        raise ValueError(f"rtol must be < 1, got {tol['rtol']}")
    if method == "rk4":
        if dt is None:
            raise ValueError("dt is required with method='rk4' (the fixed step, in s)")
        dt = real_number("dt", dt)
        if not 0 < dt < t1:
            raise ValueError(f"dt must be in (0, t1) = (0, {t1}), got {dt}")
    elif dt is not None:
        raise ValueError(
            f"dt is only used by method='rk4'; the adaptive {method!r} chooses its own steps "
            "(leave dt=None)"
        )
    check_int("max_steps", max_steps, 1, most=MAX_STEPS_LIMIT)
    if chunk_size is not None:
        check_int("chunk_size", chunk_size, 1)
    band = real_number("band", band)
    if not 0 < band < 1:
        raise ValueError(f"band must be in (0, 1) (relative to the frequency), got {band}")
    fraction = real_number("window_fraction", fraction)
    if not 0 < fraction <= 1:
        raise ValueError(f"window_fraction must be in (0, 1], got {fraction}")
    bound = real_number("divergence_bound", bound)
    if bound <= 0:
        raise ValueError(f"divergence_bound must be > 0, got {bound}")
    return t1, tol["rtol"], tol["atol"], dt, int(max_steps), band, fraction, bound


# The keywords `jf.sweep` took before the option objects, by where they went.
_OLD_SOLVE = ("method", "rtol", "atol", "dt")
_OLD_METRICS = ("band", "window_fraction", "divergence_bound")
_OLD_RUN = ("chunk_size", "devices", "dtype", "engine", "progress", "sort", "max_steps")
_OLD_STORE = ("out", "collect")
_INITIAL = ("theta0", "r_hat0")


def _settings(where, initial, solver, stepsize_controller, dt0, metrics, run, old: dict) -> dict:
    """The keyword arguments of `_sweep` from the new spelling, with the deprecated
    keywords `old` (each a `DeprecationWarning` naming its replacement) taking the place
    of the object they belong to. The values are handed on as given, so that `_sweep`
    checks both spellings with the same messages and computes the same numbers."""
    refuse_unknown(where, old, _OLD_SOLVE + _OLD_METRICS + _OLD_RUN + _OLD_STORE + _INITIAL)
    kw: dict[str, Any] = initial_fields(where, initial, old, _INITIAL)
    solve_old = [k for k in _OLD_SOLVE if k in old]
    if solve_old:
        if solver is not None or stepsize_controller is not None or dt0 is not None:
            refuse_both(where, "/".join(solve_old), "solver=/stepsize_controller=/dt0=")
        for k in solve_old:
            deprecated(
                where,
                k,
                {
                    "method": "solver=diffrax.Tsit5() (Dopri5(), Dopri8(), jf.RK4())",
                    "rtol": "stepsize_controller=diffrax.PIDController(rtol=, atol=)",
                    "atol": "stepsize_controller=diffrax.PIDController(rtol=, atol=)",
                    "dt": "solver=jf.RK4(), stepsize_controller=diffrax.ConstantStepSize(), dt0=",
                }[k],
                stacklevel=4,
            )
        kw.update(
            method=old.get("method", _METHOD_OF_DEFAULT()),
            rtol=old.get("rtol", SWEEP_RTOL),
            atol=old.get("atol", SWEEP_ATOL),
            dt=old.get("dt"),
            safety=SAFETY,
            factormin=FACTORMIN,
            factormax=FACTORMAX,
        )
    else:
        solver = SWEEP_SOLVER() if solver is None else solver
        if stepsize_controller is None:
            stepsize_controller = (
                diffrax.ConstantStepSize()
                if isinstance(solver, RK4)
                else diffrax.PIDController(rtol=SWEEP_RTOL, atol=SWEEP_ATOL)
            )
        solve = lane_solve(solver, stepsize_controller, dt0, where=where)
        _check_controller(solve)
        kw.update(
            method=solve.method,
            # A fixed step has no tolerances: the defaults keep the settings (and a
            # store's fingerprint) those of the old `method="rk4"`.
            rtol=SWEEP_RTOL if solve.rtol is None else solve.rtol,
            atol=SWEEP_ATOL if solve.atol is None else solve.atol,
            dt=solve.dt,
            safety=solve.safety,
            factormin=solve.factormin,
            factormax=solve.factormax,
        )
    for group, name, cls in (
        (_OLD_METRICS, "metrics", MetricSettings),
        (_OLD_RUN, "run", RunSettings),
    ):
        chosen = metrics if name == "metrics" else run
        given = old_fields(where, old, group, name, cls, chosen)
        if given:
            # The old keywords' values as given (checked by `_sweep`, as before).
            defaults = {f.name: getattr(cls(), f.name) for f in dataclasses.fields(cls)}
            values = {k: old.get(k, defaults[k]) for k in group}
        else:
            module = check_module(name, chosen, cls)
            if isinstance(module, RunSettings) and module.adjoint is not None:
                raise ValueError(
                    f"{where}: run.adjoint is not used here (a sweep is differentiated in "
                    "forward mode by its own tangents: leave it None)"
                )
            # The modules hold their numbers as float64 arrays: handed on as the Python
            # numbers the old keywords were, so both spellings compute alike.
            values = {k: plain(getattr(module, k)) for k in group}
        kw.update(values)
    kw["max_steps"] = SWEEP_MAX_STEPS if kw["max_steps"] is None else kw["max_steps"]
    return kw


def _check_controller(solve) -> None:
    """The ranges of the I-controller's factors in which it controls anything."""
    if not 0 < solve.safety <= 1:
        raise ValueError(f"stepsize_controller.safety must be in (0, 1], got {solve.safety}")
    if not 0 < solve.factormin < 1:
        raise ValueError(f"stepsize_controller.factormin must be in (0, 1), got {solve.factormin}")
    if not solve.factormax > 1:
        raise ValueError(f"stepsize_controller.factormax must be > 1, got {solve.factormax}")


def _METHOD_OF_DEFAULT() -> str:
    return lane_solve(
        SWEEP_SOLVER(), diffrax.PIDController(rtol=SWEEP_RTOL, atol=SWEEP_ATOL), None, where=""
    ).method


def sweep(
    model,
    identifier,
    stimulus,
    *,
    t1: ArrayInput,
    initial: InitialState | None = None,
    solver: diffrax.AbstractSolver | None = None,
    stepsize_controller: diffrax.AbstractStepSizeController | None = None,
    dt0: ArrayInput | None = None,
    metrics: MetricSettings | None = None,
    run: RunSettings | None = None,
    **deprecated_keywords,
):
    """Run a batch of trajectories and reduce each to per-trajectory metrics.

    `sweep` is a host-side driver (inputs go through numpy, chunks to disk) around a
    `lax.while_loop` per chunk. It is differentiable in forward mode: `jax.jvp`,
    `jax.jacfwd` and `jax.linearize` of a function of the array fields of `model`,
    `identifier`, `stimulus` and of `theta0`, `r_hat0` that returns the sweep's results
    (`gain`, `phase_deg`, `x_final`, `theta_hat_final`, `rms_error`, ...) give their
    forward sensitivities (reverse mode, `jax.grad`, is not supported: use `jax.jacfwd`).

    **Sensitivities.** When any of those inputs is a JAX tracer (under `jax.jvp`,
    `jax.jacfwd`, `jax.linearize`, `jax.jit`, `jax.vmap`), each chunk is a
    `jax.custom_jvp` whose tangents are the variational equations of the model's own
    vector field (its `jax.jvp`, and that of the window quadratures and the final
    metrics), integrated beside the states on the same accepted steps by the same
    Runge-Kutta method. The step control sees the primal only (as CVODES with
    `errconS = False`): the tangents never change a step, so the primal values are the
    primal sweep's, with its statuses and step counts, to within the solver's tolerance
    (XLA compiles the larger program differently, as for one device and two), and the
    tangents are the derivatives of the solution on those steps, as accurate as the
    primal's error control makes them, not error-controlled themselves. Under
    `jax.jacfwd` the directions are one batch of tangent states beside one primal
    solve. Steps are held fixed under differentiation, but the steady-state window
    moves with the stimulus frequency (its start `t_w` and length have tangents), so
    gain and phase are differentiable in `freq_hz` too. `convergence_time`, a step-end
    time, has tangent 0 (the derivative of a fixed step grid's time, not of a band
    crossing of the exact solution); integer fields have none. A trajectory that is not
    `OK` has NaN tangents in every floating field. Such a sweep cannot be stored
    (`jf.sweep_to_parquet`: a `ValueError`), runs over the devices of this process, is
    not sorted when the stimulus frequencies are traced, and checks the values of only
    its concrete inputs.

    Both engines compute the tangents themselves. On `engine="native"` (and `"auto"`
    where the kernel builds) the variational equations are C like the field: the
    generator writes the linearisation of the model's vector field and of the window
    quadratures' rates (`jax.linearize` of them) into a second kernel, which integrates
    the tangent states as extra states by the same Runge-Kutta stages on the primal's
    accepted steps, with the error norm, the step control and the divergence bound on
    the primal states only (CVODES' `errconS = False`, as on XLA). The primal under
    differentiation is the primal kernel's (states, steps and statuses bitwise the
    plain native sweep's; metrics computed from them to rounding); under
    `jax.jacfwd` all directions (up to 8 per call) are tangent states of one kernel call
    beside one primal solve. `SweepResult.engine` names the engine that ran.

    **Arguments:**

    - `model`, `identifier`, `stimulus`: modules whose fields carry a leading batch axis
      N (unbatched ones are broadcast); N = 0 is an error, and so is an N whose results
      cannot fit in memory (a `ValueError` giving N, before anything is allocated). Any
      identifier: with n frequencies the loop is `model.loop(n)` and the stimulus must
      have n components (a `jf.SumOfSines` with `freqs_hz` of shape (N, n) batches them).
    - `t1`: duration (s) of every trajectory; `window_fraction * t1` must hold at least
      one period of every stimulus.
    - `initial`: a `jf.InitialState` (default `jf.InitialState()`): `theta0`, the
      identifier's initial parameter (`None`: its default): for `jf.AdaptiveIdentifier`
      the initial `theta_hat`, shape () or (N,) (default `-(2 pi 0.1)^2`); for
      `jf.MultiSineIdentifier(n)` the initial frequency guesses in Hz, shape (n,) or
      (N, n). `r_hat0`: shape (2,) or (N, 2) (zeros for an identifier without a state
      estimate). The loops start at rest (`x0`, `x_ideal0` must stay `None`).
    - `solver`: the per-trajectory method, a diffrax solver object: `diffrax.Dopri8()`
      (default, `SWEEP_SOLVER` in `jaxfish/_options.py`: eighth order, fewer and dearer
      steps, the least time at the sweep's accuracy), `diffrax.Tsit5()`,
      `diffrax.Dopri5()`, read by the lane engines from their tableaus; or `jf.RK4()`,
      the classical fixed-step method.
    - `stepsize_controller`: for the adaptive solvers a `diffrax.PIDController(rtol=,
      atol=)` (default `rtol = atol = 1e-8`), each trajectory with its own step size:
      `rtol` in (0, 1), `atol` > 0 relative to each state's own scale (the stimulus
      amplitude `A = max |A_k|` for the stimulus, loop and ideal-loop states, the
      identifier's `tolerance_scales` for its states, e.g. `w0^2` for `theta_hat`, `A^2`
      for the window's quadratures; see `docs/conventions.md`). Only its I-controller
      part is implemented (`pcoeff = dcoeff = 0`, `icoeff = 1`, no `dtmin`/`dtmax`,
      diffrax's RMS norm; anything else is a `ValueError`); its `safety` (in (0, 1]),
      `factormin` (in (0, 1)) and `factormax` (> 1) are the controller's, run-time
      values of both engines (changing them reuses the compiled sweep). For `jf.RK4()`:
      `diffrax.ConstantStepSize()` (its default) with `dt0`.
    - `dt0`: the fixed step of `jf.RK4()` (s, in (0, t1); required there, an error with a
      `PIDController`); a `dt0` whose step-doubling error estimate on the hardest lanes
      exceeds `RK4_WARN_ERROR` gives a `RuntimeWarning` (stable is not accurate).
    - `metrics`: a `jf.MetricSettings` (default `jf.MetricSettings()`): the band of
      `convergence_time`, the steady-state window's `window_fraction` (the window is the
      whole stimulus periods within this last fraction of `[0, t1]`) and the
      `divergence_bound`: a trajectory whose state (any entry of the stimulus,
      identifier, loop or ideal-loop state) exceeds `divergence_bound` times its scale
      after an accepted step is stopped there with status `DIVERGED`. The scale is the
      largest of 1, `sum_k |A_k| (1 + w_k)` over the stimulus components (amplitude
      `A_k`, frequency `w_k` in rad/s), `prod_i (1 + w_i^2)` over the frequencies the
      identifier estimates (the size of its coefficient states; `1 + w0^2` for one) and
      the largest initial state entry.
    - `run`: a `jf.RunSettings` (default `jf.RunSettings()`):
        - `max_steps` bounds each trajectory's step attempts (default 200000).
        - `chunk_size`: trajectories per compiled call (bounds memory); default 4096
          with the native engine, 256 per device with `"xla"`. A shorter chunk (the
          last, or a small sweep) is padded to one of a few sizes (powers of two, then
          multiples of an eighth of `chunk_size`), so sweeps of other sizes reuse the
          compiled programs.
        - `progress`: a progress bar on stderr.
        - `sort`: group trajectories of similar step counts (by stimulus frequency) into
          the same chunk, so no chunk waits for one hard trajectory; results keep input
          order.
        - `devices`: a non-empty sequence of devices to run on (default `jax.devices()`:
          all local CPU devices, or every process's under `jax.distributed`, where each
          process runs the same call, all receive the full result and only process 0
          writes to disk). Both engines shard each chunk over them (the native kernel is
          an XLA FFI call that each device runs on its share at once, on an equal part
          of the process's cores; `jf.configure()` exposes one device per core).
        - `dtype`: float64 (default) or float32 (XLA engine only; about twice as fast as
          XLA in float64 at equal tolerance, not faster than the native engine in
          float64, with a rounding floor on the results).
        - `engine`: `"auto"` (default): `"native"` for the adaptive solvers in float64
          when its kernel builds here, else `"xla"`. `"xla"`: every step is JAX, compiled
          by XLA. `"native"`: the same per-lane algorithm (steps, controller, window
          quadratures, observer, divergence bound, statuses) in a C kernel that is
          generated from the model's own vector field, compiled with the system's C
          compiler (`$CC`, else `gcc` or `cc`, with OpenMP) on first use in a process,
          and run with one trajectory per SIMD lane; only the state-independent parts of
          the model (computed by JAX) and the metrics stay in JAX. Statuses are the same
          as with `"xla"` and metrics agree to within the tolerance, not bitwise (the
          compilers round differently; step counts may differ by a few per trajectory).
          Whether the kernel builds is tried before any chunk runs: where it cannot (no
          C compiler, an operation of the model the generator has no C for, `jf.RK4()`,
          float32), `"native"` and `"auto"` run `"xla"` over every device with a
          `RuntimeWarning` naming the reason (`"auto"` says nothing for `jf.RK4()` and
          float32, which are XLA's by design). `SweepResult.engine` is the engine that
          ran; a store written by one engine is not resumed by the other.

    **Deprecated keywords** (one release, each a `DeprecationWarning`, the same
    results): `theta0=`, `r_hat0=` (`initial=`), `method=` (`solver=`), `rtol=`,
    `atol=` (`stepsize_controller=`), `dt=` (`dt0=`), `band=`, `window_fraction=`,
    `divergence_bound=` (`metrics=`), `chunk_size=`, `devices=`, `dtype=`, `engine=`,
    `progress=`, `sort=`, `max_steps=` (`run=`), `out=` (`jf.sweep_to_parquet`; with
    `out=` alone the results are written and returned) and `collect=False`
    (`jf.sweep_to_parquet`, which returns the path).

    **Returns:**

    A `SweepResult`, bitwise the same for any `chunk_size`, `sort` and `devices` with
    the native engine (on one machine: the kernel is compiled for its CPU); with
    `"xla"`, for any `chunk_size` or `sort` and any set of two or more `devices` (on
    one device: the same to within the solver's tolerance, see
    `jaxfish/_sweep/devices.py`). To write the results to disk as they are computed
    (resumable), use `jf.sweep_to_parquet`.
    """
    where = "jf.sweep"
    old = dict(deprecated_keywords)
    out, collect = old.pop("out", None), old.pop("collect", True)
    if out is not None:
        deprecated(where, "out", "jf.sweep_to_parquet(out, ...)")
    if "collect" in deprecated_keywords:
        deprecated(where, "collect", "jf.sweep_to_parquet(out, ...), which returns the path")
    kw = _settings(where, initial, solver, stepsize_controller, dt0, metrics, run, old)
    _bool_option("collect", collect)
    res = _sweep(
        model, identifier, stimulus, t1=t1, out=out,
        collect=collect, **kw,
    )  # fmt: skip
    # A `SweepResult`, except the `pathlib.Path` of the deprecated `collect=False` (one
    # release): the signature carries no return annotation, so that the run-time type
    # check lets that through, and the cast gives type checkers the one real type.
    return cast(SweepResult, res)


def sweep_to_parquet(
    out: str | os.PathLike,
    model,
    identifier,
    stimulus,
    *,
    t1: ArrayInput,
    initial: InitialState | None = None,
    solver: diffrax.AbstractSolver | None = None,
    stepsize_controller: diffrax.AbstractStepSizeController | None = None,
    dt0: ArrayInput | None = None,
    metrics: MetricSettings | None = None,
    run: RunSettings | None = None,
) -> pathlib.Path:
    """`jf.sweep`, each finished chunk written to the directory `out` as a Parquet file
    and dropped from memory: memory does not grow with N beyond the inputs given and a
    few bytes of bookkeeping per trajectory (order, done mask).

    **Arguments:**

    - `out`: a directory (str or path). Each finished chunk is written there atomically,
      and a rerun with the same inputs and numerical settings resumes, recomputing only
      the rows not on disk, whatever `run.chunk_size`, `run.devices` or `run.sort` it
      uses. `pandas.read_parquet(out).sort_values("index", ignore_index=True)` holds one
      row per trajectory, the columns of `SweepResult.to_dataframe()`: `index` (its
      input position), every field of `SweepResult` (same status codes, NaN for failed
      trajectories; vectors as `x_final_0` ...) and every input field. Every chunk is
      verified on resume (a foreign, edited, truncated or duplicated one is moved to
      `out/_rejected/` with a warning and recomputed); the run holds a lock on `out`,
      and a second sweep into the same directory is refused (`RuntimeError` while the
      first runs, `ValueError` if its inputs differ from the finished one's). A sweep of
      traced inputs (under `jax.jvp`, ...) cannot be stored (`ValueError`).
    - The other arguments: as for `jf.sweep`.

    **Returns:**

    The `pathlib.Path` of `out`, whose rows are the results `jf.sweep` returns for the
    same arguments.
    """
    where = "jf.sweep_to_parquet"
    if out is None:
        raise TypeError(f"{where}: out must be a directory path (str or os.PathLike), got None")
    kw = _settings(where, initial, solver, stepsize_controller, dt0, metrics, run, {})
    path = _sweep(
        model, identifier, stimulus, t1=t1, out=out,
        collect=False, **kw,
    )  # fmt: skip
    assert isinstance(path, pathlib.Path)
    return path


def sweep_stored(
    out,
    model,
    identifier,
    stimulus,
    *,
    t1,
    initial=None,
    solver=None,
    stepsize_controller=None,
    dt0=None,
    metrics=None,
    run=None,
) -> SweepResult:
    """`jf.sweep` that also writes its chunks to `out` (and resumes from them) when `out`
    is not None: the command line's `jaxfish sweep --out`, which reports the results."""
    kw = _settings("jf.sweep", initial, solver, stepsize_controller, dt0, metrics, run, {})
    res = _sweep(
        model, identifier, stimulus, t1=t1, out=out,
        collect=True, **kw,
    )  # fmt: skip
    assert isinstance(res, SweepResult)
    return res


def _sweep(
    model,
    identifier,
    stimulus,
    *,
    t1,
    theta0,
    r_hat0,
    out,
    collect: bool,
    method,
    rtol,
    atol,
    dt,
    safety: float,
    factormin: float,
    factormax: float,
    band,
    window_fraction,
    divergence_bound,
    chunk_size,
    progress,
    sort,
    devices,
    dtype,
    engine,
    max_steps,
) -> SweepResult | pathlib.Path:
    """`jf.sweep` and `jf.sweep_to_parquet` with every setting read out of the option
    objects (or taken from the deprecated keywords): one implementation of both."""
    _check_types(model, identifier, stimulus)
    t1, rtol, atol, dt, max_steps, band, window_fraction, divergence_bound = _check_options(
        t1, rtol, atol, dt, method, max_steps, chunk_size, band, window_fraction, divergence_bound
    )
    _bool_option("progress", progress)
    _bool_option("sort", sort)
    _bool_option("collect", collect)
    devices = check_devices(devices)
    if not isinstance(engine, str):
        raise TypeError(f"engine must be a str ('auto', 'xla' or 'native'), got {engine!r}")
    if engine not in _ENGINES:
        raise ValueError(f"engine must be 'auto', 'xla' or 'native', got {engine!r}")
    out = _check_out(out)
    traced = _is_traced((model, identifier, stimulus, theta0, r_hat0))
    if traced and out is not None:
        raise ValueError(
            f"out={out!r}: a sweep of traced inputs (under jax.jvp, jax.jacfwd, jax.jit, "
            "jax.vmap, ...) is not stored: its values are not known here (leave out=None)"
        )
    if not collect and out is None:
        raise ValueError("collect=False needs out=...: the results must go somewhere")
    dtype = require_dtype("dtype", dtype)
    if rtol < 4 * np.finfo(dtype).eps:
        # Below a few units of rounding no step can meet the tolerance (the lanes would
        # end NONFINITE or MAX_STEPS after the fact): refuse it where it enters.
        raise ValueError(
            f"rtol must be >= 4 eps of {dtype} ({4 * np.finfo(dtype).eps:.3g}), got {rtol}"
        )
    check_composition(model, identifier, stimulus)
    theta0_core = tuple(identifier.theta0_shape)
    theta0 = _real_array("theta0", identifier.default_theta0() if theta0 is None else theta0)
    r_hat0 = _real_array("r_hat0", r_hat0)
    check_r_hat0(identifier, r_hat0)
    n = _batch_size(model, identifier, stimulus, theta0)
    # Refused before any input is copied or result allocated: collected results hold
    # every field (states, metrics, inputs) per trajectory, a stream only its bookkeeping.
    num_frequencies = identifier.num_frequencies
    states = model.loop(num_frequencies).num_states
    check_points("sweep", [("N", n)], 8 * (4 * states + 64) if collect else 64)
    resolve_theta0(identifier, theta0, (n,))
    if r_hat0.shape not in ((2,), (n, 2)):
        raise ValueError(f"r_hat0 must have shape (2,) or (N, 2) = ({n}, 2), got {r_hat0.shape}")
    model, identifier, stimulus = (
        broadcast_module(m, (n,)) for m in _to_host((model, identifier, stimulus), dtype)
    )
    _check_window(stimulus, t1, window_fraction)
    xp = jnp if traced else np
    theta0 = xp.broadcast_to(theta0.astype(dtype), (n, *theta0_core))
    r_hat0 = xp.broadcast_to(r_hat0.astype(dtype), (n, 2))
    settings = SweepSettings(
        *(
            jnp.asarray(v, dtype)
            for v in (t1, rtol, atol, 0.0 if dt is None else dt, band, window_fraction)
        ),
        divergence_bound=jnp.asarray(divergence_bound, dtype),
        method=method,
        max_steps=max_steps,
        # The controller's factors are run-time values of both engines (one program).
        safety=jnp.asarray(safety, dtype),
        factormin=jnp.asarray(factormin, dtype),
        factormax=jnp.asarray(factormax, dtype),
        engine="xla",
    )
    lanes = (model, identifier, stimulus, theta0, r_hat0)
    settings = _resolve_engine(engine, settings, lanes, devices, np.dtype(dtype), traced)
    inputs = _input_columns((model, identifier, stimulus), theta0, r_hat0, n)
    key = _difficulty(stimulus) if sort else None
    order = np.arange(n) if key is None else np.argsort(key, kind="stable")
    runner = ShardedRunner(settings, devices)
    # The native kernel refills its SIMD lanes within a chunk: larger chunks, less JAX per lane.
    chunk = chunk_size or (4096 if settings.engine == "native" else 256 * runner.num_devices)
    slowest = _slowest_period(stimulus, num_frequencies, traced)
    if traced:
        return _sweep_traced(runner, lanes, inputs, order, chunk, progress, t1, slowest)
    store = None
    if out is not None:
        # Inputs and numerical settings only: chunking, devices and order change nothing.
        unthreaded = dataclasses.replace(settings, threads=1)  # threads change nothing
        fingerprint = _fingerprint_inputs((lanes, unthreaded, str(dtype)))
        said = _clear_settings(settings, dtype, inputs)
        store = _open_store(out, fingerprint, n, runner.multiprocess, said)
    try:
        fields = _finished_rows(store, runner, lanes, n, collect)
        todo = order[~fields.pop(".done")[order]] if fields else order
        chunks = [todo[i : i + chunk] for i in range(0, todo.size, chunk)]
        number = store.next_number() if store is not None and store.writer else 0
        bar = _progress(len(chunks), progress)
        transient = []  # the ideal abscissas of the TRANSIENT lanes, for the warning
        for k, idx in enumerate(chunks):
            part = runner.run(_take(lanes, idx), size=_bucket(idx.size, chunk))
            part["convergence_time"] = _known_convergence(
                part["convergence_time"], t1, slowest[idx], np
            )
            is_transient = part["status"] == int(SweepStatus.TRANSIENT)
            transient.append(part["ideal_abscissa"][is_transient])
            if store is not None:
                rows = np.argsort(idx, kind="stable")  # each file's rows in input order
                store.save(
                    number + k,
                    idx[rows],
                    {key: part[key][rows] for key in result_fields()},
                    {key: v[idx[rows]] for key, v in inputs.items()},
                )
            if collect:
                for key, v in part.items():
                    if key not in fields:
                        fields[key] = np.zeros((n, *v.shape[1:]), v.dtype)
                    fields[key][idx] = v
            bar.update(1)
        bar.close()
    finally:
        if store is not None:
            store.close()
    if settings.method == "rk4":
        _warn_rk4_error(settings, devices, lanes)
    _warn_transient(np.concatenate(transient) if chunks else np.zeros(0), t1, window_fraction)
    if not collect:
        assert out is not None  # checked where collect entered
        return pathlib.Path(out)
    return SweepResult(
        **{k: jax.device_put(fields[k]) for k in result_fields()},
        inputs={k: jax.device_put(np.ascontiguousarray(v)) for k, v in inputs.items()},
        engine=settings.engine,
    )


# rk4's step-doubling check: the `RK4_CHECK_LANES` hardest lanes (highest stimulus
# frequency) are solved again with `dt / 2`; a relative difference of their steady-state
# gains, final frequency estimates or final states above `RK4_WARN_ERROR` is a warning.
RK4_CHECK_LANES = 2
RK4_WARN_ERROR = 1e-3


def rk4_error_estimate(settings: SweepSettings, devices, lanes, idx) -> float:
    """Step-doubling estimate of rk4's relative error on the lanes `idx`: Richardson's
    `|y_dt - y_dt/2| * 16 / 15` relative to `|y_dt/2|`, largest over the steady-state
    gains (`gain`, `gain_ideal`), `omega_hat_final` and `x_final` of the lanes that end
    `OK` at both steps (NaN if none does)."""
    size = idx.size
    half = dataclasses.replace(settings, dt=settings.dt / 2)
    coarse, fine = (
        ShardedRunner(s, devices).run(_take(lanes, idx), size=size) for s in (settings, half)
    )
    ok = (coarse["status"] == SweepStatus.OK) & (fine["status"] == SweepStatus.OK)
    if not ok.any():
        return float("nan")
    worst = 0.0
    for key in ("gain", "gain_ideal", "omega_hat_final", "x_final"):
        a, b = np.asarray(coarse[key])[ok], np.asarray(fine[key])[ok]
        a, b = a.reshape(a.shape[0], -1), b.reshape(b.shape[0], -1)
        scale = np.max(np.abs(b), axis=-1, keepdims=True)
        err = np.abs(a - b) * 16 / 15 / np.where(scale > 0, scale, 1.0)
        if np.isfinite(err).any():
            worst = max(worst, float(np.nanmax(err)))
    return worst


def _warn_rk4_error(settings: SweepSettings, devices, lanes) -> None:
    difficulty = _difficulty(lanes[2])
    if difficulty is None:  # traced frequencies: no concrete lanes to check
        return
    hardest = np.argsort(difficulty, kind="stable")[-RK4_CHECK_LANES:]
    idx = np.sort(hardest)
    err = rk4_error_estimate(settings, devices, lanes, idx)
    if err > RK4_WARN_ERROR:
        warnings.warn(
            f"solver=jf.RK4() with dt0={float(settings.dt):g}: step doubling on the hardest "
            f"lanes estimates a relative error of {err:.2g} in the steady-state gains, "
            "frequency estimates or final states (stable but inaccurate): use a smaller "
            "dt0 or an adaptive solver",
            RuntimeWarning,
            stacklevel=4,
        )


def _is_traced(tree) -> bool:
    """Whether any leaf of `tree` is a JAX tracer (the sweep is being transformed)."""
    return not all(is_concrete(x) for x in jax.tree_util.tree_leaves(tree))


def _slowest_period(stimulus, num_frequencies: int, traced: bool):
    """Each lane's period of its slowest ideal-loop frequency (s), `(N,)`: the
    convergence time's "seen to stay" span (`_simulate.convergence_unknown`)."""
    # `ideal_omegas` is JAX (and typed so): the host-side stimulus goes in as JAX arrays.
    on_device = jax.tree_util.tree_map(jnp.asarray, stimulus)
    w = jnp.min(jnp.stack(ideal_omegas(on_device, num_frequencies)), axis=0)
    return 2 * jnp.pi / w if traced else 2 * np.pi / np.asarray(w)


def _known_convergence(t_conv, t1: float, slowest, xp):
    """`convergence_time` with NaN where it is not a result: the estimate entered its band
    less than one slowest period before `t1` (the rule of `Trajectory.convergence_time`)."""
    unknown = convergence_unknown(t_conv, t1, slowest, xp)
    return xp.where(unknown, xp.nan, t_conv).astype(t_conv.dtype)


def _sweep_traced(
    runner: ShardedRunner, lanes, inputs, order, chunk: int, progress, t1: float, slowest
) -> SweepResult:
    """The chunks of a sweep of traced inputs (`sensitivity.run_traced`), in JAX: no
    store, the results as JAX values (tracers) in input order."""
    chunks = [order[i : i + chunk] for i in range(0, order.size, chunk)]
    bar = _progress(len(chunks), progress)
    parts = []
    for idx in chunks:
        # Padded to whole lane blocks only, not to `_bucket`'s shared shapes: a traced
        # sweep is compiled into its caller's program (a fit's, say) whatever its size,
        # and every padding lane is integrated with all its tangents.
        part = run_traced(runner, _take(lanes, idx))
        part = dict(part)
        part["convergence_time"] = _known_convergence(
            part["convergence_time"], t1, slowest[idx], jnp
        )
        parts.append(part)
        bar.update(1)
    bar.close()
    inverse = np.argsort(np.concatenate(chunks), kind="stable")
    fields = {k: jnp.concatenate([p[k] for p in parts])[inverse] for k in result_fields()}
    return SweepResult(**fields, inputs=inputs, engine=runner.settings.engine)


# What the native kernel was built for in this process, so that a sweep of the same
# kind does not trace its probe again: the keys of the compiled chunk programs (devices,
# static settings, the lanes' structure and per-lane shapes), less the chunk's size.
_NATIVE_BUILT: set = set()


def _native_key(settings: SweepSettings, one_lane, devices) -> tuple:
    leaves, treedef = jax.tree_util.tree_flatten(one_lane)
    shapes = tuple(
        (np.shape(x), str(jnp.result_type(x))) if eqx.is_array(x) else repr(x) for x in leaves
    )
    static = eqx.partition(settings, eqx.is_array)[1]
    return (tuple(devices), static, treedef, shapes, native_engine.CONTRACT)


def _bucket(m: int, chunk: int) -> int:
    """The lanes a chunk of `m <= chunk` trajectories is padded to: the next power of
    two up to `chunk / 8`, above it the next multiple of `chunk / 8`. So sweeps of any
    size share a few compiled chunk shapes, and a short chunk is padded by less than
    itself or an eighth of a full one (padding lanes are copies of a lane, integrated in
    full; the runner pads further to whole SIMD blocks per device)."""
    step = max(1, chunk // 8)
    if m <= step:
        return min(step, 1 << max(0, m - 1).bit_length())
    return min(chunk, -(-m // step) * step)


def _resolve_engine(
    engine: str, settings: SweepSettings, lanes, devices, dtype, traced: bool = False
) -> SweepSettings:
    """`settings` with the engine that will run: `"xla"`, or `"native"` if its kernel
    builds for these lanes (tried here, before any chunk or store, so that a fallback
    runs XLA over every device and the store's fingerprint names the engine that ran).
    `"auto"` asks for XLA without a word where the native kernel cannot run by design
    (`"rk4"`, float32); any other reason is a `RuntimeWarning`, as for `"native"`. Under
    jax.distributed every process makes the same choice (native only if all can). For
    `traced` lanes (a differentiated sweep) the native sensitivity kernel must build too."""
    xla = dataclasses.replace(settings, engine="xla", threads=1)
    if engine == "xla" or (engine == "auto" and (settings.method == "rk4" or dtype != np.float64)):
        return xla
    devices = default_devices() if devices is None else devices
    # Each device of this process runs its share of the lanes (one FFI call per device,
    # concurrently) on an equal part of the cores.
    me = jax.process_index()
    mine = sum(d.process_index == me for d in devices)
    native = dataclasses.replace(settings, engine="native", threads=max(1, cores() // mine))
    try:
        compiler()
        reason = None
    except BuildError as err:
        reason = str(err)
    one_lane = _take(lanes, np.arange(1))
    key = _native_key(native, one_lane, devices)
    if reason is None and key not in _NATIVE_BUILT:
        probe = ShardedRunner(native, devices)
        reason = unavailable(lambda: probe.output_spec(one_lane))
        if reason is None:
            _NATIVE_BUILT.add(key)
    if reason is None and traced and (key, "tangents") not in _NATIVE_BUILT:
        probe = ShardedRunner(native, devices)
        reason = unavailable(lambda: probe.tangent_spec(one_lane))
        if reason is None:
            _NATIVE_BUILT.add((key, "tangents"))
        else:
            reason = f"its sensitivity kernel cannot be generated: {reason}"
    if len({d.process_index for d in devices}) > 1:
        from jax.experimental import multihost_utils

        can = np.asarray(multihost_utils.process_allgather(np.int32(reason is None)))
        if reason is None and not can.all():
            reason = "the native kernel is not available on another process of this run"
    if reason is None:
        return native
    warnings.warn(
        f"jf.sweep: engine={engine!r} runs engine='xla' (several times slower): {reason}",
        RuntimeWarning,
        stacklevel=4,
    )
    return xla


def _clear_settings(settings: SweepSettings, dtype, inputs: dict) -> dict:
    """The store manifest's settings in clear text (JSON values): what a reader needs to
    know what was computed, and what a refused resume names when it differs."""
    from .. import __version__

    def number(v) -> float:
        return float(np.asarray(v))

    return {
        "t1": number(settings.t1),
        "rtol": number(settings.rtol),
        "atol": number(settings.atol),
        "dt0": number(settings.dt) or None,
        "band": number(settings.band),
        "window_fraction": number(settings.window_fraction),
        "divergence_bound": number(settings.divergence_bound),
        "method": settings.method,
        "max_steps": int(settings.max_steps),
        "engine": settings.engine,
        "dtype": str(np.dtype(dtype)),
        "jaxfish_version": __version__,
        "inputs": {
            k: {
                "shape": list(np.shape(v)),
                "min": float(np.min(v)) if np.size(v) else None,
                "max": float(np.max(v)) if np.size(v) else None,
            }
            for k, v in inputs.items()
        },
    }


def _open_store(out, fingerprint, n: int, multiprocess: bool, settings: dict) -> SweepStore:
    """The store (process 0 writes and locks). Under jax.distributed every process learns
    whether any of them could not open it, so that none waits for ever in the collectives
    that follow: the process that failed raises its own error, the others say which did."""
    writer = jax.process_index() == 0
    store, error = None, None
    try:
        store = SweepStore(
            out, fingerprint, writer=writer, num_rows=n, lock=writer, settings=settings
        )
    except Exception as err:  # re-raised below, after the others have been told
        error = err
    if multiprocess:
        from jax.experimental import multihost_utils

        failed = np.asarray(multihost_utils.process_allgather(np.int32(error is not None)))
        if error is None and failed.any():
            if store is not None:
                store.close()
            who = ", ".join(str(i) for i in np.flatnonzero(failed.reshape(-1)))
            raise RuntimeError(
                f"out={str(out)!r}: process {who} could not open the sweep's store (see its "
                "error); nothing was computed"
            )
    if error is not None:
        raise error
    assert store is not None  # opened, or an error was raised above
    return store


def _finished_rows(store, runner, lanes, n, collect=True) -> dict[str, np.ndarray]:
    """The rows already on disk, as full `(n, ...)` arrays plus the mask `".done"` (the
    mask alone when not `collect`); {} without a store. Under jax.distributed process 0
    reads and verifies them and sends them to every process, so all enter the same
    sharded computations."""
    if store is None:
        return {}
    spec = runner.output_spec(_take(lanes, np.arange(1)))
    spec = {k: spec[k] for k in result_fields()}
    fields = {k: np.zeros((n, *s.shape[1:]), s.dtype) for k, s in spec.items()} if collect else {}
    done = np.zeros(n, bool)
    if store.writer:
        expect = {k: (tuple(s.shape[1:]), str(np.dtype(s.dtype))) for k, s in spec.items()}
        index, rows = store.finished(expect, rows=collect)
        done[index] = True
        for k, v in rows.items():
            fields[k][index] = v
    fields[".done"] = done
    if runner.multiprocess:
        from jax.experimental import multihost_utils

        sent = multihost_utils.broadcast_one_to_all(fields)
        fields = {k: np.array(v) for k, v in sent.items()}  # writable copies
    return fields


def _warn_transient(abscissa: np.ndarray, t1: float, fraction: float) -> None:
    """A warning when lanes came back `TRANSIENT`: `t1` is too short for their window to
    be a steady state; the `t1` that would do for all of them (the window's start is
    at least `(1 - window_fraction) t1`)."""
    if abscissa.size == 0:
        return
    need = np.log(STEADY_THRESHOLD) / (float(np.max(abscissa)) * max(1.0 - fraction, 1e-300))
    warnings.warn(
        f"jf.sweep: {abscissa.size} trajectories are TRANSIENT (NaN metrics, left out of "
        f"summary()): at t1 = {t1:g} s their steady-state window starts before the ideal "
        f"loop's transient has decayed (exp(ideal_abscissa * t_w) > {STEADY_THRESHOLD:g}; "
        f"the slowest has ideal_abscissa {float(np.max(abscissa)):.3g}/s); t1 >= "
        f"{np.ceil(need * 10) / 10:g} s"
        " would hold a steady window for all of them",
        RuntimeWarning,
        stacklevel=4,
    )


def _take(tree, idx):
    return jax.tree_util.tree_map(lambda x: x[idx] if eqx.is_array(x) else x, tree)


def _fingerprint_inputs(tree) -> list:
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    return [str(treedef)] + [np.asarray(x) if eqx.is_array(x) else repr(x) for x in leaves]


class _NoBar:
    def update(self, n):
        pass

    def close(self):
        pass


def _progress(total, enabled):
    if not enabled or total <= 1:
        return _NoBar()
    from tqdm.auto import tqdm

    return tqdm(total=total, desc="jaxfish sweep", unit="chunk", file=sys.stderr)

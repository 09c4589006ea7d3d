"""`simulate`: one trajectory of the adaptive-IMP model with diffrax."""

from __future__ import annotations

import warnings

import diffrax
import equinox as eqx
import jax.numpy as jnp
import jax.tree_util as jtu
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from ._batching import require_single
from ._config import require_dtype
from ._identifier import DEFAULT_THETA0
from ._interfaces import AbstractIdentifier
from ._model import TrackingModel
from ._options import (
    BAND,
    RK4,
    SIMULATE_ATOL,
    SIMULATE_MAX_STEPS,
    SIMULATE_RTOL,
    SIMULATE_SOLVER,
    InitialState,
    RunSettings,
    deprecated,
    initial_fields,
    old_fields,
    refuse_both,
    refuse_unknown,
    run_fields,
)
from ._steady_state import phasor, steady_window
from ._stimulus import AbstractStimulus
from ._sweep.runge_kutta import MAX_STEPS_LIMIT
from ._system import (
    array_vector_field,
    check_composition,
    ideal_omegas,
    initial_state,
    observe,
    saved_states,
    stack_omegas,
)
from ._tolerance import state_scales
from ._validation import (
    check_int,
    check_positive_scalar,
    check_real,
    check_scalar,
    is_concrete,
)

# Re-exported: the sweep and older callers import the default from here.
DEFAULT_THETA0 = DEFAULT_THETA0
# The default `ts` holds 100 samples per second up to this many samples, then spreads them
# evenly: a long run with the default saving stays within tens of megabytes.
DEFAULT_MAX_SAMPLES = 100_001
# An explicit `ts` longer than this is refused: each sample stores about 40 floats, so this
# bounds a trajectory near 0.3 GB in float64.
MAX_SAMPLES = 1_000_000
# A steady-state phasor needs at least this many samples per stimulus period.
MIN_SAMPLES_PER_PERIOD = 8


class SolverError(RuntimeError):
    """The ODE solve did not finish (e.g. `max_steps` reached); raised by `simulate`."""


def _unknown(what: str, why: str) -> None:
    warnings.warn(
        f"{what} cannot be known from this run ({why}): returning NaN", RuntimeWarning, stacklevel=4
    )


# The default band of `Trajectory.convergence_time` (relative half-width), the sweep's.
CONVERGENCE_BAND = BAND


def convergence_time(ts, omega_hat, omega_ref, band) -> tuple[Array, Array]:
    """`Trajectory.convergence_time` of the samples `omega_hat` (time axis first) at `ts`:
    `(time, unknown)`, `unknown` where the time is not a result (`convergence_unknown`).

    The one definition of a convergence time, the sweep's too (on its grid of accepted
    step ends): the first time of the run's grid from which every estimate stays within
    `band` (relative) of its ideal-loop frequency `omega_ref` to the end; inf if it is
    outside at the end; unknown if it has been inside for less than one period of the
    slowest `omega_ref` at the end."""
    outside = jnp.abs(omega_hat - omega_ref) > band * omega_ref
    if outside.ndim > 1:
        outside = jnp.any(outside, axis=-1)
    idx = jnp.arange(ts.shape[0])
    last_out = jnp.max(jnp.where(outside, idx, -1))
    n = ts.shape[0]
    t_in = jnp.where(last_out == n - 1, jnp.inf, ts[jnp.clip(last_out + 1, 0, n - 1)])
    return t_in, convergence_unknown(t_in, ts[-1], 2 * jnp.pi / jnp.min(omega_ref), jnp)


def convergence_unknown(t_conv, t_end, slowest_period, xp=np):
    """Where a convergence time `t_conv` (finite) leaves less than `slowest_period` (one
    period of the slowest ideal-loop frequency) before the end of the run `t_end`: the
    estimate has not been seen to stay, so the time is unknown (NaN), in `jf.simulate`
    and in `jf.sweep` alike. `xp`: `numpy` or `jax.numpy`."""
    return xp.isfinite(t_conv) & (t_end - t_conv < slowest_period)


class Trajectory(eqx.Module):
    """Signals of one simulated trajectory, sampled at `ts` (time axis first).

    `r`, `r_hat` are `(n, 2)`; `x`, `x_ideal` are `(n, s)` (the loop's states, 6 for the
    paper's model); `omega_hat` is `(n,)` for an identifier of one frequency and
    `(n, k)`, ascending, for `k` frequencies; `identifier_state` is the identifier's
    whole state `(n, m)` (the order of its `initial_state`); the rest `(n,)`. `r_hat` and
    `theta_hat` are NaN for an identifier without those states (`jf.MultiSineIdentifier`).
    `omega_ref` holds the frequencies of the ideal loop (rad/s; shape `()` or `(k,)`);
    `num_steps` the solver's step count; `success` whether the solver finished.
    """

    ts: Float[Array, " n"]
    r: Float[Array, "n 2"]
    r_hat: Float[Array, "n 2"]
    theta_hat: Float[Array, " n"]
    omega_hat: Float[Array, "n ..."]
    identifier_state: Float[Array, "n m"]
    x: Float[Array, "n s"]
    x_ideal: Float[Array, "n s"]
    y: Float[Array, " n"]
    y_ideal: Float[Array, " n"]
    e: Float[Array, " n"]
    e_ideal: Float[Array, " n"]
    omega_ref: Float[Array, " *k"]
    num_steps: Int[Array, ""]
    success: Bool[Array, ""]

    @property
    def l(self) -> Float[Array, "n s"]:  # noqa: E743
        """`l = x - x_ideal`, the deviation from the loop with perfect information."""
        return self.x - self.x_ideal

    def convergence_time(self, band: float = CONVERGENCE_BAND) -> Float[Array, ""]:
        """First sample time from which `|omega_hat - omega_ref| <= band * omega_ref` holds
        to the end (for every estimate, with several frequencies). The same definition as
        `SweepResult.convergence_time`, whose grid is the solver's accepted step ends
        instead of the samples `ts` (see `docs/conventions.md`).

        **Arguments:**

        - `band`: relative half-width of the band, in `(0, 1)`.

        **Returns:**

        The time in seconds; `inf` if the last sample is outside the band (not converged by
        the end of the run); NaN, with a warning, if the solve failed or the estimate has
        been in the band for less than one stimulus period at the end of the run (the run
        is too short to tell whether it stays).
        """
        check_scalar("band", band)
        if is_concrete(band) and not 0 < float(band) < 1:
            raise ValueError(f"band must be in (0, 1), got {band!r}")
        t, unknown = convergence_time(self.ts, self.omega_hat, self.omega_ref, band)
        unknown = unknown | ~self.success
        if is_concrete(unknown) and bool(unknown):
            _unknown(
                "convergence_time",
                "the solve failed"
                if not bool(self.success)
                else "omega_hat is in the band for less than one stimulus period at the end",
            )
        return jnp.where(unknown, jnp.nan, t)

    def steady_state(self, fraction: float = 0.5) -> dict[str, Array]:
        """Gain and phase (deg) of `y` and `y_ideal` relative to `r1` at `omega_ref`,
        over the whole stimulus periods in the last `fraction` of the run.

        **Arguments:**

        - `fraction`: the share of the run, in `(0, 1]`, that may hold the window.

        **Returns:**

        A dict with `gain`, `phase_deg`, `gain_ideal`, `phase_deg_ideal`. All are NaN, with a
        warning, if the solve failed, if not one whole stimulus period fits in the last
        `fraction` of the run, or if the samples are coarser than
        `MIN_SAMPLES_PER_PERIOD` per period: a transient or aliased fit is not a steady state.
        With several ideal-loop frequencies there is no single-frequency gain: `ValueError`.
        """
        check_scalar("fraction", fraction)
        if is_concrete(fraction) and not 0 < float(fraction) <= 1:
            raise ValueError(f"fraction must be in (0, 1], got {fraction!r}")
        if jnp.ndim(self.omega_ref) != 0:
            raise ValueError(
                "steady_state is the response at one frequency; this trajectory's ideal loop "
                f"is tuned to {jnp.shape(self.omega_ref)[0]} frequencies"
            )
        period = 2 * jnp.pi / self.omega_ref
        span = self.ts[-1] - self.ts[0]
        short = fraction * span < period
        dt = jnp.max(jnp.diff(self.ts)) if self.ts.shape[0] > 1 else jnp.inf
        coarse = dt * MIN_SAMPLES_PER_PERIOD > period
        unknown = short | coarse | ~self.success
        if is_concrete(unknown) and bool(unknown):
            why = (
                "the solve failed"
                if not bool(self.success)
                else "no whole stimulus period fits in the window"
                if bool(short)
                else f"fewer than {MIN_SAMPLES_PER_PERIOD} samples per stimulus period"
            )
            _unknown("steady_state", why)
        # The window counts from the first sample, so a `ts` that starts late still holds
        # whole periods only.
        t_start = self.ts[0] + steady_window(span, self.omega_ref, fraction)
        ref = phasor(self.ts, self.r[:, 0], self.omega_ref, t_start)
        out = {}
        for name, sig in (("", self.y), ("_ideal", self.y_ideal)):
            h = phasor(self.ts, sig, self.omega_ref, t_start) / ref
            out["gain" + name] = jnp.where(unknown, jnp.nan, jnp.abs(h))
            out["phase_deg" + name] = jnp.where(unknown, jnp.nan, jnp.degrees(jnp.angle(h)))
        return out


def _cast(tree, dtype):
    def cast(x):
        if eqx.is_array(x) and jnp.issubdtype(x.dtype, jnp.floating):
            return x.astype(dtype)
        return x

    return jtu.tree_map(cast, tree)


def _check_types(model, identifier, stimulus):
    for name, value, cls in (
        ("model", model, TrackingModel),
        ("identifier", identifier, AbstractIdentifier),
        ("stimulus", stimulus, AbstractStimulus),
    ):
        if not isinstance(value, cls):
            raise TypeError(f"{name} must be a jf.{cls.__name__}, got {type(value).__name__}")


def resolve_theta0(identifier, theta0, batch: tuple[int, ...] = ()):
    """`theta0` checked against the identifier's `theta0_shape` (with optional leading
    `batch` axes allowed), `None` -> the identifier's default; `r_hat0` is checked by
    `check_r_hat0`."""
    if theta0 is None:
        theta0 = identifier.default_theta0()
    if isinstance(theta0, (str, bytes, bool, np.bool_)):
        raise TypeError(f"theta0 must be a real number or array, got {theta0!r}")
    check_real("theta0", theta0)
    # numpy's shape for lists and numbers; a tracer (vmap over simulate) has its own.
    shape = tuple(np.shape(theta0) if is_concrete(theta0) else theta0.shape)
    core = tuple(identifier.theta0_shape)
    lead = len(shape) - len(core)
    if lead < 0 or shape[lead:] != core or (lead and shape[:lead] != batch):
        want = f"{core}" + (f" or {batch + core}" if batch else "")
        raise ValueError(
            f"theta0 must have shape {want} for {type(identifier).__name__}, got {shape}"
        )
    return theta0


def check_r_hat0(identifier, r_hat0) -> None:
    """A nonzero `r_hat0` for an identifier that has no state estimate is refused."""
    if identifier.uses_r_hat0 or r_hat0 is None or not is_concrete(r_hat0):
        return
    if np.any(np.asarray(r_hat0) != 0):
        raise ValueError(
            f"r_hat0 is not used by {type(identifier).__name__} (it has no state estimate): "
            "leave it at zeros"
        )


def default_ts(t1) -> Array:
    """100 samples per second over `[0, t1]`, both ends included, at most
    `DEFAULT_MAX_SAMPLES` samples (spread evenly beyond that)."""
    return jnp.linspace(0.0, t1, min(int(round(100 * float(t1))) + 1, DEFAULT_MAX_SAMPLES))


def _check_ts(ts, t1):
    if jnp.ndim(ts) != 1 or jnp.shape(ts)[0] < 1:
        raise ValueError(f"ts must be a non-empty 1-D array, got shape {jnp.shape(ts)}")
    if jnp.shape(ts)[0] > MAX_SAMPLES:
        raise ValueError(
            f"ts has {jnp.shape(ts)[0]} samples, more than MAX_SAMPLES = {MAX_SAMPLES}: "
            "save fewer samples (a trajectory stores about 40 floats per sample)"
        )
    check_real("ts", ts)
    if is_concrete(ts) and is_concrete(t1):
        v = np.asarray(ts)
        if np.any(np.diff(v) <= 0) or v[0] < 0 or v[-1] > float(t1) * (1 + 1e-12):
            raise ValueError("ts must be strictly increasing within [0, t1]")


def _vector(name, value, n, dtype):
    if value is None:
        return jnp.zeros(n, dtype)
    check_real(name, value)
    if np.shape(value) != (n,):
        raise ValueError(f"{name} must have shape ({n},), got {np.shape(value)}")
    return jnp.asarray(value, dtype)


def _check_options(t1, solver, stepsize_controller, dt0, max_steps, adjoint):
    check_int("max_steps", max_steps, 1, MAX_STEPS_LIMIT)
    if dt0 is not None:
        check_positive_scalar("dt0", dt0)
        if is_concrete(dt0) and is_concrete(t1) and float(dt0) > float(t1):
            raise ValueError(f"dt0 must be <= t1 = {float(t1)!r}, got {dt0!r}")
    for name, value, cls in (
        ("solver", solver, diffrax.AbstractSolver),
        ("stepsize_controller", stepsize_controller, diffrax.AbstractStepSizeController),
        ("adjoint", adjoint, diffrax.AbstractAdjoint),
    ):
        if value is not None and not isinstance(value, cls):
            raise TypeError(f"{name} must be a diffrax.{cls.__name__}, got {value!r}")
    if isinstance(stepsize_controller, diffrax.PIDController):
        check_positive_scalar("stepsize_controller.rtol", stepsize_controller.rtol)
        check_positive_scalar("stepsize_controller.atol", stepsize_controller.atol)
        if isinstance(solver, RK4):
            raise ValueError(
                "jf.RK4() has no error estimate, so a PIDController cannot control it: use "
                "stepsize_controller=diffrax.ConstantStepSize() and dt0="
            )


def make_controller(solver, stepsize_controller, scale, dt0):
    """The step-size controller diffrax runs: a `PIDController` (given, or the default
    `SIMULATE_RTOL`, `SIMULATE_ATOL` for an adaptive solver) with its `atol` multiplied by
    each state's scale `scale` (as the lane engines read it), any other controller as it
    is, constant steps for a fixed-step solver."""
    if stepsize_controller is None:
        adaptive = isinstance(solver, diffrax.AbstractAdaptiveSolver) and not isinstance(
            solver, RK4
        )
        if not adaptive:
            if dt0 is None:
                raise ValueError(
                    f"dt0 is required with the fixed-step solver {type(solver).__name__}"
                )
            return diffrax.ConstantStepSize()
        stepsize_controller = diffrax.PIDController(rtol=SIMULATE_RTOL, atol=SIMULATE_ATOL)
    if isinstance(stepsize_controller, diffrax.PIDController):
        atol = stepsize_controller.atol * scale
        return eqx.tree_at(lambda c: c.atol, stepsize_controller, atol)
    return stepsize_controller


@eqx.filter_jit
def _solve(loop, identifier, stimulus, y0, t1, ts, solver, controller, dt0, max_steps, adjoint):
    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(array_vector_field),
        solver,
        t0=0.0,
        t1=t1,
        dt0=dt0,
        y0=y0,
        args=(loop, identifier, stimulus, identifier.precompute()),
        saveat=diffrax.SaveAt(ts=ts),
        stepsize_controller=controller,
        max_steps=max_steps,
        adjoint=adjoint,
        throw=False,
    )
    sig = observe(
        loop, identifier, stimulus, tuple(saved_states(sol)[:, i] for i in range(y0.shape[0]))
    )
    ok = sol.result == diffrax.RESULTS.successful
    return sig, sol.stats["num_steps"], ok


# The run fields `jf.simulate` uses (the others must stay at their defaults).
_SIMULATE_RUN = ("max_steps", "dtype", "adjoint")


def _old_keywords(old: dict, stepsize_controller, initial, run) -> tuple:
    """`stepsize_controller`, the initial state and the run fields of `jf.simulate` from
    the new spelling or its deprecated keywords `old` (`rtol=`, `atol=`: the
    `PIDController` they stood for; `theta0=`, `r_hat0=`, `x0=`, `x_ideal0=`:
    `initial=`; `max_steps=`, `dtype=`, `adjoint=`: `run=`; each a
    `DeprecationWarning`), the old values as given."""
    where = "jf.simulate"
    refuse_unknown(where, old, ("rtol", "atol") + INITIAL + _SIMULATE_RUN)
    state = initial_fields(where, initial, old, INITIAL)
    if old_fields(where, old, _SIMULATE_RUN, "run", RunSettings, run):
        settings = {k: old.pop(k, v) for k, v in _RUN_DEFAULTS.items()}
    else:
        settings = run_fields(where, run, **_RUN_DEFAULTS)
    if not old:
        return stepsize_controller, state, settings
    if stepsize_controller is not None:
        refuse_both(where, "rtol=/atol=", "stepsize_controller=")
    for k in old:
        deprecated(
            where, k, "stepsize_controller=diffrax.PIDController(rtol=, atol=)", stacklevel=4
        )
    rtol, atol = old.get("rtol", SIMULATE_RTOL), old.get("atol", SIMULATE_ATOL)
    check_positive_scalar("rtol", rtol)
    check_positive_scalar("atol", atol)
    return diffrax.PIDController(rtol=rtol, atol=atol), state, settings


INITIAL = ("theta0", "r_hat0", "x0", "x_ideal0")
_RUN_DEFAULTS = dict(max_steps=SIMULATE_MAX_STEPS, dtype=jnp.float64, adjoint=None)


def simulate(
    model: TrackingModel,
    identifier: AbstractIdentifier,
    stimulus: AbstractStimulus,
    *,
    t1,
    ts=None,
    initial: InitialState | None = None,
    solver: diffrax.AbstractSolver | None = None,
    stepsize_controller: diffrax.AbstractStepSizeController | None = None,
    dt0=None,
    run: RunSettings | None = None,
    **deprecated_keywords,
) -> Trajectory:
    """Simulate the adaptive-IMP model (identifier + closed loop + ideal loop) on `[0, t1]`.

    **Arguments:**

    - `model`, `identifier`, `stimulus`: one system each (for a batch use `jf.sweep`,
      or `jax.vmap` over this function). Any identifier (`jf.AdaptiveIdentifier`, with
      or without `normalized`, `jf.MultiSineIdentifier`, ...): with `n` frequencies the
      loop is `model.loop(n)`, and for `n > 1` the stimulus must have at least `n`
      components (the ideal loop is tuned to the `n` of largest amplitude, sorted).
    - `t1`: end time in seconds.
    - `ts`: sample times in `[0, t1]`, at most `MAX_SAMPLES`; default 100 per second,
      both ends included, at most `DEFAULT_MAX_SAMPLES` (evenly spread beyond).
    - `initial`: a `jf.InitialState` (default `jf.InitialState()`): the identifier's
      initial parameter `theta0` (`None`: its default, `jf.AdaptiveIdentifier`:
      `theta_hat(0) = -(2 pi 0.1)^2`, i.e. 0.1 Hz; `jf.MultiSineIdentifier`: the initial
      frequency guesses in Hz, `(n,)`), the state estimate `r_hat0` (zeros; must be zeros
      for an identifier without one) and the loop states `x0`, `x_ideal0` (zeros),
      `loop.num_states` entries each.
    - `solver`: a diffrax solver, default `diffrax.Tsit5()`; fixed-step solvers
      (`jf.RK4()`, or any solver with `diffrax.ConstantStepSize()`) need `dt0`.
    - `stepsize_controller`: default `diffrax.PIDController(rtol=1e-8, atol=1e-10)` for
      an adaptive solver, `diffrax.ConstantStepSize()` for a fixed-step one. A
      `PIDController`'s `atol` is relative to each state's own scale, as in `jf.sweep`
      (the refuge amplitude `max |A_k|` for the stimulus, loop and ideal-loop states and
      `r_hat`, `w0^2` for `theta_hat`, see `docs/conventions.md`): a refuge measured in
      mm or in km is solved alike; `rtol`, `atol` finite and > 0.
    - `dt0`: passed to `diffrax.diffeqsolve` (the first step; the step of a fixed-step
      solver), in `(0, t1]`.
    - `run`: a `jf.RunSettings` (default `jf.RunSettings()`); its `max_steps` (default
      200000, an int >= 1) and `adjoint` are passed to `diffrax.diffeqsolve` (default
      adjoint: `RecursiveCheckpointAdjoint`, i.e. reverse-mode through the solver, for
      `jax.grad` and `jax.jacrev`; `adjoint=diffrax.ForwardMode()` for `jax.jvp` and
      `jax.jacfwd`, which with a reverse-mode adjoint are a `TypeError` saying so); its
      `dtype` is the floating dtype of the computation (float64 by default; float32 for
      speed). Its other fields must stay at their defaults.

    The keywords `rtol=`, `atol=` (`stepsize_controller=diffrax.PIDController(rtol=,
    atol=)`), `theta0=`, `r_hat0=`, `x0=`, `x_ideal0=` (`initial=`), `max_steps=`,
    `adjoint=`, `dtype=` (`run=`) are deprecated (one release, a `DeprecationWarning`,
    the same results).

    **Returns:**

    A `Trajectory`. Under `jax.jit`/`jax.vmap` a failed solve is reported through
    `Trajectory.success` (and NaNs); called directly, it raises `SolverError` (a
    `RuntimeError`). Bad arguments raise `ValueError`/`TypeError` naming them.
    """
    stepsize_controller, state, settings = _old_keywords(
        dict(deprecated_keywords), stepsize_controller, initial, run
    )
    theta0, r_hat0, x0, x_ideal0 = (state[k] for k in INITIAL)
    max_steps, dtype, adjoint = (settings[k] for k in _SIMULATE_RUN)
    dtype = require_dtype("dtype", dtype)
    _check_types(model, identifier, stimulus)
    for name, module in (("model", model), ("identifier", identifier), ("stimulus", stimulus)):
        require_single(name, module)
    check_positive_scalar("t1", t1)
    _check_options(t1, solver, stepsize_controller, dt0, max_steps, adjoint)
    if ts is None:
        ts = default_ts(t1)
    else:
        check_real("ts", ts)
        ts = jnp.asarray(ts)
    _check_ts(ts, t1)
    loop = check_composition(model, identifier, stimulus)
    theta0 = resolve_theta0(identifier, theta0)
    check_r_hat0(identifier, r_hat0)
    n = loop.num_states
    y0_parts = (
        _vector("r_hat0", r_hat0, 2, dtype),
        _vector("x0", x0, n, dtype),
        _vector("x_ideal0", x_ideal0, n, dtype),
    )
    solver = SIMULATE_SOLVER() if solver is None else solver
    adjoint = diffrax.RecursiveCheckpointAdjoint() if adjoint is None else adjoint
    loop, identifier, stimulus = _cast((loop, identifier, stimulus), dtype)
    # Each state's absolute tolerance follows its own scale (the refuge amplitude for the
    # signals, w0^2 for theta_hat, ...): a refuge in mm or in km is solved alike.
    scale = jnp.stack(state_scales(loop, identifier, stimulus))
    controller = make_controller(solver, stepsize_controller, scale, dt0)
    theta0 = jnp.asarray(theta0, dtype)
    y0 = jnp.stack(initial_state(loop, identifier, stimulus, theta0, *y0_parts))
    t1 = jnp.asarray(t1, dtype)
    try:
        sig, steps, ok = _solve(
            loop,
            identifier,
            stimulus,
            y0,
            t1,
            ts.astype(dtype),
            solver,
            controller,
            dt0,
            max_steps,
            adjoint,
        )
    except TypeError as err:
        # jax.jvp / jax.jacfwd through a reverse-mode adjoint (diffrax's custom_vjp).
        if "forward-mode" not in str(err) or isinstance(adjoint, diffrax.ForwardMode):
            raise
        raise TypeError(
            "forward-mode differentiation (jax.jvp, jax.jacfwd) through jf.simulate needs "
            f"adjoint=diffrax.ForwardMode(); the adjoint {type(adjoint).__name__} is "
            "reverse-mode only (jax.grad, jax.jacrev)"
        ) from err
    if is_concrete(ok) and not bool(ok):
        raise SolverError(
            f"the ODE solve did not finish ({int(steps)} steps; max_steps={max_steps}): "
            "raise max_steps or loosen the stepsize_controller's rtol/atol"
        )
    omega_ref = stack_omegas(ideal_omegas(stimulus, loop.num_frequencies))
    return Trajectory(ts=ts.astype(dtype), omega_ref=omega_ref, num_steps=steps, success=ok, **sig)

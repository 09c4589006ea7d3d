"""A fused, batched explicit Runge-Kutta integrator with one adaptive step size per lane.

The sweep layer's engine. Each lane (trajectory) carries its own time, step size and
error control, exactly as if it were solved alone, so results do not depend on which
other lanes share a batch, on the chunk size or on the number of devices. The state is
a tuple of `(N,)` arrays (one per state component, "struct of arrays"), the stages are
unrolled, and everything in a step is elementwise over lanes, so XLA fuses a whole step
into a few vectorised loops instead of the per-stage loop of a generic solver.

A stacked `(n, N)` state was tried and is slower: XLA then splits each stage into
as many kernels and adds the concatenations. Integrals that start during a solve (the
sweep's steady-state window) are extra states of the same loop (`Quadratures`), so one
compiled step serves the whole solve.

The vector field is applied to the lane tuple directly: jaxfish's model code is
elementwise, so the same function that describes one system runs the whole batch
without `vmap` and its reshapes. `diffrax.diffeqsolve` under `jax.vmap` runs the same
per-lane algorithm; this module exists because it is several times faster for the
large sweeps jaxfish is used for (see `benchmarks/sweep_throughput.py`).
"""

from __future__ import annotations

import enum
import functools
from collections.abc import Callable
from typing import Any, NamedTuple

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from .._config import multi_output_fusion

Lanes = tuple[Array, ...]  # one (N,) array per state component


# Step counters are int32 lanes: a larger budget would wrap.
MAX_STEPS_LIMIT = 2**31 - 1


class SweepStatus(enum.IntEnum):
    """Outcome of one trajectory: the same codes in the integrator's lanes, in
    `SweepResult.status` and in the `status` column of a sweep's Parquet files.

    - `OK` (0): solved to `t1`; the metrics are results.
    - `NONFINITE` (1): the state or the solver's error estimate became inf or NaN.
    - `MAX_STEPS` (2): `max_steps` step attempts did not reach `t1`.
    - `DIVERGED` (3): the state left the divergence bound (see `jf.sweep`'s
      `divergence_bound`); the lane was stopped there.
    - `UNSTABLE` (4): the ideal loop is not Hurwitz at the stimulus frequency (spectral
      abscissa >= 0), so the model has no steady state there, whatever the solve did.
    - `TRANSIENT` (5): solved to `t1`, but the steady-state window starts before the
      ideal loop's transient has decayed: `exp(ideal_abscissa * t_w) >
      STEADY_THRESHOLD` (`jaxfish._sweep.kernel`) at the window's start `t_w`, so its
      gain and phase would still hold the transient (lengthen `t1`).
    """

    OK = 0
    NONFINITE = 1
    MAX_STEPS = 2
    DIVERGED = 3
    UNSTABLE = 4
    TRANSIENT = 5


# A lane still integrating; never in a result (every lane ends with a `SweepStatus`).
_RUNNING = -1


class StepConstants(NamedTuple):
    """The step control's numbers, defined here once for both lane engines: `integrate`
    reads them from `STEP` when it is traced, and the native kernel's C source is
    written with them (`native.codegen.kernel_constants`, so the built kernel's hash
    covers them).

    - `safety`, `factormin`, `factormax`: the I-controller's defaults, `h_next = h
      clip(safety err^(-1/order), factormin, factormax)`; run-time values in both
      engines (`SweepSettings`, `integrate`'s `controller`), these are the defaults.
    - `error_floor`: `err` is taken as at least this in the controller (a step with no
      error grows by `factormax` at most, never by `inf`).
    - `landing_ulps`: a step ending within this many ulp of its target lands on it.
    - `hairer_*`: Hairer, Norsett & Wanner's starting step (II.4): `h0 =
      hairer_first_fraction d0 / d1` (or `hairer_small_step` when `d0` or `d1 <
      hairer_tiny_norm`), `h1 = (hairer_error_target / max(d1, d2))^(1/order)` (or
      `max(hairer_small_step, hairer_flat_shrink h0)` when `max(d1, d2) <=
      hairer_flat_norm`; the divisor at least `hairer_divisor_floor`), the step
      `min(hairer_growth h0, h1, span)`.
    """

    safety: float = 0.9
    factormin: float = 0.2
    factormax: float = 10.0
    error_floor: float = 1e-10
    landing_ulps: float = 100.0
    hairer_tiny_norm: float = 1e-5
    hairer_small_step: float = 1e-6
    hairer_first_fraction: float = 0.01
    hairer_error_target: float = 0.01
    hairer_flat_norm: float = 1e-15
    hairer_flat_shrink: float = 1e-3
    hairer_divisor_floor: float = 1e-300
    hairer_growth: float = 100.0


STEP = StepConstants()


class Controller(eqx.Module):
    """The lanes' I-controller at run time (scalars or per-lane arrays; defaults
    `STEP`'s when `integrate` is traced): the step after an attempt with error norm
    `err` is `h clip(safety max(err, error_floor)^(-1/order), factormin, factormax)`."""

    safety: Any = None
    factormin: Any = None
    factormax: Any = None

    def resolved(self) -> tuple[Any, Any, Any]:
        """`(safety, factormin, factormax)`, `STEP`'s where not given."""
        return (
            STEP.safety if self.safety is None else self.safety,
            STEP.factormin if self.factormin is None else self.factormin,
            STEP.factormax if self.factormax is None else self.factormax,
        )


class Tableau(eqx.Module):
    """Explicit Runge-Kutta coefficients (FSAL methods: the last stage is `f(y1)`)."""

    a: tuple[tuple[float, ...], ...] = eqx.field(static=True)
    b: tuple[float, ...] = eqx.field(static=True)
    b_error: tuple[float, ...] | None = eqx.field(static=True)
    error_order: int = eqx.field(static=True)
    fsal: bool = eqx.field(static=True)


# The lane engines' methods: adaptive (FSAL, embedded error estimate) and fixed-step.
METHODS = ("tsit5", "dopri5", "dopri8", "rk4")
METHODS_MESSAGE = "method must be 'tsit5', 'dopri5', 'dopri8' or 'rk4'"


def tableau_of(method: str) -> Tableau:
    """`"tsit5"`, `"dopri5"`, `"dopri8"` (adaptive, diffrax's tableaus) or `"rk4"` (fixed step)."""
    solvers = {"tsit5": diffrax.Tsit5, "dopri5": diffrax.Dopri5, "dopri8": diffrax.Dopri8}
    if method in solvers:
        solver = solvers[method]()
        t = solver.tableau
        a = tuple(tuple(float(v) for v in row) for row in t.a_lower)
        b = tuple(float(v) for v in t.b_sol)
        if not (t.fsal and b[-1] == 0.0 and a[-1] == b[:-1]):  # pragma: no cover
            raise AssertionError(f"{method}: the lanes need an FSAL tableau ending in b_sol")
        return Tableau(
            a,
            b,
            tuple(float(v) for v in t.b_error),
            # diffrax's controller exponent is 1 / error_order (the method's order).
            error_order=int(solver.error_order(None)),
            fsal=True,
        )
    if method == "rk4":
        a = ((0.5,), (0.0, 0.5), (0.0, 0.0, 1.0))
        return Tableau(a, (1 / 6, 1 / 3, 1 / 3, 1 / 6), None, error_order=4, fsal=False)
    raise ValueError(f"{METHODS_MESSAGE}, got {method!r}")


def _axpy(y: Lanes, h: Array, ks: list[Lanes], coeffs) -> Lanes:
    """`y + h * sum_j c_j k_j` componentwise, over the nonzero `c_j`."""
    terms = [(c, k) for c, k in zip(coeffs, ks) if c != 0.0]
    if not terms:
        return y
    return tuple(yi + h * sum(c * k[i] for c, k in terms) for i, yi in enumerate(y))


def _as_field(f, args, n_extra: int = 0, extra=None):
    """`f` with `n_extra` trailing states whose rates `extra(y, args)` are taken where
    `on` and 0 elsewhere."""

    def field(y: Lanes, on=None) -> Lanes:
        if extra is None or on is None:
            return tuple(f(y, args))
        lanes = y[: len(y) - n_extra]
        rates = tuple(jnp.where(on, v, 0.0) for v in extra(lanes, args))
        return tuple(f(lanes, args)) + rates

    return field


def _stage(live: Array, k: Lanes) -> Lanes:
    """`k`, computed once and stored: a conditional on `live` (true in every step that
    runs) that XLA cannot fuse through.

    Without multi-output fusion (XLA's CPU default) XLA fuses each stage's cheap
    elementwise arithmetic into every later stage that reads it, recursively: a Dopri8
    step becomes about 3x the arithmetic, in fusions of thousands of operations, and ran
    about 70x slower (the Monte Carlo, measured). The false branch is never taken: a
    step in which no lane is running keeps no result."""
    return jax.lax.cond(live, lambda v: v, lambda v: tuple(jnp.zeros_like(a) for a in v), k)


def _rk_step(field, tab: Tableau, y: Lanes, k1: Lanes, h: Array, on=None, on_last=None, live=None):
    """One step: `(y1, k_last or None, error or None)`. The stages see `on`; the FSAL
    stage at `y1`, which is the next step's first, sees `on_last`. With `live` (a scalar
    bool, true where the step's result is used), each stage is stored before the later
    stages read it (`_stage`)."""
    ks = [k1]
    for s, row in enumerate(tab.a):
        fsal_stage = tab.fsal and s == len(tab.a) - 1
        k = field(_axpy(y, h, ks, row), on_last if fsal_stage else on)
        ks.append(k if live is None else _stage(live, k))
    if tab.fsal:
        # The last stage of an FSAL tableau is evaluated at y1 itself.
        y1 = _axpy(y, h, ks, tab.a[-1])
        k_last = ks[-1]
    else:
        y1 = _axpy(y, h, ks, tab.b)
        k_last = None
    if tab.b_error is None:
        return y1, k_last, None
    err = _axpy(tuple(jnp.zeros_like(v) for v in y), h, ks, tab.b_error)
    return y1, k_last, err


def rk_step(f, tab: Tableau, y: Lanes, k1: Lanes, h: Array, args):
    """One step from `y` with `k1 = f(y)`: returns `(y1, k_last, error or None)`."""
    return _rk_step(_as_field(f, args), tab, y, k1, h)


def per_state(atol, size: int) -> tuple:
    """`atol` as one entry per state: a tuple (or list) of `size` per-state tolerances
    as it is, anything else (a scalar or per-lane array) repeated for every state."""
    if isinstance(atol, (tuple, list)):
        if len(atol) != size:
            raise ValueError(f"atol holds {len(atol)} per-state tolerances for {size} states")
        return tuple(atol)
    return (atol,) * size


def _sum_squares(err: Lanes, y0: Lanes, y1: Lanes, rtol, atol) -> Array:
    """Per-lane sum over states of `(err / (atol + rtol max(|y0|, |y1|)))^2` (`atol` one
    per state, `per_state`)."""
    atol = per_state(atol, len(err))
    terms = [
        jnp.square(e / (tol + rtol * jnp.maximum(jnp.abs(a), jnp.abs(b))))
        for e, a, b, tol in zip(err, y0, y1, atol)
    ]
    return functools.reduce(jnp.add, terms)


def initial_step(f, y0: Lanes, k0: Lanes, args, order: int, rtol, atol, span: Array) -> Array:
    """Hairer, Norsett & Wanner's starting step (II.4), per lane, capped at the span."""
    return _hairer(_as_field(f, args), y0, k0, None, order, rtol, atol, span, len(y0))


def _hairer(field, y0: Lanes, k0: Lanes, on, order: int, rtol, atol, span, n: int) -> Array:
    """`initial_step` measured on the first `n` states (those in the error norm at the
    start); `field` sees `on`."""
    scale = tuple(tol + rtol * jnp.abs(v) for v, tol in zip(y0[:n], per_state(atol, len(y0))))

    def rms(v):
        return jnp.sqrt(sum(jnp.square(a / s) for a, s in zip(v, scale)) / n)

    c = STEP
    d0, d1 = rms(y0), rms(k0)
    tiny = (d0 < c.hairer_tiny_norm) | (d1 < c.hairer_tiny_norm)
    h0 = jnp.where(tiny, c.hairer_small_step, c.hairer_first_fraction * d0 / d1)
    k1 = field(tuple(v + h0 * k for v, k in zip(y0, k0)), on)
    d2 = rms(tuple(a - b for a, b in zip(k1, k0))) / h0
    dmax = jnp.maximum(d1, d2)
    h1 = jnp.where(
        dmax <= c.hairer_flat_norm,
        jnp.maximum(c.hairer_small_step, h0 * c.hairer_flat_shrink),
        (c.hairer_error_target / jnp.maximum(dmax, c.hairer_divisor_floor)) ** (1.0 / order),
    )
    return jnp.minimum(jnp.minimum(c.hairer_growth * h0, h1), span)


class LaneResult(eqx.Module):
    """What `integrate` returns: final state, observer state and per-lane statistics;
    `h`, `k` (the step to continue with and the FSAL stage at `y`) for continuing the
    solve (`integrate(..., h0=h, k0=k)`; `None` from an engine that does not keep them)."""

    y: Lanes
    observed: Any
    t: Float[Array, " N"]
    status: Int[Array, " N"]
    num_steps: Int[Array, " N"]
    num_rejected: Int[Array, " N"]
    h: Float[Array, " N"] | None = None
    k: Lanes | None = None

    @property
    def success(self) -> Bool[Array, " N"]:
        return self.status == SweepStatus.OK


class Quadratures(eqx.Module):
    """Integrals that start during a solve: `integrate` appends `len(rates(y, args))`
    states, 0 until each lane's time `start` and `d/dt = rates(y, args)` from there on
    (in the error norm from there on too). Each lane lands a step exactly on its
    `start`, so every step lies wholly before or after it."""

    start: Float[Array, " N"]
    rates: Callable[[Lanes, Any], Lanes] = eqx.field(static=True)
    size: int = eqx.field(static=True)


def _select(mask, new, old):
    return jax.tree_util.tree_map(lambda a, b: jnp.where(mask, a, b), new, old)


def integrate(
    f: Callable[[Lanes, Any], Lanes],
    y0: Lanes,
    args: Any,
    t0: Float[Array, " N"],
    t1: Float[Array, " N"],
    *,
    method: str = "tsit5",
    rtol: float | Array = 1e-8,
    atol: float | Array | Lanes = 1e-10,
    dt: float | Array | None = None,
    max_steps: int | Int[Array, " N"] = 100_000,
    observe: Callable[[Array, Lanes, Any], Any] | None = None,
    observed0: Any = None,
    bound: Float[Array, " N"] | None = None,
    bound_states: int | None = None,
    quadratures: Quadratures | None = None,
    h0: Float[Array, " N"] | None = None,
    k0: Lanes | None = None,
    controller: Controller | None = None,
) -> LaneResult:
    """Integrate the autonomous lane-wise ODE `dy/dt = f(y, args)` from `t0` to `t1`.

    **Arguments:**

    - `f`: elementwise-over-lanes vector field on a tuple of `(N,)` arrays.
    - `y0`, `args`: initial state and (lane-batched) constants.
    - `t0`, `t1`: per-lane start and end times; each lane lands exactly on its `t1`.
    - `rtol`, `atol`: the error norm's tolerances; `atol` a scalar, a per-lane array, or
      a tuple of one of those per state (the states of `y0`, then the quadratures'), so
      that each state's absolute tolerance can follow its own scale.
    - `method`: `"tsit5"`, `"dopri5"` or `"dopri8"` (adaptive, per-lane I-controller,
      `controller`) or `"rk4"` (fixed step `dt`, shortened to land on `t1`).
    - `observe`: optional `observe(t, y, observed) -> observed`, called for every lane
      after each accepted step with the states of `y0` (its result is kept only for
      lanes that stepped).
    - `bound`, `bound_states`: a lane whose first `bound_states` components (default
      all of `y0`) reach `max_i |y_i| > bound` after an accepted step stops there with
      status `DIVERGED` (one max over the state per step: cheap next to the stages).
    - `quadratures`: optional `Quadratures`, integrals appended to the state from a
      per-lane start time on (in the same loop, so one compiled step serves both).
    - `h0`, `k0`: the first step and `f(y0)` of a solve continued from an earlier
      `LaneResult` (its `h`, `k`); default: Hairer's starting step and `f(y0)`.
      `max_steps` may then be per lane (the budget left).
    - `controller`: the adaptive methods' safety factor and step-factor bounds
      (`Controller`; default `STEP`'s, safety 0.9, factors in [0.2, 10]).

    **Returns:**

    A `LaneResult` whose `y` holds the states of `y0` followed by the quadratures, and
    whose `status` is a `SweepStatus` per lane: `OK` on reaching `t1`, `NONFINITE` when
    the state or error estimate becomes non-finite, `DIVERGED` (see `bound`),
    `MAX_STEPS` when `max_steps` attempts did not reach `t1`; `num_steps <= max_steps`
    always.
    """
    tab = tableau_of(method)
    adaptive = tab.b_error is not None
    constants = STEP
    safety, factormin, factormax = (controller or Controller()).resolved()
    if dt is None:
        if not adaptive:
            raise ValueError("dt is required for the fixed-step method 'rk4'")
        dt = 0.0
    n = len(y0)
    span = t1 - t0
    y = tuple(jnp.broadcast_to(v, span.shape) for v in y0)
    if quadratures is None:
        field = _as_field(f, args)
        t_switch = None
        on0 = None
    else:
        field = _as_field(f, args, quadratures.size, quadratures.rates)
        y = y + tuple(jnp.zeros_like(span) for _ in range(quadratures.size))
        # A start outside [t0, t1] is clipped: the integrals then cover the whole span
        # or nothing.
        t_switch = jnp.clip(quadratures.start, t0, t1)
        on0 = t0 >= t_switch
    k0 = field(y, on0) if k0 is None else k0
    n_all = len(y)
    atol = per_state(atol, n_all)
    if h0 is None:
        h0 = (
            _hairer(field, y, k0, on0, tab.error_order, rtol, atol, span, n)
            if adaptive
            else jnp.full_like(span, dt)
        )
    # Under differentiation the steps are held fixed (the step control sees the primal
    # only, as CVODES' errconS = False): the tangents are the same Runge-Kutta method
    # applied to the variational equations on the primal's steps. Landing times keep
    # their tangents (a moving `t_switch` moves the steps after it).
    h0 = jax.lax.stop_gradient(h0)
    zero = jnp.zeros(span.shape, jnp.int32)
    start = jnp.where(span > 0, _RUNNING, int(SweepStatus.OK)).astype(jnp.int32)
    # No attempt left (a continued solve's budget, `integrate_sampled`): out of steps
    # before the first, which would otherwise be taken, and if it landed, counted OK.
    start = jnp.where((start == _RUNNING) & (max_steps <= 0), int(SweepStatus.MAX_STEPS), start)
    n_bound = n if bound_states is None else bound_states
    # Where XLA would fuse the stages into each other, they are stored instead (`_stage`);
    # with multi-output fusion (`jf.configure()`) XLA's own fusion is faster, and the
    # program is as it always was.
    store_stages = not multi_output_fusion()

    def cond(c):
        return jnp.any(c[4] == _RUNNING)

    def body(c):
        t, h, y, k, status, nsteps, nrej, obs = c
        active = status == _RUNNING
        if t_switch is None:
            on, target = None, t1
        else:
            on = t >= t_switch
            target = jnp.where(on, t1, t_switch)
        # A step ending within `landing_ulps` of its target lands on it (as diffrax clips):
        # accumulated rounding must not leave a last step of 1e-16 s (e.g. rk4 with
        # dt = 0.1 on [0, 1]).
        ulps = constants.landing_ulps * jnp.finfo(t.dtype).eps
        last = t + h >= target - ulps * jnp.abs(target)
        h_use = jnp.where(last, target - t, h)
        # The FSAL stage at y1 is the next step's first: it sees the quadratures when
        # this step ends on their start.
        on_last = None if on is None else on | last
        live = jnp.any(active) if store_stages else None
        y1, k_last, err = _rk_step(field, tab, y, k, h_use, on, on_last, live)
        if err is not None:  # adaptive: the tableau has an embedded error estimate
            total = _sum_squares(err[:n], y[:n], y1[:n], rtol, atol[:n])
            if on is None:
                en = jnp.sqrt(total / n)
            else:
                q = _sum_squares(err[n:], y[n:], y1[n:], rtol, atol[n:])
                en = jnp.sqrt(jnp.where(on, (total + q) / n_all, total / n))
            accept = en <= 1.0
            grow = jnp.maximum(en, constants.error_floor) ** (-1.0 / tab.error_order)
            fac = jnp.clip(safety * grow, factormin, factormax)
            h_next = h_use * fac
            finite = jnp.isfinite(en)
        else:
            accept = jnp.ones_like(active)
            h_next = h
            finite = functools.reduce(jnp.logical_and, [jnp.isfinite(v) for v in y1])
        step = active & accept & finite
        t_new = jnp.where(last, target, t + h_use)
        if k_last is None:
            k_last = field(y1, on_last)
        y = _select(step, y1, y)
        k = _select(step, k_last, k)
        if observe is not None:
            # The observer records step-end times: with the steps fixed, no tangent.
            t_seen = jax.lax.stop_gradient(t_new)
            obs = _select(step, observe(t_seen, y[:n], obs), obs)
        t = jnp.where(step, t_new, t)
        nsteps = nsteps + active.astype(jnp.int32)
        status = jnp.where(active & ~finite, int(SweepStatus.NONFINITE), status)
        status = jnp.where(step & last & (target >= t1), int(SweepStatus.OK), status)
        if bound is not None:
            size = functools.reduce(jnp.maximum, [jnp.abs(v) for v in y[:n_bound]])
            status = jnp.where(step & (size > bound), int(SweepStatus.DIVERGED), status)
        status = jnp.where(
            (status == _RUNNING) & (nsteps >= max_steps), int(SweepStatus.MAX_STEPS), status
        )
        if adaptive and on is not None:
            # A step shortened to land on the quadratures' start says little about the
            # step size after it: continue from the larger of its proposal and the step
            # the controller had chosen before shortening it.
            landed = step & last & ~on
            h_next = jnp.where(landed, jnp.maximum(h_next, h), h_next)
        if adaptive:
            # Likewise at `t1`, for a solve continued from there (`h0=`); the step after
            # a lane's end is used for nothing else.
            h_next = jnp.where(step & last & (target >= t1), jnp.maximum(h_next, h), h_next)
        h = jnp.where(active, jax.lax.stop_gradient(h_next), h)
        return t, h, y, k, status, nsteps, nrej + (active & ~accept).astype(jnp.int32), obs

    init = (t0, h0, y, k0, start, zero, zero, observed0)
    t, h, y, k, status, nsteps, nrej, obs = jax.lax.while_loop(cond, body, init)
    return LaneResult(y, obs, t, status, nsteps, nrej, h, k)


def start_lanes(
    f: Callable[[Lanes, Any], Lanes],
    y0: Lanes,
    args: Any,
    t0: Float[Array, " N"],
    span: Float[Array, " N"],
    *,
    method: str,
    rtol: float | Array,
    atol: float | Array | Lanes,
) -> LaneResult:
    """The state of a solve about to start at `t0` (no step taken): `f(y0)` and Hairer's
    starting step (capped at `span`), for `integrate_sampled`."""
    y0 = tuple(jnp.broadcast_to(v, t0.shape) for v in y0)
    k0 = tuple(f(y0, args))
    h0 = initial_step(f, y0, k0, args, tableau_of(method).error_order, rtol, atol, span)
    zero = jnp.zeros(t0.shape, jnp.int32)
    return LaneResult(y0, None, t0, zero + int(SweepStatus.OK), zero, zero, h0, k0)


def integrate_sampled(
    f: Callable[[Lanes, Any], Lanes],
    start: LaneResult,
    args: Any,
    ts: Float[Array, " K"],
    *,
    method: str,
    rtol: float | Array,
    atol: float | Array | Lanes,
    max_steps: int | Array,
) -> tuple[Lanes, LaneResult]:
    """Continue the solve `start` (from `start_lanes` or an earlier call) through the
    times `ts` (shared by the lanes, after `start.t`), every lane landing a step on every
    `ts[k]`, so the states there are the solution's own, not interpolated.

    One `integrate` per interval, each continued from the last (step size, FSAL stage,
    the step budget `max_steps` less the steps taken), so the step control is that of a
    single solve whose steps are shortened to land on the samples. A lane that fails
    (`NONFINITE`, `MAX_STEPS`) stops there: its later samples repeat its last state and
    its status says why. An interval of length 0 (e.g. `ts` padded by repeating its
    last time) takes no step.

    **Returns:**

    `(samples, end)`: the state at every `ts[k]`, one `(K, N)` array per component, and
    the solve's state at `ts[-1]` (`num_steps`, `num_rejected` counted from the start).
    """

    def segment(c: LaneResult, t_next):
        failed = c.status != int(SweepStatus.OK)
        # A failed lane is given an empty interval: it stays where it stopped.
        res = integrate(
            f,
            c.y,
            args,
            c.t,
            jnp.where(failed, c.t, t_next),
            method=method,
            rtol=rtol,
            atol=atol,
            max_steps=max_steps - c.num_steps,
            h0=c.h,
            k0=c.k,
        )
        # A lane given an empty interval keeps its step size (`integrate` leaves it).
        end = LaneResult(
            res.y,
            None,
            res.t,
            jnp.where(failed, c.status, res.status),
            c.num_steps + res.num_steps,
            c.num_rejected + res.num_rejected,
            res.h,
            res.k,
        )
        return end, res.y

    end, samples = jax.lax.scan(segment, start, ts)
    return samples, end


def as_lanes(y: Float[Array, "N n"]) -> Lanes:
    return tuple(y[:, i] for i in range(y.shape[1]))

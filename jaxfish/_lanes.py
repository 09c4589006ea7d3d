"""A fused, batched explicit Runge-Kutta integrator with one adaptive step size per lane.

The sweep layer's engine. Each lane (trajectory) carries its own time, step size and
error control, exactly as if it were solved alone, so results do not depend on which
other lanes share a batch, on the chunk size or on the number of devices. The state is
a tuple of `(N,)` arrays (one per state component, "struct of arrays"), the stages are
unrolled, and everything in a step is elementwise over lanes, so XLA fuses a whole step
into a few vectorised loops instead of the per-stage loop of a generic solver.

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
from typing import Any

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

Lanes = tuple[Array, ...]  # one (N,) array per state component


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
    """

    OK = 0
    NONFINITE = 1
    MAX_STEPS = 2
    DIVERGED = 3
    UNSTABLE = 4


# A lane still integrating; never in a result (every lane ends with a `SweepStatus`).
_RUNNING = -1


class Tableau(eqx.Module):
    """Explicit Runge-Kutta coefficients (FSAL methods: the last stage is `f(y1)`)."""

    a: tuple[tuple[float, ...], ...] = eqx.field(static=True)
    b: tuple[float, ...] = eqx.field(static=True)
    b_error: tuple[float, ...] | None = eqx.field(static=True)
    error_order: int = eqx.field(static=True)
    fsal: bool = eqx.field(static=True)


def tableau_of(method: str) -> Tableau:
    """`"tsit5"`, `"dopri5"` (adaptive, from diffrax's tableaus) or `"rk4"` (fixed step)."""
    if method in ("tsit5", "dopri5"):
        t = (diffrax.Tsit5 if method == "tsit5" else diffrax.Dopri5).tableau
        a = tuple(tuple(float(v) for v in row) for row in t.a_lower)
        return Tableau(
            a,
            tuple(float(v) for v in t.b_sol),
            tuple(float(v) for v in t.b_error),
            error_order=5,
            fsal=True,
        )
    if method == "rk4":
        a = ((0.5,), (0.0, 0.5), (0.0, 0.0, 1.0))
        return Tableau(a, (1 / 6, 1 / 3, 1 / 3, 1 / 6), None, error_order=4, fsal=False)
    raise ValueError(f"method must be 'tsit5', 'dopri5' or 'rk4', got {method!r}")


def _axpy(y: Lanes, h: Array, terms) -> Lanes:
    """`y + h * sum_j c_j k_j` componentwise; `terms` is `[(c_j, k_j), ...]`."""
    terms = [(c, k) for c, k in terms if c != 0.0]
    return tuple(yi + h * sum(c * k[i] for c, k in terms) for i, yi in enumerate(y))


def rk_step(f, tab: Tableau, y: Lanes, k1: Lanes, h: Array, args):
    """One step from `y` with `k1 = f(y)`: returns `(y1, k_last, error or None)`."""
    ks = [k1]
    for row in tab.a:
        ks.append(f(_axpy(y, h, list(zip(row, ks))), args))
    if tab.fsal:
        # The last stage of an FSAL tableau is evaluated at y1 itself.
        y1 = _axpy(y, h, list(zip(tab.a[-1], ks)))
        k_last = ks[-1]
    else:
        y1 = _axpy(y, h, list(zip(tab.b, ks)))
        k_last = None
    err = (
        None
        if tab.b_error is None
        else _axpy(tuple(jnp.zeros_like(v) for v in y), h, list(zip(tab.b_error, ks)))
    )
    return y1, k_last, err


def error_norm(err: Lanes, y0: Lanes, y1: Lanes, rtol, atol) -> Array:
    """Per-lane RMS of `err / (atol + rtol max(|y0|, |y1|))` (diffrax's default norm)."""
    total = sum(
        jnp.square(e / (atol + rtol * jnp.maximum(jnp.abs(a), jnp.abs(b))))
        for e, a, b in zip(err, y0, y1)
    )
    return jnp.sqrt(total / len(err))


def initial_step(f, y0: Lanes, k0: Lanes, args, order: int, rtol, atol, span: Array) -> Array:
    """Hairer, Norsett & Wanner's starting step (II.4), per lane, capped at the span."""
    scale = tuple(atol + rtol * jnp.abs(v) for v in y0)
    n = len(y0)
    d0 = jnp.sqrt(sum(jnp.square(v / s) for v, s in zip(y0, scale)) / n)
    d1 = jnp.sqrt(sum(jnp.square(v / s) for v, s in zip(k0, scale)) / n)
    h0 = jnp.where((d0 < 1e-5) | (d1 < 1e-5), 1e-6, 0.01 * d0 / d1)
    y1 = tuple(v + h0 * k for v, k in zip(y0, k0))
    k1 = f(y1, args)
    d2 = jnp.sqrt(sum(jnp.square((a - b) / s) for a, b, s in zip(k1, k0, scale)) / n) / h0
    dmax = jnp.maximum(d1, d2)
    h1 = jnp.where(
        dmax <= 1e-15,
        jnp.maximum(1e-6, h0 * 1e-3),
        (0.01 / jnp.maximum(dmax, 1e-300)) ** (1.0 / order),
    )
    return jnp.minimum(jnp.minimum(100 * h0, h1), span)


class LaneResult(eqx.Module):
    """What `integrate` returns: final state, observer state and per-lane statistics."""

    y: Lanes
    observed: Any
    t: Float[Array, " N"]
    status: Int[Array, " N"]
    num_steps: Int[Array, " N"]
    num_rejected: Int[Array, " N"]

    @property
    def success(self) -> Bool[Array, " N"]:
        return self.status == SweepStatus.OK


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
    atol: float | Array = 1e-10,
    dt: float | Array | None = None,
    max_steps: int = 100_000,
    observe: Callable[[Array, Lanes, Any], Any] | None = None,
    observed0: Any = None,
    bound: Float[Array, " N"] | None = None,
    bound_states: int | None = None,
    status0: Int[Array, " N"] | None = None,
    num_steps0: Int[Array, " N"] | None = None,
    num_rejected0: Int[Array, " N"] | None = None,
) -> LaneResult:
    """Integrate the autonomous lane-wise ODE `dy/dt = f(y, args)` from `t0` to `t1`.

    **Arguments:**

    - `f`: elementwise-over-lanes vector field on a tuple of `(N,)` arrays.
    - `y0`, `args`: initial state and (lane-batched) constants.
    - `t0`, `t1`: per-lane start and end times; each lane lands exactly on its `t1`.
    - `method`: `"tsit5"` or `"dopri5"` (adaptive, per-lane I-controller, safety 0.9,
      factors in [0.2, 10]) or `"rk4"` (fixed step `dt`, shortened to land on `t1`).
    - `observe`: optional `observe(t, y, observed) -> observed`, called for every lane
      after each accepted step (its result is kept only for lanes that stepped).
    - `bound`, `bound_states`: a lane whose first `bound_states` components (default
      all) reach `max_i |y_i| > bound` after an accepted step stops there with status
      `DIVERGED` (one max over the state per step: cheap next to the stages).
    - `status0`, `num_steps0`, `num_rejected0`: the outcome of an earlier phase of the
      same lanes: lanes not `OK` there keep their status and do not step; the step
      counters continue from these, and `max_steps` bounds their total.

    **Returns:**

    A `LaneResult` whose `status` is a `SweepStatus` per lane: `OK` on reaching `t1`,
    `NONFINITE` when the state or error estimate becomes non-finite, `DIVERGED` (see
    `bound`), `MAX_STEPS` when `max_steps` attempts (counted from `num_steps0`) did not
    reach `t1`; `num_steps <= max_steps` always.
    """
    tab = tableau_of(method)
    adaptive = tab.b_error is not None
    if dt is None:
        if not adaptive:
            raise ValueError("dt is required for the fixed-step method 'rk4'")
        dt = 0.0
    k0 = f(y0, args)
    span = t1 - t0
    h0 = (
        initial_step(f, y0, k0, args, tab.error_order, rtol, atol, span)
        if adaptive
        else jnp.full_like(span, dt)
    )
    zero = jnp.zeros(span.shape, jnp.int32)
    nsteps0 = zero if num_steps0 is None else num_steps0.astype(jnp.int32)
    nrej0 = zero if num_rejected0 is None else num_rejected0.astype(jnp.int32)
    start = jnp.where(span > 0, _RUNNING, int(SweepStatus.OK)).astype(jnp.int32)
    if status0 is not None:
        start = jnp.where(status0 == int(SweepStatus.OK), start, status0).astype(jnp.int32)
    start = jnp.where(
        (start == _RUNNING) & (nsteps0 >= max_steps), int(SweepStatus.MAX_STEPS), start
    ).astype(jnp.int32)
    n_bound = len(y0) if bound_states is None else bound_states

    def cond(c):
        return jnp.any(c[4] == _RUNNING)

    def body(c):
        t, h, y, k, status, nsteps, nrej, obs = c
        active = status == _RUNNING
        # A step ending within 100 ulp of t1 lands on t1 (as diffrax clips): accumulated
        # rounding must not leave a last step of 1e-16 s (e.g. rk4 with dt = 0.1 on [0, 1]).
        last = t + h >= t1 - 100 * jnp.finfo(t.dtype).eps * jnp.abs(t1)
        h_use = jnp.where(last, t1 - t, h)
        y1, k_last, err = rk_step(f, tab, y, k, h_use, args)
        if err is not None:  # adaptive: the tableau has an embedded error estimate
            en = error_norm(err, y, y1, rtol, atol)
            accept = en <= 1.0
            fac = jnp.clip(0.9 * jnp.maximum(en, 1e-10) ** (-1.0 / tab.error_order), 0.2, 10.0)
            h_next = h_use * fac
            finite = jnp.isfinite(en)
        else:
            accept = jnp.ones_like(active)
            h_next = h
            finite = jnp.all(jnp.stack([jnp.isfinite(v) for v in y1]), axis=0)
        step = active & accept & finite
        t_new = jnp.where(last, t1, t + h_use)
        if not tab.fsal:
            k_last = f(y1, args)
        y = _select(step, y1, y)
        k = _select(step, k_last, k)
        if observe is not None:
            obs = _select(step, observe(t_new, y, obs), obs)
        t = jnp.where(step, t_new, t)
        nsteps = nsteps + active.astype(jnp.int32)
        status = jnp.where(active & ~finite, int(SweepStatus.NONFINITE), status)
        status = jnp.where(step & last, int(SweepStatus.OK), status)
        if bound is not None:
            size = functools.reduce(jnp.maximum, [jnp.abs(v) for v in y[:n_bound]])
            status = jnp.where(step & (size > bound), int(SweepStatus.DIVERGED), status)
        status = jnp.where(
            (status == _RUNNING) & (nsteps >= max_steps), int(SweepStatus.MAX_STEPS), status
        )
        h = jnp.where(active, h_next, h)
        return t, h, y, k, status, nsteps, nrej + (active & ~accept).astype(jnp.int32), obs

    init = (t0, h0, y0, k0, start, nsteps0, nrej0, observed0)
    t, _, y, _, status, nsteps, nrej, obs = jax.lax.while_loop(cond, body, init)
    return LaneResult(y, obs, t, status, nsteps, nrej)


def as_lanes(y: Float[Array, "N n"]) -> Lanes:
    return tuple(y[:, i] for i in range(y.shape[1]))

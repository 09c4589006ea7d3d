"""`integrate` on the native kernel: the same lanes, results and statuses as
`runge_kutta.integrate`, computed by C generated from the model's own functions.

The lane functions (vector field, quadrature rates, observer) are traced on one lane and
written in C (`codegen`); their state-independent parts run in JAX before the kernel,
per lane (`vmap`), and reach it as residuals. The kernel (`build`) is an XLA FFI
custom call (`jax.ffi.ffi_call`), one call per device's share of the chunk.
"""

from __future__ import annotations

import contextvars
import os
import warnings
from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..._config import affinity_cores
from ..runge_kutta import Controller, LaneResult, Lanes, Quadratures, per_state, tableau_of
from . import build, codegen

# Fused multiply-adds in the generated C (faster; not bitwise XLA's rounding). The tests
# turn them off to compare lane by lane with the XLA engine.
CONTRACT = True


class Fallback(Exception):
    """The native engine cannot run this sweep (the reason is the message)."""


def _known_leaves(tree, n_lanes: int):
    """Array leaves of `tree` with their per-lane abstract values and vmap axes (a leaf
    with a leading axis of `n_lanes` is per lane, any other is shared)."""
    dynamic, static = eqx.partition(tree, eqx.is_array)
    leaves, treedef = jax.tree_util.tree_flatten(dynamic)
    axes, avals = [], []
    for leaf in leaves:
        batched = np.ndim(leaf) >= 1 and np.shape(leaf)[0] == n_lanes
        axes.append(0 if batched else None)
        shape = np.shape(leaf)[1:] if batched else np.shape(leaf)
        avals.append(jax.ShapeDtypeStruct(shape, jnp.result_type(leaf)))

    def rebuild(flat):
        return eqx.combine(jax.tree_util.tree_unflatten(treedef, list(flat)), static)

    return leaves, axes, avals, rebuild


class Program(eqx.Module):
    """What `prepare` returns: the kernel and the residuals' computation."""

    kernel: Any = eqx.field(static=True)
    generated: Any = eqx.field(static=True)
    residuals: Callable = eqx.field(static=True)
    axes: tuple = eqx.field(static=True)
    ns: int = eqx.field(static=True)
    nq: int = eqx.field(static=True)


def prepare(
    f: Callable[[Lanes, Any], Lanes],
    y0: Lanes,
    args: Any,
    n_lanes: int,
    *,
    method: str,
    observe: Callable | None = None,
    observe_args: Any = None,
    quadratures: Quadratures | None = None,
    contract: bool | None = None,
) -> Program:
    """Generate and build the kernel for these lane functions; `Fallback` with the
    reason if that is not possible (unsupported primitive, no compiler, fixed-step
    method, a dtype other than float64)."""
    tab = tableau_of(method)
    if tab.b_error is None or not tab.fsal:
        raise Fallback(f"method {method!r} (the native kernel runs the adaptive FSAL methods)")
    if any(jnp.result_type(v) != jnp.float64 for v in y0):
        raise Fallback("a state dtype other than float64")
    ns = len(y0)
    leaves, axes, avals, rebuild = _known_leaves((args, observe_args), n_lanes)
    nk = len(leaves)

    def field(*xs):
        y, known = xs[:ns], xs[ns:]
        return tuple(f(tuple(y), rebuild(known)[0]))

    functions = [codegen.LaneFunction("field", field, ns)]
    nq = 0
    if quadratures is not None:
        nq = quadratures.size
        rates_fn = quadratures.rates

        def rates(*xs):
            y, known = xs[:ns], xs[ns:]
            return tuple(rates_fn(tuple(y), rebuild(known)[0]))

        functions.append(codegen.LaneFunction("rates", rates, ns))
    if observe is not None:

        def observer(*xs):
            t, y, obs, known = xs[0], xs[1 : ns + 1], xs[ns + 1], xs[ns + 2 :]
            return (observe(t, tuple(y), obs, rebuild(known)[1]),)

        functions.append(codegen.LaneFunction("observe", observer, ns + 2))
    assert len(avals) == nk
    try:
        gen, residuals = codegen.generate(functions, avals)
    except codegen.Unsupported as err:
        raise Fallback(f"code generation: {err}") from err
    if gen.num_outputs.get("rates", 0) not in (0, nq) or gen.num_outputs["field"] != ns:
        raise Fallback("the lane functions' outputs do not match the state")
    if observe is not None and gen.num_outputs["observe"] != 1:
        raise Fallback("the observer must return one float per lane")
    source = build.c_source(gen, tab, ns, nq, observe is not None)
    try:
        kern = build.kernel(source, contract=CONTRACT if contract is None else contract)
    except build.BuildError as err:
        raise Fallback(str(err)) from err
    return Program(kern, gen, residuals, tuple(axes), ns, nq)


def cores() -> int:
    """The cores this process may run on (all the machine's where the platform does not
    say)."""
    return affinity_cores() or os.cpu_count() or 1


# Set while `unavailable` traces: a fallback is raised to it instead of warned about.
_strict: contextvars.ContextVar[bool] = contextvars.ContextVar("jaxfish_native", default=False)


def unavailable(trace: Callable[[], Any]) -> str | None:
    """Call `trace` (which traces a program that integrates on the native kernel) and
    return why the kernel cannot run it, or `None` if it can (the kernel is then built
    and cached for the program's real trace)."""
    token = _strict.set(True)
    try:
        trace()
    except Fallback as err:
        return str(err)
    finally:
        _strict.reset(token)
    return None


def integrate(
    program: Program,
    y0: Lanes,
    args: Any,
    t1,
    *,
    rtol,
    atol,
    max_steps: int,
    observe_args: Any = None,
    observed0=None,
    bound=None,
    quadratures: Quadratures | None = None,
    threads: int = 1,
    controller: Controller | None = None,
) -> LaneResult:
    """`runge_kutta.integrate` from `t0 = 0` on the kernel of `program` (see `prepare`):
    the same arguments, with the observer's arguments `observe_args` explicit, run on
    `threads` OpenMP threads (no result depends on their number). `atol` may be one per
    state (the system's, then the quadratures'), and `controller` the I-controller's
    run-time values, as there."""
    n_lanes = t1.shape[0]
    dtype = jnp.float64
    leaves, _, _, _ = _known_leaves((args, observe_args), n_lanes)
    res = jax.vmap(program.residuals, in_axes=program.axes)(*leaves)
    res = res.reshape(n_lanes, -1).astype(dtype)
    y = jnp.stack([jnp.broadcast_to(v, (n_lanes,)) for v in y0], axis=1).astype(dtype)

    def lane_vector(v, default):
        v = default if v is None else v
        return jnp.broadcast_to(jnp.asarray(v, dtype), (n_lanes,))

    start = None if quadratures is None else quadratures.start
    na = program.ns + program.nq
    # The kernel's lane row: t1, t_switch, bound, observed0, then one atol per state.
    lane = jnp.stack(
        [
            lane_vector(t1, 0.0),
            lane_vector(start, jnp.inf),
            lane_vector(bound, jnp.inf),
            lane_vector(observed0, 0.0),
            *(lane_vector(tol, 0.0) for tol in per_state(atol, na)),
        ],
        axis=1,
    )
    kern = program.kernel
    shapes = (
        jax.ShapeDtypeStruct((n_lanes, na), dtype),
        jax.ShapeDtypeStruct((n_lanes, 2), dtype),
        jax.ShapeDtypeStruct((n_lanes, 3), jnp.int32),
    )
    # A typed XLA custom call: it runs inside the compiled program on whichever device
    # owns the lanes (several at once under shard_map), with no Python in between.
    call = jax.ffi.ffi_call(kern.target, shapes, vmap_method="sequential")
    # The kernel's run-time control values, in the order of `codegen.CONTROL_OPERAND`.
    safety, factormin, factormax = (controller or Controller()).resolved()
    values = dict(rtol=rtol, safety=safety, factormin=factormin, factormax=factormax)
    ctrl = jnp.stack([jnp.asarray(values[k], dtype) for k in codegen.CONTROL_OPERAND])
    y_out, obs_t, ints = call(
        y,
        res,
        lane,
        ctrl,
        max_steps=np.int64(max_steps),
        threads=np.int64(threads),
    )
    obs, t = obs_t[:, 0], obs_t[:, 1]
    status, nsteps, nrej = ints[:, 0], ints[:, 1], ints[:, 2]
    return LaneResult(
        tuple(y_out[:, i] for i in range(na)),
        obs if observed0 is not None else None,
        t,
        status,
        nsteps,
        nrej,
    )


def integrate_or_fallback(
    f,
    y0: Lanes,
    args,
    t1,
    *,
    method: str,
    observe=None,
    observe_args=None,
    quadratures: Quadratures | None = None,
    **kwargs,
) -> LaneResult | None:
    """`integrate` on a kernel built for these functions, or `None` after a warning
    naming the reason when the native engine cannot run them (the caller then runs
    `runge_kutta.integrate`)."""
    try:
        program = prepare(
            f,
            y0,
            args,
            t1.shape[0],
            method=method,
            observe=observe,
            observe_args=observe_args,
            quadratures=quadratures,
        )
    except Fallback as err:
        if _strict.get():
            raise
        warnings.warn(
            f"jf.sweep: engine='native' is not available here, running engine='xla': {err}",
            RuntimeWarning,
            stacklevel=2,
        )
        return None
    return integrate(
        program,
        y0,
        args,
        t1,
        observe_args=observe_args,
        quadratures=quadratures,
        **kwargs,
    )

"""`integrate` on the native kernel: the same lanes, results and statuses as
`runge_kutta.integrate`, computed by C generated from the model's own functions.

The lane functions (vector field, quadrature rates, observer) are traced on one lane and
written in C (`codegen`); their state-independent parts run in JAX before the kernel,
per lane (`vmap`), and reach it as residuals. The kernel (`build`) is an XLA FFI
custom call (`jax.ffi.ffi_call`), one call per device's share of the chunk.

`integrate` is a `jax.custom_jvp`: its tangents come from a second kernel generated for
the same lane functions augmented by their forward-mode derivatives (the linearisation
of the field and of the quadrature rates, `jax.linearize`, written in C like the field),
which integrates the tangents as extra states on the primal's accepted steps, with the
error norm and the divergence bound on the primal states only (as the XLA engine under
differentiation: CVODES' `errconS = False`). Under `jax.jacfwd` (a `vmap` over tangent
directions) the directions are folded into that one kernel call (`custom_vmap`), up to
`MAX_DIRECTIONS` per call, so one primal solve carries all of them. The kernel carries
only the tangents that can be nonzero: the rule sees which inputs JAX knows to have
zero tangents (`symbolic_zeros`), and a dependency pass over the field's jaxpr
(`codegen.dependencies`) finds the states those inputs cannot reach (under a
derivative in the loop's parameters, the exosystem's and the identifier's).
"""

from __future__ import annotations

import contextvars
import functools
import os
import warnings
from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.custom_batching import custom_vmap

from ..._config import affinity_cores
from ..runge_kutta import Controller, LaneResult, Lanes, Quadratures, per_state, tableau_of
from . import build, codegen

# Fused multiply-adds in the generated C (faster; not bitwise XLA's rounding). The tests
# turn them off to compare lane by lane with the XLA engine.
CONTRACT = True
# Tangent directions per sensitivity kernel call: more are split into calls of at most
# this many (each solves the primal again), so the generated C stays of moderate size.
MAX_DIRECTIONS = 8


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
    # A sensitivity kernel's tangent directions (0: the primal kernel), which known
    # leaves carry tangents (the primal kernel: all floating ones), and the states whose
    # tangents it integrates (the others' are structurally zero, `tangent_states`).
    directions: int = eqx.field(static=True, default=0)
    floating: tuple = eqx.field(static=True, default=())
    states: tuple = eqx.field(static=True, default=())
    # `sensitivity(p)`: the sensitivity program of the same functions for p directions.
    sensitivity: Callable | None = eqx.field(static=True, default=None)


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
    directions: int = 0,
    tangent_leaves: tuple[int, ...] | None = None,
    tangent_states: tuple[int, ...] | None = None,
    moving: bool = True,
) -> Program:
    """Generate and build the kernel for these lane functions; `Fallback` with the
    reason if that is not possible (unsupported primitive, no compiler, fixed-step
    method, a dtype other than float64).

    With `directions = p > 0`, the sensitivity kernel: its known inputs are the lane
    functions' followed by `p` tangents of the known leaves `tangent_leaves` (default:
    every floating one), and it integrates `p` tangents of the states that can have
    nonzero ones and of every quadrature beside it (`gen_field_tan`: the linearisation
    of the field and of the rates, `jax.linearize`). Those states (`Program.states`)
    are `tangent_states` (those with nonzero initial tangents; default: all) closed
    under the field's structural dependencies (`_tangent_states`); `moving`: whether
    the quadratures' start has a tangent (then every state's tangent moves with the
    step that lands on it)."""
    tab = tableau_of(method)
    if tab.b_error is None or not tab.fsal:
        raise Fallback(f"method {method!r} (the native kernel runs the adaptive FSAL methods)")
    if any(jnp.result_type(v) != jnp.float64 for v in y0):
        raise Fallback("a state dtype other than float64")
    ns = len(y0)
    leaves, axes, avals, rebuild = _known_leaves((args, observe_args), n_lanes)
    nk = len(leaves)
    floating = tuple(i for i, a in enumerate(avals) if jnp.issubdtype(a.dtype, jnp.inexact))
    if tangent_leaves is not None:
        if not set(tangent_leaves) <= set(floating):
            raise ValueError(f"tangent_leaves {tangent_leaves} must be floating leaves {floating}")
        floating = tuple(sorted(tangent_leaves))
    # The sensitivity kernel's known inputs: the functions', then each direction's
    # tangents of the leaves that have them (the primal functions ignore these).
    avals = avals + [avals[i] for i in floating] * directions
    axes = axes + [axes[i] for i in floating] * directions

    def field(*xs):
        y, known = xs[:ns], xs[ns : ns + nk]
        return tuple(f(tuple(y), rebuild(known)[0]))

    functions = [codegen.LaneFunction("field", field, ns)]
    nq = 0
    rates: Callable | None = None
    if quadratures is not None:
        nq = quadratures.size
        rates_fn = quadratures.rates

        def quadrature_rates(*xs):
            y, known = xs[:ns], xs[ns : ns + nk]
            return tuple(rates_fn(tuple(y), rebuild(known)[0]))

        rates = quadrature_rates
        functions.append(codegen.LaneFunction("rates", rates, ns))
    if observe is not None:

        def observer(*xs):
            t, y, obs, known = xs[0], xs[1 : ns + 1], xs[ns + 1], xs[ns + 2 : ns + 2 + nk]
            return (observe(t, tuple(y), obs, rebuild(known)[1]),)

        functions.append(codegen.LaneFunction("observe", observer, ns + 2))
    states: tuple[int, ...] = ()
    if directions:
        start = tuple(range(ns)) if tangent_states is None or moving else tangent_states
        states = _tangent_states(field, ns, avals[:nk], floating, start)
        n_in = ns + len(states) * directions

        # The functions whose tangents the kernel integrates, the field's (of the
        # carried states) and the quadrature rates' (the observer's value has none), as
        # one: what their linearisations share (the loop's output's tangent, ...) is
        # then computed once.
        def lanes(*xs):
            return (*field(*xs), *(() if rates is None else rates(*xs)))

        outputs = (*states, *range(ns, ns + nq))
        tangent = _tangents(
            lanes, ns=ns, nk=nk, floating=floating, states=states, directions=directions,
            outputs=outputs,
        )  # fmt: skip
        # The tangents are read where the kernel keeps them (`din`: direction g's slot j
        # at g NT + j, NT = ND + NQ) and written where it keeps the stages' (`out`, the
        # same layout): no copies in and out per stage.
        nt = len(states) + nq
        names = tuple(f"in[{i}]" for i in range(ns)) + tuple(
            f"din[{g * nt + j}]" for g in range(directions) for j in range(len(states))
        )
        functions.append(
            codegen.LaneFunction("field_tan", tangent, n_in, names, "const vd *restrict din, ")
        )
    assert len(avals) == nk + len(floating) * directions
    try:
        gen, residuals = codegen.generate(functions, avals)
    except codegen.Unsupported as err:
        raise Fallback(f"code generation: {err}") from err
    if gen.num_outputs.get("rates", 0) not in (0, nq) or gen.num_outputs["field"] != ns:
        raise Fallback("the lane functions' outputs do not match the state")
    if observe is not None and gen.num_outputs["observe"] != 1:
        raise Fallback("the observer must return one float per lane")
    if directions and gen.num_outputs["field_tan"] != (len(states) + nq) * directions:
        raise Fallback("the lane functions' tangents do not match the state")
    source = build.c_source(
        gen, tab, ns, nq, observe is not None, directions, states=states, moving=moving
    )
    if directions and _strict.get():
        # A probe (`unavailable`) only traces. Its sensitivity kernel (tangents in every
        # floating leaf) is not one the sweep then runs, so compiling it would cost a
        # compiler run for nothing: its code generation is the test. (The primal kernel
        # is built, so that a failing compiler is found before the sweep chooses.)
        kern: Any = _UNBUILT
    else:
        try:
            kern = build.kernel(source, contract=CONTRACT if contract is None else contract)
        except build.BuildError as err:
            raise Fallback(str(err)) from err
    sensitivity = None
    if not directions:
        sensitivity = functools.partial(
            prepare, f, y0, args, n_lanes, method=method, observe=observe,
            observe_args=observe_args, quadratures=quadratures, contract=contract,
        )  # fmt: skip
    return Program(
        kern, gen, residuals, tuple(axes), ns, nq, directions, floating, states, sensitivity
    )


def _tangent_states(
    field: Callable, ns: int, known_avals: list, leaves: tuple, start: tuple
) -> tuple[int, ...]:
    """The states whose tangents can be nonzero: those of `start` (nonzero initial
    tangents), closed under "the field's component i depends (structurally, through its
    jaxpr's equations) on such a state or on a known leaf of `leaves` (with tangents)".
    The others' tangents stay exactly zero (their rates' tangents are), so the kernel
    need not integrate them: for tangents in the loop's parameters only, the exosystem's
    and the identifier's states (which see the refuge, not the loop)."""
    scalar = jax.ShapeDtypeStruct((), jnp.float64)
    closed = jax.make_jaxpr(field)(*([scalar] * ns), *known_avals)
    deps = codegen.dependencies(closed)
    if len(deps) != ns:  # not one scalar per state: no pruning
        return tuple(range(ns))
    sources = {ns + i for i in leaves}
    live = set(start)
    while True:
        more = {i for i in range(ns) if deps[i] & (sources | live)} - live
        if not more:
            return tuple(sorted(live))
        live |= more


def _tangents(
    fn: Callable,
    *,
    ns: int,
    nk: int,
    floating: tuple,
    states: tuple,
    directions: int,
    outputs: tuple | None = None,
) -> Callable:
    """The lane function `fn(*y, *known, ...)` -> its tangents in `directions`
    directions: `(*y, *dy_1, ..., *dy_p, *known, *dknown_1, ..., *dknown_p)` -> the
    tangents of its outputs `outputs` (default: all), direction after direction, where
    `dy_j` are the tangents of the states `states` (the others' are zero) and `dknown_j`
    those of the known leaves `floating` (the others' are zero). One `jax.linearize`:
    the primal values the tangents need are computed once, the linear map applied per
    direction; only the nonzero tangents enter it, so the terms of the zero ones are
    not written at all."""
    nf, nd = len(floating), len(states)

    def tangents(*xs):
        y, dys = xs[:ns], xs[ns : ns + nd * directions]
        rest = xs[ns + nd * directions :]
        known, dknowns = list(rest[:nk]), rest[nk:]

        def of(yd, kf):
            full_y = list(y)
            for j, i in enumerate(states):
                full_y[i] = yd[j]
            full = list(known)
            for j, i in enumerate(floating):
                full[i] = kf[j]
            out = tuple(fn(*full_y, *full))
            return out if outputs is None else tuple(out[i] for i in outputs)

        primal = (tuple(y[i] for i in states), tuple(known[i] for i in floating))
        _, lin = jax.linearize(of, *primal)
        out = []
        for g in range(directions):
            dy = tuple(dys[g * nd : (g + 1) * nd])
            out += list(lin(dy, tuple(dknowns[g * nf : (g + 1) * nf])))
        return tuple(out)

    return tangents


def cores() -> int:
    """The cores this process may run on (all the machine's where the platform does not
    say)."""
    return affinity_cores() or os.cpu_count() or 1


# Set while `unavailable` traces: a fallback is raised to it instead of warned about.
_strict: contextvars.ContextVar[bool] = contextvars.ContextVar("jaxfish_native", default=False)


class _Unbuilt:
    """A probe's sensitivity kernel: traced, never compiled, lowered or run."""

    target = "jf_unbuilt_probe"


_UNBUILT = _Unbuilt()


def unavailable(trace: Callable[[], Any]) -> str | None:
    """Call `trace` (which traces, under `jax.eval_shape`, a program that integrates on
    the native kernel) and return why the kernel cannot run it, or `None` if it can (the
    primal kernel is then built and cached for the program's real trace; a sensitivity
    kernel is only generated, the real trace builds the ones it runs)."""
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
    run-time values, as there.

    Differentiable (`jax.jvp`, `jax.jacfwd`, `jax.linearize`) in `y0`, `args` and the
    quadratures' start, as `runge_kutta.integrate`: the steps are the primal's (the
    tangents of `rtol`, `atol`, `bound`, `observed0` and the controller change nothing;
    the observed value has a zero tangent, as a step-end time)."""
    n_lanes = t1.shape[0]
    dtype = jnp.float64
    leaves, _, _, _ = _known_leaves((args, observe_args), n_lanes)
    # One operand per state (stacked inside the differentiable call): so its rule sees
    # which states' initial tangents are (symbolically) zero.
    ys = tuple(jnp.broadcast_to(v, (n_lanes,)).astype(dtype) for v in y0)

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
    # The kernel's run-time control values, in the order of `codegen.CONTROL_OPERAND`.
    safety, factormin, factormax = (controller or Controller()).resolved()
    values = dict(rtol=rtol, safety=safety, factormin=factormin, factormax=factormax)
    ctrl = jnp.stack([jnp.asarray(values[k], dtype) for k in codegen.CONTROL_OPERAND])
    run = _differentiable(program, int(max_steps), int(threads))
    y_out, obs_t, ints = run(ys, list(leaves), lane, ctrl)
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


# The kernel's lane row's column of the quadratures' start (kernel.c.in, L_TSWITCH).
_L_TSWITCH = 1


def _call(program: Program, y, known, lane, ctrl, max_steps: int, threads: int, tangents=()):
    """The kernel of `program` on the lanes: `(y, obs_t, ints)`, and with `tangents =
    (dy0 (n, p, NS), dknown (the tangents of the leaves `program.floating`, each (p,
    ...)), dtsw (n, p))` for a sensitivity program also `dy (n, p, NA)` (exact zeros for
    the states outside `program.states`, whose tangents the kernel does not carry)."""
    n_lanes, dtype = y.shape[0], y.dtype
    ns, na = program.ns, program.ns + program.nq
    inputs = list(known)
    if program.directions:
        _, dknown, _ = tangents
        for g in range(program.directions):
            inputs += [d[g] for d in dknown]
    res = jax.vmap(program.residuals, in_axes=program.axes)(*inputs)
    res = res.reshape(n_lanes, -1).astype(dtype)
    nt = len(program.states) + program.nq  # tangents per direction: states, quadratures
    carried = np.asarray(program.states, np.int64)
    shapes = [
        jax.ShapeDtypeStruct((n_lanes, na), dtype),
        jax.ShapeDtypeStruct((n_lanes, 2), dtype),
        jax.ShapeDtypeStruct((n_lanes, 3), jnp.int32),
    ]
    operands = [y, res, lane, ctrl]
    if program.directions:
        dy0, _, dtsw = tangents
        shapes.append(jax.ShapeDtypeStruct((n_lanes, program.directions, nt), dtype))
        operands += [dy0[:, :, carried].astype(dtype), dtsw.astype(dtype)]
    # A typed XLA custom call: it runs inside the compiled program on whichever device
    # owns the lanes (several at once under shard_map), with no Python in between.
    call = jax.ffi.ffi_call(program.kernel.target, tuple(shapes), vmap_method="sequential")
    out = call(*operands, max_steps=np.int64(max_steps), threads=np.int64(threads))
    if not program.directions:
        return out
    *primal, dy_c = out
    # Back to every state's slot: the carried states' tangents and the quadratures',
    # exact zeros elsewhere.
    slots = np.concatenate([carried, np.arange(ns, na)])
    if len(slots) == na and np.array_equal(slots, np.arange(na)):
        return (*primal, dy_c)
    dy = jnp.zeros((n_lanes, program.directions, na), dtype).at[:, :, slots].set(dy_c)
    return (*primal, dy)


def _is_zero(tangent) -> bool:
    """A tangent JAX knows to be zero (`custom_jvp`'s `symbolic_zeros`)."""
    return isinstance(tangent, jax.custom_derivatives.SymbolicZero)


def _differentiable(program: Program, max_steps: int, threads: int) -> Callable:
    """`_call` of the primal kernel as a `jax.custom_jvp` of `(y0 (one (n,) array per
    state), known leaves, lane row, ctrl)`: its rule runs the primal kernel (so the
    primal is the primal sweep's, bitwise, and stays known under `jax.linearize`) and
    the sensitivity kernel for the tangents. The rule sees JAX's symbolic zeros: which
    initial states, which known leaves and whether the quadratures' start carry
    tangents is static (part of the sensitivity kernel), so the kernel integrates only
    the tangents that can be nonzero."""

    @jax.custom_jvp
    def run(ys, known, lane, ctrl):
        return tuple(_call(program, jnp.stack(ys, axis=1), known, lane, ctrl, max_steps, threads))

    def run_jvp(primals, tangents) -> Any:
        ys, known, lane, ctrl = primals
        dys, dknown, dlane, _ = tangents
        out = run(ys, known, lane, ctrl)
        leaves = tuple(i for i in program.floating if not _is_zero(dknown[i]))
        states = tuple(i for i, d in enumerate(dys) if not _is_zero(d))
        moving = not _is_zero(dlane)
        zero = jnp.zeros_like(out[1])
        ints = np.zeros(out[2].shape, jax.dtypes.float0)
        if not (leaves or states or moving):  # nothing reaches the kernel's outputs
            return out, (jnp.zeros_like(out[0]), zero, ints)
        y = jnp.stack(ys, axis=1)
        dy = jnp.stack([jnp.zeros_like(v) if _is_zero(d) else d for v, d in zip(ys, dys)], axis=1)
        dtsw = jnp.zeros_like(ys[0]) if not moving else dlane[:, _L_TSWITCH]
        dfloat = [jnp.asarray(dknown[i])[None] for i in leaves]
        sens = _sensitivities(program, max_steps, threads, leaves, states, moving)
        _, dy_out = sens(y, known, lane, ctrl, dy[:, None], dfloat, dtsw[:, None])
        return out, (_forward_only(dy_out[:, 0]), zero, ints)

    run.defjvp(run_jvp, symbolic_zeros=True)
    return run


def _forward_only(x: Any) -> Any:
    """`x`, through a while loop that never iterates. Reverse mode (`jax.grad`,
    `jax.vjp`) transposes the tangents from the last operation back, so it meets this
    loop before the kernel and stops with JAX's own `ValueError` on reverse-mode
    differentiation of a while loop, the XLA engine's error, instead of a
    `NotImplementedError` about the kernel's call."""
    # The body must not be the identity, or JAX forwards the carry past the loop.
    return jax.lax.while_loop(lambda _: False, lambda v: jax.tree.map(lambda a: a + a, v), x)


def _sensitivities(
    program: Program, max_steps: int, threads: int, leaves: tuple, states: tuple, moving: bool
) -> Callable:
    """`(y0, known, lane, ctrl, dy0 (n, p, NS), dknown (the tangents of the leaves
    `leaves`, each (p, ...)), dtsw (n, p))` -> `(y, dy (n, p, NA))` on sensitivity
    kernels of at most `MAX_DIRECTIONS` directions, for tangents in the known leaves
    `leaves`, the initial states `states` and, if `moving`, the quadratures' start (the
    others are zero). Batched over tangents only (`jax.jacfwd`'s `vmap`), the batch
    becomes more directions of the same call; batched primal inputs are mapped one by
    one."""

    @custom_vmap
    def sens(y, known, lane, ctrl, dy0, dknown, dtsw):
        p = dy0.shape[1]
        assert program.sensitivity is not None
        y_out, parts = None, []
        for g0 in range(0, p, MAX_DIRECTIONS):
            g1 = min(p, g0 + MAX_DIRECTIONS)
            try:
                tangent = program.sensitivity(
                    directions=g1 - g0, tangent_leaves=leaves, tangent_states=states,
                    moving=moving,
                )  # fmt: skip
            except Fallback as err:  # the primal kernel built: this should too
                if _strict.get():  # a probe (`unavailable`): the sweep then runs XLA
                    raise
                raise RuntimeError(f"the native sensitivity kernel: {err}") from err
            cut = (dy0[:, g0:g1], [d[g0:g1] for d in dknown], dtsw[:, g0:g1])
            y_g, _, _, dy_g = _call(tangent, y, known, lane, ctrl, max_steps, threads, cut)
            y_out = y_g if y_out is None else y_out
            parts.append(dy_g)
        return y_out, jnp.concatenate(parts, axis=1)

    @sens.def_vmap
    def sens_batched(axis_size, in_batched, y, known, lane, ctrl, dy0, dknown, dtsw):
        yb, kb, lb, rb, dyb, dkb, dtb = in_batched
        if yb or any(kb) or lb or rb:
            # Batched primal inputs (a vmapped sweep): one kernel call per batch member.
            def member(xs):
                return sens(*xs)

            def batched(x, b):
                return x if b else jnp.broadcast_to(x, (axis_size, *jnp.shape(x)))

            xs = jax.tree_util.tree_map(
                batched, (y, known, lane, ctrl, dy0, dknown, dtsw), tuple(in_batched)
            )
            return jax.lax.map(member, xs), (True, True)
        n, p = dy0.shape[1:3] if dyb else dy0.shape[:2]

        def fold(x, b, axis):  # the batch (axis 0) into the direction axis `axis`
            x = x if b else jnp.broadcast_to(x, (axis_size, *jnp.shape(x)))
            x = jnp.moveaxis(x, 0, axis)
            return x.reshape(*x.shape[:axis], axis_size * p, *x.shape[axis + 2 :])

        y_out, dy_out = sens(
            y,
            known,
            lane,
            ctrl,
            fold(dy0, dyb, 1),
            [fold(d, b, 0) for d, b in zip(dknown, dkb)],
            fold(dtsw, dtb, 1),
        )
        dy_out = jnp.moveaxis(dy_out.reshape(n, axis_size, p, -1), 1, 0)
        return (y_out, dy_out), (False, True)

    return sens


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

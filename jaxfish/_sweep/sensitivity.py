"""Forward sensitivities of a sweep: a chunk whose inputs are JAX tracers.

`jf.sweep` given a tracer among the array fields of its modules or its initial
conditions (under `jax.jvp`, `jax.jacfwd`, `jax.linearize`, `jax.jit` or `jax.vmap`)
runs each chunk through `chunk`, a `jax.custom_jvp` around the chunk program of the XLA
engine. Its rule is the forward-mode derivative of that same program (`jax.jvp`): the
lanes' states are augmented by their tangents, which are integrated beside them on the
same accepted steps by the same Runge-Kutta method applied to the variational equations
of the model's own vector field (and of the window quadratures and the final metrics).
The step control sees the primal only (`runge_kutta.integrate` holds the steps fixed
under differentiation, CVODES' `errconS = False`), so the tangents never change a step.

The rule is one compiled program per kind of chunk; under `jax.jacfwd` (a `vmap` over
the tangent directions) it is batched as a whole, so the directions become a batch of
tangent states inside the one while loop, beside one primal solve, not one sweep each.
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.custom_derivatives import SymbolicZero

from .devices import (
    _LANES,
    _REPLICATED,
    ShardedRunner,
    _chunk_program,
    _inexact,
    _run_sharded,
)
from .kernel import finalize


@functools.cache
def _run_sharded_jvp(mesh, static, treedef, only_given: bool = False):
    """`(primal, tangent)` of the chunk program over `mesh` (as `devices._run_sharded`),
    for the lanes' flat leaves and the tangents of their floating ones (None elsewhere);
    only the floating outputs' tangents are returned. With `only_given`, the program is
    differentiated in the leaves with a tangent only (the others are its constants), so
    JAX knows the others' tangents to be zero all the way down (the native kernel's
    rule then integrates only the tangents that can be nonzero)."""

    def program(leaves, tangents, dynamic):
        def chunk_of(flat):
            model, identifier, stimulus, theta0, r_hat0 = jax.tree_util.tree_unflatten(
                treedef, flat
            )
            return _chunk_program(model, identifier, stimulus, theta0, r_hat0, dynamic, static)

        if only_given:
            given = [i for i, t in enumerate(tangents) if t is not None]

            def of(xs):
                flat = list(leaves)
                for i, x in zip(given, xs):
                    flat[i] = x
                return chunk_of(flat)

            primal, dots = [leaves[i] for i in given], [tangents[i] for i in given]
            out, dot = jax.jvp(of, (primal,), (dots,))
        else:
            dots = [
                np.zeros(np.shape(x), jax.dtypes.float0) if t is None else t
                for x, t in zip(leaves, tangents)
            ]
            out, dot = jax.jvp(chunk_of, (list(leaves),), (dots,))
        return out, {k: v for k, v in dot.items() if _inexact(out[k])}

    specs = (_LANES, _LANES, _REPLICATED)
    return jax.jit(
        jax.shard_map(program, mesh=mesh, in_specs=specs, out_specs=_LANES, check_vma=False)
    )


@functools.partial(jax.custom_jvp, nondiff_argnums=(0, 1, 2))
def chunk(mesh, static, treedef, leaves, dynamic):
    """The raw results of one padded chunk (`devices._chunk_program` over `mesh`), for
    the lanes' flat array leaves; differentiable in `leaves` (not in the settings
    `dynamic`, constants of the sweep)."""
    return _run_sharded(mesh, static)(*jax.tree_util.tree_unflatten(treedef, leaves), dynamic)


def _chunk_jvp(mesh, static, treedef, primals, tangents):
    leaves, dynamic = primals
    if static.engine == "native":
        # The leaves JAX knows to have no tangent (e.g. the identifier's and the
        # stimulus's under a derivative in the loop's parameters) are left out of the
        # differentiation, so that the kernel does not integrate tangents that are zero.
        dots = [
            None if not _inexact(x) or isinstance(t, SymbolicZero) else t
            for x, t in zip(leaves, tangents[0])
        ]
        program = _run_sharded_jvp(mesh, static, treedef, only_given=True)
    else:
        # The XLA engine's program differentiates every floating leaf, zero tangents as
        # arrays (as without symbolic zeros): its arithmetic, and so its rounding, is that
        # of the program it has always compiled.
        dots = [
            (jnp.zeros(jnp.shape(x), jnp.result_type(x)) if isinstance(t, SymbolicZero) else t)
            if _inexact(x)
            else None
            for x, t in zip(leaves, tangents[0])
        ]
        program = _run_sharded_jvp(mesh, static, treedef)
    out, dot = program(list(leaves), dots, dynamic)
    float0 = {k: np.zeros(np.shape(v), jax.dtypes.float0) for k, v in out.items() if k not in dot}
    return out, {k: dot[k] if k in dot else float0[k] for k in out}


# Symbolic zeros: the rule learns which leaves have no tangent (see `_chunk_jvp`).
chunk.defjvp(_chunk_jvp, symbolic_zeros=True)


def run_traced(runner: ShardedRunner, lanes, size: int | None = None) -> dict:
    """`ShardedRunner.run` for lanes holding JAX tracers: the same padding and dealing
    over the devices, in JAX operations, and the results finalized in JAX (`finalize`),
    so that they carry the tangents of `chunk`."""
    if runner.multiprocess:
        raise ValueError(
            "a sweep of traced inputs (under jax.jvp, jax.jit, ...) runs on the devices of "
            "one process: pass devices= of this process under jax.distributed"
        )
    n = jax.tree_util.tree_leaves(lanes)[0].shape[0]
    rows, inverse = runner.layout(n, size)
    leaves, treedef = jax.tree_util.tree_flatten(lanes)
    leaves = [jnp.asarray(x)[rows] for x in leaves]
    dynamic, static = eqx.partition(runner.settings, eqx.is_array)
    raw = chunk(runner.mesh(), static, treedef, leaves, dynamic)
    return finalize({k: v[inverse] for k, v in raw.items()})

"""Running a chunk of lanes over CPU devices, in one process or several.

XLA runs each device's work on its own thread, so with `jax_num_cpu_devices` (or
`--xla_force_host_platform_device_count`) set to the number of cores a chunk split over
the devices keeps every core busy. Lanes never interact, so each device integrates its
share with its own while loop and no collectives, all in one SPMD program (compiled
once, whatever the number of devices). Results are bitwise reproducible across chunk
sizes, orderings and any number of devices from two up: each lane's arithmetic is the
same wherever it sits. A single device compiles the same program without XLA's SPMD
partitioner, whose fusion choices differ, so some lanes round differently; after the
adaptive step control that is a difference near the tolerance (about 1e-13 to 1e-10 of
the states at rtol 1e-10), with the same statuses. One compiled program per device
would make one device and many agree bitwise, at one compilation per device.

Under `jax.distributed` (one process per host) the devices of every process share the
work: each process builds the same chunk, runs the shares of its own devices, and all
processes receive the whole result by one all-gather (gloo on CPU).
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import multihost_utils

from .._system import initial_state
from .kernel import SweepSettings, finalize, run_chunk


def _inexact(x) -> bool:
    """A floating (or complex) leaf: the ones that carry tangents."""
    return jnp.issubdtype(jnp.result_type(x), jnp.inexact)


# Lanes per device are padded to a multiple of this: whole unrolled AVX-512 loop bodies,
# so a lane's arithmetic does not depend on where in the array it sits.
_LANE_BLOCK = 64


def _initial_states(model, identifier, stimulus, theta0, r_hat0):
    def one(m, i, s, th, rh):
        # The loop's states start at zero; their number depends on the identifier.
        return jnp.stack(initial_state(m, i, s, th, rh))

    return jax.vmap(one)(model, identifier, stimulus, theta0, r_hat0)


def _chunk_program(model, identifier, stimulus, theta0, r_hat0, dynamic, static):
    y0 = _initial_states(model, identifier, stimulus, theta0, r_hat0)
    return run_chunk(model, identifier, stimulus, y0, eqx.combine(dynamic, static))


_LANES = jax.sharding.PartitionSpec("lanes")
_REPLICATED = jax.sharding.PartitionSpec()


@functools.cache
def _run_sharded(mesh, static):
    """The chunk program over `mesh`: each device runs `_chunk_program` on its share of
    the lanes (no collectives), all in one compiled SPMD program."""

    def program(model, identifier, stimulus, theta0, r_hat0, dynamic):
        return _chunk_program(model, identifier, stimulus, theta0, r_hat0, dynamic, static)

    specs = (_LANES,) * 5 + (_REPLICATED,)
    # check_vma=False: lanes never meet, so there is no replication to track (the loop's
    # freshly made constants would otherwise need casting to "varying" one by one).
    return jax.jit(
        jax.shard_map(program, mesh=mesh, in_specs=specs, out_specs=_LANES, check_vma=False)
    )


def default_devices() -> tuple:
    """Every device of the run: the local ones, or all processes' under jax.distributed."""
    return tuple(jax.devices())


class ShardedRunner:
    """Runs `run_chunk` with the lanes split over `devices`."""

    def __init__(self, settings: SweepSettings, devices=None):
        devices = default_devices() if devices is None else devices
        # Grouped by process, so the all-gather below returns shares in device order.
        self.devices = tuple(sorted(devices, key=lambda d: (d.process_index, d.id)))
        self.settings = settings
        self.multiprocess = len({d.process_index for d in self.devices}) > 1
        me = jax.process_index()
        self._mine = [i for i, d in enumerate(self.devices) if d.process_index == me]

    @property
    def num_devices(self) -> int:
        return len(self.devices)

    def output_spec(self, lanes) -> dict[str, jax.ShapeDtypeStruct]:
        """Shapes and dtypes of `run`'s results for `lanes` (traced, not run)."""
        dynamic, static = eqx.partition(self.settings, eqx.is_array)
        model, identifier, stimulus, theta0, r_hat0 = lanes
        raw = jax.eval_shape(
            lambda m, i, s, th, rh: _chunk_program(m, i, s, th, rh, dynamic, static),
            model,
            identifier,
            stimulus,
            theta0,
            r_hat0,
        )
        rows = finalize({k: np.zeros(v.shape, v.dtype) for k, v in raw.items()})
        return {k: jax.ShapeDtypeStruct(v.shape, v.dtype) for k, v in rows.items()}

    def tangent_spec(self, lanes) -> None:
        """Trace (not run) the forward sensitivities of `lanes`' chunk program in every
        floating leaf, so that an engine that cannot differentiate these lanes says so
        before any chunk runs."""
        dynamic, static = eqx.partition(self.settings, eqx.is_array)
        leaves, treedef = jax.tree_util.tree_flatten(lanes)
        floating = [
            i for i, x in enumerate(leaves) if jnp.issubdtype(jnp.result_type(x), jnp.inexact)
        ]

        def program(xs):
            full = list(leaves)
            for i, x in zip(floating, xs):
                full[i] = x
            model, identifier, stimulus, theta0, r_hat0 = jax.tree_util.tree_unflatten(
                treedef, full
            )
            return _chunk_program(model, identifier, stimulus, theta0, r_hat0, dynamic, static)

        xs = [leaves[i] for i in floating]
        jax.eval_shape(lambda v: jax.jvp(program, (v,), (v,)), xs)

    def run(self, lanes, size: int | None = None) -> dict[str, np.ndarray]:
        """Results for `lanes = (model, identifier, stimulus, theta0, r_hat0)` (leading
        lane axis), in order, finalized (`kernel.finalize`).

        Lanes are padded (by repeating the last) to `size` and to whole blocks of
        `_LANE_BLOCK` per device, and dealt round-robin to the devices so that each gets
        a similar mix of easy and hard trajectories.
        """
        n = jax.tree_util.tree_leaves(lanes)[0].shape[0]
        lanes = jax.tree_util.tree_map(np.asarray, lanes)
        rows, inverse = self.layout(n, size)
        part = jax.tree_util.tree_map(lambda x: x[rows] if eqx.is_array(x) else x, lanes)
        mesh = self.mesh()
        dynamic, static = eqx.partition(self.settings, eqx.is_array)
        part = jax.device_put(part, jax.sharding.NamedSharding(mesh, _LANES))
        dynamic = jax.device_put(dynamic, jax.sharding.NamedSharding(mesh, _REPLICATED))
        result = jax.block_until_ready(_run_sharded(mesh, static)(*part, dynamic))
        local = {k: np.asarray(v) for k, v in result.items()}
        out = local
        if self.multiprocess:
            gathered = multihost_utils.process_allgather(local, tiled=False)
            out = {k: np.concatenate(list(v)) for k, v in gathered.items()}
        return finalize({k: v[inverse] for k, v in out.items()})

    def layout(self, n: int, size: int | None) -> tuple[np.ndarray, np.ndarray]:
        """`(rows, inverse)`: the lanes of this process's devices' shares (`run`'s
        padding and dealing) and, for the whole padded chunk, the position of each of the
        `n` lanes."""
        d = self.num_devices
        block = _LANE_BLOCK * d
        total = -(-max(size or n, n) // block) * block
        per = total // d
        pad = np.concatenate([np.arange(n), np.full(total - n, n - 1)])
        deal = np.concatenate([np.arange(k, total, d) for k in range(d)])
        # This process's devices' shares, one after the other, as one array sharded over
        # them: one program compiled once for all of them (a program per device would be
        # compiled once per device), each device running its own share's while loop.
        rows = np.concatenate([pad[deal[i * per : (i + 1) * per]] for i in self._mine])
        inverse = np.empty(total, dtype=np.int64)
        inverse[deal] = np.arange(total)
        return rows, inverse[:n]

    def mesh(self) -> jax.sharding.Mesh:
        """The mesh of this process's devices, over which a chunk's lanes are split."""
        return jax.sharding.Mesh(np.array([self.devices[i] for i in self._mine]), ("lanes",))

"""Running a chunk of lanes sharded over CPU devices, in one process or several.

XLA runs each device's program on its own thread, so with `jax_num_cpu_devices` (or
`--xla_force_host_platform_device_count`) set to the number of cores a chunk split over
the devices keeps every core busy. Lanes never interact, so each device integrates its
share with its own while loop and no collectives.

Under `jax.distributed` (one process per host) the mesh spans the devices of every
process: each process builds the same chunk, contributes the shards of its own devices
and receives the whole result by one all-gather (gloo on CPU).
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import numpy as np
from jax.experimental import multihost_utils
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from ._sweep_kernel import SweepSettings, run_chunk

_LANE_BLOCK = 8  # float64 lanes per AVX-512 vector


@functools.cache
def _compiled(devices: tuple):
    """One jitted (and, over several devices, shard_mapped) chunk function per device set,
    so repeated sweeps reuse compiled programs."""
    if len(devices) == 1:
        return eqx.filter_jit(run_chunk)
    mesh = Mesh(np.array(devices), ("lanes",))
    lanes = PartitionSpec("lanes")

    @eqx.filter_jit
    def sharded(model, identifier, stimulus, y0, settings):
        dynamic, static = eqx.partition(settings, eqx.is_array)

        def body(model, identifier, stimulus, y0, dynamic):
            return run_chunk(model, identifier, stimulus, y0, eqx.combine(dynamic, static))

        fn = jax.shard_map(body, mesh=mesh, in_specs=(lanes,) * 4 + (PartitionSpec(),),
                           out_specs=lanes, check_vma=False)
        return fn(model, identifier, stimulus, y0, dynamic)

    return sharded


def default_devices() -> tuple:
    """Every device of the run: the local ones, or all processes' under jax.distributed."""
    return tuple(jax.devices())


class ShardedRunner:
    """Runs `run_chunk` sharded over `devices` along the lanes."""

    def __init__(self, settings: SweepSettings, devices=None):
        self.devices = tuple(default_devices() if devices is None else devices)
        self.settings = settings
        self.multiprocess = len({d.process_index for d in self.devices}) > 1
        self._mesh = Mesh(np.array(self.devices), ("lanes",))
        self._fn = _compiled(self.devices)

    @property
    def num_devices(self) -> int:
        return len(self.devices)

    def _global(self, tree, spec):
        """Host arrays (identical in every process) as global arrays on the mesh."""
        sharding = NamedSharding(self._mesh, spec)

        def make(x):
            x = np.asarray(x)
            return jax.make_array_from_callback(x.shape, sharding, lambda idx: x[idx])

        return jax.tree_util.tree_map(lambda x: make(x) if eqx.is_array(x) else x, tree)

    def run(self, lanes, size: int | None = None) -> dict[str, np.ndarray]:
        """Results for the lanes of `lanes` (modules and y0 with leading axis), in order.

        Lanes are padded (by repeating the last) to `size` and to whole blocks of
        `_LANE_BLOCK` lanes per device, and dealt round-robin to the devices so that each
        gets a similar mix of easy and hard trajectories.
        """
        n = jax.tree_util.tree_leaves(lanes)[0].shape[0]
        d = self.num_devices
        # Whole SIMD blocks per device: a lane's arithmetic is then the same vectorised
        # code wherever it sits, so results do not depend on chunking.
        block = _LANE_BLOCK * d
        total = -(-max(size or n, n) // block) * block
        pad = np.concatenate([np.arange(n), np.full(total - n, n - 1)])
        deal = np.concatenate([np.arange(k, total, d) for k in range(d)])
        taken = jax.tree_util.tree_map(lambda x: x[pad[deal]] if eqx.is_array(x) else x, lanes)
        settings = self.settings
        if self.multiprocess:
            taken = self._global(taken, PartitionSpec("lanes"))
            settings = self._global(settings, PartitionSpec())
        out = self._fn(*taken, settings)
        if self.multiprocess:
            out = multihost_utils.process_allgather(out, tiled=True)
        out = jax.tree_util.tree_map(np.asarray, out)
        inverse = np.empty(total, dtype=np.int64)
        inverse[deal] = np.arange(total)
        return {k: v[inverse][:n] for k, v in out.items()}

"""Running a chunk of lanes sharded over the local CPU devices.

XLA runs each device's program on its own thread, so with `jax_num_cpu_devices` (or
`--xla_force_host_platform_device_count`) set to the number of cores a chunk split over
the devices keeps every core busy. Lanes never interact, so each device integrates its
share with its own while loop and no collectives.
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import numpy as np
from jax.sharding import Mesh, PartitionSpec

from ._sweep_kernel import SweepSettings, run_chunk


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

        fn = jax.shard_map(body, mesh=mesh, in_specs=(lanes, lanes, lanes, lanes,
                                                      PartitionSpec()),
                           out_specs=lanes, check_vma=False)
        return fn(model, identifier, stimulus, y0, dynamic)

    return sharded


class ShardedRunner:
    """Runs `run_chunk` sharded over `devices` along the lanes."""

    def __init__(self, settings: SweepSettings, devices=None):
        self.devices = tuple(jax.local_devices() if devices is None else devices)
        self.settings = settings
        self._fn = _compiled(self.devices)

    @property
    def num_devices(self) -> int:
        return len(self.devices)

    def run(self, lanes, size: int | None = None) -> dict[str, np.ndarray]:
        """Results for the lanes of `lanes` (modules and y0 with leading axis), in order.

        Lanes are padded (by repeating the last) to `size` and to a multiple of the device
        count, and dealt round-robin to the devices so that each gets a similar mix.
        """
        n = jax.tree_util.tree_leaves(lanes)[0].shape[0]
        d = self.num_devices
        total = max(size or n, n)
        total = -(-total // d) * d
        pad = np.concatenate([np.arange(n), np.full(total - n, n - 1)])
        deal = np.concatenate([np.arange(k, total, d) for k in range(d)])
        perm = pad[deal]
        taken = jax.tree_util.tree_map(lambda x: x[perm] if eqx.is_array(x) else x, lanes)
        out = self._fn(*taken, self.settings)
        out = jax.tree_util.tree_map(np.asarray, out)
        inverse = np.empty(total, dtype=np.int64)
        inverse[deal] = np.arange(total)
        return {k: v[inverse][:n] for k, v in out.items()}


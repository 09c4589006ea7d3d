"""Batch shapes of jaxfish modules: a batch is the same module with leading axes on its fields."""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from ._identifier import AdaptiveIdentifier
from ._model import TrackingModel
from ._stimulus import Sine, SumOfSines

# Number of trailing (per-system) axes of each array field.
_CORE_NDIM = {
    TrackingModel: dict(k1=0, k2=0, k3=0, k4=0, zeta=0, tau=0),
    AdaptiveIdentifier: dict(Am=2, Q=2, gamma=0, omega_min=0),
    Sine: dict(freq_hz=0, amplitude=0, phase=0),
    SumOfSines: dict(freqs_hz=1, amplitudes=1, phases=1, ideal_freq_hz=0),
}


def _array_fields(module: eqx.Module):
    core = _CORE_NDIM[type(module)]
    for f in dataclasses.fields(module):
        value = getattr(module, f.name)
        if f.name in core and value is not None:
            yield f.name, value, core[f.name]


def batch_shape(module: eqx.Module) -> tuple[int, ...]:
    """The broadcast batch shape of a module's fields (`()` for a single system)."""
    shapes = []
    for name, value, ndim in _array_fields(module):
        shape = jnp.shape(value)
        shapes.append(shape[: len(shape) - ndim])
    try:
        return tuple(np.broadcast_shapes(*shapes))
    except ValueError as err:
        raise ValueError(
            f"{type(module).__name__}: the batch axes of its fields do not broadcast: "
            + ", ".join(f"{n}{jnp.shape(v)}" for n, v, _ in _array_fields(module))
        ) from err


def broadcast_module(module: eqx.Module, shape: tuple[int, ...]) -> eqx.Module:
    """Give every array field the leading batch shape `shape` (numpy fields stay numpy)."""
    for name, value, ndim in _array_fields(module):
        core = jnp.shape(value)[jnp.ndim(value) - ndim :]
        xp = np if isinstance(value, np.ndarray) else jnp
        module = eqx.tree_at(
            lambda m, n=name: getattr(m, n), module, xp.broadcast_to(value, shape + core)
        )
    return module


def require_single(name: str, module: eqx.Module) -> None:
    """Raise if `module` carries a batch axis where one system is expected."""
    shape = batch_shape(module)
    if shape:
        raise ValueError(
            f"{name} has batch shape {shape}; this function runs one system. "
            "Use jf.sweep (or jax.vmap) for a batch."
        )

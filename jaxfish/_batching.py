"""Batch shapes of jaxfish modules: a batch is the same module with leading axes on its fields."""

from __future__ import annotations

import dataclasses
import functools
import typing

import equinox as eqx
import jax.numpy as jnp
import numpy as np

_M = typing.TypeVar("_M", bound=eqx.Module)


def array_fields(module: eqx.Module, prefix: str = ""):
    """`(name, value, core_ndim)` of every array field, recursing into sub-modules
    (named `outer.inner`). The number of per-system axes comes from the field's
    `core_ndim` metadata (`jaxfish._interfaces.core_ndim`), 0 when it has none."""
    for f in dataclasses.fields(module):
        if f.metadata.get("static", False):
            continue
        value = getattr(module, f.name)
        if isinstance(value, eqx.Module):
            yield from array_fields(value, f"{prefix}{f.name}.")
        elif eqx.is_array(value):
            yield prefix + f.name, value, f.metadata.get("core_ndim", 0)


def _replace(module: eqx.Module, name: str, value):
    return eqx.tree_at(lambda m: functools.reduce(getattr, name.split("."), m), module, value)


def batch_shape(module: eqx.Module) -> tuple[int, ...]:
    """The broadcast batch shape of a module's fields (`()` for a single system)."""
    shapes = []
    for name, value, ndim in array_fields(module):
        shape = jnp.shape(value)
        shapes.append(shape[: len(shape) - ndim])
    try:
        return tuple(np.broadcast_shapes(*shapes))
    except ValueError as err:
        raise ValueError(
            f"{type(module).__name__}: the batch axes of its fields do not broadcast: "
            + ", ".join(f"{n}{jnp.shape(v)}" for n, v, _ in array_fields(module))
        ) from err


def broadcast_module(module: eqx.Module, shape: tuple[int, ...]) -> eqx.Module:
    """Give every array field the leading batch shape `shape` (numpy fields stay numpy)."""
    for name, value, ndim in array_fields(module):
        core = jnp.shape(value)[jnp.ndim(value) - ndim :]
        xp = np if isinstance(value, np.ndarray) else jnp
        module = _replace(module, name, xp.broadcast_to(value, shape + core))
    return module


def require_single(name: str, module: eqx.Module) -> None:
    """Raise if `module` carries a batch axis where one system is expected."""
    shape = batch_shape(module)
    if shape:
        raise ValueError(
            f"{name} has batch shape {shape}; this function runs one system. "
            "Use jf.sweep (or jax.vmap) for a batch."
        )


def take_flat(module: _M, shape: tuple[int, ...], idx: np.ndarray) -> _M:
    """The systems at the flat (C order) indices `idx` of `module` broadcast to `shape`,
    as a module of batch shape `(len(idx),)`, without materialising the broadcast: each
    field (per-system axes kept, `core_ndim`) is indexed along its own batch axes."""
    idx = np.asarray(idx)
    return take_where(module, shape, np.unravel_index(idx, shape) if shape else (), idx.size)


def take_where(module: _M, shape: tuple[int, ...], where: tuple, n: int) -> _M:
    """`take_flat` at the `n` multi-indices `where` (`np.unravel_index` of the flat
    indices into `shape`, numpy or JAX arrays): traceable, so a jitted caller gathers
    and computes in one program."""
    out: eqx.Module = module
    for name, value, ndim in array_fields(module):
        out = _replace(out, name, take_flat_array(value, shape, where, n, ndim))
    return typing.cast(_M, out)


def take_flat_array(value, shape: tuple[int, ...], where: tuple, n: int, core_ndim: int = 0):
    """`value` (batch axes right-aligned against `shape`, then `core_ndim` per-system
    axes) at the `n` multi-indices `where` (`np.unravel_index` of flat indices into
    `shape`, numpy or JAX arrays), shape `(n, *core)`."""
    batch = jnp.shape(value)[: jnp.ndim(value) - core_ndim]
    lead = len(shape) - len(batch)
    index = tuple(0 * where[lead + k] if n == 1 else where[lead + k] for k, n in enumerate(batch))
    if not index:  # no batch axes: one system, repeated
        core = jnp.shape(value)
        xp = np if isinstance(value, np.ndarray) else jnp
        return xp.broadcast_to(value, (n,) + tuple(core))
    return value[index]

"""Input checks that name the offending argument.

Checks run on concrete values only: inside `jax.jit`, `jax.vmap` or `jax.grad` the
values are tracers and the checks are skipped, so validation never breaks a
transformation. Every public constructor and entry point calls these before any
JAX work, so bad input fails with a `ValueError`/`TypeError` instead of an XLA
traceback or a silent NaN.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.core
import jax.numpy as jnp
import numpy as np


def is_concrete(x: Any) -> bool:
    """True when `x` holds values (not a tracer), so it can be checked here."""
    return not isinstance(x, jax.core.Tracer)


def as_float_array(name: str) -> Callable[[Any], jax.Array]:
    """A field converter: real floating JAX array, integers promoted to the default float.

    Raises `TypeError` naming `name` for booleans, complex numbers, strings or objects.
    """

    def convert(x: Any) -> jax.Array:
        if isinstance(x, (jax.Array, np.ndarray, np.generic)):
            dtype = x.dtype
        else:
            if isinstance(x, (str, bytes)) or x is None:
                raise TypeError(f"{name} must be a real number or array, got {x!r}")
            try:
                x = np.asarray(x)
            except (TypeError, ValueError) as err:
                raise TypeError(f"{name} must be a real number or array, got {x!r}") from err
            dtype = x.dtype
        if dtype == np.bool_ or not (
            np.issubdtype(dtype, np.floating) or np.issubdtype(dtype, np.integer)
        ):
            raise TypeError(f"{name} must be real-valued, got dtype {dtype}")
        if np.issubdtype(dtype, np.integer):
            return jnp.asarray(x, dtype=jnp.result_type(float))
        return jnp.asarray(x)

    return convert


def _values(x: Any, name: str = "value", complex_ok: bool = False) -> np.ndarray | None:
    """Concrete values as a numpy array (`None` for a tracer); `TypeError` naming `name`
    for strings, `None`, booleans, complex numbers (unless `complex_ok`) and non-numbers."""
    if not is_concrete(x):
        return None
    if isinstance(x, (str, bytes)) or x is None:
        raise TypeError(f"{name} must be a real number or array, got {x!r}")
    try:
        v = np.asarray(x)
    except (TypeError, ValueError) as err:
        raise TypeError(f"{name} must be a real number or array, got {x!r}") from err
    kinds = (np.floating, np.integer) + ((np.complexfloating,) if complex_ok else ())
    if v.dtype == np.bool_ or not any(np.issubdtype(v.dtype, k) for k in kinds):
        raise TypeError(f"{name} must be real-valued, got {x!r} (dtype {v.dtype})")
    return v


def check_finite(name: str, x: Any) -> None:
    """Finite numbers (complex allowed); `TypeError` for strings, `None`, booleans."""
    v = _values(x, name, complex_ok=True)
    if v is not None and not np.all(np.isfinite(v)):
        raise ValueError(f"{name} must be finite, got {_show(v)}")


def real_number(name: str, value: Any) -> float:
    """A real, finite number (Python or numpy scalar, or a 0-d array; not a bool or a
    string), as a float; `TypeError`/`ValueError` naming `name` otherwise."""
    if isinstance(value, (bool, np.bool_, str, bytes)) or value is None:
        raise TypeError(f"{name} must be a real number, got {value!r}")
    try:
        v = np.asarray(value)
    except (TypeError, ValueError) as err:
        raise TypeError(f"{name} must be a real number, got {value!r}") from err
    if v.ndim != 0:
        raise ValueError(f"{name} must be a scalar, got shape {v.shape}")
    if not (np.issubdtype(v.dtype, np.floating) or np.issubdtype(v.dtype, np.integer)):
        raise TypeError(f"{name} must be a real number, got {value!r}")
    if not np.isfinite(v):
        raise ValueError(f"{name} must be finite, got {v.item()!r}")
    return float(v)


def check_real(name: str, x: Any) -> None:
    """Finite real numbers; `TypeError` for complex numbers, strings, `None`, booleans."""
    _values(x, name)
    check_finite(name, x)


def check_positive(name: str, x: Any) -> None:
    check_real(name, x)
    v = _values(x, name)
    if v is not None and not np.all(v > 0):
        raise ValueError(f"{name} must be > 0, got {_show(v, ~(v > 0))}")


def check_int(name: str, value: Any, least: int, most: int | None = None) -> None:
    """A Python/numpy integer (not bool) `>= least` (and `<= most`)."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise TypeError(f"{name} must be an int, got {value!r}")
    if value < least:
        raise ValueError(f"{name} must be >= {least}, got {value}")
    if most is not None and value > most:
        raise ValueError(f"{name} must be <= {most}, got {value}")


def check_nonnegative(name: str, x: Any) -> None:
    check_real(name, x)
    v = _values(x, name)
    if v is not None and not np.all(v >= 0):
        raise ValueError(f"{name} must be >= 0, got {_show(v, ~(v >= 0))}")


def check_core_shape(name: str, x: Any, core_shape: tuple[int, ...]) -> None:
    """`x` must have shape `(*batch, *core_shape)` (batch axes lead, as in a batched module)."""
    shape = tuple(np.shape(x))
    n = len(core_shape)
    core = shape[len(shape) - n :] if n else ()
    if len(shape) < n or core != core_shape:
        want = "(" + ", ".join(["N"] + [str(c) for c in core_shape]) + ")"
        raise ValueError(
            f"{name} must have shape {tuple(core_shape)} or {want} for a batch, got {shape}"
        )


def check_scalar(name: str, x: Any) -> None:
    """A real, finite number (0-d)."""
    check_real(name, x)
    if np.ndim(x) != 0:
        raise ValueError(f"{name} must be a scalar, got shape {np.shape(x)}")


def check_positive_scalar(name: str, x: Any) -> None:
    """A real, finite number > 0 (0-d)."""
    check_scalar(name, x)
    check_positive(name, x)


def check_broadcast(owner: str, **fields: Any) -> None:
    """The batch shapes of a module's fields broadcast together (`ValueError` naming them)."""
    try:
        np.broadcast_shapes(*(np.shape(v) for v in fields.values()))
    except ValueError as err:
        shapes = ", ".join(f"{k} {np.shape(v)}" for k, v in fields.items())
        raise ValueError(f"{owner}: the shapes of its fields do not broadcast: {shapes}") from err


def _show(v: np.ndarray, bad_mask: np.ndarray | np.bool_ | None = None) -> str:
    """`v` for a message: the value, or for an array its shape and an offending entry.

    `bad_mask` is a 0-d `np.bool_` when `v` is 0-d (numpy's comparisons return scalars).
    """
    if v.ndim == 0:
        return repr(v.item())
    bad = v[~np.isfinite(v) if bad_mask is None else bad_mask]
    return f"array of shape {v.shape} (e.g. {bad.ravel()[0].item()!r})"


def check_devices(devices: Any) -> tuple | None:
    """`devices` as a non-empty tuple of distinct JAX devices, or `None` (the caller's
    default) unchanged; `TypeError`/`ValueError` naming `devices` otherwise."""
    if devices is None:
        return None
    if isinstance(devices, (str, bytes)) or not hasattr(devices, "__iter__"):
        raise TypeError(f"devices must be a sequence of jax devices, got {devices!r}")
    devices = tuple(devices)
    if not devices:
        raise ValueError("devices must be a non-empty sequence of jax devices, got none")
    for d in devices:
        if not isinstance(d, jax.Device):
            raise TypeError(f"devices must hold jax devices (jax.devices()), got {d!r}")
    if len(set(devices)) != len(devices):
        raise ValueError(f"devices must not repeat a device, got {devices}")
    return devices


def check_key(name: str, key: Any) -> jax.Array:
    """One JAX PRNG key: a typed key of shape `()` (`jax.random.key(seed)`) or a legacy
    `uint32` key of shape `(2,)` (`jax.random.PRNGKey(seed)`), returned typed.

    An array of keys where one is expected is a `ValueError` naming `name` (a batch of
    keys would otherwise be split or folded along the wrong axis); anything else a
    `TypeError`. A tracer is returned unchecked.
    """
    if not is_concrete(key):
        return key
    if isinstance(key, jax.Array) and jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
        if key.shape != ():
            raise ValueError(
                f"{name} must be one PRNG key, got an array of keys of shape {key.shape}: "
                f"pass one of them (e.g. {name}[0]) or jax.random.key(seed)"
            )
        return key
    if isinstance(key, (jax.Array, np.ndarray)) and key.dtype == np.uint32:
        if key.shape != (2,):
            raise ValueError(
                f"{name} must be one PRNG key (a uint32 key has shape (2,)), got shape "
                f"{key.shape}: pass one key, e.g. jax.random.key(seed)"
            )
        return jax.random.wrap_key_data(jnp.asarray(key))
    raise TypeError(
        f"{name} must be a JAX PRNG key (jax.random.key(seed)), got {type(key).__name__}"
    )

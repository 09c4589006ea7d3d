"""`configure`: the JAX settings jaxfish is built for, applied only when the user asks.

Importing jaxfish changes nothing outside the package: JAX's precision, its device count
and `XLA_FLAGS` stay as the user left them. `configure()` is the one explicit switch (the
command line calls it for its own process); the same settings can be made by hand with
`jax.config.update` and `XLA_FLAGS`, as its docstring lists.
"""

from __future__ import annotations

import functools
import os
import re
import warnings

import jax
import jax.numpy as jnp
import numpy as np

from ._validation import check_int

_FUSION = "xla_cpu_use_multi_output_fusion"
_EXTRA = "--xla_backend_extra_options="


def affinity_cores() -> int | None:
    """The cores this process may run on (its CPU affinity), or `None` where the platform
    does not say."""
    if not hasattr(os, "sched_getaffinity"):
        return None
    return len(os.sched_getaffinity(0)) or None


def configure(
    *, x64: bool = True, num_cpu_devices: int | None = None, xla_cpu_tuning: bool = True
) -> None:
    """Set up JAX for jaxfish. Call it once, right after `import jax`/`import jaxfish` and
    before any JAX computation.

    **Arguments:**

    - `x64`: turn on 64-bit mode (`jax.config.update("jax_enable_x64", True)`). jaxfish
      computes in float64 by default and raises an error, rather than compute in float32,
      when float64 is asked for while this mode is off.
    - `num_cpu_devices`: expose this many CPU devices
      (`jax.config.update("jax_num_cpu_devices", n)`); `jf.sweep(engine="xla")` and the
      Monte Carlo run one share of each chunk per device, so one device per core keeps
      every core busy. Default: one per core available to this process. Pass `1` to
      leave JAX's device count alone.
    - `xla_cpu_tuning`: add to `XLA_FLAGS` XLA's CPU multi-output fusion and 512-bit
      vectors (`--xla_backend_extra_options=xla_cpu_use_multi_output_fusion
      --xla_cpu_prefer_vector_width=512`), which make the fused Runge-Kutta steps of
      XLA's lane loops (`jf.sweep(engine="xla")`, the Monte Carlo, the worst-case
      search) markedly faster on CPUs.

    **Raises:**

    `RuntimeError` if JAX has already run a computation (its devices and flags are then
    fixed for this process) with other settings than these, `TypeError`/`ValueError` for a
    bad `num_cpu_devices`. Calling it again once JAX runs with exactly these settings (as
    several scripts or documentation pages run in one process do) changes nothing.
    """
    if not isinstance(x64, bool):
        raise TypeError(f"x64 must be a bool, got {x64!r}")
    if not isinstance(xla_cpu_tuning, bool):
        raise TypeError(f"xla_cpu_tuning must be a bool, got {xla_cpu_tuning!r}")
    if num_cpu_devices is None:
        num_cpu_devices = affinity_cores() or 1
    check_int("num_cpu_devices", num_cpu_devices, 1)
    n = int(num_cpu_devices)
    try:
        # Public JAX raises on a *changed* device count once its backends have started, so
        # probe with a different value first: a started JAX is then always detected.
        jax.config.update("jax_num_cpu_devices", n + 1)
        jax.config.update("jax_num_cpu_devices", n)
    except RuntimeError as err:
        if _in_effect(n, x64, xla_cpu_tuning):
            return
        raise RuntimeError(
            "jaxfish.configure() must be called before any JAX computation in this process "
            "(JAX's devices and XLA flags are fixed once it has started)"
        ) from err
    jax.config.update("jax_enable_x64", x64)
    if xla_cpu_tuning:
        os.environ["XLA_FLAGS"] = tuned_xla_flags(os.environ.get("XLA_FLAGS", ""))


def _in_effect(n: int, x64: bool, xla_cpu_tuning: bool) -> bool:
    """Whether the started JAX already runs as `configure(n, x64, xla_cpu_tuning)` sets it."""
    flags = os.environ.get("XLA_FLAGS", "")
    return (
        getattr(jax.config, "jax_num_cpu_devices") == n
        and bool(getattr(jax.config, "jax_enable_x64")) == x64
        and (not xla_cpu_tuning or tuned_xla_flags(flags) == flags)
    )


def warn_untuned(what: str) -> None:
    """A `RuntimeWarning` if XLA's multi-output fusion is off in this process
    (`multi_output_fusion`): `what` (a lane solve that lands on many sample times) then
    runs about 3x slower (the Monte Carlo's lane solve of 64 samples on one CPU device,
    measured; it was 100x or more before the lane engine stored its stages there)."""
    if not multi_output_fusion():
        warnings.warn(
            f"{what} runs about 3x slower without XLA's CPU multi-output fusion: call "
            "jaxfish.configure() (its default xla_cpu_tuning=True) before any JAX "
            "computation, or add --xla_backend_extra_options=" + _FUSION + " to XLA_FLAGS",
            RuntimeWarning,
            stacklevel=3,
        )


@functools.cache
def multi_output_fusion() -> bool:
    """Whether XLA fuses a producer with several consumers into one multi-output fusion
    on the default backend (on the CPU only with `--xla_backend_extra_options=
    xla_cpu_use_multi_output_fusion`, which `configure()` adds to `XLA_FLAGS`).

    Measured, not read from `XLA_FLAGS`: XLA reads its flags once, when the backend
    starts, so the environment may say otherwise. A two-output program is compiled
    (about 0.1 s, once per process) and its optimized HLO looked at; the backend's
    flags are fixed from then on, hence the cache."""

    def program(x):
        e = jnp.exp(x)  # expensive: without multi-output fusion, a fusion of its own
        return e * 2.0, e + 3.0

    shape = jax.ShapeDtypeStruct((16,), np.float32)
    text = jax.jit(program).lower(shape).compile().as_text()
    return bool(re.search(r"= \([^)]*\) fusion\(", text or ""))


def tuned_xla_flags(flags: str) -> str:
    """`flags` with XLA's CPU multi-output fusion and 512-bit vectors added (kept if set)."""
    if _FUSION not in flags:
        if _EXTRA in flags:
            flags = flags.replace(_EXTRA, f"{_EXTRA}{_FUSION},", 1)
        else:
            flags = f"{flags} {_EXTRA}{_FUSION}"
    if "xla_cpu_prefer_vector_width" not in flags:
        flags += " --xla_cpu_prefer_vector_width=512"
    return flags.strip()


def require_dtype(name: str, dtype) -> np.dtype:
    """`dtype` as a numpy floating dtype that JAX will honour, or a clear error.

    With 64-bit mode off JAX silently computes float64 requests in float32; jaxfish
    refuses instead, naming the switch.
    """
    try:
        dt = np.dtype(dtype)
    except TypeError as err:
        raise TypeError(f"{name} must be a floating dtype, got {dtype!r}") from err
    if dt not in (np.dtype(np.float32), np.dtype(np.float64)):
        raise TypeError(f"{name} must be float32 or float64, got {dt}")
    if dt == np.float64:
        require_x64(f"{name}=float64", alternative=f"pass {name}=jnp.float32")
    return dt


def require_x64(what: str, *, alternative: str | None = None) -> None:
    """Refuse to compute `what` in float64 while JAX's 64-bit mode is off (JAX would
    silently compute it in float32): the one precision error of the package."""
    if not jax.config.read("jax_enable_x64"):
        raise ValueError(
            f"{what} needs JAX's 64-bit mode, which is off: call jaxfish.configure() (or "
            "jax.config.update('jax_enable_x64', True)) before any computation"
            + ("" if alternative is None else f", or {alternative}")
        )

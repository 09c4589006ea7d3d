"""Stability maps: the spectral abscissa of the ideal loop over dense parameter grids.

`jf.spectral_abscissa` builds `closed_loop_matrix` and calls LAPACK's `geev` once per
matrix, about 14 us per 6x6 matrix on one CPU core (6.5 s for a 256 x 256 x 7 grid).
Here no matrix is formed: the characteristic polynomial of `A_c + D F - B C` follows
exactly from the loop's transfer-function pieces,

    det(sI - H) = d1 d2 dP + (n1 d2 + n2 d1) nP,

(pathway `n1/d1`, oscillator `n2/d2`, Pade delay `nP/dP`: the open-loop poles times
`1 + L(s)`), and its roots come from a batched Aberth-Ehrlich iteration written
elementwise over the batch, so XLA fuses it into one loop that runs in cache on
chunks of polynomials, chunks sharded over the CPU devices. Aberth converges cubically
from a circle of starting points (15-25 iterations for these polynomials); the rare
polynomial that has not converged after `max_iter` iterations (a near-multiple root)
is recomputed with LAPACK, so the result always matches `numpy.linalg.eigvals`.
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, PartitionSpec
from jaxtyping import Array, Bool, Complex, Float

from .._batching import batch_shape, take_flat_array, take_where
from .._frequency import closed_loop_matrix
from .._limits import check_points
from .._model import TrackingModel
from .._types import AnyArray
from .._validation import (
    as_float_array,
    check_devices as validate_devices,
    check_finite,
    check_int,
    check_nonnegative,
    check_positive,
)

# The TrackingModel fields a map may run over; `k4`, `zeta` only build the default
# internal model, so they are axes only when the model has no explicit one.
_PATHWAY_FIELDS = ("k1", "k2", "k3", "tau")
_OSCILLATOR_FIELDS = ("k4", "zeta")
_MODEL_FIELDS = ("k1", "k2", "k3", "k4", "zeta", "tau")


def characteristic_polynomial(model: TrackingModel, omega) -> Float[Array, "... m"]:
    """Coefficients of `det(sI - closed_loop_matrix(model, omega))`, lowest power first.

    The polynomial is monic of degree `model.num_states`, formed from the blocks of
    `model.loop()` (`Loop.characteristic_polynomial`); the fields of `model` and `omega`
    (rad/s; a last axis of `n` frequencies for an internal model of `n > 1`) broadcast
    against each other (no vmap: everything is elementwise).
    """
    return model.loop().characteristic_polynomial(jnp.asarray(omega, dtype=model.k1.dtype))


def polynomial_roots(
    coeffs: Float[AnyArray, "... m"], *, max_iter: int = 100, tol: float = 1e-12
) -> tuple[Complex[Array, "... m-1"], Bool[Array, ...]]:
    """All roots of monic real polynomials by the Aberth-Ehrlich iteration.

    **Arguments:**

    - `coeffs`: coefficients, lowest power first, leading (last) coefficient 1.
    - `max_iter`: iteration cap; `tol`: stop once every root of the batch moves by less
      than `tol` relative to its modulus (one more cubic step then lands at rounding).

    **Returns:**

    `(roots, converged)`: roots `(..., m-1)` complex and a per-polynomial flag.
    """
    n = coeffs.shape[-1] - 1
    cdtype = jnp.complex128 if coeffs.dtype == jnp.float64 else jnp.complex64
    c = [coeffs[..., k].astype(cdtype) for k in range(n + 1)]
    # Start on a circle of the Fujiwara radius scale, rotated off the real axis so that
    # conjugate pairs separate at once.
    radius = jnp.max(jnp.abs(coeffs[..., :-1]) ** (1.0 / (n - np.arange(n))), axis=-1)
    z0 = tuple(
        radius.astype(cdtype) * complex(np.exp(1j * (2 * np.pi * k / n + 0.4))) for k in range(n)
    )

    def horner(x):
        p, dp = c[n] + 0 * x, 0 * x
        for k in range(n - 1, -1, -1):
            dp = dp * x + p
            p = p * x + c[k]
        return p, dp

    def body(state):
        i, z, _ = state
        new, change = [], jnp.zeros(coeffs.shape[:-1], coeffs.dtype)
        # 1 / (z_a - z_b) is antisymmetric: one division per pair.
        inv = {(a, b): 1.0 / (z[a] - z[b]) for a in range(n) for b in range(a + 1, n)}
        for a in range(n):
            p, dp = horner(z[a])
            repel = sum(inv[(a, b)] if a < b else -inv[(b, a)] for b in range(n) if b != a)
            # The Aberth step (p/p') / (1 - (p/p') repel), with one division.
            step = p / (dp - p * repel)
            new.append(z[a] - step)
            change = jnp.maximum(change, jnp.abs(step) / (jnp.abs(z[a]) + 1e-300))
        return i + 1, tuple(new), change

    def cond(state):
        i, _, change = state
        return (i < max_iter) & (jnp.max(change) > tol)

    init = (0, z0, jnp.full(coeffs.shape[:-1], jnp.inf, coeffs.dtype))
    _, z, change = jax.lax.while_loop(cond, body, init)
    ok = (change <= tol) & jnp.all(jnp.isfinite(jnp.stack(z, -1)), axis=-1)
    return jnp.stack(z, axis=-1), ok


@functools.cache
def _abscissa_program(devices: tuple, chunk: int, max_iter: int):
    """Jitted: flat coefficients (d * k * chunk, m) -> (abscissa, converged), sharded."""

    def per_device(coeffs):
        def one_chunk(cc):
            roots, ok = polynomial_roots(cc, max_iter=max_iter)
            return jnp.max(roots.real, axis=-1), ok

        a, ok = jax.lax.map(one_chunk, coeffs.reshape(-1, chunk, coeffs.shape[-1]))
        return a.reshape(-1), ok.reshape(-1)

    if len(devices) == 1:
        return jax.jit(per_device)
    spec = PartitionSpec("lanes")
    mesh = Mesh(np.array(devices), ("lanes",))
    return jax.jit(
        jax.shard_map(per_device, mesh=mesh, in_specs=spec, out_specs=(spec, spec), check_vma=False)
    )


def _check_omega(model, omega) -> tuple[int, tuple[int, ...]]:
    """`(n, shape)`: the model's number of frequencies and the broadcast batch shape of
    the model and `omega` (whose last axis holds the `n` frequencies when `n > 1`)."""
    n = model.internal().num_frequencies
    if n > 1 and omega.shape[-1:] != (n,):
        raise ValueError(
            f"omega must have a last axis of {n} frequencies (the model's internal_model "
            f"has {n}), got shape {omega.shape}"
        )
    omega_batch = omega.shape if n == 1 else omega.shape[:-1]
    try:
        shape = tuple(np.broadcast_shapes(batch_shape(model), omega_batch))
    except ValueError:
        raise ValueError(
            f"omega of shape {omega.shape} does not broadcast against the model's batch "
            f"shape {batch_shape(model)}"
        ) from None
    return n, shape


def spectral_abscissa_batched(
    model: TrackingModel,
    omega,
    *,
    method: str = "roots",
    chunk_size: int = 2048,
    max_iter: int = 100,
    devices=None,
) -> Float[Array, ...]:
    """`jf.spectral_abscissa(model, omega)` for large batches, fast.

    Works for every composition of `model.loop()` (any internal model): the
    characteristic polynomial comes from the loop's blocks
    (`Loop.characteristic_polynomial`), the reference from `closed_loop_matrix`.

    **Arguments:**

    - `model`: a `jf.TrackingModel` (any `internal_model`) whose batch shape, the
      internal model's batched fields included, broadcasts against `omega`.
    - `omega`: the internal model's frequencies in rad/s (>= 0): any shape for one
      frequency; for an internal model of `n > 1` frequencies a last axis of `n` (as
      in `closed_loop_matrix`).
    - `method`: `"roots"` (characteristic polynomial + batched Aberth-Ehrlich, default)
      or `"eigvals"` (`closed_loop_matrix` + LAPACK per matrix, the reference).
    - `chunk_size`: polynomials per fused iteration (sized to stay in cache).
    - `max_iter`: Aberth iteration cap; polynomials not converged by then are
      recomputed with LAPACK.
    - `devices`: devices to shard over (default: all local devices).

    **Returns:**

    The largest real part of the eigenvalues, shape the broadcast batch shape of the
    model and `omega` (without the frequency axis of `n > 1`), computed in blocks of
    `BLOCK_POINTS` systems gathered from the fields' own axes (the batch is never
    broadcast whole); a batch whose result cannot fit is a `ValueError` giving its size.
    """
    if not isinstance(model, TrackingModel):
        raise TypeError(f"model must be a jf.TrackingModel, got {type(model).__name__}")
    omega = as_float_array("omega")(omega)
    check_nonnegative("omega", omega)
    if method not in ("roots", "eigvals"):
        raise ValueError(f"method must be 'roots' or 'eigvals', got {method!r}")
    check_int("chunk_size", chunk_size, 8)
    check_int("max_iter", max_iter, 1)
    devices = check_devices(devices)
    n_freq, shape = _check_omega(model, omega)
    n = check_points(
        "spectral_abscissa_batched", zip(_dimension_names(len(shape)), shape), BYTES_PER_POINT
    )
    omega = jnp.asarray(omega, dtype=model.k1.dtype)
    core = () if n_freq == 1 else (n_freq,)
    d = len(devices)
    # Blocks of at most BLOCK_POINTS systems, each gathered from the fields' own axes (no
    # broadcast of the whole batch), so memory is the result plus one block. (Padding
    # small batches to one size would save compilations, but the Aberth loop runs until
    # its whole chunk converges: other chunks, other last bits of the roots.)
    first = min(n, BLOCK_POINTS)
    per_device = -(-first // d)
    chunk = min(chunk_size, -(-per_device // 8) * 8)
    block = -(-first // (d * chunk)) * d * chunk
    absc = np.empty(n)
    for lo in range(0, n, block):
        idx = np.arange(lo, min(lo + block, n))
        if method == "eigvals":
            mats = _gathered(model, omega, shape, idx, len(core), idx.size, matrices=True)
            absc[idx] = np.asarray(jnp.max(jnp.linalg.eigvals(mats).real, axis=-1))
            continue
        # The last block is padded by repeating its last system: the same shapes, the
        # same compiled programs, for every block.
        coeffs = _gathered(model, omega, shape, idx, len(core), block, matrices=False)
        check_finite("model", coeffs)
        a, ok = _abscissa_program(devices, chunk, max_iter)(coeffs)
        a, ok = np.array(a[: idx.size]), np.asarray(ok[: idx.size])
        if not ok.all():
            # Near-multiple roots converge only linearly: hand the few stragglers to LAPACK
            # (their matrices built by one program per power-of-two count).
            bad = idx[~ok]
            size = max(8, 1 << int(bad.size - 1).bit_length())
            mats = np.asarray(_gathered(model, omega, shape, bad, len(core), size, matrices=True))
            a[~ok] = np.linalg.eigvals(mats[: bad.size]).real.max(axis=-1)
        absc[idx] = a
    return jnp.asarray(absc.reshape(shape))


def _gathered(model, omega, shape, idx, core_ndim: int, size: int, *, matrices: bool):
    """The characteristic polynomials `(size, m)` (or the closed-loop matrices) of the
    systems at the flat indices `idx` of the batch `shape`, padded to `size` by repeating
    the last, gathered and built in one compiled program."""
    idx = np.concatenate([idx, np.full(size - idx.size, idx[-1])])
    where = tuple(jnp.asarray(w) for w in np.unravel_index(idx, shape)) if shape else ()
    return _gather_program(model, omega, where, shape, size, core_ndim, matrices)


@functools.partial(jax.jit, static_argnums=(3, 4, 5, 6))
def _gather_program(model, omega, where, shape, size, core_ndim, matrices):
    part_model = take_where(model, shape, where, size)
    part_omega = take_flat_array(omega, shape, where, size, core_ndim)
    if matrices:
        return closed_loop_matrix(part_model, part_omega)
    coeffs = characteristic_polynomial(part_model, part_omega)
    return jnp.broadcast_to(coeffs, part_omega.shape[:1] + coeffs.shape[-1:])


# Systems per block of `spectral_abscissa_batched` (coefficients of a block: a few tens
# of MB), and the bytes a map holds per point at once (the result in numpy and in JAX,
# and `stability_map`'s broadcast of it).
BLOCK_POINTS = 2**18
BYTES_PER_POINT = 24


def _dimension_names(ndim: int) -> list[str]:
    return [f"axis {k}" for k in range(ndim)]


def check_devices(devices) -> tuple:
    """`devices` checked (see `_validation.check_devices`); default all local devices."""
    checked = validate_devices(devices)
    return tuple(jax.local_devices()) if checked is None else checked


def whole_shares(chunk_size: int, devices: tuple) -> int:
    """`chunk_size` rounded up to a multiple of `len(devices)`: every device's share of a
    sharded chunk has the same number of lanes."""
    return -(-chunk_size // len(devices)) * len(devices)


class StabilityMap(eqx.Module):
    """The spectral abscissa of the ideal loop on a cartesian grid.

    `abscissa` has shape `tuple(len(v) for v in axes.values())` (axes in the order
    given); negative means Hurwitz (Prop. 2's assumption), `-abscissa` is `lambda`.
    `names` are the axis names (fields of `TrackingModel`, or the internal model's
    frequencies in Hz: `freq_hz`, or `freq_hz_1, ..., freq_hz_n` for `n > 1`).
    """

    abscissa: Float[Array, ...]
    axes: dict[str, Float[Array, " _"]]
    names: tuple[str, ...] = eqx.field(static=True)

    @property
    def hurwitz(self) -> Bool[Array, ...]:
        return self.abscissa < 0

    def save(self, path) -> str:
        """Write `abscissa` and every axis to one `.npz` file (read with `numpy.load`)."""
        path = str(path)
        np.savez(
            path,
            allow_pickle=False,  # numbers and strings only
            abscissa=np.asarray(self.abscissa),
            names=np.array(self.names),
            **{f"axis_{k}": np.asarray(v) for k, v in self.axes.items()},
        )
        return path if path.endswith(".npz") else path + ".npz"


def _frequency_axes(n: int) -> tuple[str, ...]:
    """The frequency axes of a map of a loop of `n` frequencies (Hz)."""
    return ("freq_hz",) if n == 1 else tuple(f"freq_hz_{i + 1}" for i in range(n))


def stability_map(
    model: TrackingModel | None = None,
    *,
    method: str = "roots",
    chunk_size: int = 2048,
    devices=None,
    **axes,
) -> StabilityMap:
    """The spectral abscissa over the cartesian product of 1-D `axes`.

    Works for every composition of `model.loop()`: the internal model is the model's
    explicit `internal_model` if it has one (its own fields, e.g. per-oscillator gains,
    are kept), else `jf.DampedOscillator(k4, zeta)`.

    **Arguments:**

    - `model`: a single `jf.TrackingModel` (no batch axes); fields not on an axis keep
      its values (default `TrackingModel()`).
    - `axes`: one or more named 1-D arrays, in the order of the map's axes:
        - `TrackingModel` fields: `k1, k2, k3, tau` always; `k4, zeta` only for a model
          without an explicit `internal_model` (with one the loop does not use them, so
          an axis over them is refused).
        - the internal model's frequencies in Hz (> 0), all required: `freq_hz` for
          one frequency (the oscillator tuned to the stimulus), `freq_hz_1, ...,
          freq_hz_n` (one per oscillator) for an internal model of `n > 1`.

      E.g. `stability_map(freq_hz=f, k4=k, zeta=z)` for a `(len(f), len(k), len(z))`
      map, or `stability_map(model, freq_hz_1=f1, freq_hz_2=f2)` for a model with
      `internal_model=jf.MultiOscillator(2, ...)`.
    - `method`, `chunk_size`, `devices`: as in `spectral_abscissa_batched`.

    **Returns:**

    A `StabilityMap` whose `names` and `axes` are the given axes, in their order. The map
    is computed in blocks of `BLOCK_POINTS` systems; a map whose result cannot fit (more
    than half the machine's memory at `BYTES_PER_POINT` bytes a point) is refused with a
    `ValueError` naming its axes and their sizes before anything is built.
    """
    model = TrackingModel() if model is None else model
    if not isinstance(model, TrackingModel):
        raise TypeError(f"model must be a jf.TrackingModel, got {type(model).__name__}")
    if batch_shape(model):
        raise ValueError(
            f"model has batch shape {batch_shape(model)}: stability_map maps one system "
            "over its axes; give the values to vary as axes"
        )
    explicit = model.internal_model is not None
    n = model.internal().num_frequencies
    freq_names = _frequency_axes(n)
    fields = _PATHWAY_FIELDS if explicit else _MODEL_FIELDS
    if not axes:
        raise ValueError("stability_map needs at least one axis, e.g. k4=..., zeta=...")
    values = {}
    for i, (name, v) in enumerate(axes.items()):
        if explicit and name in _OSCILLATOR_FIELDS:
            raise ValueError(
                f"axis {name!r}: the model has an explicit internal_model, which the loop "
                f"uses instead of the TrackingModel field {name}; set the internal "
                "model's own fields instead (one map per internal model)"
            )
        if name not in fields + freq_names:
            hint = ""
            if name.startswith("freq_hz"):
                hint = f" (the model's internal model has {n} frequencies)"
            raise ValueError(f"unknown axis {name!r}: use one of {fields + freq_names}{hint}")
        v = np.asarray(v, dtype=float)
        if v.ndim != 1 or v.size == 0:
            raise ValueError(f"axis {name!r} must be a non-empty 1-D array, got shape {v.shape}")
        check_finite(name, v)
        shape = [1] * len(axes)
        shape[i] = v.size
        values[name] = jnp.asarray(v.reshape(shape))
    # Refused before any model or coefficient is built for it.
    check_points("stability_map", [(k, np.size(v)) for k, v in values.items()], BYTES_PER_POINT)
    missing = [f for f in freq_names if f not in values]
    if missing:
        raise ValueError(
            "stability_map needs the internal model's frequencies: give "
            + ", ".join(f"{f}=[...]" for f in missing)
            + " as an axis (one value for a single map)"
        )
    freqs = [values.pop(f) for f in freq_names]
    for name, f in zip(freq_names, freqs):
        check_positive(name, f)
    if n == 1:
        omega = 2.0 * np.pi * freqs[0]
    else:
        omega = 2.0 * np.pi * jnp.stack(jnp.broadcast_arrays(*freqs), axis=-1)
    grid_model = TrackingModel(
        *(values.get(f, getattr(model, f)) for f in _MODEL_FIELDS),
        pade_order=model.pade_order,
        internal_model=model.internal_model,
    )  # validates the values
    absc = spectral_abscissa_batched(
        grid_model, omega, method=method, chunk_size=chunk_size, devices=devices
    )
    full = tuple(np.asarray(v).size for v in axes.values())
    return StabilityMap(
        jnp.broadcast_to(absc, full),
        {k: jnp.asarray(np.asarray(v, dtype=float)) for k, v in axes.items()},
        tuple(axes),
    )

"""Linear analysis of the ideal loop: frequency response, closed-loop matrix, stability."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, Complex, Float

from ._batching import batch_shape, broadcast_module
from ._model import TrackingModel
from ._types import ArrayInput
from ._validation import as_float_array, check_finite, check_nonnegative, check_positive


def _check_model(model):
    if not isinstance(model, TrackingModel):
        raise TypeError(f"model must be a jf.TrackingModel, got {type(model).__name__}")


def _check_batch(model, name, x):
    """The model's batch shape and the shape of `x` must broadcast (`ValueError` naming `x`)."""
    try:
        jnp.broadcast_shapes(batch_shape(model), jnp.shape(x))
    except ValueError:
        raise ValueError(
            f"{name} of shape {jnp.shape(x)} does not broadcast against the model's batch "
            f"shape {batch_shape(model)}"
        ) from None


def frequency_response(model: TrackingModel, freq_hz: ArrayInput) -> Complex[Array, ...]:
    """Closed-loop response `r1 -> y` of the ideal loop, `L / (1 + L)` at `s = j 2 pi f`.

    At each frequency the oscillator is tuned to that frequency (as after the
    identifier has converged) and the delay is the model's Pade approximation. The
    model's fields broadcast against `freq_hz`.

    **Arguments:**

    - `model`: a `jf.TrackingModel` (fields of any broadcastable batch shape).
    - `freq_hz`: stimulus frequencies in Hz, > 0.

    **Returns:**

    The complex response, shape the broadcast of the model's batch and `freq_hz`. An
    undamped oscillator (`zeta = 0`) has an infinite loop gain at its own frequency, so
    the response there is exactly 1 (the internal-model principle), not `inf / inf`.
    """
    _check_model(model)
    loop = model.loop()
    if loop.num_frequencies != 1:
        raise ValueError(
            f"model's internal_model has {loop.num_frequencies} frequencies: "
            "frequency_response tunes one oscillator to each frequency; use "
            "model.loop().closed_loop_response(s, omegas) for a loop of several"
        )
    freq_hz = as_float_array("freq_hz")(freq_hz)
    if freq_hz.size == 0:
        raise ValueError("freq_hz must not be empty")
    check_positive("freq_hz", freq_hz)
    _check_batch(model, "freq_hz", freq_hz)
    w = 2.0 * jnp.pi * jnp.asarray(freq_hz, dtype=model.k1.dtype)
    s = jax.lax.complex(jnp.zeros_like(w), w)
    # From the blocks' numerators and denominators as N / (D + N): with zeta = 0 the
    # oscillator's denominator vanishes at s = j w, where L itself is inf.
    return loop.closed_loop_response(s, w)


def _over_batch(fn, model: TrackingModel, omega, n: int):
    """Apply the one-system `fn(model, omega)` over the broadcast batch of model and omega
    (`omega` has a last axis of `n` frequencies when `n > 1`)."""
    omega = jnp.asarray(omega)
    core = () if n == 1 else (n,)
    omega_batch = omega.shape[: omega.ndim - len(core)]
    shape = jnp.broadcast_shapes(batch_shape(model), omega_batch)
    if not shape:
        return fn(model, omega)
    flat_model = jax.tree_util.tree_map(
        lambda x: x.reshape((-1,) + x.shape[len(shape) :]), broadcast_module(model, shape)
    )
    flat_omega = jnp.broadcast_to(omega, shape + core).reshape((-1, *core))
    out = jax.vmap(fn)(flat_model, flat_omega)
    return out.reshape(shape + out.shape[1:])


def closed_loop_matrix(model: TrackingModel, omega: ArrayInput) -> Float[Array, "... n n"]:
    """`A_c + D F - B C` of `model.loop()` with the internal model at `omega` (rad/s);
    batched over broadcast axes. For a model whose `internal_model` has `n > 1`
    frequencies, `omega` has a last axis of length `n`."""
    _check_model(model)
    omega = as_float_array("omega")(omega)
    check_nonnegative("omega", omega)
    n = model.loop().num_frequencies
    if n > 1 and omega.shape[-1:] != (n,):
        raise ValueError(
            f"omega must have a last axis of {n} frequencies (the model's internal_model "
            f"has {n}), got shape {omega.shape}"
        )
    _check_batch(model, "omega", omega[..., 0] if n > 1 else omega)
    return _over_batch(lambda m, w: m.closed_loop_matrix(w), model, omega, n)


def spectral_abscissa(model: TrackingModel, omega: ArrayInput) -> Float[Array, ...]:
    """Largest real part of the eigenvalues of `closed_loop_matrix(model, omega)`.

    Negative means the ideal loop is Hurwitz (the assumption of the paper's Prop. 2);
    `-spectral_abscissa` is the decay rate `lambda` of its slowest mode. `omega` as in
    `closed_loop_matrix`.
    """
    mats = closed_loop_matrix(model, omega)
    check_finite("model", mats)
    return jnp.max(jnp.linalg.eigvals(mats).real, axis=-1)

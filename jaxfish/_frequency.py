"""Linear analysis of the ideal loop: frequency response, closed-loop matrix, stability."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jaxtyping import Array, Complex, Float

from ._batching import batch_shape, broadcast_module
from ._blocks import as_complex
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
    freq_hz = as_float_array("freq_hz")(freq_hz)
    if freq_hz.size == 0:
        raise ValueError("freq_hz must not be empty")
    check_positive("freq_hz", freq_hz)
    _check_batch(model, "freq_hz", freq_hz)
    w = 2.0 * jnp.pi * jnp.asarray(freq_hz, dtype=model.k1.dtype)
    s = jax.lax.complex(jnp.zeros_like(w), w)
    # L / (1 + L) as one ratio of polynomials, N / (D + N): with zeta = 0 the oscillator's
    # denominator vanishes at s = j w, where L itself is inf and L / (1 + L) would be NaN.
    cast = functools.partial(as_complex, like=s)
    k1, k2, k3, k4, zeta = (cast(getattr(model, f)) for f in ("k1", "k2", "k3", "k4", "zeta"))
    wc = cast(w)
    n1, d1 = k1 * s + k2, s * (s + k3)
    # Without an oscillator (k4 = 0) its vanishing denominator is no pole of L: drop it.
    d2 = jnp.where(k4 == 0, jnp.ones_like(s), s * s + 2.0 * zeta * wc * s + wc * wc)
    n_pade, d_pade = model.delay.polynomials()
    np_s = sum(cast(c) * s**k for k, c in enumerate(n_pade))
    dp_s = sum(cast(c) * s**k for k, c in enumerate(d_pade))
    num = (n1 * d2 + k4 * d1) * np_s
    return num / (d1 * d2 * dp_s + num)


def _over_batch(fn, model: TrackingModel, omega):
    """Apply the one-system `fn(model, omega)` over the broadcast batch of model and omega."""
    omega = jnp.asarray(omega)
    shape = jnp.broadcast_shapes(batch_shape(model), omega.shape)
    if not shape:
        return fn(model, omega)
    flat_model = jax.tree_util.tree_map(
        lambda x: x.reshape((-1,) + x.shape[len(shape) :]), broadcast_module(model, shape)
    )
    out = jax.vmap(fn)(flat_model, jnp.broadcast_to(omega, shape).reshape(-1))
    return out.reshape(shape + out.shape[1:])


def closed_loop_matrix(model: TrackingModel, omega: ArrayInput) -> Float[Array, "... n n"]:
    """`A_c + D F - B C` with the oscillator at `omega` (rad/s); batched over broadcast axes."""
    _check_model(model)
    omega = as_float_array("omega")(omega)
    check_nonnegative("omega", omega)
    _check_batch(model, "omega", omega)
    return _over_batch(lambda m, w: m.closed_loop_matrix(w), model, omega)


def spectral_abscissa(model: TrackingModel, omega: ArrayInput) -> Float[Array, ...]:
    """Largest real part of the eigenvalues of `closed_loop_matrix(model, omega)`.

    Negative means the ideal loop is Hurwitz (the assumption of the paper's Prop. 2);
    `-spectral_abscissa` is the decay rate `lambda` of its slowest mode.
    """
    mats = closed_loop_matrix(model, omega)
    check_finite("model", mats)
    return jnp.max(jnp.linalg.eigvals(mats).real, axis=-1)

"""Steady-state gain and phase of a sampled response at a known frequency."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Complex, Float

from ._types import AnyArray


def steady_window(
    t1: Float[ArrayLike, ...],
    omega: Float[ArrayLike, ...],
    fraction: Float[ArrayLike, ""] = 0.5,
) -> Float[Array, ...]:
    """Start time of the window of whole stimulus periods ending at `t1` (elementwise; the
    sweep passes `fraction` as a traced scalar).

    The window holds the largest whole number of periods `2 pi / omega` that fits in
    the last `fraction` of `[0, t1]`, and at least one period.
    """
    period = 2.0 * jnp.pi / jnp.asarray(omega)
    n = jnp.maximum(jnp.floor(fraction * t1 / period), 1.0)
    return jnp.asarray(t1) - n * period


def phasor(
    ts: Float[AnyArray, " n"], signal: Float[AnyArray, " n"], omega, t_start
) -> Complex[Array, ""]:
    """Least-squares complex amplitude `c` of `signal ~ Im(c exp(j omega t)) + offset`.

    Only samples with `t >= t_start` count. For `signal = G sin(omega t + p)`,
    `c = G exp(j p)`, so the ratio of two phasors is the complex gain between them.
    """
    w = (ts >= t_start).astype(signal.dtype)
    basis = jnp.stack([jnp.sin(omega * ts), jnp.cos(omega * ts), jnp.ones_like(ts)], -1)
    bw = basis * w[:, None]
    coef = jnp.linalg.solve(bw.T @ basis, bw.T @ signal)
    # a sin + b cos = Im((a + j b) exp(j omega t)).
    return jax.lax.complex(coef[0], coef[1])

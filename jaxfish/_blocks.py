"""The two controller-plant pathways of the tracking loop, in state-space form.

Both take the sensory error `e` as input. Each gives its dynamics on a state tuple
(elementwise, so one system and a batch of lanes run the same code), its state-space
matrices `(A, B, C)` (strictly proper, so no feedthrough) and its transfer function, so
the simulation, the closed-loop matrix and the frequency response share the pieces.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Complex, Float

from ._interfaces import AbstractInternalModel
from ._validation import as_float_array, check_broadcast, check_finite, check_nonnegative


def as_complex(x: ArrayLike, like: ArrayLike) -> Array:
    """`x` cast to the complex dtype of `like` (explicit, as strict dtype promotion requires)."""
    return jnp.asarray(x).astype(jnp.asarray(like).dtype)


def polymul(a: list, b: list) -> list:
    """Product of two polynomials given as coefficient lists, lowest power first (entries
    are elementwise arrays or floats, so a batch multiplies out in one pass)."""
    out = [0.0] * (len(a) + len(b) - 1)
    for i, x in enumerate(a):
        for j, y in enumerate(b):
            out[i + j] = out[i + j] + x * y
    return out


def polyadd(a: list, b: list) -> list:
    """Sum of two coefficient lists, lowest power first."""
    n = max(len(a), len(b))
    return [sum(p[k] for p in (a, b) if k < len(p)) for k in range(n)]


def polyval(coeffs: list, s: Array) -> Array:
    """`sum_k coeffs[k] s^k` (Horner), with the coefficients cast to the dtype of `s`."""
    out = as_complex(coeffs[-1], s) + 0 * s
    for c in coeffs[-2::-1]:
        out = out * s + as_complex(c, s)
    return out


class SecondOrderPathway(eqx.Module):
    """The second-order pathway `(k1 s + k2) / (s^2 + k3 s)`.

    State `z1 = [z11, z12]`: `z1' = [[0, 1], [0, -k3]] z1 + [0, 1] e`,
    `u1 = [k2, k1] z1`.
    """

    k1: Float[Array, "*#batch"] = eqx.field(converter=as_float_array("k1"))
    k2: Float[Array, "*#batch"] = eqx.field(converter=as_float_array("k2"))
    k3: Float[Array, "*#batch"] = eqx.field(converter=as_float_array("k3"))

    def __check_init__(self):
        for name in ("k1", "k2", "k3"):
            check_finite(name, getattr(self, name))
        check_broadcast("SecondOrderPathway", k1=self.k1, k2=self.k2, k3=self.k3)

    def derivative(self, z, e):
        """`z1'` for the state tuple `z = (z11, z12)` (elementwise)."""
        return z[1], -self.k3 * z[1] + e

    def output(self, z):
        return self.k2 * z[0] + self.k1 * z[1]

    def state_space(self):
        """`(A, B, C)` with `A` 2x2, `B` (2,), `C` (2,)."""
        zero, one = jnp.zeros_like(self.k3), jnp.ones_like(self.k3)
        a = jnp.stack([jnp.stack([zero, one]), jnp.stack([zero, -self.k3])])
        return a, jnp.stack([zero, one]), jnp.stack([self.k2, self.k1])

    def polynomials(self) -> tuple[list, list]:
        """`(num, den)` = `([k2, k1], [0, k3, 1])`, lowest power first."""
        zero, one = jnp.zeros_like(self.k3), jnp.ones_like(self.k3)
        return [self.k2, self.k1], [zero, self.k3, one]

    def transfer_parts(self, s: Complex[ArrayLike, ...]):
        """`(k1 s + k2, s (s + k3))` at `s`."""
        k1, k2, k3 = (as_complex(k, s) for k in (self.k1, self.k2, self.k3))
        return k1 * s + k2, s * (s + k3)

    def transfer(self, s: Complex[ArrayLike, ...]) -> Complex[Array, ...]:
        num, den = self.transfer_parts(s)
        return num / den


def _single_omega(omegas):
    """The one frequency of a one-oscillator block: a 1-tuple, or the array itself."""
    if isinstance(omegas, (tuple, list)):
        if len(omegas) != 1:
            raise ValueError(f"omegas must hold 1 frequency, got {len(omegas)}")
        return omegas[0]
    return omegas


class DampedOscillator(AbstractInternalModel):
    """The internal-model pathway `k4 / (s^2 + 2 zeta w s + w^2)`, tuned to a time-varying `w`.

    State `z2 = [z21, z22]`: `z2' = [[0, 1], [-w^2, -2 zeta w]] z2 + [0, 1] e`,
    `u2 = [k4, 0] z2`. The frequency `w` (rad/s) is an input, `omega_hat(t)` in the
    adaptive loop and `w0` in the ideal loop.
    """

    k4: Float[Array, "*#batch"] = eqx.field(converter=as_float_array("k4"))
    zeta: Float[Array, "*#batch"] = eqx.field(converter=as_float_array("zeta"))

    def __check_init__(self):
        check_finite("k4", self.k4)
        check_nonnegative("zeta", self.zeta)
        check_broadcast("DampedOscillator", k4=self.k4, zeta=self.zeta)

    @property
    def num_frequencies(self) -> int:
        return 1

    @property
    def num_states(self) -> int:
        return 2

    def derivative(self, z, e, omegas):
        """`z2'` for the state tuple `z = (z21, z22)` at frequency `omegas` (rad/s: a
        1-tuple or the frequency itself), elementwise."""
        w = _single_omega(omegas)
        return z[1], -(w * w) * z[0] - 2.0 * self.zeta * w * z[1] + e

    def output(self, z):
        return self.k4 * z[0]

    def state_space(self, omegas):
        """`(A, B, C)` at frequency `omegas` (rad/s: a 1-tuple or the frequency)."""
        w = jnp.asarray(_single_omega(omegas), dtype=self.zeta.dtype)
        zero, one = jnp.zeros_like(w), jnp.ones_like(w)
        a = jnp.stack([jnp.stack([zero, one]), jnp.stack([-(w * w), -2.0 * self.zeta * w])])
        return a, jnp.stack([zero, one]), jnp.stack([self.k4, zero])

    def polynomials(self, omegas) -> tuple[list, list]:
        """`(num, den)` = `([k4], [w^2, 2 zeta w, 1])`, lowest power first."""
        w = jnp.asarray(_single_omega(omegas), dtype=self.zeta.dtype)
        return [self.k4 + 0 * w], [w * w, 2.0 * self.zeta * w, jnp.ones_like(w)]

    def transfer_parts(self, s: Complex[ArrayLike, ...], omegas):
        """`(k4, s^2 + 2 zeta w s + w^2)` at `s`; with `k4 = 0` the denominator is 1: a
        zero-gain oscillator is no pole of the loop (its factor would cancel)."""
        k4, zeta, w = (as_complex(v, s) for v in (self.k4, self.zeta, _single_omega(omegas)))
        den = s * s + 2.0 * zeta * w * s + w * w
        return k4 + 0 * s, jnp.where(k4 == 0, jnp.ones_like(den), den)

    def transfer(self, s: Complex[ArrayLike, ...], omegas) -> Complex[Array, ...]:
        k4, zeta, w = (as_complex(v, s) for v in (self.k4, self.zeta, _single_omega(omegas)))
        return k4 / (s * s + 2.0 * zeta * w * s + w * w)

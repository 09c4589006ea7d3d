"""The closed tracking loop: second-order pathway + internal-model oscillator + delay."""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Complex, Float

from ._blocks import DampedOscillator, SecondOrderPathway
from ._pade import PadeDelay
from ._validation import as_float_array, check_broadcast, check_int


class TrackingModel(eqx.Module):
    """The closed loop of the adaptive-IMP model, for one system.

    With `e = ref - y`: `u = u1 + u2` from the second-order pathway
    `(k1 s + k2)/(s^2 + k3 s)` (states `z1`) and the damped oscillator
    `k4/(s^2 + 2 zeta w s + w^2)` (states `z2`) in parallel, both driven by `e`; the
    delay `exp(-tau s)` (Pade, states `v`) maps `u` to the fish position `y`. State
    `x = [z11, z12, z21, z22, v1, v2]`; `dx/dt = (A(w) + D F - B C) x + B ref`.

    **Arguments:**

    - `k1, k2, k3`: second-order pathway gains (1/s units with frequency in rad/s).
    - `k4`: oscillator gain.
    - `zeta`: oscillator damping ratio (>= 0).
    - `tau`: sensorimotor delay in seconds (> 0).
    - `pade_order`: order of the delay's Pade approximation (static; default 2, the
      paper's; the state then has `4 + pade_order` entries).

    The defaults are the lab's published second-order fit for fish "hope" at 210 lx
    (k1 = 3.037, k2 = 1.395, k3 = 2.297, tau = 0.0918 s) with k4 = 2, zeta = 0.1: a
    lightly damped oscillator that keeps the ideal loop Hurwitz at every frequency in
    0.05-2.05 Hz (spectral abscissa <= -0.027, <= -0.08 from 0.1 Hz up) and gives
    near-perfect single-sine tracking at low frequency (gain 1.00 and -2 deg at 0.1 Hz)
    that degrades above 0.5 Hz (0.88 and -35 deg at 0.55 Hz, 0.39 and -140 deg at 2.05
    Hz), as Roth et al. (2011) report for the fish.
    """

    k1: Float[Array, "*#batch"] = eqx.field(default=3.037, converter=as_float_array("k1"))
    k2: Float[Array, "*#batch"] = eqx.field(default=1.395, converter=as_float_array("k2"))
    k3: Float[Array, "*#batch"] = eqx.field(default=2.297, converter=as_float_array("k3"))
    k4: Float[Array, "*#batch"] = eqx.field(default=2.0, converter=as_float_array("k4"))
    zeta: Float[Array, "*#batch"] = eqx.field(default=0.1, converter=as_float_array("zeta"))
    tau: Float[Array, "*#batch"] = eqx.field(default=0.0918, converter=as_float_array("tau"))
    pade_order: int = eqx.field(default=2, static=True)

    def __check_init__(self):
        check_int("pade_order", self.pade_order, 1)
        # Building the blocks runs their checks, which name the offending field.
        for block in (self.pathway, self.oscillator, self.delay):
            del block
        names = ("k1", "k2", "k3", "k4", "zeta", "tau")
        check_broadcast("TrackingModel", **{k: getattr(self, k) for k in names})

    @property
    def pathway(self) -> SecondOrderPathway:
        return SecondOrderPathway(self.k1, self.k2, self.k3)

    @property
    def oscillator(self) -> DampedOscillator:
        return DampedOscillator(self.k4, self.zeta)

    @property
    def delay(self) -> PadeDelay:
        return PadeDelay(self.tau, self.pade_order)

    @property
    def num_states(self) -> int:
        return 4 + self.pade_order

    def output(self, x) -> Array:
        """Fish position `y = C x` for the state tuple `x` (elementwise)."""
        u = self.pathway.output(x[0:2]) + self.oscillator.output(x[2:4])
        return self.delay.output(x[4:], u)

    def derivative(self, x, ref, w) -> tuple[Array, ...]:
        """`dx/dt` for the state tuple `x`, the reference `ref` (the refuge position seen)
        and the oscillator frequency `w` (elementwise, so it also runs on lane batches)."""
        u = self.pathway.output(x[0:2]) + self.oscillator.output(x[2:4])
        e = ref - self.delay.output(x[4:], u)
        return (
            self.pathway.derivative(x[0:2], e)
            + self.oscillator.derivative(x[2:4], e, w)
            + self.delay.derivative(x[4:], u)
        )

    def matrices(self, w: Float[ArrayLike, ...]):
        """The paper's `(A(w), B, C, D, F)`, so that `dx/dt = (A + D F - B C) x + B ref`."""
        a1, b1, c1 = self.pathway.state_space()
        a2, b2, c2 = self.oscillator.state_space(w)
        av, dv, cv, feed = self.delay.state_space()
        n = self.num_states
        dtype = a1.dtype
        a = jnp.zeros((n, n), dtype).at[0:2, 0:2].set(a1).at[2:4, 2:4].set(a2).at[4:, 4:].set(av)
        b = jnp.concatenate([b1, b2, jnp.zeros(n - 4, dtype)])
        d = jnp.concatenate([jnp.zeros(4, dtype), dv])
        f = jnp.concatenate([c1, c2, jnp.zeros(n - 4, dtype)])
        c = jnp.concatenate([feed * c1, feed * c2, cv])
        return a, b, c, d, f

    def closed_loop_matrix(self, w: Float[ArrayLike, ...]) -> Float[Array, "n n"]:
        """`A(w) + D F - B C` at oscillator frequency `w` (rad/s)."""
        a, b, c, d, f = self.matrices(w)
        return a + jnp.outer(d, f) - jnp.outer(b, c)

    def open_loop(
        self, s: Complex[ArrayLike, ...], w: Float[ArrayLike, ...]
    ) -> Complex[Array, ...]:
        """`L(s) = (pathway(s) + oscillator(s; w)) * pade(s)`."""
        return (self.pathway.transfer(s) + self.oscillator.transfer(s, w)) * self.delay.transfer(s)

"""The full adaptive-IMP system: exosystem, identifier, and the loop with estimates beside
the ideal loop.

The state is a flat tuple of arrays, `[s (2K), w (m), x (n), x_ideal (n)]` with `K`
stimulus components, `m = identifier.num_states` (3 for the paper's identifier:
`r_hat1, r_hat2, theta_hat`) and `n = loop.num_states` (6 for one oscillator and the
paper's second-order Pade delay), 17 entries for a single sine and the paper's model.
The vector field only talks to the blocks' interfaces (`AbstractStimulus`,
`AbstractIdentifier`, `Loop`), so every member of the family runs through it. Every
operation is elementwise, so the same function is the vector field of one trajectory
(scalar entries, used by `simulate` through diffrax) and of a batch of lanes (`(N,)`
entries and fields with a leading axis N, used by `sweep`), where XLA fuses it across
the batch.
"""

from __future__ import annotations

import diffrax
import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array

from ._interfaces import AbstractIdentifier
from ._model import Loop, TrackingModel
from ._stimulus import AbstractStimulus

State = tuple[Array, ...]


class Layout(eqx.Module):
    """Positions in the flat state for `k` stimulus components, an `m`-state identifier
    and an `n`-state loop."""

    k: int = eqx.field(static=True)
    m: int = eqx.field(static=True)
    n: int = eqx.field(static=True)

    @property
    def size(self) -> int:
        return 2 * self.k + self.m + 2 * self.n

    def split(self, y: State):
        """`(s, w, x, x_ideal)`, each a tuple."""
        i = 2 * self.k
        j = i + self.m
        return tuple(y[:i]), tuple(y[i:j]), tuple(y[j : j + self.n]), tuple(y[j + self.n :])

    def join(self, s, w, x, x_ideal) -> State:
        return tuple(s) + tuple(w) + tuple(x) + tuple(x_ideal)


def layout_of(loop: Loop, identifier: AbstractIdentifier, stimulus: AbstractStimulus) -> Layout:
    return Layout(stimulus.num_components, identifier.num_states, loop.num_states)


def check_composition(model: TrackingModel, identifier, stimulus) -> Loop:
    """The loop for `identifier` (host-side checks naming the arguments): the model's
    internal model must have the identifier's number of frequencies, and for `n > 1`
    the stimulus must have at least `n` components (the ideal loop is tuned to the `n`
    largest, `ideal_omegas`)."""
    n = identifier.num_frequencies
    loop = model.loop(n)
    if n > 1 and stimulus.num_components < n:
        raise ValueError(
            f"the identifier ({type(identifier).__name__}) estimates {n} frequencies but "
            f"the stimulus ({type(stimulus).__name__}) has {stimulus.num_components} "
            "components: the ideal loop is tuned to the stimulus's n largest components, "
            "so it needs at least n"
        )
    return loop


def ideal_omegas(stimulus: AbstractStimulus, n: int) -> State:
    """The ideal loop's frequencies (rad/s): `stimulus.ideal_omega` for one oscillator; for
    `n > 1` the frequencies of the stimulus's `n` components of largest amplitude (the
    first such if tied; all of them when it has exactly `n`), in ascending order."""
    if n == 1:
        return (stimulus.ideal_omega,)
    w, a, _ = stimulus.components()
    largest = jnp.argsort(-jnp.abs(a), axis=-1, stable=True)[..., :n]
    w = jnp.sort(jnp.take_along_axis(w, largest, axis=-1), axis=-1)
    return tuple(w[..., i] for i in range(n))


def initial_state(model, identifier, stimulus, theta0, r_hat0, x0=None, x_ideal0=None) -> State:
    """The initial state. `theta0`, `r_hat0` as the identifier reads them (see its
    `initial_state`); `x0`, `x_ideal0` are sequences of loop-state entries (default
    zeros)."""
    loop = model if isinstance(model, Loop) else model.loop(identifier.num_frequencies)
    s0 = stimulus.initial_state()
    dtype = jnp.result_type(s0[0])
    zeros = tuple(jnp.zeros_like(s0[0]) for _ in range(loop.num_states))
    x0 = zeros if x0 is None else tuple(x0[i] for i in range(len(x0)))
    x_ideal0 = zeros if x_ideal0 is None else tuple(x_ideal0[i] for i in range(len(x_ideal0)))
    for name, v in (("x0", x0), ("x_ideal0", x_ideal0)):
        if len(v) != loop.num_states:
            raise ValueError(f"{name} must have {loop.num_states} entries, got {len(v)}")
    r_hat0 = tuple(jnp.asarray(r_hat0[i], dtype) for i in range(2))
    w0 = identifier.initial_state(stimulus.output(s0), jnp.asarray(theta0, dtype), r_hat0)
    return layout_of(loop, identifier, stimulus).join(s0, w0, x0, x_ideal0)


def vector_field(y: State, args) -> State:
    """`dy/dt` of the whole system; `args = (loop, identifier, stimulus, cache)` with
    `cache = identifier.precompute()`."""
    loop, identifier, stimulus, cache = args
    lay = layout_of(loop, identifier, stimulus)
    s, w, x, x_ideal = lay.split(y)
    r = stimulus.output(s)
    return lay.join(
        stimulus.derivative(s),
        identifier.state_derivative(w, r, cache),
        loop.derivative(x, identifier.reference(w, r), identifier.omegas(w)),
        loop.derivative(x_ideal, r[0], ideal_omegas(stimulus, loop.num_frequencies)),
    )


def array_vector_field(t, y: Array, args) -> Array:
    """`vector_field` on a stacked `(size,)` state, as diffrax's `ODETerm` wants it."""
    del t  # autonomous: the stimulus is generated by its exosystem states
    return jnp.stack(vector_field(tuple(y[i] for i in range(y.shape[0])), args))


def stack_omegas(omegas: State) -> Array:
    """Frequencies as one array: the array itself for one, last axis `n` for `n > 1`."""
    return omegas[0] if len(omegas) == 1 else jnp.stack(omegas, -1)


def observe(loop: Loop, identifier, stimulus, y: State) -> dict:
    """Named signals of a state (tuples stacked on the last axis). `r_hat` and
    `theta_hat` are NaN for an identifier that has no such state."""
    s, w, x, x_ideal = layout_of(loop, identifier, stimulus).split(y)
    r = stimulus.output(s)
    y_fish, y_ideal = loop.output(x), loop.output(x_ideal)
    named = identifier.observables(w)
    nan = jnp.full_like(r[0], jnp.nan)
    r_hat = named.get("r_hat", (nan, nan))
    return dict(
        r=jnp.stack(r, -1),
        r_hat=jnp.stack(r_hat, -1),
        theta_hat=named.get("theta_hat", nan),
        omega_hat=stack_omegas(identifier.omegas(w)),
        identifier_state=jnp.stack(w, -1),
        x=jnp.stack(x, -1),
        x_ideal=jnp.stack(x_ideal, -1),
        y=y_fish,
        y_ideal=y_ideal,
        e=identifier.reference(w, r) - y_fish,
        e_ideal=r[0] - y_ideal,
    )


def saved_states(sol: diffrax.Solution) -> Array:
    """`sol.ys` of a solve whose state is one array: diffrax types `ys` as optional (it is
    `None` when nothing is saved), and every solve here saves through its `SaveAt`.

    **Arguments:**

    - `sol`: the solution of `diffrax.diffeqsolve`.

    **Returns:**

    The saved states, an array with the time axis first.
    """
    if sol.ys is None:
        raise ValueError("sol saved no states: the solve's SaveAt asked for none")
    return sol.ys

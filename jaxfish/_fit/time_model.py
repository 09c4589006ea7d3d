"""The tracking loop driven by a recorded refuge trajectory, in periodic steady state.

The identifier of the adaptive-IMP model assumes a single sine, so recorded sum-of-sines trials
(the LIMBS data) are simulated without it: the linear loop `dx/dt = A_cl x + B ref(t)`,
`y = C x`, built from [`jaxfish.TrackingModel.matrices`][] with either the second-order pathway
and Pade delay alone (k4 = 0; the oscillator states are dropped) or the full loop with the
oscillator frozen at a chosen frequency.

The refuge enters as a periodic natural cubic spline through its 25 Hz samples (scipy, computed
once from the concrete data; relative error about 2e-4 at 2.05 Hz). A LIMBS trial is one whole
period (20 s) of a stimulus whose components are all multiples of 0.05 Hz, recorded with the fish
in steady state, so the loop is compared in its periodic steady state: the rest solution `x0(t)`
(one `diffrax.diffeqsolve` over the period, `x0(0) = 0`) plus the free response
`exp(A_cl t) x_p` with `x_p = (I - exp(A_cl T))^-1 x0(T)`, which makes `x(0) = x(T)`. No samples
are skipped; the slowest closed-loop mode of hope at 210 lx decays at only 0.28 / s, so starting
at rest would spoil the first 10 s.
"""

from __future__ import annotations

import functools

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import scipy.interpolate
from jaxtyping import Array, Float

from .._model import TrackingModel
from .._system import saved_states
from .._types import AnyArray

PATHWAY_NAMES = ("k1", "k2", "k3", "tau")
OSCILLATOR_NAMES = PATHWAY_NAMES + ("k4", "zeta")


def periodic_spline(refuge_x: np.ndarray, sample_hz: float) -> tuple[np.ndarray, tuple]:
    """Knots (S+1,) and diffrax cubic coefficients `(d, c, b, a)`, each (S, *batch), of the
    periodic cubic splines through the samples of `refuge_x` (*batch, S) (the period closes at
    t = S / fs)."""
    n = refuge_x.shape[-1]
    ts = np.arange(n + 1) / sample_hz
    closed = np.concatenate([refuge_x, refuge_x[..., :1]], axis=-1)
    spline = scipy.interpolate.CubicSpline(ts, closed, axis=-1, bc_type="periodic")
    # scipy's c[m] (S, *batch) multiplies (t - t_i)^(3 - m); diffrax wants (d, c, b, a) in the
    # same order: cubic, square, linear, constant.
    coeffs = tuple(np.ascontiguousarray(spline.c[m]) for m in range(4))
    return ts, coeffs


def loop_system(
    params: Float[AnyArray, " P"], omega: Float[AnyArray, "*n"] | None, pade_order: int = 2
):
    """`(A_cl, B, C)` of the loop for `params` = (k1, k2, k3, tau[, k4, zeta]), assembled from
    the blocks' state spaces (pathway, the internal model if `omega` is given, Pade delay
    of order `pade_order`), states in the model's order.

    `omega` (rad/s) is `None`, one frequency (the oscillator of the paper frozen there) or
    an `(n,)` array: the model's internal model for `n` frequencies
    (`TrackingModel.internal(n)`, n oscillators sharing k4 and zeta), frozen at them. The
    controller blocks run in parallel on the error `e = ref - y` and sum to `u`; the
    delay maps `u` to `y = C_v v + feed u`. Without the internal model its states are left
    out (with k4 = 0 they never reach the output)."""
    model = TrackingModel(params[0], params[1], params[2], 0.0, 0.0, params[3], pade_order)
    blocks = [model.pathway.state_space()]
    if omega is not None:
        omega = jnp.asarray(omega)
        n = 1 if omega.ndim == 0 else omega.shape[0]
        omega = omega.reshape(()) if n == 1 else omega  # one frequency: the paper's oscillator
        internal = TrackingModel(
            params[0], params[1], params[2], params[4], params[5], params[3], pade_order
        ).internal(n)
        blocks.append(internal.state_space(omega))
    a_v, d_v, c_v, feed = model.delay.state_space()
    a_p = jax.scipy.linalg.block_diag(*(a for a, _, _ in blocks))
    b_p = jnp.concatenate([b for _, b, _ in blocks])
    c_p = jnp.concatenate([c for _, _, c in blocks])
    acl = jnp.block(
        [[a_p - feed * jnp.outer(b_p, c_p), -jnp.outer(b_p, c_v)], [jnp.outer(d_v, c_p), a_v]]
    )
    b = jnp.concatenate([b_p, jnp.zeros_like(d_v)])
    return acl, b, jnp.concatenate([feed * c_p, c_v])


def _vector_field(t, x, args):
    acl, b, spline = args  # (N, n, n), (N, n), refuge (N, trials) at t
    return jnp.einsum("kij,kjt->kit", acl, x) + b[:, :, None] * spline.evaluate(t)[:, None, :]


def _rest_solution(acl, b, ts, coeffs, substeps, solver, adjoint):
    """States (S+1, N, n, trials) at the knots, started at rest.

    Every dataset and trial shares the knots, so all of them form one ODE on an
    (N, n, trials) state instead of a vmap of solves (a vmapped diffeqsolve compiled 2-4x
    slower here); `substeps` fixed steps per sample interval keep every step inside one
    cubic piece of the refuge.
    """
    n_steps = (ts.shape[0] - 1) * substeps
    if adjoint is None:
        # A checkpoint per step (the state is small). The default online checkpointing
        # (checkpoints=None) with SaveAt(ts) gives gradients wrong by ~0.5-1% when ts is a
        # compile-time constant under jit (diffrax 0.7.2; see tests/test_fit_time.py).
        adjoint = diffrax.RecursiveCheckpointAdjoint(checkpoints=n_steps + 8)
    spline = diffrax.CubicInterpolation(ts, coeffs)
    y0 = jnp.zeros(b.shape + coeffs[0].shape[-1:], b.dtype)
    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(_vector_field),
        solver,
        t0=ts[0],
        t1=ts[-1],
        dt0=(ts[-1] - ts[0]) / n_steps,
        y0=y0,
        args=(acl, b, spline),
        saveat=diffrax.SaveAt(ts=ts),
        stepsize_controller=diffrax.ConstantStepSize(),
        adjoint=adjoint,
        max_steps=n_steps + 8,
    )
    return saved_states(sol)


def periodic_response(
    params: Float[AnyArray, "N P"],
    ts: Float[AnyArray, " knots"],
    coeffs: tuple,
    *,
    omega=None,
    substeps: int,
    solver: diffrax.AbstractSolver,
    adjoint: diffrax.AbstractAdjoint | None,
    pade_order: int = 2,
) -> Float[Array, "N trials knots-1"]:
    """Periodic steady-state fish position `y` at the S = knots - 1 sample times, for N
    parameter sets, each driving its own trials (`coeffs` (S, N, trials) from
    `periodic_spline`). `adjoint` None: `RecursiveCheckpointAdjoint` with one checkpoint
    per step."""
    acl, b, c = jax.vmap(lambda p: loop_system(p, omega, pade_order))(params)
    period = ts[-1] - ts[0]
    rest = _rest_solution(acl, b, ts, coeffs, substeps, solver, adjoint)  # (S+1, N, n, trials)
    eye = jnp.eye(acl.shape[-1], dtype=acl.dtype)
    # The Pade states are scaled by tau^n, so A_cl * period has a large norm for n >= 3:
    # jax's default limit of 16 squarings would return NaN there.
    expm = jax.vmap(functools.partial(jax.scipy.linalg.expm, max_squarings=48))
    # x_p makes x(0) = x(T): the periodic solution is the rest solution plus a free response.
    x_p = jnp.linalg.solve(eye - expm(acl * period), rest[-1])
    step = expm(acl * (ts[1] - ts[0]))

    def advance(h, _):
        return jnp.einsum("kij,kjt->kit", step, h), h

    _, free = jax.lax.scan(advance, x_p, None, length=ts.shape[0] - 1)  # (S, N, n, trials)
    return jnp.einsum("kn,sknt->kts", c, rest[:-1] + free)

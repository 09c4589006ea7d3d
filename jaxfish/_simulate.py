"""`simulate`: one trajectory of the adaptive-IMP model with diffrax."""

from __future__ import annotations

import diffrax
import equinox as eqx
import jax.numpy as jnp
import jax.tree_util as jtu
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from ._batching import require_single
from ._config import require_dtype
from ._identifier import AdaptiveIdentifier
from ._model import TrackingModel
from ._steady_state import phasor, steady_window
from ._stimulus import AbstractStimulus
from ._system import array_vector_field, initial_state, observe
from ._validation import check_finite, check_positive, is_concrete

DEFAULT_THETA0 = -((2.0 * np.pi * 0.1) ** 2)


class Trajectory(eqx.Module):
    """Signals of one simulated trajectory, sampled at `ts` (time axis first).

    `r`, `r_hat` are `(n, 2)`; `x`, `x_ideal` are `(n, 6)`; the rest `(n,)`.
    `omega_ref` is the stimulus frequency of the ideal loop (rad/s); `num_steps` the
    solver's step count; `success` whether the solver finished.
    """

    ts: Float[Array, " n"]
    r: Float[Array, "n 2"]
    r_hat: Float[Array, "n 2"]
    theta_hat: Float[Array, " n"]
    omega_hat: Float[Array, " n"]
    x: Float[Array, "n s"]
    x_ideal: Float[Array, "n s"]
    y: Float[Array, " n"]
    y_ideal: Float[Array, " n"]
    e: Float[Array, " n"]
    e_ideal: Float[Array, " n"]
    omega_ref: Float[Array, ""]
    num_steps: Int[Array, ""]
    success: Bool[Array, ""]

    @property
    def l(self) -> Float[Array, "n s"]:  # noqa: E743
        """`l = x - x_ideal`, the deviation from the loop with perfect information."""
        return self.x - self.x_ideal

    def convergence_time(self, band: float = 0.02) -> Float[Array, ""]:
        """First sample time from which `|omega_hat - omega_ref| <= band * omega_ref` holds
        to the end (`inf` if the last sample is outside the band)."""
        outside = jnp.abs(self.omega_hat - self.omega_ref) > band * self.omega_ref
        idx = jnp.arange(self.ts.shape[0])
        last_out = jnp.max(jnp.where(outside, idx, -1))
        n = self.ts.shape[0]
        return jnp.where(last_out == n - 1, jnp.inf, self.ts[jnp.clip(last_out + 1, 0, n - 1)])

    def steady_state(self, fraction: float = 0.5) -> dict[str, Array]:
        """Gain and phase (deg) of `y` and `y_ideal` relative to `r1` at `omega_ref`,
        over the whole stimulus periods in the last `fraction` of the run."""
        t_start = steady_window(self.ts[-1], self.omega_ref, fraction)
        ref = phasor(self.ts, self.r[:, 0], self.omega_ref, t_start)
        out = {}
        for name, sig in (("", self.y), ("_ideal", self.y_ideal)):
            h = phasor(self.ts, sig, self.omega_ref, t_start) / ref
            out["gain" + name] = jnp.abs(h)
            out["phase_deg" + name] = jnp.degrees(jnp.angle(h))
        return out


def _cast(tree, dtype):
    def cast(x):
        if eqx.is_array(x) and jnp.issubdtype(x.dtype, jnp.floating):
            return x.astype(dtype)
        return x

    return jtu.tree_map(cast, tree)


def _check_types(model, identifier, stimulus):
    for name, value, cls in (
        ("model", model, TrackingModel),
        ("identifier", identifier, AdaptiveIdentifier),
        ("stimulus", stimulus, AbstractStimulus),
    ):
        if not isinstance(value, cls):
            raise TypeError(f"{name} must be a jf.{cls.__name__}, got {type(value).__name__}")


def default_ts(t1) -> Array:
    """100 samples per second over `[0, t1]`, both ends included."""
    return jnp.linspace(0.0, t1, int(round(100 * float(t1))) + 1)


def _check_ts(ts, t1):
    if jnp.ndim(ts) != 1 or jnp.shape(ts)[0] < 1:
        raise ValueError(f"ts must be a non-empty 1-D array, got shape {jnp.shape(ts)}")
    check_finite("ts", ts)
    if is_concrete(ts) and is_concrete(t1):
        v = np.asarray(ts)
        if np.any(np.diff(v) <= 0) or v[0] < 0 or v[-1] > float(t1) * (1 + 1e-12):
            raise ValueError("ts must be strictly increasing within [0, t1]")


def _vector(name, value, n, dtype):
    value = jnp.zeros(n, dtype) if value is None else jnp.asarray(value, dtype)
    if value.shape != (n,):
        raise ValueError(f"{name} must have shape ({n},), got {value.shape}")
    check_finite(name, value)
    return value


def make_controller(solver, stepsize_controller, rtol, atol, dt0):
    """The step-size controller: adaptive PID for embedded solvers, constant steps otherwise."""
    if stepsize_controller is not None:
        return stepsize_controller
    if isinstance(solver, diffrax.AbstractAdaptiveSolver):
        return diffrax.PIDController(rtol=rtol, atol=atol)
    if dt0 is None:
        raise ValueError(f"dt0 is required with the fixed-step solver {type(solver).__name__}")
    return diffrax.ConstantStepSize()


@eqx.filter_jit
def _solve(model, identifier, stimulus, y0, t1, ts, solver, controller, dt0, max_steps, adjoint):
    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(array_vector_field),
        solver,
        t0=0.0,
        t1=t1,
        dt0=dt0,
        y0=y0,
        args=(model, identifier, stimulus, identifier.P),
        saveat=diffrax.SaveAt(ts=ts),
        stepsize_controller=controller,
        max_steps=max_steps,
        adjoint=adjoint,
        throw=False,
    )
    sig = observe(model, identifier, stimulus, tuple(sol.ys[:, i] for i in range(y0.shape[0])))
    ok = sol.result == diffrax.RESULTS.successful
    return sig, sol.stats["num_steps"], ok


def simulate(
    model: TrackingModel,
    identifier: AdaptiveIdentifier,
    stimulus: AbstractStimulus,
    *,
    t1,
    ts=None,
    theta0=DEFAULT_THETA0,
    r_hat0=(0.0, 0.0),
    x0=None,
    x_ideal0=None,
    rtol: float = 1e-8,
    atol: float = 1e-10,
    solver: diffrax.AbstractSolver | None = None,
    stepsize_controller: diffrax.AbstractStepSizeController | None = None,
    dt0=None,
    max_steps: int = 200_000,
    adjoint: diffrax.AbstractAdjoint | None = None,
    dtype=jnp.float64,
) -> Trajectory:
    """Simulate the adaptive-IMP model (identifier + closed loop + ideal loop) on `[0, t1]`.

    **Arguments:**

    - `model`, `identifier`, `stimulus`: one system each (for a batch use `jf.sweep`,
      or `jax.vmap` over this function).
    - `t1`: end time in seconds.
    - `ts`: sample times in `[0, t1]`; default 100 per second, both ends included.
    - `theta0`: initial `theta_hat` (default `-(2 pi 0.1)^2`, i.e. 0.1 Hz).
    - `r_hat0`: initial state estimate; `x0`, `x_ideal0`: initial loop states (zeros).
    - `rtol`, `atol`: tolerances of the default adaptive controller.
    - `solver`: a diffrax solver, default `diffrax.Tsit5()`; fixed-step solvers need `dt0`.
    - `stepsize_controller`, `dt0`, `max_steps`, `adjoint`: passed to `diffrax.diffeqsolve`
      (default adjoint: `RecursiveCheckpointAdjoint`, i.e. reverse-mode through the solver).
    - `dtype`: floating dtype of the computation (float64 by default; float32 for speed).

    **Returns:**

    A `Trajectory`. Under `jax.jit`/`jax.vmap` a failed solve is reported through
    `Trajectory.success` (and NaNs); called directly, it raises `RuntimeError`.
    """
    dtype = require_dtype("dtype", dtype)
    _check_types(model, identifier, stimulus)
    for name, module in (("model", model), ("identifier", identifier), ("stimulus", stimulus)):
        require_single(name, module)
    check_positive("t1", t1)
    ts = default_ts(t1) if ts is None else jnp.asarray(ts)
    _check_ts(ts, t1)
    check_finite("theta0", theta0)
    if np.ndim(theta0) != 0:
        raise ValueError(f"theta0 must be a scalar, got shape {np.shape(theta0)}")
    n = model.num_states
    y0_parts = (
        _vector("r_hat0", r_hat0, 2, dtype),
        _vector("x0", x0, n, dtype),
        _vector("x_ideal0", x_ideal0, n, dtype),
    )
    solver = diffrax.Tsit5() if solver is None else solver
    controller = make_controller(solver, stepsize_controller, rtol, atol, dt0)
    adjoint = diffrax.RecursiveCheckpointAdjoint() if adjoint is None else adjoint
    model, identifier, stimulus = _cast((model, identifier, stimulus), dtype)
    theta0 = jnp.asarray(theta0, dtype)
    y0 = jnp.stack(initial_state(model, identifier, stimulus, theta0, *y0_parts))
    t1 = jnp.asarray(t1, dtype)
    sig, steps, ok = _solve(
        model,
        identifier,
        stimulus,
        y0,
        t1,
        ts.astype(dtype),
        solver,
        controller,
        dt0,
        max_steps,
        adjoint,
    )
    if is_concrete(ok) and not bool(ok):
        raise RuntimeError(
            f"the ODE solve did not finish ({int(steps)} steps; max_steps={max_steps}): "
            "raise max_steps or loosen rtol/atol"
        )
    return Trajectory(
        ts=ts.astype(dtype), omega_ref=stimulus.ideal_omega, num_steps=steps, success=ok, **sig
    )

"""The per-chunk computation of a sweep: integrate every lane and reduce it to metrics.

Each lane runs from 0 to `t1` with its own adaptive steps (`runge_kutta.integrate`), landing
a step on `t_w`, the start of the steady-state window `[t_w, t1]`, which holds a whole
number of stimulus periods. In the window the state is augmented with quadratures of `y r1`,
`y r2/w0` and `e^2` (and the same for the ideal loop), so that gain, phase and RMS error
are exact integrals of the continuous solution (no sampling). The convergence time of
`omega_hat` is tracked after every accepted step.

A lane stops early when its state leaves the divergence bound (`_divergence_bound`).
`finalize` checks each lane's ideal loop for being Hurwitz at the stimulus frequency and
masks failed lanes, once per chunk, so the result in memory and the rows on disk are the
same.
"""

from __future__ import annotations

import functools
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .._steady_state import steady_window
from .._stimulus import Sine
from .._sum_of_sines import unwrapped_phase_deg
from .._system import ideal_omegas, layout_of, stack_omegas, vector_field
from .._tolerance import amplitude_scale, state_scales
from .runge_kutta import STEP, Controller, Quadratures, SweepStatus, as_lanes, integrate

# A lane is `TRANSIENT`, not `OK`, when its ideal loop's slowest mode still holds more
# than this share of its initial size at the window's start, `exp(abscissa * t_w)`: a
# guard against windows that plainly hold the transient (the gain's error is of the
# order of this share times how strongly the start excites that mode), not a bound.
STEADY_THRESHOLD = 0.5


class SweepSettings(eqx.Module):
    """Solver and metric settings shared by all lanes.

    `method` and `max_steps` are static (they change the program); the numbers are
    arrays, so changing `t1`, a tolerance or the controller's `safety`, `factormin`,
    `factormax` (default `runge_kutta.STEP`'s) reuses the compiled sweep.
    """

    t1: Float[Array, ""]
    rtol: Float[Array, ""]
    atol: Float[Array, ""]
    dt: Float[Array, ""]
    band: Float[Array, ""]
    window_fraction: Float[Array, ""]
    divergence_bound: Float[Array, ""]
    method: str = eqx.field(static=True)
    max_steps: int = eqx.field(static=True)
    safety: Float[Array, ""] = eqx.field(default=STEP.safety, converter=jnp.asarray)
    factormin: Float[Array, ""] = eqx.field(default=STEP.factormin, converter=jnp.asarray)
    factormax: Float[Array, ""] = eqx.field(default=STEP.factormax, converter=jnp.asarray)
    engine: str = eqx.field(static=True, default="xla")
    # The native kernel's OpenMP threads: no result depends on them (not in a store's
    # fingerprint).
    threads: int = eqx.field(static=True, default=1)


def num_quadratures(stimulus) -> int:
    """The window's quadratures: four per stimulus component (`y` and `y_ideal` against
    its sine and cosine), then `e^2` and `e_ideal^2`; see `_quadrature_rates`."""
    return 4 * stimulus.num_components + 2


def _quadrature_rates(y, args):
    """Integrands of the window quadratures, elementwise: for each component k, `y s1_k`,
    `y s2_k / w_k` (its `A_k sin` and `A_k cos` of the component's phase, the exosystem's
    states), the same for `y_ideal`, then `e^2` and `e_ideal^2`."""
    loop, identifier, stimulus, _ = args
    s, w, x, x_ideal = layout_of(loop, identifier, stimulus).split(y)
    r = stimulus.output(s)
    y_fish, y_ideal = loop.output(x), loop.output(x_ideal)
    omegas, _, _ = stimulus.components()
    k = len(s) // 2
    sines = tuple(s[:k])
    cosines = tuple(s[k + i] / omegas[..., i] for i in range(k))
    e, e_ideal = identifier.reference(w, r) - y_fish, r[0] - y_ideal
    return (
        tuple(y_fish * v for v in sines)
        + tuple(y_fish * v for v in cosines)
        + tuple(y_ideal * v for v in sines)
        + tuple(y_ideal * v for v in cosines)
        + (e * e, e_ideal * e_ideal)
    )


def _outside_band(y, args, band):
    """Whether any estimate is outside `band` (relative) of its ideal-loop frequency."""
    loop, identifier, stimulus, _ = args
    w = layout_of(loop, identifier, stimulus).split(y)[1]
    pairs = zip(identifier.omegas(w), ideal_omegas(stimulus, loop.num_frequencies))
    outside = [jnp.abs(est - w0) > band * w0 for est, w0 in pairs]
    return functools.reduce(jnp.logical_or, outside)


def _convergence_observer(args, band, n):
    def observe_step(t, y, t_conv):
        out = _outside_band(y[:n], args, band)
        # inf while outside the band; the first step end of the final inside-run.
        return jnp.where(out, jnp.inf, jnp.where(jnp.isinf(t_conv), t, t_conv))

    return observe_step


def _observe_lane(t, y, t_conv, observe_args):
    """The observer with its arguments explicit, for the native engine's code generator."""
    args, band = observe_args
    return _convergence_observer(args, band, len(y))(t, y, t_conv)


def _window_metrics(
    q: Float[Array, "Q N"], window, amplitudes: Float[Array, "N K"], freqs: Float[Array, "N K"]
):
    """Per-component gain/phase of y and y_ideal against r1 on a window of whole periods
    of every component, where `int s1_k^2 = int (s2_k/w_k)^2 = A_k^2 W / 2` and the
    components are orthogonal: the Fourier coefficients `y ~ a_k s1_k + b_k s2_k/w_k` give
    `gain_k = hypot(a_k, b_k)`, `phase_k = atan2(b_k, a_k)` (unwrapped across frequency,
    as `jf.unwrapped_phase_deg`). And RMS errors."""
    k = amplitudes.shape[-1]
    ee, eei = q[4 * k], q[4 * k + 1]
    norm = 2.0 / (amplitudes * amplitudes * window[:, None])

    def gain_phase(a, b):
        a, b = a.T, b.T
        return jnp.hypot(a, b) * norm, unwrapped_phase_deg(freqs, jax.lax.complex(a, b))

    gain, phase = gain_phase(q[:k], q[k : 2 * k])
    gain_i, phase_i = gain_phase(q[2 * k : 3 * k], q[3 * k : 4 * k])
    return dict(
        component_gain=gain,
        component_phase_deg=phase,
        component_gain_ideal=gain_i,
        component_phase_deg_ideal=phase_i,
        rms_error=jnp.sqrt(ee / window),
        rms_error_ideal=jnp.sqrt(eei / window),
    )


_GAIN_PHASE = ("gain", "phase_deg", "gain_ideal", "phase_deg_ideal")


def _divergence_bound(stimulus, y0, relative, n_frequencies: int):
    """Per-lane bound on `max_i |y_i|`: `relative` times the lane's own scale, the
    largest of 1, the stimulus size `sum_k |A_k| (1 + w_k)` (its exosystem states are
    `A sin` and `A w cos`), `prod_i (1 + w_i^2)` over the `n_frequencies` frequencies the
    identifier estimates (it bounds every coefficient of `prod_i (p + w_i^2)`, the states
    an n-frequency identifier converges to; `theta = -w0^2` for one) and `max_i |y0_i|`."""
    w, a, _ = stimulus.components()
    coefficients = functools.reduce(
        jnp.multiply, [1.0 + v * v for v in ideal_omegas(stimulus, n_frequencies)]
    )
    scale = jnp.maximum(jnp.sum(jnp.abs(a) * (1.0 + w), axis=-1), coefficients)
    scale = jnp.maximum(scale, jnp.max(jnp.abs(y0), axis=1))
    return relative * jnp.maximum(scale, 1.0)


def ideal_loop_matrices(loop, stimulus):
    """Each lane's ideal closed-loop matrix at its stimulus frequencies, `(N, n, n)`."""
    w = stack_omegas(ideal_omegas(stimulus, loop.num_frequencies))
    return jax.vmap(lambda m, w: m.closed_loop_matrix(w))(loop, w)


def finalize(out: dict) -> dict:
    """A chunk's raw results -> its rows: `ideal_abscissa` from the matrices (numpy's
    LAPACK, one matrix at a time, so a lane's value does not depend on its chunk, and no
    LAPACK call runs inside the devices' concurrent programs), the final status
    (`UNSTABLE` wherever the ideal loop is not Hurwitz, `TRANSIENT` where an `OK` lane's
    window starts before its transient has decayed, `STEADY_THRESHOLD`, else the
    solver's), `finite`, and NaN in every floating field of a lane that is not `OK`.
    Applied once per computed chunk, before the rows go to memory or to disk.

    A chunk of JAX arrays (a sweep of traced inputs, `sensitivity.run_traced`) is
    finalized in JAX, differentiably: a failed lane's values are multiplied by NaN, so
    its tangents are NaN too (a `where` would give them zero tangents)."""
    out = dict(out)
    mats = out.pop("ideal_loop_matrix")
    window_start = out.pop("window_start")
    xp = np if isinstance(mats, np.ndarray) else jnp
    abscissa = xp.max(xp.linalg.eigvals(mats).real, axis=-1).astype(mats.dtype)
    unstable = ~(abscissa < 0)  # NaN counts as not Hurwitz
    status = out.pop("status")
    transient = (status == int(SweepStatus.OK)) & ~(
        xp.exp(abscissa * window_start) <= STEADY_THRESHOLD
    )
    status = xp.where(transient, int(SweepStatus.TRANSIENT), status)
    status = xp.where(unstable, int(SweepStatus.UNSTABLE), status).astype(np.int32)
    ok = status == int(SweepStatus.OK)
    masked = {}
    for key, v in out.items():
        if np.issubdtype(v.dtype, np.floating):
            lane_ok = ok.reshape((-1,) + (1,) * (v.ndim - 1))
            if xp is np:
                v = np.where(lane_ok, v, np.nan).astype(v.dtype)
            else:
                v = v * jnp.where(lane_ok, 1.0, jnp.nan).astype(v.dtype)
        masked[key] = v
    masked.update(ideal_abscissa=abscissa, finite=ok, status=status)
    return masked


def run_chunk(model, identifier, stimulus, y0, settings: SweepSettings) -> dict[str, Array]:
    """Metrics for one chunk of lanes; modules and `y0` carry a leading lane axis."""
    n_lanes, n = y0.shape
    loop = model.loop(identifier.num_frequencies)
    args = (loop, identifier, stimulus, identifier.precompute())
    t1 = jnp.full((n_lanes,), settings.t1, y0.dtype)
    settings = jax.tree_util.tree_map(lambda x: x.astype(y0.dtype), settings)
    single = isinstance(stimulus, Sine)
    if single:
        t_w = steady_window(t1, stimulus.ideal_omega, settings.window_fraction)
    else:
        t_w = t1 * (1.0 - settings.window_fraction)
    observe_step = _convergence_observer(args, settings.band, n)
    lanes = as_lanes(y0)
    conv0 = jnp.where(_outside_band(lanes, args, settings.band), jnp.inf, 0.0).astype(y0.dtype)
    # One loop for the transient and the window: the quadratures start at t_w (one
    # compiled step instead of two; each lane lands a step on its t_w).
    common: dict[str, Any] = dict(
        rtol=settings.rtol,
        controller=Controller(settings.safety, settings.factormin, settings.factormax),
        atol=_state_atol(settings.atol, loop, identifier, stimulus),
        max_steps=settings.max_steps,
        bound=_divergence_bound(
            stimulus, y0, settings.divergence_bound, identifier.num_frequencies
        ),
        observed0=conv0,
        quadratures=Quadratures(t_w, _quadrature_rates, num_quadratures(stimulus)),
    )
    second = None
    if settings.engine == "native":
        from .native.engine import integrate_or_fallback

        second = integrate_or_fallback(
            vector_field, lanes, args, t1, method=settings.method, observe=_observe_lane,
            observe_args=(args, settings.band), threads=settings.threads, **common,
        )  # fmt: skip
    if second is None:
        second = integrate(
            vector_field,
            lanes,
            args,
            jnp.zeros_like(t1),
            t1,
            method=settings.method,
            dt=settings.dt,
            bound_states=n,  # the system's states, not the window's quadratures
            observe=observe_step,
            **common,
        )
    y_final = jnp.stack(second.y[:n], axis=1)
    q = jnp.stack(second.y[n:])
    out = _final_metrics(loop, identifier, stimulus, y_final, q, t1 - t_w, single)
    out.update(
        convergence_time=second.observed,
        num_steps=second.num_steps,
        num_rejected=second.num_rejected,
    )
    out.update(
        status=_undefined_metrics_fail(
            out, second.status, single, identifier, _lane_amplitudes(stimulus, n_lanes)
        ),
        ideal_loop_matrix=ideal_loop_matrices(loop, stimulus),
        window_start=t_w,
    )
    return out


def _undefined_metrics_fail(out, status, single, identifier, amplitudes):
    """A lane that finished but whose metrics are not all finite (e.g. the window's
    quadratures underflowed for a tiny amplitude) is `NONFINITE`, not `OK` with a NaN or
    inf beside numbers. Gain and phase count for single sines only (NaN by design
    otherwise), `theta_hat_final` / `r_hat_final` for identifiers that have them;
    `convergence_time` is inf by definition when `omega_hat` is outside its band at
    `t1`."""
    skip = {"convergence_time"} | (set() if single else set(_GAIN_PHASE))
    skip |= set(_ESTIMATES) - set(_estimates_of(identifier))
    finite = jnp.ones(status.shape, bool)
    for key, v in out.items():
        if key not in skip and jnp.issubdtype(v.dtype, jnp.floating):
            v = v.reshape(v.shape[0], -1)
            if key.startswith("component_"):
                # A component of zero amplitude has no response (NaN by design).
                v = jnp.where(amplitudes == 0, 0.0, v)
            finite &= jnp.all(jnp.isfinite(v), axis=1)
    ok = status == int(SweepStatus.OK)
    return jnp.where(ok & ~finite, int(SweepStatus.NONFINITE), status).astype(status.dtype)


def _state_atol(atol, loop, identifier, stimulus):
    """Each lane's absolute tolerance per state: `atol` times the state's own scale
    (`_tolerance.state_scales`: the refuge amplitude `A` for the signals, the
    identifier's for its states), and `A^2` for the window's quadratures (integrals of
    products of two signals), so a refuge in mm or in km is solved alike."""
    scales = state_scales(loop, identifier, stimulus)
    a = amplitude_scale(stimulus)
    scales = scales + (a * a,) * num_quadratures(stimulus)
    return tuple(atol * jnp.broadcast_to(v, a.shape) for v in scales)


# The final estimates an identifier may have, by the names of its observables.
_ESTIMATES = {"theta_hat_final": "theta_hat", "r_hat_final": "r_hat"}


def _estimates_of(identifier) -> tuple[str, ...]:
    state = tuple(jnp.zeros(()) for _ in range(identifier.num_states))
    named = identifier.observables(state)
    return tuple(k for k, v in _ESTIMATES.items() if v in named)


def _lane_amplitudes(stimulus, n_lanes: int) -> Array:
    """Each lane's component amplitudes, `(N, K)`."""
    return jnp.broadcast_to(stimulus.components()[1], (n_lanes, stimulus.num_components))


def _final_metrics(loop, identifier, stimulus, y_final, q, window, single):
    _, w, x, x_ideal = layout_of(loop, identifier, stimulus).split(as_lanes(y_final))
    x, x_ideal = (jnp.stack(v, axis=1) for v in (x, x_ideal))
    named = identifier.observables(w)
    nan = jnp.full_like(w[0], jnp.nan)
    out = dict(
        x_final=x,
        x_ideal_final=x_ideal,
        # NaN for an identifier without these states (by design, not a failure).
        theta_hat_final=named.get("theta_hat", nan),
        r_hat_final=jnp.stack(named.get("r_hat", (nan, nan)), axis=1),
        omega_hat_final=stack_omegas(identifier.omegas(w)),
        l_final=jnp.linalg.norm(x - x_ideal, axis=1),
    )
    amplitudes = _lane_amplitudes(stimulus, window.shape[0])
    freqs = jnp.broadcast_to(
        stimulus.components()[0], amplitudes.shape
    )  # rad/s: only their order matters here
    metrics = _window_metrics(q, window, amplitudes, freqs)
    for key in _GAIN_PHASE:
        # Gain and phase against r1 are defined for a single sine only.
        one = metrics["component_" + key][:, 0]
        metrics[key] = one if single else jnp.full_like(one, jnp.nan)
    out.update(metrics)
    return out

"""What happens when the paper's assumptions fail: measured, with an exact reference.

The identifier's error system (Prop. 1) is exactly linear and `T`-periodic,
`d/dt (dr, dtheta) = [[Am, M r(t)], [-gamma (P M r(t))^T, 0]] (dr, dtheta)`, because it
involves only the true `r(t)`: its decay rate `nu` is minus the largest Floquet
exponent, which `identifier_floquet_rate` computes from the monodromy matrix. It does
not depend on `theta_hat`'s sign (the clamp acts on `omega_hat`, outside the
identifier), on `theta0` or `r_hat0`; for small excitation it scales as
`gamma amplitude^2` (averaging), the "slow excitation" failure of a uniform rate.
"""

from __future__ import annotations

import functools

import diffrax
import jax
import jax.numpy as jnp
import numpy as np

from ._batching import batch_shape, broadcast_module
from ._identifier import AdaptiveIdentifier
from ._model import TrackingModel
from ._monte_carlo_result import fit_decay_rate
from ._simulate import DEFAULT_THETA0, simulate
from ._stability import spectral_abscissa_batched
from ._stimulus import Sine
from ._system import saved_states
from ._validation import as_float_array, check_int, check_positive


def _error_matrix(t, ident, stim, P):
    r1 = stim.amplitude * jnp.sin(stim.ideal_omega * t + stim.phase)
    a, g = ident.Am, ident.gamma
    zero = jnp.zeros_like(r1)
    return jnp.stack(
        [
            jnp.stack([a[0, 0], a[0, 1], zero]),
            jnp.stack([a[1, 0], a[1, 1], r1]),
            jnp.stack([-g * r1 * P[0, 1], -g * r1 * P[1, 1], zero]),
        ]
    )


def _floquet_one(ident, stim, pieces, rtol, atol):
    period = 2.0 * jnp.pi / stim.ideal_omega
    P = ident.P
    term = diffrax.ODETerm(lambda t, y, args: _error_matrix(t, ident, stim, P) @ y)

    def piece(carry, k):
        phi, log_scale = carry
        sol = diffrax.diffeqsolve(
            term,
            diffrax.Tsit5(),
            k * period / pieces,
            (k + 1) * period / pieces,
            period / (50 * pieces),
            phi,
            stepsize_controller=diffrax.PIDController(rtol=rtol, atol=atol),
            max_steps=100_000,
        )
        phi = saved_states(sol)[-1]
        norm = jnp.max(jnp.abs(phi))
        # Renormalise every piece: over a period a fast identifier decays by up to
        # exp(-50), and the monodromy's entries would fall below atol.
        return (phi / norm, log_scale + jnp.log(norm)), None

    (phi, log_scale), _ = jax.lax.scan(
        piece, (jnp.eye(3, dtype=period.dtype), 0.0), jnp.arange(pieces, dtype=period.dtype)
    )
    return phi, log_scale, period


@functools.cache
def _floquet_program(pieces: int, rtol: float, atol: float):
    return jax.jit(jax.vmap(lambda i, s: _floquet_one(i, s, pieces, rtol, atol)))


def identifier_floquet_rate(
    identifier: AdaptiveIdentifier,
    stimulus: Sine,
    *,
    pieces: int = 8,
    rtol: float = 1e-11,
    atol: float = 1e-13,
) -> np.ndarray:
    """The exact exponential rate `nu` of the identifier error (minus the largest Floquet
    exponent of its periodic linear error system), batched over the modules' axes.

    **Arguments:**

    - `identifier`: a `jf.AdaptiveIdentifier` without projection floor (the projected
      system is not linear).
    - `stimulus`: a `jf.Sine` (the system has the stimulus period).
    - `pieces`, `rtol`, `atol`: the period is integrated in `pieces` renormalised parts.

    **Returns:**

    `nu` (1/s), shape the broadcast batch shape.
    """
    if not isinstance(identifier, AdaptiveIdentifier) or identifier.omega_min is not None:
        raise TypeError("identifier must be a jf.AdaptiveIdentifier without omega_min")
    if not isinstance(stimulus, Sine):
        raise TypeError(f"stimulus must be a jf.Sine, got {type(stimulus).__name__}")
    check_int("pieces", pieces, 1)
    for name, v in (("rtol", rtol), ("atol", atol)):
        check_positive(name, as_float_array(name)(v))
    shape = tuple(np.broadcast_shapes(batch_shape(identifier), batch_shape(stimulus)))
    flat = [
        jax.tree_util.tree_map(
            lambda x: x.reshape((-1,) + x.shape[len(shape) :]), broadcast_module(m, shape)
        )
        for m in (identifier, stimulus)
    ]
    phi, log_scale, period = (np.asarray(v) for v in _floquet_program(pieces, rtol, atol)(*flat))
    rho = np.abs(np.linalg.eigvals(phi)).max(axis=-1)
    return (-(np.log(rho) + log_scale) / period).reshape(shape)


def amplitude_scaling(amplitudes, *, freq_hz: float = 0.55, identifier=None) -> dict:
    """`nu(amplitude)` from Floquet theory and the slope of `log nu` against
    `log amplitude` (2 for slow excitation: `nu ~ gamma amplitude^2`)."""
    amps = np.asarray(amplitudes, dtype=float)
    ident = AdaptiveIdentifier() if identifier is None else identifier
    nu = identifier_floquet_rate(ident, Sine(freq_hz, jnp.asarray(amps)))
    slope = np.polyfit(np.log(amps), np.log(nu), 1)[0]
    return {
        "freq_hz": freq_hz,
        "gamma": float(ident.gamma),
        "amplitudes": amps.tolist(),
        "nu": nu.tolist(),
        "nu_over_gamma_a2": (nu / (float(ident.gamma) * amps**2)).tolist(),
        "slope": float(slope),
    }


def _measure(
    model,
    ident,
    stim,
    *,
    t1,
    theta0=DEFAULT_THETA0,
    r_hat0=(0.5, -1.0),
    sample_hz=20.0,
    rtol=1e-10,
    atol=1e-12,
) -> dict:
    ts = np.linspace(0.0, t1, int(round(sample_hz * t1)) + 1)
    traj = simulate(
        model, ident, stim, t1=t1, ts=ts, theta0=theta0, r_hat0=r_hat0, rtol=rtol, atol=atol
    )
    w0 = float(stim.ideal_omega)
    err = np.sqrt(
        np.sum(np.asarray(traj.r_hat - traj.r) ** 2, -1) + (np.asarray(traj.theta_hat) + w0**2) ** 2
    )
    l_norm = np.linalg.norm(np.asarray(traj.l), axis=-1)
    th = np.asarray(traj.theta_hat)
    return dict(
        lam=-float(spectral_abscissa_batched(model, w0)),
        nu=fit_decay_rate(ts, err, floor=1e-10 * (1 + w0**2))[0],
        rate_l=fit_decay_rate(ts, l_norm, floor=1e-10)[0],
        rate_x_ideal=fit_decay_rate(ts, np.linalg.norm(np.asarray(traj.x_ideal), axis=-1))[0],
        theta_hat_max=float(th.max()),
        time_theta_hat_positive=float(np.sum(th > 0) / sample_hz),
        omega_hat_min=float(np.min(np.asarray(traj.omega_hat)[ts > 0])),
        convergence_time=float(traj.convergence_time()),
        final_abs_l=float(l_norm[-1]),
        final_omega_error=float(abs(float(traj.omega_hat[-1]) - w0)),
    )


def theta_positive_study(
    freq_hz: float = 0.55, *, omega_min_hz: float = 0.05, t1: float = 40.0
) -> dict:
    """The defaults at `freq_hz` from `theta0 = -(2 pi 0.1)^2`: `theta_hat > 0` in the
    transient (`omega_hat` clamped to 0) against the projection floor `omega_min`, and
    a floor above the stimulus frequency (where the projection blocks convergence)."""
    model, stim = TrackingModel(), Sine(freq_hz)
    out: dict[str, dict | float] = {"clamp": _measure(model, AdaptiveIdentifier(), stim, t1=t1)}
    for name, f_min in (("projection", omega_min_hz), ("floor_above_w0", 1.5 * freq_hz)):
        ident = AdaptiveIdentifier(omega_min=2.0 * np.pi * f_min)
        out[name] = {"omega_min_hz": f_min, **_measure(model, ident, stim, t1=t1)}
    out["abscissa_at_omega_hat_0"] = float(spectral_abscissa_batched(model, 0.0))
    return out


def non_hurwitz_study(
    freqs_hz=(0.25, 0.95, 1.45), *, k4: float = 32.0, zeta: float = 0.1, t1: float = 40.0
) -> dict:
    """The default gains with a strong oscillator (`k4`, `zeta`): Hurwitz at low
    frequency, not above ~0.5 Hz. Per frequency: the spectral abscissa and the measured
    rates of `|l|` and `|x_ideal|` (negative = growth)."""
    model = TrackingModel(k4=k4, zeta=zeta)
    return {
        "k4": k4,
        "zeta": zeta,
        "freqs_hz": list(freqs_hz),
        "cases": [
            {"freq_hz": f, **_measure(model, AdaptiveIdentifier(), Sine(f), t1=t1)}
            for f in freqs_hz
        ],
    }

"""When the paper's assumptions fail: the measurements behind `jaxfish stability`'s
`assumptions` section, as modules with named fields.

- `theta_positive_study`: the defaults from `theta0 = -(2 pi 0.1)^2` overshoot through
  `theta_hat > 0` (where `omega_hat` is clamped to 0), against a projection floor
  `omega_min` and a floor above the stimulus frequency (which blocks convergence).
- `amplitude_scaling`: the identifier's exact rate `nu` (Floquet) against the stimulus
  amplitude, and the slope of `log nu` against `log amplitude` (2 for slow excitation).
- `non_hurwitz_study`: a strong oscillator that makes the ideal loop non-Hurwitz above
  about 0.5 Hz, where `|l|` grows at the spectral abscissa.

Each case is simulated by `jf.simulate` (diffrax, tight tolerances) and its rates fitted
by `fit_decay_rate`, the Monte Carlo's window rule.
"""

from __future__ import annotations

import diffrax
import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .._identifier import AdaptiveIdentifier
from .._model import TrackingModel
from .._options import STABILITY_ATOL, STABILITY_RTOL, InitialState
from .._simulate import DEFAULT_THETA0, simulate
from .._stimulus import Sine
from .._validation import check_finite, check_positive, check_positive_scalar
from .floquet import identifier_floquet_rate
from .maps import spectral_abscissa_batched
from .monte_carlo_result import fit_decay_rate


class RateMeasurement(eqx.Module):
    """One loop simulated and measured (rates in 1/s, negative = growth).

    - `lam`: `-spectral_abscissa` of the ideal loop at the stimulus frequency.
    - `nu`, `rate_l`, `rate_x_ideal`: fitted decay rates of the identifier error
      `|(r_hat - r, theta_hat + w0^2)|`, of `|l|` and of `|x_ideal|`.
    - `theta_hat_max`, `time_theta_hat_positive` (s): how far and how long `theta_hat`
      went above 0; `omega_hat_min`: the smallest `omega_hat` after `t = 0` (rad/s).
    - `convergence_time` (s, inf if never), `final_abs_l`, `final_omega_error` (rad/s):
      `Trajectory.convergence_time()`, `|l(t1)|` and `|omega_hat(t1) - w0|`.
    """

    lam: float
    nu: float
    rate_l: float
    rate_x_ideal: float
    theta_hat_max: float
    time_theta_hat_positive: float
    omega_hat_min: float
    convergence_time: float
    final_abs_l: float
    final_omega_error: float


def measure_loop(
    model: TrackingModel,
    identifier,
    stimulus: Sine,
    *,
    t1: float,
    theta0: float = DEFAULT_THETA0,
    r_hat0=(0.5, -1.0),
    sample_hz: float = 20.0,
    rtol: float = STABILITY_RTOL,
    atol: float = STABILITY_ATOL,
) -> RateMeasurement:
    """Simulate one loop over `[0, t1]` (saved at `sample_hz`) and measure its rates."""
    ts = np.linspace(0.0, t1, int(round(sample_hz * t1)) + 1)
    traj = simulate(
        model,
        identifier,
        stimulus,
        t1=t1,
        ts=ts,
        initial=InitialState(theta0=theta0, r_hat0=r_hat0),
        stepsize_controller=diffrax.PIDController(rtol=rtol, atol=atol),
    )
    w0 = float(stimulus.ideal_omega)
    err = np.sqrt(
        np.sum(np.asarray(traj.r_hat - traj.r) ** 2, -1) + (np.asarray(traj.theta_hat) + w0**2) ** 2
    )
    l_norm = np.linalg.norm(np.asarray(traj.l), axis=-1)
    th = np.asarray(traj.theta_hat)
    return RateMeasurement(
        lam=-float(spectral_abscissa_batched(model, w0)),
        nu=float(fit_decay_rate(ts, err, floor=1e-10 * (1 + w0**2))[0]),
        rate_l=float(fit_decay_rate(ts, l_norm, floor=1e-10)[0]),
        rate_x_ideal=float(
            fit_decay_rate(ts, np.linalg.norm(np.asarray(traj.x_ideal), axis=-1))[0]
        ),
        theta_hat_max=float(th.max()),
        time_theta_hat_positive=float(np.sum(th > 0) / sample_hz),
        omega_hat_min=float(np.min(np.asarray(traj.omega_hat)[ts > 0])),
        convergence_time=float(traj.convergence_time()),
        final_abs_l=float(l_norm[-1]),
        final_omega_error=float(abs(float(traj.omega_hat[-1]) - w0)),
    )


class ThetaPositiveStudy(eqx.Module):
    """`theta_positive_study`'s three cases at `freq_hz`: `clamp` (the default
    identifier, `omega_hat` clamped to 0 while `theta_hat > 0`), `projection` (floor
    `omega_min_hz`) and `floor_above_w0` (floor `floor_above_w0_hz`, above the stimulus);
    `abscissa_at_omega_hat_0`: the frozen loop's spectral abscissa at `omega_hat = 0`."""

    freq_hz: float
    clamp: RateMeasurement
    projection: RateMeasurement
    omega_min_hz: float
    floor_above_w0: RateMeasurement
    floor_above_w0_hz: float
    abscissa_at_omega_hat_0: float


def theta_positive_study(
    freq_hz: float = 0.55, *, omega_min_hz: float = 0.05, t1: float = 40.0
) -> ThetaPositiveStudy:
    """The defaults at `freq_hz` (Hz) from `theta0 = -(2 pi 0.1)^2`: `theta_hat > 0` in
    the transient (`omega_hat` clamped to 0) against the projection floor `omega_min_hz`,
    and a floor at `1.5 freq_hz` (above the stimulus, where the projection blocks
    convergence), each simulated over `t1` s."""
    freq_hz, omega_min_hz, t1 = (
        _positive(name, v)
        for name, v in (("freq_hz", freq_hz), ("omega_min_hz", omega_min_hz), ("t1", t1))
    )
    model, stim = TrackingModel(), Sine(freq_hz)
    above = 1.5 * freq_hz

    def floor(f_min):
        return measure_loop(model, AdaptiveIdentifier(omega_min=2.0 * np.pi * f_min), stim, t1=t1)

    return ThetaPositiveStudy(
        freq_hz=freq_hz,
        clamp=measure_loop(model, AdaptiveIdentifier(), stim, t1=t1),
        projection=floor(omega_min_hz),
        omega_min_hz=omega_min_hz,
        floor_above_w0=floor(above),
        floor_above_w0_hz=above,
        abscissa_at_omega_hat_0=float(spectral_abscissa_batched(model, 0.0)),
    )


class AmplitudeScaling(eqx.Module):
    """`amplitude_scaling`'s result: the exact rate `nu` (1/s) at each of `amplitudes`,
    `nu / (gamma amplitude^2)`, and `slope`, the least-squares slope of `log nu` against
    `log amplitude` (2 for slow excitation)."""

    freq_hz: float
    gamma: float
    amplitudes: Float[Array, " a"]
    nu: Float[Array, " a"]
    nu_over_gamma_a2: Float[Array, " a"]
    slope: float


def amplitude_scaling(
    amplitudes, *, freq_hz: float = 0.55, identifier: AdaptiveIdentifier | None = None
) -> AmplitudeScaling:
    """`nu(amplitude)` from Floquet theory (`identifier_floquet_rate`) for a sine of
    `freq_hz` (Hz) and each of `amplitudes` (> 0, at least two), and the slope of
    `log nu` against `log amplitude` (2 for slow excitation: `nu ~ gamma amplitude^2`)."""
    check_finite("amplitudes", amplitudes)  # TypeError naming it for strings, None
    check_positive("amplitudes", amplitudes)
    amps = np.asarray(amplitudes, dtype=float)
    if amps.ndim != 1 or amps.size < 2:
        raise ValueError(f"amplitudes must be a 1-D array of >= 2 values, got shape {amps.shape}")
    freq_hz = _positive("freq_hz", freq_hz)
    ident = AdaptiveIdentifier() if identifier is None else identifier
    nu = np.asarray(identifier_floquet_rate(ident, Sine(freq_hz, jnp.asarray(amps))))
    gamma = float(ident.gamma)
    return AmplitudeScaling(
        freq_hz=freq_hz,
        gamma=gamma,
        amplitudes=jnp.asarray(amps),
        nu=jnp.asarray(nu),
        nu_over_gamma_a2=jnp.asarray(nu / (gamma * amps**2)),
        slope=float(np.polyfit(np.log(amps), np.log(nu), 1)[0]),
    )


class NonHurwitzStudy(eqx.Module):
    """`non_hurwitz_study`'s result: the oscillator (`k4`, `zeta`) and one
    `RateMeasurement` per frequency of `freqs_hz` (`cases`, in that order)."""

    k4: float
    zeta: float
    freqs_hz: tuple[float, ...]
    cases: tuple[RateMeasurement, ...]


def non_hurwitz_study(
    freqs_hz=(0.25, 0.95, 1.45), *, k4: float = 32.0, zeta: float = 0.1, t1: float = 40.0
) -> NonHurwitzStudy:
    """The default gains with a strong oscillator (`k4`, `zeta`): Hurwitz at low
    frequency, not above ~0.5 Hz. Per frequency of `freqs_hz` (Hz): the spectral abscissa
    and the measured rates of `|l|` and `|x_ideal|` (negative = growth)."""
    freqs = tuple(_positive("freqs_hz", f) for f in np.atleast_1d(freqs_hz))
    t1 = _positive("t1", t1)
    model = TrackingModel(k4=k4, zeta=zeta)  # checks k4, zeta
    return NonHurwitzStudy(
        k4=float(k4),
        zeta=float(zeta),
        freqs_hz=freqs,
        cases=tuple(measure_loop(model, AdaptiveIdentifier(), Sine(f), t1=t1) for f in freqs),
    )


def _positive(name: str, value) -> float:
    check_positive_scalar(name, value)  # TypeError / ValueError naming it
    check_finite(name, value)
    return float(value)

"""The words and JSON reports of `jaxfish stability` (command-line side only): why a Monte
Carlo sample misses Prop. 2's rate, the worst-case search and its check as JSON, and the
assumption-failure studies (the library's measurements assembled into reports)."""

from __future__ import annotations

from typing import Any

import jax.numpy as jnp
import numpy as np

from .._identifier import AdaptiveIdentifier
from .._model import TrackingModel
from .._options import STABILITY_ATOL, STABILITY_RTOL
from .._simulate import DEFAULT_THETA0, simulate
from .._stability.floquet import identifier_floquet_rate
from .._stability.maps import spectral_abscissa_batched
from .._stability.monte_carlo_result import (
    BASE_KEYS,
    MonteCarloResult,
    fit_decay_rate,
    two_mode_rate,
)
from .._stability.worst_case import PointCheck, WorstCaseResult
from .._stimulus import Sine
from .._sweep.runge_kutta import SweepStatus


def explain(row: dict, threshold: float) -> str:
    """Why a sample misses `rate >= threshold min(lambda, nu)` (measured causes)."""
    reasons = []
    lam, nu, rate = row["lam"], row["nu"], row["rate_l"]
    if row["theta_error_in_window"] > 0.05:
        reasons.append(
            f"pre-asymptotic: the identifier is slow (nu = {nu:.3g}/s, gamma A^2 = "
            f"{row['gamma'] * row['amplitude'] ** 2:.3g}) and at the start of the |l| fit "
            f"window |theta_hat - theta| / w0^2 is still {row['theta_error_in_window']:.2g}; "
            "|l| follows omega_hat - w0 nonlinearly there (the proof's A_p(t) ~ f(t) "
            "linearisation holds only once this is small), so its rate is still rising "
            "towards min(lambda, nu)"
        )
    if not (row["l_clean"] and row["nu_clean"]):
        reasons.append(
            f"no clean decay window within t1 = {row['t1_used']:g} s: fitted over "
            "the second half of the run"
        )
    model = two_mode_rate(lam, nu, row["l_t0"], row["l_t1"])
    if model < threshold * min(lam, nu) and rate >= 0.9 * model:
        reasons.append(
            f"lambda ~ nu (|lambda - nu| = {abs(lam - nu):.3g}): a resonant "
            f"two-mode response over the same window has rate {model:.3g} "
            f"(measured {rate:.3g}), a finite-window deficit of order 1/t"
        )
    exact = row.get("nu_floquet", np.nan)
    if np.isfinite(exact) and abs(nu / exact - 1) > 0.05:
        reasons.append(
            f"measured nu {nu:.3g} differs from the exact Floquet rate "
            f"{exact:.3g} (ratio with the exact nu: {row['ratio_exact']:.3g})"
        )
    if rate < 0:
        reasons.append("|l| still growing at the end of the run")
    return "; ".join(reasons) or "unexplained"


def sample_report(res: MonteCarloResult, i: int, before_extension: bool = False) -> dict:
    """`res.row(i)` with `reason`: why it misses the rate (for the measurement within the
    base `t1` if `before_extension`, with what the longer run measured)."""
    out = res.row(i)
    thr = float(res.threshold)
    if not before_extension:
        out["reason"] = explain(out, thr)
        return out
    base = {**out, **{k: out[k + "_base"] for k in BASE_KEYS if k + "_base" in out}}
    base["ratio_exact"] = base["rate_l"] / min(base["lam"], base["nu_floquet"])
    out["reason"] = explain(base, thr)
    if out["t1_used"] > base["t1_used"]:
        verdict = "meets" if out["meets"] else "still misses"
        out["reason"] += (
            f"; over t1 = {out['t1_used']:g} s the fit window is "
            f"{'clean' if out['l_clean'] and out['nu_clean'] else 'not clean'}"
            f", |l| rate {out['rate_l']:.4g} = {out['ratio']:.3f} "
            f"min(lambda, nu): {verdict}"
        )
    return out


def counterexample_reports(res: MonteCarloResult, before_extension: bool = False) -> list[dict]:
    """Every counterexample of `res` as `sample_report`."""
    return [
        sample_report(res, int(i), before_extension) for i in res.counterexamples(before_extension)
    ]


def _why_failed(status: int, t1: float, max_steps: int) -> str:
    if status == SweepStatus.MAX_STEPS:
        return f"t1={t1:g} s: the solve ran out of steps (max_steps={max_steps})"
    return f"t1={t1:g} s: the simulated signals are not finite (diverged)"


def check_report(check: PointCheck) -> dict:
    """A `PointCheck` as JSON values, with `error` (why it failed, or None) and
    `history` (one entry per horizon tried)."""
    f = lambda v: float(np.asarray(v))  # noqa: E731
    history: list[dict[str, Any]] = []
    error = None
    for j in range(np.asarray(check.horizons).size):
        t1, status = f(check.horizons[j]), int(check.horizon_status[j])
        if status != SweepStatus.OK:
            error = _why_failed(status, t1, int(check.horizon_max_steps[j]))
            history.append(dict(t1=t1, success=False, error=error))
            continue
        history.append(
            dict(
                t1=t1,
                success=True,
                nu=f(check.horizon_nu[j]),
                rate_l=f(check.horizon_rate_l[j]),
                ratio=f(check.horizon_ratio[j]),
                clean=bool(check.horizon_clean[j]),
            )
        )
    return dict(
        lam=f(check.lam),
        nu=f(check.nu),
        rate_l=f(check.rate_l),
        predicted=f(check.predicted),
        ratio=f(check.ratio),
        meets=bool(check.meets),
        nu_floquet=f(check.nu_floquet),
        nu_window=np.asarray(check.nu_window).tolist(),
        l_window=np.asarray(check.l_window).tolist(),
        clean=bool(check.clean),
        t1_used=f(check.t1_used),
        rtol=f(check.rtol),
        success=bool(check.success),
        error=error,
        convergence_time=f(check.convergence_time),
        theta_hat_max=f(check.theta_hat_max),
        num_steps=int(check.num_steps),
        history=history,
    )


def search_report(res: WorstCaseResult, settings: dict) -> dict:
    """A `WorstCaseResult` as the JSON of `jaxfish stability`'s `worst_case` section."""
    names, i = res.names, int(res.best_start)
    params, initial = np.asarray(res.params), np.asarray(res.initial_params)
    return {
        "objective": res.objective,
        "names": list(names),
        "settings": dict(settings),
        "best": {
            "start": i,
            "step": int(res.best_step[i]),
            "surrogate": float(res.best_loss[i]),
            "params": {k: float(params[i, j]) for j, k in enumerate(names)},
            "at_box_face": [k for j, k in enumerate(names) if bool(res.at_box_face[j])],
        },
        "starts": [
            {
                "initial_surrogate": float(res.initial_loss[s]),
                "best_surrogate": float(res.best_loss[s]),
                "initial_params": {k: float(initial[s, j]) for j, k in enumerate(names)},
                "params": {k: float(params[s, j]) for j, k in enumerate(names)},
            }
            for s in range(params.shape[0])
        ],
        "history": np.asarray(res.history).tolist(),
        "check": check_report(res.check),
        "params_all": {k: float(v) for k, v in res.point.items()},
    }


# ---- When the paper's assumptions fail ---------------------------------------------------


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
    rtol=STABILITY_RTOL,
    atol=STABILITY_ATOL,
) -> dict:
    import diffrax

    ts = np.linspace(0.0, t1, int(round(sample_hz * t1)) + 1)
    controller = diffrax.PIDController(rtol=rtol, atol=atol)
    traj = simulate(
        model, ident, stim, t1=t1, ts=ts, theta0=theta0, r_hat0=r_hat0,
        stepsize_controller=controller,
    )  # fmt: skip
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

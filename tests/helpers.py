"""Shared test helpers: build jaxfish modules from the reference's parameter dicts."""

import numpy as np

import jaxfish as jf

DEFAULT_THETA0 = -((2 * np.pi * 0.1) ** 2)


def modules(p):
    """`(model, identifier, stimulus)` for a reference parameter dict."""
    model = jf.TrackingModel(p["k1"], p["k2"], p["k3"], p["k4"], p["zeta"], p["tau"])
    identifier = jf.AdaptiveIdentifier(
        np.asarray(p["Am"]), np.asarray(p["Q"]), p["gamma"], omega_min=p.get("omega_min")
    )
    if len(p["freqs_hz"]) == 1:
        stimulus = jf.Sine(p["freqs_hz"][0], p["amplitudes"][0], p["phases"][0])
    else:
        stimulus = jf.SumOfSines(
            np.asarray(p["freqs_hz"]),
            np.asarray(p["amplitudes"]),
            np.asarray(p["phases"]),
            ideal_freq_hz=p.get("ideal_freq_hz"),
        )
    return model, identifier, stimulus


def default_params(**overrides):
    """The jaxfish defaults as a reference parameter dict."""
    p = dict(
        k1=3.037,
        k2=1.395,
        k3=2.297,
        k4=2.0,
        zeta=0.1,
        tau=0.0918,
        Am=np.array([[-4.0, 1.0], [-4.0, -4.0]]),
        Q=np.eye(2),
        gamma=200.0,
        freqs_hz=[0.55],
        amplitudes=[1.0],
        phases=[0.0],
        theta0=DEFAULT_THETA0,
        r_hat0=np.zeros(2),
        omega_min=None,
    )
    p.update(overrides)
    return p


def log_linear_rate(t, v, floor=1e-11):
    """Least-squares slope of `log v(t)` over samples above `floor` (negative = decay)."""
    t, v = np.asarray(t), np.asarray(v)
    keep = v > floor
    slope, _ = np.polyfit(t[keep], np.log(v[keep]), 1)
    return slope

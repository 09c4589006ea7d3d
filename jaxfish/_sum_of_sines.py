"""Sum-of-sines stimuli: fitting a recorded refuge trajectory, and per-frequency responses.

The LIMBS stimulus is 13 sines at 0.05 Hz x primes 2..41, so a 20 s window at 25 Hz
holds a whole number of periods of every component and each lies on a DFT bin. The
per-frequency response of a simulated fish is then `Y(f_k) / R(f_k)` of the windowed
DFTs, exactly as the experiments are analysed (numpy's `exp(-j w t)` convention: a lag
is a negative phase, the convention of the data's `cp`, `gain` and `phase_deg`).
"""

from __future__ import annotations

import pathlib

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Complex, Float

from ._options import INITIAL_FIELDS as INITIAL, InitialState, deprecated
from ._scaling import power_of_two
from ._simulate import Trajectory, simulate
from ._stimulus import SumOfSines
from ._validation import check_finite, check_positive

#: The LIMBS refuge's component frequencies (Hz): 0.05 x primes 2..41.
LIMBS_STIMULUS_HZ = 0.05 * np.array([2, 3, 5, 7, 11, 13, 17, 19, 23, 29, 31, 37, 41])


def fit_sum_of_sines(ts, signal, freqs_hz) -> tuple[SumOfSines, float]:
    """Least-squares amplitudes and phases of `signal(t)` at known frequencies.

    Fits `signal ~ c + sum_k A_k sin(2 pi f_k t + phi_k)` and returns the `SumOfSines`
    (without the offset `c`) and the RMS of the residual, in the signal's unit.

    **Raises:**

    `ValueError` when the samples do not determine every amplitude (a duplicated frequency,
    frequencies closer than the record resolves, or fewer samples than unknowns): the
    least-squares problem is then rank-deficient and its minimum-norm answer is no fit.
    """
    values = []
    for name, v in (("ts", ts), ("signal", signal), ("freqs_hz", freqs_hz)):
        try:
            values.append(np.asarray(v, dtype=float))
        except (TypeError, ValueError) as err:
            raise TypeError(f"{name} must be a real array, got {v!r:.60}") from err
    ts, signal, freqs = values
    if freqs.ndim != 1 or freqs.size == 0:
        raise ValueError(f"freqs_hz must be a non-empty 1-D array, got shape {freqs.shape}")
    if ts.ndim != 1 or signal.shape != ts.shape:
        raise ValueError(
            f"ts and signal must be 1-D of equal length, got {ts.shape} and {signal.shape}"
        )
    check_finite("signal", signal)
    check_finite("ts", ts)
    check_positive("freqs_hz", freqs)
    w = 2 * np.pi * freqs
    basis = np.concatenate(
        [np.sin(np.outer(ts, w)), np.cos(np.outer(ts, w)), np.ones((ts.size, 1))], axis=1
    )
    # Singular values below 1e-8 of the largest: amplitudes along such a direction would be
    # amplified 1e8 times from the noise, so the frequencies count as unresolved.
    # Linear in the signal: fit it over a power of two of its size (exact), so that a
    # signal of 1e-300 or 1e300 keeps its residual from underflowing or overflowing.
    unit = float(power_of_two(np.max(np.abs(signal))))
    coef, _, rank, _ = np.linalg.lstsq(basis, signal / unit, rcond=1e-8)
    if rank < basis.shape[1]:
        raise ValueError(
            f"freqs_hz are not all resolved by these {ts.size} samples (least-squares rank "
            f"{rank} < {basis.shape[1]} unknowns): remove duplicated or too-close "
            "frequencies, or give a longer record"
        )
    a, b = coef[: w.size], coef[w.size : 2 * w.size]
    # a sin + b cos = A sin(. + phi) with A = hypot(a, b), phi = atan2(b, a).
    stim = SumOfSines(freqs, unit * np.hypot(a, b), np.arctan2(b, a))
    residual = signal / unit - basis @ coef
    return stim, unit * float(np.sqrt(np.mean(residual**2)))


def load_shuttle(path) -> tuple[np.ndarray, np.ndarray]:
    """The LIMBS refuge trajectory `shuttle.mat`: `(ts, x)`, 25 Hz, metres."""
    import scipy.io

    path = pathlib.Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no shuttle file at {str(path)!r}")
    try:
        mat = scipy.io.loadmat(path, squeeze_me=True)
    except Exception as err:  # scipy raises several types for non-MATLAB files
        raise ValueError(f"{str(path)!r} is not a MATLAB .mat file: {err}") from err
    if "shuttle" not in mat:
        raise ValueError(f"{str(path)!r} has no variable 'shuttle'")
    x = np.asarray(mat["shuttle"], dtype=float).ravel()
    return np.arange(x.size) / 25.0, x


def limbs_stimulus(scale: float = 1.0) -> SumOfSines:
    """The LIMBS sum-of-sines refuge as documented (no data file needed).

    Amplitudes are equal in velocity, `0.15 cm Hz / f` (REFERENCES.md), given in cm
    times `scale`; phases are zero. `fit_sum_of_sines(*load_shuttle(path), ...)` gives
    the recorded amplitudes and phases instead.
    """
    return SumOfSines(
        LIMBS_STIMULUS_HZ, scale * 0.15 / LIMBS_STIMULUS_HZ, np.zeros_like(LIMBS_STIMULUS_HZ)
    )


def spectral_response(ts, y, r, freqs_hz) -> Complex[Array, "... K"]:
    """`Y(f_k) / R(f_k)` from DFTs of uniformly sampled `y` and `r` (last axis time).

    `ts` must span a whole number of periods of every `f_k` (e.g. 20 s for multiples of
    0.05 Hz) so that the components do not leak into each other.
    """
    ts = jnp.asarray(ts)
    arg = 2 * jnp.pi * jnp.outer(ts - ts[0], jnp.asarray(freqs_hz, ts.dtype))
    phase = jnp.exp(jax.lax.complex(jnp.zeros_like(arg), -arg))
    ycast, rcast = (jnp.asarray(v).astype(phase.dtype) for v in (y, r))
    return (ycast @ phase) / (rcast @ phase)


def _with_theta0(theta0, simulate_kw: dict) -> dict:
    """`simulate_kw` with `theta0` in its initial state (`initial=`; beside the
    deprecated initial-state keywords, if those are given, as one of them)."""
    if any(k in simulate_kw for k in INITIAL):
        return {**simulate_kw, "theta0": theta0}
    initial = simulate_kw.get("initial")
    if initial is None:
        return {**simulate_kw, "initial": InitialState(theta0=theta0)}
    if not isinstance(initial, InitialState):
        raise TypeError(f"initial must be a jf.InitialState, got {initial!r}")
    if initial.theta0 is not None:
        raise TypeError("jf.sum_of_sines_response: pass theta0= or initial.theta0, not both")
    fields = {k: getattr(initial, k) for k in INITIAL}
    return {**simulate_kw, "initial": InitialState(**{**fields, "theta0": theta0})}


def sum_of_sines_response(
    model,
    identifier,
    stimulus: SumOfSines,
    *,
    t1: float = 40.0,
    window: float = 20.0,
    sample_hz: float = 25.0,
    theta0=None,
    **simulate_kw,
) -> dict[str, Float[Array, ...] | Trajectory]:
    """Per-frequency closed-loop response of the adaptive and the ideal loop to `stimulus`.

    Simulates `[0, t1]` and analyses the last `window` seconds sampled at `sample_hz`,
    like the experiments (20 s at 25 Hz; the keyword `sample_rate=` is deprecated, one
    release). `theta0` is passed to `jf.simulate` (`None`: the
    identifier's own default). Returns `freq_hz`, `response` (complex, `y` vs `r1`),
    `response_ideal`, `gain`, `phase_deg` (degrees, negative = lag, unwrapped across
    frequency: a lag past 180 deg reads -200, not +160), `gain_ideal`, `phase_deg_ideal`
    (the same for the ideal loop) and the trajectory `traj` (at the samples).
    """
    if "sample_rate" in simulate_kw:
        deprecated("jf.sum_of_sines_response", "sample_rate", "sample_hz=")
        sample_hz = simulate_kw.pop("sample_rate")
    if window > t1:
        raise ValueError(f"window ({window} s) must not exceed t1 ({t1} s)")
    n = int(round(window * sample_hz))
    ts = t1 - window + jnp.arange(n, dtype=float) / sample_hz
    if theta0 is not None:
        simulate_kw = _with_theta0(theta0, simulate_kw)
    traj = simulate(model, identifier, stimulus, t1=t1, ts=ts, **simulate_kw)
    freqs = stimulus.freqs_hz
    h = spectral_response(traj.ts, traj.y, traj.r[:, 0], freqs)
    h_ideal = spectral_response(traj.ts, traj.y_ideal, traj.r[:, 0], freqs)
    return dict(
        freq_hz=freqs,
        response=h,
        response_ideal=h_ideal,
        gain=jnp.abs(h),
        phase_deg=unwrapped_phase_deg(freqs, h),
        gain_ideal=jnp.abs(h_ideal),
        phase_deg_ideal=unwrapped_phase_deg(freqs, h_ideal),
        traj=traj,
    )


def unwrapped_phase_deg(freq_hz, response) -> Float[Array, "... K"]:
    """Phase of `response` (last axis at `freq_hz`) in degrees, continuous across frequency.

    Unwrapped in ascending frequency from the principal value at the lowest one, so a lag
    that grows past 180 deg stays negative (-200 deg, not +160 deg); returned in the order
    of `freq_hz`. Needs the true phase to change by less than 180 deg between neighbouring
    frequencies, as it does on the LIMBS grid for delays below a second. `freq_hz` may carry
    batch axes broadcasting with `response`'s.
    """
    response = jnp.asarray(response)
    freq_hz = jnp.broadcast_to(jnp.asarray(freq_hz), response.shape)
    order = jnp.argsort(freq_hz, axis=-1)
    ascending = jnp.take_along_axis(jnp.angle(response), order, axis=-1)
    phase = jnp.unwrap(ascending, axis=-1)
    return jnp.degrees(jnp.take_along_axis(phase, jnp.argsort(order, axis=-1), axis=-1))


def log_complex_cost(model_response, data_response) -> Float[Array, ...]:
    """`sum_f |log(model / data)|^2` (principal log), the cost of `jf.fit_open_loop`."""
    ratio = jnp.asarray(model_response) / jnp.asarray(data_response)
    return jnp.sum(jnp.abs(jnp.log(ratio)) ** 2, axis=-1)

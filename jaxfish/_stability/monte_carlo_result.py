"""Rate measurement and the result table of `monte_carlo_stability`."""

from __future__ import annotations

from typing import Any

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .._stimulus import TWO_PI
from .._sweep.runge_kutta import SweepStatus

# Measurements also kept as `<key>_base`: as fitted within the base t1, before longer runs.
BASE_KEYS = (
    "rate_l",
    "nu",
    "l_clean",
    "nu_clean",
    "l_t0",
    "l_t1",
    "theta_error_in_window",
    "t1_used",
)


def fit_decay_rate(
    t,
    v,
    *,
    floor: float = 1e-10,
    start_fraction: float = 1e-2,
    min_window: float = 10.0,
    min_drop: float = 1e3,
    min_points: int = 20,
) -> tuple[float, float, float, bool]:
    """Exponential decay rate of `v(t) > 0` by log-linear least squares over a clean window.

    The fit is to the envelope `E(t) = max_{s >= t} v(s)` (the tightest non-increasing
    bound, as in `|l(t)| <= c exp(-rate t)`): `|l|` and the identifier error oscillate
    (at the stimulus and loop-mode frequencies, with periods up to ~20 s), which biases
    a fit of `log v` itself by up to (oscillation in log v) / (window length).

    The window rule: it starts where `E` falls below `start_fraction` times the maximum
    of `v` (the initial transient is over, `v` never returns above) and ends just before
    `v` first reaches `floor` (the numerical floor, where the solver's error becomes the
    signal) or at the last sample. It is clean if it has `min_points` samples and spans
    `min_window` seconds or a drop of `E` by `min_drop`. Otherwise (decay too slow for
    `t1`, or growth) the fit falls back to the second half of the run above `floor`,
    to `E` there, or for growth to the past envelope `max_{s <= t} v(s)`.

    **Returns:**

    `(rate, t_start, t_end, clean)`: `rate = -slope` (positive = decay), the window and
    whether the clean rule applied. NaN rate if `v` is not finite or too few samples.
    """
    t, v = np.asarray(t, dtype=float), np.asarray(v, dtype=float)
    if not np.all(np.isfinite(v)) or v.size < min_points:
        return np.nan, np.nan, np.nan, False
    idx = np.arange(v.size)
    future = np.maximum.accumulate(v[::-1])[::-1]
    below = future <= start_fraction * v.max()
    if below.any():
        i0 = int(np.argmax(below))
        at_floor = (idx >= i0) & (v <= floor)
        i1 = int(np.argmax(at_floor)) if at_floor.any() else v.size
        if i1 - i0 >= min_points and (
            t[i1 - 1] - t[i0] >= min_window or future[i0] >= min_drop * future[i1 - 1]
        ):
            sel = slice(i0, i1)
            slope = np.polyfit(t[sel], np.log(future[sel]), 1)[0]
            return float(-slope), float(t[i0]), float(t[i1 - 1]), True
    keep = (t >= 0.5 * t[-1]) & (v > floor)
    if keep.sum() < min_points:
        first_floor = int(np.argmax(v <= floor)) if np.any(v <= floor) else v.size
        keep = (idx < first_floor) & (v > floor)
    if keep.sum() < 2:
        return np.nan, np.nan, np.nan, False
    tk, vk = t[keep], v[keep]
    if np.polyfit(tk, np.log(vk), 1)[0] > 0:
        env = np.maximum.accumulate(vk)
    else:
        env = np.maximum.accumulate(vk[::-1])[::-1]
    slope = np.polyfit(tk, np.log(env), 1)[0]
    return float(-slope), float(tk[0]), float(tk[-1]), False


def _fits(ts, values, floors, start_fraction):
    out = np.array(
        [
            fit_decay_rate(ts, v, floor=f, start_fraction=start_fraction)
            for v, f in zip(values, floors)
        ],
        dtype=float,
    ).reshape(-1, 4)
    return out[:, 0], out[:, 1], out[:, 2], out[:, 3].astype(bool)


def measure_rates(s, lam, series, *, ts, floor, start_fraction) -> dict[str, np.ndarray]:
    """Fit `nu` and the `|l|` rate of every sample (rows of `series`, sampled at `ts`)."""
    n = lam.shape[0]
    w0 = TWO_PI * s["freq_hz"]
    finite = series["success"].astype(bool) & np.all(
        np.isfinite(series["id_err"]) & np.isfinite(series["l_norm"]), axis=1
    )
    # The solve's `SweepStatus`; a series that is not finite though the solve reached its
    # end (an overflow in a signal) is NONFINITE too, so `finite == (status == OK)`.
    status = np.asarray(series["status"]).astype(np.int32)
    status = np.where(finite | (status != int(SweepStatus.OK)), status, int(SweepStatus.NONFINITE))
    m = {"lam": lam, "finite": finite, "hurwitz": lam > 0, "status": status.astype(np.int32)}
    m["nu"], m["nu_t0"], m["nu_t1"], m["nu_clean"] = _fits(
        ts, series["id_err"], floor * (1.0 + w0**2), start_fraction
    )
    m["rate_l"], m["l_t0"], m["l_t1"], m["l_clean"] = _fits(
        ts, series["l_norm"], np.full(n, floor), start_fraction
    )
    # How far the identifier still is from theta where the |l| fit starts: Prop. 2's proof
    # linearises omega_hat - w0 ~ dtheta / (2 w0), valid only once this is small.
    start = np.clip(np.searchsorted(ts, np.nan_to_num(m["l_t0"])), 0, ts.size - 1)
    m["theta_error_in_window"] = series["id_err"][np.arange(n), start] / w0**2
    late = ts >= 0.5 * ts[-1]
    with np.errstate(divide="ignore", invalid="ignore"):
        logx = np.log(series["x_norm"][:, late])
        m["x_growth"] = np.array(
            [np.polyfit(ts[late], lx, 1)[0] if np.all(np.isfinite(lx)) else np.nan for lx in logx]
        )
    for k in ("convergence_time", "theta_hat_max", "num_steps"):
        m[k] = np.asarray(series[k])
    return m


def _quantiles(v) -> dict:
    v = np.asarray(v)[np.isfinite(v)]
    if not v.size:
        return {}
    qs = {"min": 0, "p01": 1, "p05": 5, "median": 50, "p95": 95, "max": 100}
    return {k: float(np.percentile(v, q)) for k, q in qs.items()}


def two_mode_rate(lam: float, nu: float, t0: float, t1: float) -> float:
    """The rate `fit_decay_rate` would see on `|exp(-lam t) - exp(-nu t)|` (equal and
    opposite amplitudes: the resonant response of Prop. 2's proof, `t exp(-lam t)` when
    `lam = nu`) over the window `[t0, t1]`: `min(lam, nu)` minus a finite-window deficit
    of order `1 / t`."""
    t = np.linspace(t0, t1, 400)
    v = t * np.exp(-lam * t) if lam == nu else np.abs(np.exp(-lam * t) - np.exp(-nu * t))
    env = np.maximum.accumulate(v[::-1])[::-1]
    return float(-np.polyfit(t, np.log(env), 1)[0])


class MonteCarloResult(eqx.Module):
    """Per-sample inputs and measurements of `monte_carlo_stability` (leading axis N).

    `params`: the sampled values (`k1`..`tau`, `gamma`, `Am`, `Q`, `freq_hz`,
    `amplitude`, `phase`, `theta0`, `r_hat0`, and the box coordinates behind Am, Q; a
    coordinate dropped by a `None` range is absent, its template's value was used).
    `metrics`: `lam` (= -spectral abscissa), `nu` and `rate_l` (fitted rates, 1/s) with
    their windows `nu_t0, nu_t1, l_t0, l_t1` and `*_clean` flags, `predicted =
    min(lam, nu)`, `ratio = rate_l / predicted`, `hurwitz`, `finite`, `meets`,
    `counterexample`, `x_growth` (slope of log|x| over the second half), and
    `convergence_time`, `theta_hat_max`, `num_steps`, and `status`, the sample's
    `jf.SweepStatus` code (int32; the codes of `jf.sweep`'s `status`): `OK`, or why its
    solve failed, `NONFINITE` (also a series that overflowed though the solve reached its
    end) or `MAX_STEPS` (an extended sample's is that of its longer run). (The simulated
    series are measured chunk by chunk and not kept: `jf.simulate` one sample to see
    them.) A failed sample has `finite = False` (`finite == (status == OK)`), NaN in every
    measurement of its solve (the rates, their windows, `ratio`, `convergence_time`,
    `theta_hat_max`, `x_growth`; `lam`, `hurwitz` and `nu_floquet` come from its
    parameters alone), and is excluded from every fraction and statistic (listed in
    `summary()["failed"]`).
    """

    params: dict[str, Array]
    metrics: dict[str, Array]
    threshold: Float[Array, ""]

    @classmethod
    def build(cls, s, m, threshold) -> MonteCarloResult:
        """Derive `predicted`, `ratio`, `meets`, `counterexample` from the fitted rates."""
        m = dict(m)
        with np.errstate(divide="ignore", invalid="ignore"):
            m["predicted"] = np.minimum(m["lam"], m["nu"])
            m["ratio"] = m["rate_l"] / m["predicted"]
            m["ratio_exact"] = m["rate_l"] / np.minimum(m["lam"], m["nu_floquet"])
        ok = m["finite"] & m["hurwitz"] & np.isfinite(m["rate_l"]) & np.isfinite(m["nu"])
        m["meets"] = ok & (m["rate_l"] >= threshold * m["predicted"])
        m["counterexample"] = ok & ~m["meets"]
        if "rate_l_base" in m:  # the verdict before any extension of t1
            m["counterexample_base"] = ok & ~(
                m["rate_l_base"] >= threshold * np.minimum(m["lam"], m["nu_base"])
            )
        m["omega0"] = TWO_PI * np.asarray(s["freq_hz"])
        return cls(
            params={k: jnp.asarray(v) for k, v in s.items()},
            metrics={k: jnp.asarray(np.asarray(v)) for k, v in m.items()},
            threshold=jnp.asarray(float(threshold)),
        )

    def _np(self, name):
        return np.asarray(self.metrics[name])

    def summary(self) -> dict:
        """The table: fraction Hurwitz, fraction meeting Prop. 2's rate, counterexamples."""
        fin, hur, meets = self._np("finite"), self._np("hurwitz"), self._np("meets")
        ok = fin & hur
        clean = ok & self._np("nu_clean") & self._np("l_clean")
        n = int(fin.size)
        tc = self._np("convergence_time")[fin]
        exact = self._np("ratio_exact")[ok]
        return {
            "n": n,
            "n_finite": int(fin.sum()),
            "failed": np.flatnonzero(~fin).tolist(),
            "fraction_hurwitz": float(hur.mean()),
            "n_hurwitz_finite": int(ok.sum()),
            "fraction_meeting": float(meets[ok].mean()) if ok.any() else float("nan"),
            "fraction_meeting_of_all": float(meets.sum() / n),
            "threshold": float(self.threshold),
            "fraction_meeting_clean": float(meets[clean].mean()) if clean.any() else np.nan,
            # NaN where the exact rate does not apply (nu_floquet NaN: normalised law).
            "fraction_meeting_exact_nu": float(np.mean(exact >= float(self.threshold)))
            if np.isfinite(exact).any()
            else np.nan,
            "n_counterexamples": int(self._np("counterexample").sum()),
            "n_counterexamples_before_extension": int(self._np("counterexample_base").sum())
            if "counterexample_base" in self.metrics
            else None,
            "fraction_meeting_before_extension": float(
                1 - self._np("counterexample_base")[ok].mean()
            )
            if "counterexample_base" in self.metrics and ok.any()
            else None,
            "n_extended": int((self._np("t1_used") > self._np("t1_used").min()).sum()),
            "nu_vs_floquet_rel_error": _quantiles(
                np.abs(self._np("nu")[fin] / self._np("nu_floquet")[fin] - 1)
            ),
            "n_fallback_windows": {
                "nu": int((~self._np("nu_clean") & fin).sum()),
                "l": int((~self._np("l_clean") & fin).sum()),
            },
            "ratio_rate_l_over_predicted": _quantiles(self._np("ratio")[ok]),
            "non_hurwitz": {
                "n": int((fin & ~hur).sum()),
                "n_l_growing": int((fin & ~hur & (self._np("rate_l") < 0)).sum()),
            },
            "fraction_theta_hat_positive": float((self._np("theta_hat_max")[fin] > 0).mean()),
            "convergence_time_s": {"n_converged": int(np.isfinite(tc).sum()), **_quantiles(tc)},
        }

    def counterexamples(self, before_extension: bool = False) -> np.ndarray:
        """Indices of every Hurwitz sample whose `|l|` rate misses the threshold
        (`before_extension`: as measured within the base `t1`, before longer runs)."""
        key = "counterexample_base" if before_extension else "counterexample"
        return np.flatnonzero(self._np(key))

    def row(self, i: int) -> dict[str, Any]:
        """Parameters and measurements of sample `i` as Python numbers (lists for `Am`,
        `Q`, `r_hat0`): JSON-able, and a starting point for `worst_case_search(init=)`."""
        out: dict[str, Any] = {"index": i}  # JSON values of mixed types
        for k, v in self.params.items():
            v = np.asarray(v[i])
            out[k] = v.tolist() if v.ndim else float(v)
        for k, v in self.metrics.items():
            v = np.asarray(v[i])
            out[k] = bool(v) if v.dtype == bool else int(v) if v.dtype.kind in "iu" else float(v)
        return out

    def columns(self) -> dict[str, np.ndarray]:
        """Per-sample scalar columns: `index`, the parameters (`Am`, `Q` as `Am_00` ...,
        `r_hat0` as `r_hat0_0`, `r_hat0_1`) and the metrics."""
        cols = {"index": np.arange(self._np("lam").size)}
        for k, v in self.params.items():
            v = np.asarray(v)
            if v.ndim == 1:
                cols[k] = v
            else:
                for pos in np.ndindex(v.shape[1:]):
                    cols[k + "_" + "".join(map(str, pos))] = v[(slice(None),) + pos]
        cols.update({k: np.asarray(v) for k, v in self.metrics.items()})
        return cols

    def to_csv(self, path) -> str:
        """Write `columns()` as CSV (one row per sample) and return the path."""
        cols = self.columns()
        names = list(cols)
        with open(path, "w") as fh:
            fh.write(",".join(names) + "\n")
            for i in range(cols["index"].size):
                fh.write(",".join(repr(cols[k][i].item()) for k in names) + "\n")
        return str(path)

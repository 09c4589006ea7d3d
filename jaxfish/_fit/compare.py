"""Model comparison against the fish: fit on half of each dataset's trials, score on the other.

**The split.** Each LIMBS dataset's trials are the experimenters' kept trials (`fish_x_clean`;
`fish_x` when a file lacks them). The training half is the even-indexed trials (0, 2, 4, ...),
the test half the odd-indexed ones (1, 3, 5, ...). Each half's closed loop at the 12 LIMBS
frequencies is `Y(f) / R(f)` of the NaN-skipping mean of its trials against the nominal refuge
(`shuttle.mat`, the stimulus every trial received), by [`jaxfish.spectral_response`][]. With all
trials this reproduces the data's `cp` (`cp = T / (1 - T)`); the per-trial `refuge_x` records
are not used because some of them hold NaN dropouts.

**The models** (all scored by [`jaxfish.log_complex_cost`][] of the closed loop `r1 -> y`):

- `"pathway"`: `(k1 s + k2) / (s (s + k3))` and the Pade delay (4 parameters), fitted by
  [`jaxfish.fit_open_loop`][] to the training open loop; its closed loop is
  [`jaxfish.frequency_response`][] with `k4 = 0`.
- the adaptive models, `"imp"` (the paper's identifier, the loop tracking its estimate
  `r_hat1`), `"imp_r1"` (the same identifier, the loop tracking `r1`), `"imp_normalized"`,
  `"imp_multisine"` (`jf.MultiSineIdentifier(n=3)`, loop on `r1`) and `"pll"` (the
  enhanced PLL, loop on `r1`): the pathway plus an internal model tuned by the
  identifier (`k4`, `zeta`: 6 parameters), *simulated* under the recorded refuge with the
  identifier running, every parameter fitted jointly with exact gradients
  ([`jaxfish.fit_sum_of_sines_model`][]), within physical ranges and, as
  `NAME_unbounded`, without them. The models whose loop tracks `r1` nest the pathway
  (`k4 = 0`); the paper's loop tracks `r_hat1`, so with no internal model it is the
  pathway behind the identifier, which under the 13-sine refuge acts as a reference
  filter: it does not nest the pathway.
- `"loewner"`: [`jaxfish.loewner`][] (strictly proper, real) of the training closed loop, its
  order chosen from the singular values at the training data's own noise level (the relative
  difference of the means of the training half's even and odd trials); `2 * order` parameters.
"""

from __future__ import annotations

import pathlib
import warnings
from collections.abc import Callable, Sequence

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Complex, Float, Int

from .._data.limbs import LimbsRecord, load_limbs
from .._frequency import frequency_response
from .._identifier import AdaptiveIdentifier
from .._loewner import loewner
from .._model import TrackingModel
from .._multisine import MultiSineIdentifier
from .._options import OptimizerSettings, RunSettings
from .._pll import PLLIdentifier
from .._stimulus import SumOfSines
from .._sum_of_sines import (
    LIMBS_STIMULUS_HZ,
    fit_sum_of_sines,
    load_shuttle,
    log_complex_cost,
    spectral_response,
)
from .._validation import check_finite, check_int, check_positive
from .diagnostics import FitStatus
from .open_loop import fit_open_loop
from .sum_of_sines_model import fit_sum_of_sines_model

__all__ = [
    "COMPARE_MODELS",
    "ComparisonData",
    "ModelComparison",
    "ModelScores",
    "compare_models",
    "comparison_data",
]

#: The models [`jaxfish.compare_models`][] knows, in the order it reports them.
COMPARE_MODELS = (
    "pathway",
    "imp",
    "imp_r1",
    "imp_normalized",
    "imp_multisine",
    "pll",
    "loewner",
)
#: The adaptive models: each is also fitted without the physical bounds, reported as
#: `NAME_unbounded`.
ADAPTIVE_MODELS = ("imp", "imp_r1", "imp_normalized", "imp_multisine", "pll")
# Reported beside the models (`jaxfish compare --json`'s `variants`): the paper's
# identifier with the loop on r1.
VARIANT_MODELS = ("imp_r1",)
LIMBS_FISH = ("doris", "finn", "hope", "len", "ruby")


class ComparisonData(eqx.Module):
    """The train/test split of LIMBS datasets, made by [`jaxfish.comparison_data`][].

    **Fields:**

    - `fish`: (N,) fish names (static).
    - `lux`: (N,) illumination in lux.
    - `freq_hz`: (F,) the LIMBS frequencies.
    - `train`, `test`: (N, F) complex closed loops `r1 -> y` of the even and the odd trials.
    - `noise`: (N,) relative noise of `train`: `median_f |log(T_a / T_b)| / 2` of the means of
        the training half's own even and odd trials (the test half is not used).
    - `n_train`, `n_test`: (N,) trials in each half.
    - `stimulus`: the recorded refuge as a [`jaxfish.SumOfSines`][] in metres (13 sines,
        least-squares fit of `shuttle.mat`).
    """

    fish: tuple[str, ...] = eqx.field(static=True)
    lux: Float[Array, " N"]
    freq_hz: Float[Array, " F"]
    train: Complex[Array, "N F"]
    test: Complex[Array, "N F"]
    noise: Float[Array, " N"]
    n_train: Int[Array, " N"]
    n_test: Int[Array, " N"]
    stimulus: SumOfSines

    def __check_init__(self):
        n, f = len(self.fish), self.freq_hz.shape[0]
        for name in ("train", "test"):
            if getattr(self, name).shape != (n, f):
                raise ValueError(
                    f"{name} must have shape {(n, f)}, got {getattr(self, name).shape}"
                )
        for name in ("lux", "noise", "n_train", "n_test"):
            if getattr(self, name).shape != (n,):
                raise ValueError(f"{name} must have shape {(n,)}, got {getattr(self, name).shape}")


class ModelScores(eqx.Module):
    """One model's fits of every dataset of a [`jaxfish.ModelComparison`][].

    **Fields:**

    - `cost_train`, `cost_test`: (N,) log-complex cost of the fitted closed loop against the
        training and the test half; NaN where the fit failed.
    - `n_params`: (N,) fitted parameters.
    - `params`: (N, P) the fitted parameters (pathway: k1, k2, k3, tau; IMP: those and k4,
        zeta; Loewner: P = 1, the order); NaN where the fit failed.
    - `status`: (N,) a [`jaxfish.FitStatus`][] code per dataset: `CONVERGED`, or why the
        fit is not usable (`NOT_FINITE`; `AT_BOUND`: the pathway fit at a bound of its
        domain, or the grid's best point on the grid's edge; `UNIDENTIFIABLE`; `UNSTABLE`:
        a Loewner model with a pole in the closed right half-plane). An IMP model that
        keeps the pathway fit inherits a degenerate pathway's status.
    - `n_residuals`: real residuals per dataset, `2 F` (static).
    """

    cost_train: Float[Array, " N"]
    cost_test: Float[Array, " N"]
    n_params: Int[Array, " N"]
    params: Float[Array, "N P"]
    status: Int[Array, " N"]
    n_residuals: int = eqx.field(static=True)

    @property
    def aic(self) -> Float[Array, " N"]:
        """Akaike's criterion per dataset, Gaussian residuals of unknown variance:
        `n log(cost_train / n) + 2 k`, `n = n_residuals`, `k = n_params`."""
        n = self.n_residuals
        k = self.n_params.astype(self.cost_train.dtype)
        return n * jnp.log(self.cost_train / n) + 2.0 * k

    @property
    def bic(self) -> Float[Array, " N"]:
        """The Bayesian (Schwarz) criterion per dataset: `n log(cost_train / n) + k log n`."""
        n = self.n_residuals
        k = self.n_params.astype(self.cost_train.dtype)
        return n * jnp.log(self.cost_train / n) + float(np.log(n)) * k


class ModelComparison(eqx.Module):
    """Result of [`jaxfish.compare_models`][].

    **Fields:**

    - `fish`, `lux`: the datasets, as in [`jaxfish.ComparisonData`][].
    - `scores`: model name -> [`jaxfish.ModelScores`][], for the models that ran.
    - `skipped`: `(name, reason)` pairs of the models that could not run (static).
    - `scale`: the factor applied to the refuge (1: metres, 100: centimetres; static).
    - `method`: `(name, description)` pairs saying how each model was fitted (static).
    """

    fish: tuple[str, ...] = eqx.field(static=True)
    lux: Float[Array, " N"]
    scores: dict[str, ModelScores]
    skipped: tuple[tuple[str, str], ...] = eqx.field(static=True)
    scale: float = eqx.field(static=True)
    method: tuple[tuple[str, str], ...] = eqx.field(static=True)


def _half_closed_loop(trials, shuttle, freq_hz, ts):
    """Closed loop of the NaN-skipping mean of `trials` against the nominal refuge."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # an all-NaN sample stays NaN
        mean = np.nanmean(trials, axis=0)
    return np.asarray(spectral_response(ts, mean, shuttle, freq_hz))


def split_record(record: LimbsRecord, shuttle) -> dict:
    """The even/odd split of one dataset (see the module docstring): `train`, `test`, `noise`,
    `n_train`, `n_test`."""
    trials = record.fish_x if record.fish_x_clean is None else record.fish_x_clean
    shuttle = np.asarray(shuttle, dtype=float)
    if trials.ndim != 2 or trials.shape[0] < 4:
        raise ValueError(
            f"{record.fish} at {record.lux} lux: the split needs at least 4 trials "
            f"(two per half and one per training sub-half), got shape {trials.shape}"
        )
    if shuttle.shape != (trials.shape[1],):
        raise ValueError(
            f"shuttle must have {trials.shape[1]} samples (one per trial sample), "
            f"got shape {shuttle.shape}"
        )
    ts = np.arange(trials.shape[1]) / record.sample_hz
    f = np.asarray(record.freq_hz)
    even, odd = trials[0::2], trials[1::2]
    train_a = _half_closed_loop(even[0::2], shuttle, f, ts)
    train_b = _half_closed_loop(even[1::2], shuttle, f, ts)
    return dict(
        train=_half_closed_loop(even, shuttle, f, ts),
        test=_half_closed_loop(odd, shuttle, f, ts),
        noise=float(np.median(np.abs(np.log(train_a / train_b)))) / 2,
        n_train=even.shape[0],
        n_test=odd.shape[0],
    )


def comparison_data(
    data_dir, *, fish: Sequence[str] | None = None, limit: int | None = None
) -> ComparisonData:
    """Load LIMBS datasets and split their trials into a training and a test half.

    **Arguments:**

    - `data_dir`: directory holding `{fish}Original.mat` and `shuttle.mat`.
    - `fish`: fish names to use (default all five LIMBS fish, in alphabetical order).
    - `limit`: keep only the first `limit` datasets (after `fish`), an int >= 1; None keeps all.

    **Returns:**

    A [`jaxfish.ComparisonData`][]. The trials are each dataset's kept trials
    (`fish_x_clean`, else `fish_x`): the even-indexed ones (0, 2, ...) train, the odd-indexed
    ones test. Each half's closed loop is `Y / R` of the NaN-skipping mean of its trials
    against the nominal refuge `shuttle.mat` at the LIMBS frequencies (with all trials this
    reproduces the dataset's `cp = T / (1 - T)`; the per-trial `refuge_x` is not used, as
    some of its records hold NaN dropouts).
    """
    data_dir = pathlib.Path(data_dir)
    if not data_dir.is_dir():
        raise ValueError(f"data_dir {str(data_dir)!r} is not a directory")
    names = LIMBS_FISH if fish is None else tuple(fish)
    if not names:
        raise ValueError("fish must name at least one fish")
    for name in names:
        if not isinstance(name, str):
            raise TypeError(f"fish must hold fish names (str), got {name!r}")
        if not (data_dir / f"{name}Original.mat").is_file():
            raise ValueError(f"fish {name!r}: no file {name}Original.mat in {str(data_dir)!r}")
    if limit is not None:
        check_int("limit", limit, 1)
    _, shuttle = load_shuttle(data_dir / "shuttle.mat")
    records = [r for name in names for r in load_limbs(data_dir / f"{name}Original.mat")]
    records = records[:limit]
    splits = [split_record(r, shuttle) for r in records]
    ts = np.arange(shuttle.size) / 25.0
    stimulus, _ = fit_sum_of_sines(ts, shuttle, LIMBS_STIMULUS_HZ)

    def stack(key, dtype=None):
        return jnp.asarray(np.array([s[key] for s in splits], dtype=dtype))

    return ComparisonData(
        fish=tuple(r.fish for r in records),
        lux=jnp.asarray([float(r.lux) for r in records]),
        freq_hz=jnp.asarray(records[0].freq_hz, dtype=float),
        train=stack("train", complex),
        test=stack("test", complex),
        noise=stack("noise", float),
        n_train=stack("n_train", int),
        n_test=stack("n_test", int),
        stimulus=stimulus,
    )


def _scores(model_train, model_test, data: ComparisonData, n_params, params, status) -> ModelScores:
    ok = jnp.all(jnp.isfinite(model_train), axis=-1) & jnp.all(jnp.isfinite(model_test), axis=-1)
    nan = jnp.asarray(jnp.nan)
    cost_train = jnp.where(ok, log_complex_cost(model_train, data.train), nan)
    cost_test = jnp.where(ok, log_complex_cost(model_test, data.test), nan)
    finite = jnp.isfinite(cost_train) & jnp.isfinite(cost_test)
    status = jnp.where(finite, jnp.asarray(status, jnp.int32), int(FitStatus.NOT_FINITE))
    return ModelScores(
        cost_train=cost_train,
        cost_test=cost_test,
        n_params=jnp.broadcast_to(jnp.asarray(n_params), ok.shape),
        params=jnp.asarray(params, dtype=float),
        status=jnp.broadcast_to(status, ok.shape).astype(jnp.int32),
        n_residuals=2 * int(data.freq_hz.shape[0]),
    )


def _pathway(data: ComparisonData) -> tuple[ModelScores, Float[Array, "N 4"], Int[Array, " N"]]:
    open_loop = data.train / (1 - data.train)
    fit = fit_open_loop(data.freq_hz, open_loop)
    p = jnp.where(jnp.isfinite(fit.cost)[:, None], fit.params, jnp.nan)
    k1, k2, k3, tau = (p[:, i, None] for i in range(4))
    # k4 = 0 removes the internal model; zeta is then irrelevant but must be valid.
    model = TrackingModel(k1, k2, k3, jnp.zeros_like(k1), jnp.full_like(k1, 0.1), tau)
    h = frequency_response(model, data.freq_hz)
    return _scores(h, h, data, 4, p, fit.status), p, fit.status


def _identifier(name: str):
    """The frequency estimator of an adaptive model (name without `_unbounded`)."""
    return {
        "imp": lambda: AdaptiveIdentifier(),
        "imp_r1": lambda: AdaptiveIdentifier(track_estimate=False),
        "imp_normalized": lambda: AdaptiveIdentifier(normalized=True),
        "imp_multisine": lambda: MultiSineIdentifier(n=3),
        "pll": lambda: PLLIdentifier(normalized=True),
    }[name]()


# The internal model of each start, beside the pathway fit: a negligible one (the pathway
# itself where the model nests it), a lightly damped one of unit gain and a heavily damped
# one (the overdamped optima an independent refit found on some datasets).
_STARTS_K4_ZETA = ((1e-3, 0.2), (1.0, 0.2), (3.0, 1.5))
_PLACEHOLDER_PATHWAY = (1.0, 1.0, 1.0, 0.1)


def _adaptive(
    name,
    data: ComparisonData,
    pathway: Float[Array, "N 4"],
    *,
    scale,
    t1,
    polish_steps,
    engine,
    warm: ModelScores | None = None,
) -> ModelScores | str:
    """The joint fit of all six loop parameters (`jf.fit_sum_of_sines_model`), bounded
    (physical ranges) or, given the bounded fit `warm`, unbounded from its optimum; a
    string says why the model could not run."""
    identifier = _identifier(name)
    amps = jnp.asarray(scale, data.stimulus.amplitudes.dtype) * data.stimulus.amplitudes
    stimulus = SumOfSines(data.stimulus.freqs_hz, amps, data.stimulus.phases)
    n = len(data.fish)
    if warm is None:
        p = np.array(pathway, dtype=float)
        p[~np.all(np.isfinite(p), axis=1)] = _PLACEHOLDER_PATHWAY
        # Inside the bounded ranges (tau in (0, 0.5) s): a pathway fit at tau = 0 starts
        # just off it.
        p[:, 3] = np.clip(p[:, 3], 1e-3, 0.45)
        starts = np.stack(
            [np.column_stack([p, np.full(n, k4), np.full(n, z)]) for k4, z in _STARTS_K4_ZETA],
            axis=1,
        )
    else:
        starts = np.array(warm.params, dtype=float)
        starts[~np.all(np.isfinite(starts), axis=1)] = _PLACEHOLDER_PATHWAY + (1e-3, 0.2)
    try:
        fit = fit_sum_of_sines_model(
            data.freq_hz,
            data.train,
            identifier,
            stimulus,
            starts=starts,
            bounded=warm is None,
            t1=t1,
            optimizer=OptimizerSettings(polish_steps=polish_steps),
            run=RunSettings(engine=engine),
        )
    except (TypeError, ValueError) as err:
        return f"model {name} could not be simulated ({err})"
    h = fit.response
    return _scores(h, h, data, 6, fit.params, fit.status)


def _loewner(data: ComparisonData) -> ModelScores:
    f = np.asarray(data.freq_hz)
    n = len(data.fish)
    h = np.full((n, f.size), np.nan + 0j)
    orders = np.zeros(n, dtype=int)
    status = np.full(n, int(FitStatus.NOT_FINITE))
    for i in range(n):
        train = np.asarray(data.train[i])
        if not np.all(np.isfinite(train)):
            continue
        # The noise level is a relative error; the threshold must stay inside (0, 1).
        rtol = float(np.clip(data.noise[i], 1e-10, 0.5))
        model = loewner(f, train, feedthrough=False, rtol=rtol)
        orders[i] = model.order
        h[i] = np.asarray(model.response(f))
        # The model is of the closed loop itself: a pole in the closed right half-plane
        # is an unstable closed loop, whatever its fit.
        poles = np.asarray(model.poles)
        stable = poles.size > 0 and bool(np.all(np.isfinite(poles)) and np.all(np.real(poles) < 0))
        status[i] = int(FitStatus.CONVERGED if stable else FitStatus.UNSTABLE)
    params = np.where(orders > 0, orders, np.nan)[:, None]
    return _scores(jnp.asarray(h), jnp.asarray(h), data, jnp.asarray(2 * orders), params, status)


def compare_models(
    data: ComparisonData,
    models: Sequence[str] = COMPARE_MODELS,
    *,
    scale: float = 1.0,
    t1: float = 40.0,
    polish_steps: int = 15,
    unbounded: bool = True,
    engine: str = "auto",
    progress: Callable[[str], None] | None = None,
) -> ModelComparison:
    """Fit each model on the training half of every dataset and score it on the test half.

    **Arguments:**

    - `data`: a [`jaxfish.ComparisonData`][] from [`jaxfish.comparison_data`][].
    - `models`: names from `COMPARE_MODELS`; the adaptive models (`ADAPTIVE_MODELS`) also
        fit the pathway, which gives their starts.
    - `scale`: factor applied to the refuge before simulating the adaptive models (> 0; 1
        keeps metres, 100 gives centimetres). Linear models do not depend on it; the
        paper's identifier does, through `gamma * amplitude^2`.
    - `t1`: simulated seconds per adaptive simulation; the last 20 s are analysed (> 20).
    - `polish_steps`: Levenberg-Marquardt iterations of each adaptive fit.
    - `unbounded`: also fit every adaptive model without its physical bounds, from its
        bounded optimum (reported as `NAME_unbounded`).
    - `engine`: the sweep engine of the adaptive fits (`"auto"`: native where a compiler
        is found).
    - `progress`: called with a one-line message after each model (or None).

    **Returns:**

    A [`jaxfish.ModelComparison`][]. The models: `"pathway"` is
    [`jaxfish.fit_open_loop`][] on the training open loop `T / (1 - T)` (k1, k2, k3, tau),
    its closed loop [`jaxfish.frequency_response`][] with `k4 = 0`. Each adaptive model is
    [`jaxfish.fit_sum_of_sines_model`][] in all six loop parameters (k1, k2, k3, tau, k4,
    zeta) jointly, its response simulated under `data.stimulus` with the paper's
    identifier (`"imp"`, the loop tracking `r_hat1`), the same identifier with the loop
    tracking `r1` (`"imp_r1"`: with `k4 = 0` it is the pathway, so it nests it), the
    normalised law (`"imp_normalized"`), `jf.MultiSineIdentifier(n=3)`
    (`"imp_multisine"`, loop on `r1`) or the enhanced PLL (`"pll"`,
    `jf.PLLIdentifier(normalized=True)`, loop on `r1`), from three starts per dataset: the
    pathway fit with a negligible internal model (`k4 = 1e-3`, `zeta = 0.2`), a lightly
    damped one (`k4 = 1`, `zeta = 0.2`) and a heavily damped one (`k4 = 3`,
    `zeta = 1.5`). A model nesting the pathway therefore never ends with a training cost
    above the pathway's (up to the simulation's accuracy). Bounded: `zeta` in [0, 2],
    `tau` in [0, 0.5] s, gains >= 0; a parameter on a bound makes the fit `AT_BOUND`.
    `"loewner"` is [`jaxfish.loewner`][] (strictly proper) of the training closed loop
    with the order from the singular values at `data.noise`, `2 * order` parameters. A
    model whose simulation cannot run at all is listed in `skipped` with the reason and
    warned about, never given numbers.
    """
    if not isinstance(data, ComparisonData):
        raise TypeError(f"data must be a jf.ComparisonData, got {type(data).__name__}")
    if isinstance(models, str):
        raise TypeError("models must be a sequence of model names, not one string")
    models = tuple(models)
    unknown = [m for m in models if m not in COMPARE_MODELS]
    if unknown or not models:
        raise ValueError(
            f"models must be names from {', '.join(COMPARE_MODELS)}, got {list(models)}"
        )
    check_positive("scale", scale)
    check_finite("scale", scale)
    check_positive("t1", t1)
    if t1 <= 20.0:
        raise ValueError(f"t1 must exceed the 20 s analysis window, got {t1}")
    check_int("polish_steps", polish_steps, 1)
    if not isinstance(unbounded, (bool, np.bool_)):
        raise TypeError(f"unbounded must be a bool, got {unbounded!r}")
    say = progress if progress is not None else (lambda _msg: None)
    scores: dict[str, ModelScores] = {}
    skipped: list[tuple[str, str]] = []
    pathway_params = None
    if "pathway" in models or any(m in models for m in ADAPTIVE_MODELS):
        pathway_scores, pathway_params, _ = _pathway(data)
        if "pathway" in models:
            scores["pathway"] = pathway_scores
        say("pathway: fitted")

    def fit(name, warm=None):
        assert pathway_params is not None
        return _adaptive(
            name,
            data,
            pathway_params,
            scale=float(scale),
            t1=float(t1),
            polish_steps=int(polish_steps),
            engine=engine,
            warm=warm,
        )

    names: list[str] = []
    for name in models:
        if name in ADAPTIVE_MODELS:
            assert pathway_params is not None
            names.append(name)
            result = fit(name)
            if isinstance(result, str):
                warnings.warn(result + "; skipped", RuntimeWarning, stacklevel=2)
                skipped.append((name, result))
                continue
            scores[name] = result
            say(f"{name}: fitted")
            if unbounded:
                names.append(name + "_unbounded")
                free = fit(name, result)
                if isinstance(free, str):
                    skipped.append((name + "_unbounded", free))
                else:
                    scores[name + "_unbounded"] = free
                say(f"{name}_unbounded: fitted")
        elif name == "loewner":
            scores[name] = _loewner(data)
            names.append(name)
            say("loewner: fitted")
        else:
            names.append(name)
    joint = (
        f"jf.fit_sum_of_sines_model: k1, k2, k3, tau, k4, zeta jointly by Levenberg-Marquardt "
        f"on the sweep's forward sensitivities ({polish_steps} iterations, 3 starts from the "
        f"pathway fit), simulated for t1 = {t1:g} s under the recorded refuge x {scale:g}, "
        f"last 20 s analysed, bounded (zeta <= 2, tau <= 0.5 s)"
    )
    free_text = "the same fit without bounds, from the bounded optimum"
    loop = {
        "imp": "jf.AdaptiveIdentifier(), loop on r_hat1 (the paper's)",
        "imp_r1": "jf.AdaptiveIdentifier(track_estimate=False), loop on r1 (nests the pathway)",
        "imp_normalized": "normalised identifier, loop on r_hat1",
        "imp_multisine": "jf.MultiSineIdentifier(n=3), loop on r1",
        "pll": "jf.PLLIdentifier(normalized=True), loop on r1",
    }
    method = {
        "pathway": "jf.fit_open_loop on the training open loop T / (1 - T)",
        "loewner": "jf.loewner of the training closed loop, order from the singular values "
        "at the training noise level, strictly proper",
    }
    for name, text in loop.items():
        method[name] = f"{joint}; {text}"
        method[name + "_unbounded"] = f"{free_text}; {text}"
    return ModelComparison(
        fish=data.fish,
        lux=data.lux,
        scores=scores,
        skipped=tuple(skipped),
        scale=float(scale),
        method=tuple((m, method[m]) for m in names),
    )

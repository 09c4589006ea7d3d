"""`worst_case_search`: gradient descent on the Monte Carlo's own measurement, for where
Prop. 2's guarantee is weakest: the slowest `|l|` decay, or the thinnest margin over its
rate.

The search runs over a box of the Monte Carlo coordinates (`DEFAULT_RANGES`), mapped from
unconstrained `u` by `lo + (hi - lo) sigmoid(u)`, with optax Adam on a smooth surrogate.
Each start and its forward finite-difference neighbours (one per searched coordinate,
`FD_STEP` apart in `u`) are solved together as one chunk of Monte Carlo samples, by the
Monte Carlo's compiled lane solve (the same measurement, no second program). The rates
are least-squares slopes of the log envelope over the same window rule as
`fit_decay_rate`, the window chosen on the start's own series and kept for its
neighbours (so the gradient is that of the fitted values, as a derivative through the
simulation with the window held fixed would be); `lambda` comes from the characteristic
polynomial, as in the Monte Carlo.

- `objective="rate"`: minimise the `|l|` rate (the convergence time of the loop is its
  inverse; the identifier's own convergence time is a threshold crossing, piecewise
  constant in the parameters, so not a usable loss).
- `objective="ratio"`: minimise `rate(|l|) / min(lambda, nu)`, the quantity the Monte
  Carlo table thresholds at 0.9. It is flat (= 1) almost everywhere, so it is best
  started from the Monte Carlo's lowest-ratio samples (`init=`).
- `objective="convergence_time"`: maximise the time `omega_hat` spends outside its 2%
  band, `int sigmoid((|omega_hat - w0| / w0 - band) / (band / 4)) dt`.

All objectives keep `lambda >= 0.02` by a penalty (outside the Hurwitz set Prop. 2 says
nothing). The best point found is then checked by a direct simulation measured exactly
like a Monte Carlo sample.

Reverse mode through `diffrax` (the earlier design) cost about 0.15 s per start and
step here and compiled for 16-24 s; the finite differences on the lane solve cost a
chunk of samples per step and no compilation of their own.
"""

from __future__ import annotations

import functools
from typing import Any

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jaxtyping import Array, Bool, Float, Int

from .._config import warn_untuned
from .._fit.engine import adam_update
from .._interfaces import AbstractIdentifier
from .._limits import MAX_ITERATIONS, MAX_STARTS
from .._model import TrackingModel
from .._options import (
    SEARCH_FIELDS,
    SEARCH_MAX_STEPS,
    SEARCH_OBJECTIVES,
    SEARCH_OPTIMIZER,
    STABILITY_ATOL,
    STABILITY_MAX_STEPS,
    STABILITY_RTOL,
    DecaySettings,
    MetricSettings,
    OptimizerSettings,
    ParameterBox,
    RunSettings,
    SearchSettings,
    box_fields,
    check_module,
    decay_settings,
    deprecated,
    lane_settings,
    old_fields,
    optimizer_settings,
    plain,
    refuse_both,
)
from .._simulate import DEFAULT_THETA0
from .._stimulus import TWO_PI, Sine
from .._sweep.runge_kutta import MAX_STEPS_LIMIT, SweepStatus
from .._validation import check_int, check_positive
from .maps import check_devices, spectral_abscissa_batched, whole_shares
from .monte_carlo import (
    _MODEL_COORDS,
    DEFAULT_RANGES,
    LANE_METHOD,
    _check_key,
    _chunk_program,
    _simulate_chunk,
    check_ranges,
    check_sizes,
    check_templates,
    complete_sample,
    floquet_rate_or_nan,
    sample_modules,
)
from .monte_carlo_result import fit_decay_rate

SEARCH_NAMES = ("k1", "k2", "k3", "k4", "zeta", "tau", "gamma", "freq_hz", "amplitude", "theta0")
# Where the unsearched coordinates sit that no module default fixes: the identifier's
# tuning frequency, a phase and an r_hat0 offset away from the degenerate zero.
_SEARCH_FREQ_HZ, _SEARCH_PHASE, _SEARCH_U = 0.55, 0.3, (1.0, -1.0)


def default_point(
    model: TrackingModel | None = None,
    identifier: AbstractIdentifier | None = None,
    ranges: dict | None = None,
) -> dict[str, float]:
    """The box point of the templates (default `TrackingModel()`, `AdaptiveIdentifier()`),
    `Sine`'s amplitude and `simulate`'s theta0 at 0.55 Hz: the coordinates a search keeps
    fixed. Coordinates dropped by `ranges` (a `None` range) are left out: the template's
    own field is used for them."""
    box = check_ranges(ranges)
    model, ident = check_templates(model, identifier, box)
    point: dict[str, float] = {}
    for k in _MODEL_COORDS:
        if k in box:
            point[k] = float(getattr(model, k))
    if "gamma" in box:
        point["gamma"] = float(ident.gamma)  # type: ignore[attr-defined]
    if "am_a" in box:
        am = np.asarray(ident.Am, dtype=float)  # type: ignore[attr-defined]
        if am[0, 1] != 1.0:
            raise ValueError(
                f"the search box needs Am[0, 1] = 1, the identifier's Am is {am.tolist()} "
                '(drop am_a, am_b, am_c with ranges={"am_a": None, ...} to keep it)'
            )
        point.update(am_a=float(-am[0, 0]), am_b=float(-am[1, 0]), am_c=float(-am[1, 1]))
    if "q_diag" in box:
        q_eps = DEFAULT_RANGES["q_eps"][0]
        q = np.asarray(ident.Q, dtype=float)  # type: ignore[attr-defined]
        low = np.linalg.cholesky(q - q_eps * np.eye(2))
        if not np.isclose(low[0, 0], low[1, 1], rtol=1e-12, atol=0):
            raise ValueError(
                "the search box needs Q - q_eps I with equal Cholesky diagonals (drop "
                'q_diag, q_offdiag, q_eps with ranges={"q_diag": None, ...} to keep Q)'
            )
        point.update(q_diag=float(low[0, 0]), q_offdiag=float(low[1, 0]), q_eps=q_eps)
    point.update(
        freq_hz=_SEARCH_FREQ_HZ,
        amplitude=float(Sine(_SEARCH_FREQ_HZ).amplitude),
        phase=_SEARCH_PHASE,
        theta0=float(DEFAULT_THETA0),
        u1=_SEARCH_U[0],
        u2=_SEARCH_U[1],
    )
    return point


def decay_window(t, v, floor, *, start_fraction=1e-2, min_window=10.0, min_drop=1e3, min_points=20):
    """`fit_decay_rate`'s window of a decaying `v`, in JAX: a 0/1 weight per sample (on
    stop-gradient values, so a slope over it is differentiable in `v`)."""
    e0 = jax.lax.stop_gradient(jax.lax.cummax(v, reverse=True))
    vs = jax.lax.stop_gradient(v)
    idx = jnp.arange(v.shape[0])
    below = e0 <= start_fraction * jnp.max(vs)
    i0 = jnp.argmax(below)
    at_floor = (idx >= i0) & (vs <= floor)
    i1 = jnp.where(jnp.any(at_floor), jnp.argmax(at_floor), v.shape[0])
    last = jnp.maximum(i1 - 1, 0)
    clean = (
        jnp.any(below)
        & (i1 - i0 >= min_points)
        & ((t[last] - t[i0] >= min_window) | (e0[i0] >= min_drop * e0[last]))
    )
    w = jnp.where(clean, (idx >= i0) & (idx < i1), (t >= 0.5 * t[-1]) & (vs > floor))
    return w.astype(v.dtype)


def window_slope(t, v, w):
    """Minus the least-squares slope of `log` of `v`'s envelope over the weights `w`."""
    env = jax.lax.cummax(v, reverse=True)
    y = jnp.log(jnp.where(w > 0, env, 1.0))
    tm = jnp.sum(w * t) / jnp.sum(w)
    ym = jnp.sum(w * y) / jnp.sum(w)
    return -jnp.sum(w * (t - tm) * (y - ym)) / jnp.sum(w * (t - tm) ** 2)


def window_rate(t, v, floor, **window):
    """`fit_decay_rate`'s rate for a decaying `v`, in JAX (`decay_window`, `window_slope`)."""
    return window_slope(t, v, decay_window(t, v, floor, **window))


OBJECTIVES = SEARCH_OBJECTIVES
# Finite-difference step of the search's gradient, in the unconstrained coordinates
# (the box coordinate moves by at most a quarter of this times its range).
FD_STEP = 1e-4


@functools.partial(jax.jit, static_argnames="objective")
def _surrogates(ts, l_norm, id_err, omega_hat, lam, w0, floor, band, *, objective):
    """The surrogate of every point `[start, j]` (`j = 0` the start itself, `j > 0` its
    finite-difference neighbours) from its series `[start, j, sample]`: the `|l|` and
    identifier-error rates over the start's own windows, so a neighbour differs from it
    by the change of the series alone, as a derivative through the simulation would."""

    def one(l_n, e, om, lam, w0):
        penalty = 100.0 * jax.nn.relu(0.02 - lam)
        w_l = decay_window(ts, l_n[0], floor)
        rate = jax.vmap(window_slope, (None, 0, None))(ts, l_n, w_l)
        if objective == "rate":
            return rate + penalty
        if objective == "ratio":
            w_e = decay_window(ts, e[0], floor * (1.0 + w0[0] ** 2))
            nu = jax.vmap(window_slope, (None, 0, None))(ts, e, w_e)
            return rate / jnp.minimum(lam, nu) + penalty
        rel = jnp.abs(om - w0[:, None]) / w0[:, None]
        outside = jax.nn.sigmoid((rel - band) / (0.25 * band))
        return -jnp.sum(0.5 * (outside[:, 1:] + outside[:, :-1]) * jnp.diff(ts), axis=1)

    return jax.vmap(one)(l_norm, id_err, omega_hat, lam, w0)


def _evaluator(names, lo, hi, bases, objective, templates, settings, devices, chunk_size):
    """`evaluate(u) -> (surrogate, gradient)` of every start (rows of `u`): each start and
    its `len(names)` forward neighbours solved as one batch of Monte Carlo samples (the
    Monte Carlo's compiled chunk program, its measurement)."""
    t1, sample_hz = settings["t1"], settings["sample_hz"]
    ts = np.linspace(0.0, t1, int(round(sample_hz * t1)) + 1)
    program = _chunk_program(
        devices,
        float(settings["rtol"]),
        float(settings["atol"]),
        settings.get("method", LANE_METHOD),
    )
    sample = functools.partial(sample_modules, model=templates[0], identifier=templates[1])
    size = whole_shares(chunk_size, devices)
    n_dim = len(names)
    shifts = np.concatenate([np.zeros((1, n_dim)), FD_STEP * np.eye(n_dim)])

    def evaluate(u):
        u = np.asarray(u, dtype=float)
        n_starts = u.shape[0]
        frac = 1.0 / (1.0 + np.exp(-(u[:, None, :] + shifts[None])))  # (S, D + 1, D)
        coords = {k: np.repeat([b[k] for b in bases], n_dim + 1) for k in bases[0]}
        for i, k in enumerate(names):
            coords[k] = (float(lo[i]) + (float(hi[i]) - float(lo[i])) * frac[..., i]).reshape(-1)
        full = complete_sample({k: jnp.asarray(v) for k, v in coords.items()})
        full = {k: np.asarray(v) for k, v in full.items()}
        model_b, _, _ = sample(full)
        w0 = TWO_PI * full["freq_hz"]
        lam = -np.asarray(spectral_abscissa_batched(model_b, w0))
        parts = [
            _simulate_chunk(
                full,
                idx,
                program=program,
                size=size,
                sample=sample,
                ts=ts,
                segment=ts.size - 1,
                max_steps=settings["max_steps"],
            )
            for idx in np.array_split(np.arange(w0.size), -(-w0.size // size))
        ]
        series = {
            k: np.concatenate([p[k] for p in parts]) for k in ("l_norm", "id_err", "omega_hat")
        }
        shape = (n_starts, n_dim + 1)
        values = np.asarray(
            _surrogates(
                ts,
                *(series[k].reshape(shape + (-1,)) for k in ("l_norm", "id_err", "omega_hat")),
                lam.reshape(shape),
                w0.reshape(shape),
                settings["floor"],
                settings["band"],
                objective=objective,
            )
        )
        return values[:, 0], (values[:, 1:] - values[:, :1]) / FD_STEP

    return evaluate


def worst_case_search(
    *,
    key,
    box: ParameterBox | None = None,
    search: SearchSettings | None = None,
    optimizer: OptimizerSettings | None = None,
    t1: float = 60.0,
    solver: diffrax.AbstractSolver | None = None,
    stepsize_controller: diffrax.AbstractStepSizeController | None = None,
    decay: DecaySettings | None = None,
    run: RunSettings | None = None,
    **deprecated_keywords,
) -> WorstCaseResult:
    """Adam on the Monte Carlo's measurement from seeded points of the box (gradients by
    forward finite differences through the simulation, windows held fixed), then the
    best point found checked by a direct simulation.

    **Arguments:**

    - `key`: JAX PRNG key for the random starting points (keyword-only, required).
    - `box`: a `jf.ParameterBox` (default `jf.ParameterBox()`), the box of coordinates
      and the templates `model`, `identifier` of the searched systems, as in
      `monte_carlo_stability` (same rules, same errors); the check uses them too.
    - `search`: a `jf.SearchSettings` (default `jf.SearchSettings()`): the `objective`
      (`"rate"`: minimise the `|l|` decay rate; `"ratio"`: minimise it over
      `min(lambda, nu)`; `"convergence_time"`: maximise the smoothed time outside the
      `band`; all keep `lambda >= 0.02` by a penalty), the coordinates searched `names`
      (keys of `DEFAULT_RANGES`; default `SEARCH_NAMES` less any the box drops; the
      others keep `default_point(model, identifier, ranges)`, the templates' values), the
      starts (`n_starts` random ones, uniform in the inner 90% of the box, or `init`, a
      list of coordinate dicts, e.g. Monte Carlo samples' `row(i)`, whose unsearched
      coordinates are also kept) and a `callback(step, steps, best)` called after every
      Adam step with the best surrogate value so far.
    - `optimizer`: a `jf.OptimizerSettings`: `steps` Adam steps (default 30) of step size
      `learning_rate` (default 0.2, unconstrained coordinates); `patience`,
      `min_improvement` (default `None`, 1e-3): stop early once no start has lowered its
      best surrogate by more than the fraction `min_improvement` for `patience` steps in
      a row (`None`: always run `steps` steps); `history` then holds the steps run.
    - `t1`, `solver`, `stepsize_controller`, `decay` (its `sample_hz` and `floor`; the
      others must stay at their defaults): the simulation and measurement settings, as
      in `monte_carlo_stability`.
    - `run`: a `jf.RunSettings`; its `max_steps` (default 100000), `devices` (default:
      all local devices) and `chunk_size` (samples per compiled call, default 64) are
      used as in `monte_carlo_stability` (with the same values the search reuses its
      compiled program), its other fields must stay at their defaults. Each Adam step
      solves every start and its `len(names)` finite-difference neighbours, in chunks of
      `chunk_size`.

    **Returns:**

    A `WorstCaseResult`: every start's initial and best point and surrogate, the loss
    history, the best point and its `check` (a `PointCheck`).

    The keywords `objective=`, `names=`, `n_starts=` (and its older `starts=`), `init=`,
    `callback=`, `band=`, `metrics=` (its `band`) (`search=`), `ranges=`, `model=`,
    `identifier=` (`box=`), `rtol=`, `atol=` (`stepsize_controller=`), `max_steps=`,
    `chunk_size=`, `devices=` (`run=`), `steps=`, `learning_rate=`, `patience=`,
    `min_improvement=` (`optimizer=`), `sample_hz=`, `floor=` (`decay=`) are deprecated
    (one release, a `DeprecationWarning`, the same results).
    """
    where = "jf.worst_case_search"
    old = dict(deprecated_keywords)
    ranges, model, identifier = box_fields(where, box, old)
    objective, band, names, starts, init, callback = _search_fields(where, search, old)
    steps, learning_rate, patience, min_improvement = optimizer_settings(
        where, optimizer, old, **SEARCH_OPTIMIZER
    )
    measure = decay_settings(where, decay, old, uses=("sample_hz", "floor"))
    sample_hz, floor = measure["sample_hz"], measure["floor"]
    kw = lane_settings(
        where,
        solver,
        stepsize_controller,
        run,
        old,
        defaults=dict(max_steps=SEARCH_MAX_STEPS, chunk_size=64, devices=None),
    )
    method, rtol, atol = kw["method"], kw["rtol"], kw["atol"]
    max_steps, chunk_size, devices = kw["max_steps"], kw["chunk_size"], kw["devices"]
    if objective not in OBJECTIVES:
        raise ValueError(
            f"objective must be 'rate', 'ratio' or 'convergence_time', got {objective!r}"
        )
    coords = check_ranges(ranges)
    templates = check_templates(model, identifier, coords)
    names = tuple(k for k in SEARCH_NAMES if k in coords) if names is None else tuple(names)
    for k in names:
        if k not in coords or k == "r_hat0_offset":
            raise ValueError(
                f"cannot search {k!r}: use keys of DEFAULT_RANGES the box keeps (not "
                "r_hat0_offset, whose u1, u2 stay fixed, nor a dropped coordinate)"
            )
    for name, v, most in (("n_starts", starts, MAX_STARTS), ("steps", steps, MAX_ITERATIONS)):
        if not (isinstance(v, int) and 1 <= v <= most):
            raise ValueError(f"{name} must be an integer in [1, {most}], got {v!r}")
    for name, v in (
        ("learning_rate", learning_rate),
        ("t1", t1),
        ("sample_hz", sample_hz),
        ("rtol", rtol),
        ("atol", atol),
        ("floor", floor),
        ("band", band),
    ):
        check_positive(name, v)
    check_int("max_steps", max_steps, 1, most=MAX_STEPS_LIMIT)
    check_int("chunk_size", chunk_size, 1)
    warn_untuned("worst_case_search")
    if init is not None and (isinstance(init, (str, dict)) or len(init) == 0):
        raise ValueError("init must be a non-empty list of coordinate dicts (or None)")
    if init is not None and len(init) > MAX_STARTS:
        raise ValueError(f"init must hold at most {MAX_STARTS} points, got {len(init)}")
    if patience is not None:
        check_int("patience", patience, 1)
    check_positive("min_improvement", min_improvement)
    if callback is not None and not callable(callback):
        raise TypeError(f"callback must be callable or None, got {type(callback).__name__}")
    lo = jnp.array([coords[k][0] for k in names])
    hi = jnp.array([coords[k][1] for k in names])
    base = default_point(*templates, ranges)
    points = _starting_points(names, coords, starts, init, base, key=key)
    devices = check_devices(devices)
    # Each Adam step solves every start and its neighbours, a chunk at a time.
    check_sizes(
        "worst_case_search",
        len(points) * (len(names) + 1),
        whole_shares(chunk_size, devices),
        t1,
        sample_hz,
    )
    frac = np.array(
        [[(p[k] - coords[k][0]) / (coords[k][1] - coords[k][0]) for k in names] for p in points]
    ).clip(0.02, 0.98)
    u = jnp.asarray(np.log(frac) - np.log1p(-frac))
    settings = dict(
        t1=t1,
        sample_hz=sample_hz,
        rtol=rtol,
        atol=atol,
        method=method,
        max_steps=max_steps,
        floor=floor,
        band=band,
    )
    evaluate = _evaluator(
        names, lo, hi, points, objective, templates, settings, devices, chunk_size
    )
    stop = (patience, float(min_improvement))
    best = _adam(evaluate, u, steps, learning_rate, stop, callback)
    # The check measures as the Monte Carlo does (its step budget, its compiled program).
    check: dict[str, Any] = {
        k: settings[k] for k in ("t1", "sample_hz", "rtol", "atol", "method", "floor")
    }
    check.update(model=templates[0], identifier=templates[1], chunk_size=chunk_size)
    return _result(names, lo, hi, points, *best, objective, check, devices)


def _search_fields(where: str, search, old: dict) -> tuple:
    """`objective`, `band`, `names`, `n_starts`, `init`, `callback` of the search: from
    `search` (a `jf.SearchSettings`) or from the deprecated keywords in `old` (popped,
    each a `DeprecationWarning`; `starts=` for `n_starts=`, `metrics=` for its `band`),
    the old values as given (checked below with the same messages as before)."""
    aliases = {}
    for alias, field in (("starts", "n_starts"), ("metrics", "band")):
        if alias not in old:
            continue
        if field in old:
            refuse_both(where, alias, f"{field}=")
        if search is not None:
            refuse_both(where, alias, f"search=jf.SearchSettings({field}=...)")
        deprecated(where, alias, f"search=jf.SearchSettings({field}=...)")
        aliases[field] = old.pop(alias)
    if "band" in aliases:
        metrics = check_module("metrics", aliases["band"], MetricSettings)
        for k in ("window_fraction", "divergence_bound"):
            if getattr(metrics, k) != getattr(MetricSettings(), k):
                raise ValueError(f"{where}: metrics.{k} is not used here (leave it at its default)")
        aliases["band"] = plain(metrics.band)
    given = old_fields(where, old, SEARCH_FIELDS, "search", SearchSettings, search)
    if given or aliases:
        unset = SearchSettings()
        values = {k: old.pop(k) if k in old else plain(getattr(unset, k)) for k in SEARCH_FIELDS}
        return tuple({**values, **aliases}[k] for k in SEARCH_FIELDS)
    search = check_module("search", search, SearchSettings)
    return tuple(plain(getattr(search, k)) for k in SEARCH_FIELDS)


def _starting_points(names, box, starts, init, base, *, key) -> list[dict]:
    if init is not None:
        missing = [k for k in base if any(k not in p for p in init)]
        if missing:
            raise ValueError(f"init: every point needs the coordinates {', '.join(missing)}")
        return [{k: float(np.asarray(p[k])) for k in base} for p in init]
    frac = np.asarray(
        jax.random.uniform(_check_key(key), (starts, len(names)), minval=0.05, maxval=0.95)
    )
    return [
        {
            **base,
            **{k: box[k][0] + (box[k][1] - box[k][0]) * f[i] for i, k in enumerate(names)},
        }
        for f in frac
    ]


def _adam(evaluate, u, steps, learning_rate, stop, callback=None):
    """Adam on all starts at once (elementwise, so each start has its own optimiser) with
    `evaluate(u) -> (surrogate, gradient)` per start, stopped early when `stop =
    (patience, min_improvement)` says it has converged."""
    patience, min_improvement = stop
    stalled = 0
    opt = optax.adam(learning_rate)
    state = opt.init(u)
    size = u.shape[0]
    history, best_loss, best_u = [], np.full(size, np.inf), np.asarray(u)
    best_step = np.zeros(size, int)
    for step in range(steps + 1):
        loss, grad = evaluate(u)
        history.append(loss.tolist())
        better = np.isfinite(loss) & (loss < best_loss)
        # Relative to |best|: the surrogates are rates and ratios of order 0.01-1.
        gained = better & (best_loss - loss > min_improvement * np.abs(loss))
        stalled = 0 if (gained.any() or step == 0) else stalled + 1
        best_loss = np.where(better, loss, best_loss)
        best_u = np.where(better[:, None], np.asarray(u), best_u)
        best_step = np.where(better, step, best_step)
        if callback is not None:
            callback(step, steps, float(np.min(best_loss)))
        if patience is not None and stalled >= patience:
            break
        if step < steps:
            u, state = adam_update(opt, u, state, grad)
    return best_u, best_loss, best_step, history


def _point(names, lo, hi, u, base) -> dict:
    c = dict(base)
    frac = 1.0 / (1.0 + np.exp(-np.asarray(u)))
    c.update({k: float(lo[i] + (hi[i] - lo[i]) * frac[i]) for i, k in enumerate(names)})
    return c


class PointCheck(eqx.Module):
    """One box point simulated directly and measured as a Monte Carlo sample
    (`check_point`).

    Scalars: `lam` (= -spectral abscissa), `nu` and `rate_l` (fitted rates, 1/s),
    `predicted = min(lam, nu)`, `ratio = rate_l / predicted`, `meets` (`rate_l >= 0.9
    predicted`), `nu_floquet` (the exact identifier rate; NaN if its solve failed),
    `nu_window`, `l_window` (fit windows, s), `clean` (both windows clean), `t1_used`
    (the horizon measured), `rtol`, `status` (a `jf.SweepStatus` code: `OK`,
    `MAX_STEPS` or `NONFINITE`), `success` (`status == OK`), `convergence_time`,
    `theta_hat_max`, `num_steps` (-1 if nothing was measured). Per horizon tried
    (leading axis H): `horizons` (s), `horizon_max_steps`, `horizon_status`, and
    `horizon_nu`, `horizon_rate_l`, `horizon_ratio`, `horizon_clean` (NaN/False where
    the solve failed).
    """

    lam: Float[Array, ""]
    nu: Float[Array, ""]
    rate_l: Float[Array, ""]
    predicted: Float[Array, ""]
    ratio: Float[Array, ""]
    meets: Bool[Array, ""]
    nu_floquet: Float[Array, ""]
    nu_window: Float[Array, " 2"]
    l_window: Float[Array, " 2"]
    clean: Bool[Array, ""]
    t1_used: Float[Array, ""]
    rtol: Float[Array, ""]
    status: Int[Array, ""]
    success: Bool[Array, ""]
    convergence_time: Float[Array, ""]
    theta_hat_max: Float[Array, ""]
    num_steps: Int[Array, ""]
    horizons: Float[Array, " H"]
    horizon_max_steps: Int[Array, " H"]
    horizon_status: Int[Array, " H"]
    horizon_nu: Float[Array, " H"]
    horizon_rate_l: Float[Array, " H"]
    horizon_ratio: Float[Array, " H"]
    horizon_clean: Bool[Array, " H"]


def check_point(
    c: dict,
    *,
    t1=60.0,
    sample_hz=20.0,
    rtol=STABILITY_RTOL,
    atol=STABILITY_ATOL,
    max_steps=STABILITY_MAX_STEPS,
    method: str = LANE_METHOD,
    floor=1e-10,
    extend=4.0,
    extensions: int = 2,
    chunk_size: int = 64,
    devices=None,
    model: TrackingModel | None = None,
    identifier: AbstractIdentifier | None = None,
) -> PointCheck:
    """Simulate box point `c` directly and measure it as a Monte Carlo sample (again over
    `t1 extend^k`, k <= `extensions`, while a fit window is not clean, as the Monte Carlo
    does).

    The solve is the Monte Carlo's own compiled program (`chunk_size` lanes over
    `devices`, the point repeated), so with the same settings the two measure alike and
    compile once. `max_steps` is the solver's step budget for `t1` and grows with the
    horizon, as in the Monte Carlo. A solve that still runs out of steps (or a candidate
    whose loop diverges) is flagged, not raised: `status` says which, `success` is False
    and the rates measured from it are NaN; the last clean horizon's values are kept if
    there is one. `convergence_time` is the Monte Carlo's (2% band). `model`,
    `identifier`: the templates `c` fills in, as in `monte_carlo_stability` (a
    coordinate of `c` the template has no field for is a ValueError naming it).

    **Returns:**

    A `PointCheck`.
    """
    check_int("chunk_size", chunk_size, 1)
    devices = check_devices(devices)
    size = whole_shares(chunk_size, devices)
    s1 = complete_sample({k: jnp.asarray(v, dtype=float) for k, v in c.items()})
    s = {k: np.asarray(v)[None] for k, v in s1.items()}  # one row, repeated to `size`
    sample = functools.partial(sample_modules, model=model, identifier=identifier)
    loop, ident, stim = sample(s1)
    w0 = TWO_PI * c["freq_hz"]
    lam = -float(spectral_abscissa_batched(loop, w0))
    nan = float("nan")
    rows, status, last, measured = [], SweepStatus.OK, None, None
    program = _chunk_program(devices, float(rtol), float(atol), method)
    for k in range(extensions + 1):
        duration = t1 * extend**k
        ts = np.linspace(0.0, duration, int(round(sample_hz * duration)) + 1)
        steps = int(max_steps * extend**k)  # the step count grows with the duration
        sig = _simulate_chunk(
            s,
            np.zeros(1, int),
            program=program,
            size=size,
            sample=sample,
            ts=ts,
            segment=int(round(sample_hz * t1)),
            max_steps=steps,
        )
        if not bool(sig["success"][0]):  # out of steps: flag it, keep the shorter horizons
            status = SweepStatus.MAX_STEPS
        elif not (np.all(np.isfinite(sig["l_norm"])) and np.all(np.isfinite(sig["id_err"]))):
            status = SweepStatus.NONFINITE
        if status != SweepStatus.OK:
            rows.append((duration, steps, status, nan, nan, nan, False))
            break
        last = sig
        nu, nu0, nu1, nu_clean = fit_decay_rate(ts, sig["id_err"][0], floor=floor * (1 + w0**2))
        rate, l0, l1, l_clean = fit_decay_rate(ts, sig["l_norm"][0], floor=floor)
        measured = (duration, nu, nu0, nu1, nu_clean, rate, l0, l1, l_clean)
        clean = bool(nu_clean and l_clean)
        rows.append((duration, steps, SweepStatus.OK, nu, rate, rate / min(lam, nu), clean))
        if clean or extend <= 1:
            break
    duration, nu, nu0, nu1, nu_clean, rate, l0, l1, l_clean = measured or (
        (nan,) * 4 + (False,) + (nan,) * 3 + (False,)
    )
    predicted = min(lam, nu) if measured else nan
    cols = list(zip(*rows))
    return PointCheck(
        lam=jnp.asarray(lam),
        nu=jnp.asarray(nu),
        rate_l=jnp.asarray(rate),
        predicted=jnp.asarray(predicted),
        ratio=jnp.asarray(rate / predicted if measured else nan),
        meets=jnp.asarray(bool(measured and rate >= 0.9 * predicted)),
        nu_floquet=jnp.asarray(_floquet_or_nan(ident, stim)),
        nu_window=jnp.asarray([nu0, nu1]),
        l_window=jnp.asarray([l0, l1]),
        clean=jnp.asarray(bool(nu_clean and l_clean)),
        t1_used=jnp.asarray(duration),
        rtol=jnp.asarray(float(rtol)),
        status=jnp.asarray(int(status)),
        success=jnp.asarray(status == SweepStatus.OK),
        convergence_time=jnp.asarray(nan if last is None else float(last["convergence_time"][0])),
        theta_hat_max=jnp.asarray(nan if last is None else float(last["theta_hat_max"][0])),
        num_steps=jnp.asarray(-1 if last is None else int(last["num_steps"][0])),
        horizons=jnp.asarray(cols[0], dtype=float),
        horizon_max_steps=jnp.asarray(cols[1], dtype=int),
        horizon_status=jnp.asarray([int(v) for v in cols[2]], dtype=int),
        horizon_nu=jnp.asarray(cols[3], dtype=float),
        horizon_rate_l=jnp.asarray(cols[4], dtype=float),
        horizon_ratio=jnp.asarray(cols[5], dtype=float),
        horizon_clean=jnp.asarray(cols[6], dtype=bool),
    )


def _floquet_or_nan(ident, stim) -> float:
    try:
        return float(floquet_rate_or_nan(ident, stim))
    except RuntimeError:  # its solve ran out of steps: no rate, flagged by the NaN
        return float("nan")


class WorstCaseResult(eqx.Module):
    """What `worst_case_search` found (S starts, D searched coordinates, K = steps + 1
    evaluations).

    - `names`, `objective`: the searched coordinates (order of the D axes) and the loss.
    - `lo`, `hi` (D,): the box.
    - `initial_params`, `params` (S, D): each start's point and its best point.
    - `initial_loss`, `best_loss` (S,): the surrogate there; `best_step` (S,): the Adam
      step of the best point; `history` (K, S): the surrogate at every step.
    - `best_start`: the start with the lowest surrogate; `at_box_face` (D,): which of its
      coordinates ended on a face of the box (sigmoid argument beyond +-4).
    - `point`: the best point with every coordinate (also the unsearched ones).
    - `check`: that point simulated directly (`PointCheck`).
    """

    lo: Float[Array, " D"]
    hi: Float[Array, " D"]
    initial_params: Float[Array, "S D"]
    params: Float[Array, "S D"]
    initial_loss: Float[Array, " S"]
    best_loss: Float[Array, " S"]
    best_step: Int[Array, " S"]
    history: Float[Array, "K S"]
    best_start: Int[Array, ""]
    at_box_face: Bool[Array, " D"]
    point: dict[str, Float[Array, ""]]
    check: PointCheck
    names: tuple[str, ...] = eqx.field(static=True)
    objective: str = eqx.field(static=True)

    @property
    def best_params(self) -> Float[Array, " D"]:
        """The searched coordinates of the best point (order of `names`)."""
        return self.params[self.best_start]


def _result(
    names, lo, hi, bases, best_u, best_loss, best_step, history, objective, settings, devices
):
    i = int(np.argmin(best_loss))
    points = [_point(names, lo, hi, u, b) for u, b in zip(best_u, bases)]
    found = points[i]
    return WorstCaseResult(
        lo=jnp.asarray(lo),
        hi=jnp.asarray(hi),
        initial_params=jnp.asarray([[b[k] for k in names] for b in bases]),
        params=jnp.asarray([[p[k] for k in names] for p in points]),
        initial_loss=jnp.asarray(history[0], dtype=float),
        best_loss=jnp.asarray(best_loss, dtype=float),
        best_step=jnp.asarray(best_step, dtype=int),
        history=jnp.asarray(history, dtype=float),
        best_start=jnp.asarray(i),
        at_box_face=jnp.asarray(np.abs(np.asarray(best_u[i], dtype=float)) > 4.0),
        point={k: jnp.asarray(float(v)) for k, v in found.items()},
        check=check_point(found, **settings, devices=devices),
        names=tuple(names),
        objective=objective,
    )

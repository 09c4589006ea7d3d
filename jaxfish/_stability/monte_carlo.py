"""`monte_carlo_stability`: Propositions 1 and 2 tested on random systems, rates measured.

Each sample draws gains, identifier settings, a single-sine stimulus and initial
conditions from a box; `lambda = -spectral_abscissa` comes from the characteristic
polynomial (`maps.py`), the trajectory from the sweep's lane engine
(`runge_kutta.integrate_sampled`: Dopri8, each sample its own step control, a step
landing on every sample time; a chunk of samples per compiled call, sharded over the
CPU devices, the same two compiled programs for every horizon), and the exponential
rates of the identifier error `|(r_hat - r, theta_hat - theta)|` (`nu`) and of `|l(t)|`
from log-linear least squares over a window where the decay is clean
(`fit_decay_rate`). Prop. 2 predicts that `|l|` decays at least at `min(lambda, nu)`.

The lane engine replaced `jf.simulate` under `jax.vmap` (diffrax's Dopri8 with dense
output), which measured the same rates (to about 1e-7) at several times the cost;
`series_of` still measures one sample that way, as a reference.
"""

from __future__ import annotations

import functools
import math
import pathlib
import sys
import typing

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, PartitionSpec

from .._batching import broadcast_module, require_single
from .._config import warn_untuned
from .._identifier import AdaptiveIdentifier, safe_sqrt
from .._interfaces import AbstractIdentifier
from .._limits import check_points
from .._model import TrackingModel
from .._options import (
    DECAY,
    STABILITY_MAX_STEPS,
    STABILITY_SOLVER,
    DecaySettings,
    InitialState,
    ParameterBox,
    RunSettings,
    box_fields,
    decay_settings,
    lane_settings,
    method_of,
)
from .._simulate import CONVERGENCE_BAND, convergence_time, simulate
from .._stimulus import TWO_PI, Sine
from .._sweep.runge_kutta import MAX_STEPS_LIMIT, SweepStatus, integrate_sampled, start_lanes
from .._sweep.store import SweepStore
from .._system import initial_state, observe, vector_field
from .._tolerance import state_scales
from .._validation import as_float_array, check_int, check_key
from .floquet import identifier_floquet_rate
from .maps import check_devices, spectral_abscissa_batched, whole_shares
from .monte_carlo_result import BASE_KEYS, MonteCarloResult, measure_rates

# Uniform sampling ranges (lo, hi); lo == hi fixes a value. Am = [[-am_a, 1], [-am_b, -am_c]]
# (Hurwitz: trace < 0 and det = am_a am_c + am_b > 0); Q = L L^T + q_eps I with L lower
# triangular (diagonal q_diag, off-diagonal q_offdiag); r_hat0 = r(0) + amplitude *
# (u1, w0 u2) with u1, u2 from r_hat0_offset (so it starts "a few amplitudes" away).
DEFAULT_RANGES: dict[str, tuple[float, float]] = {
    "k1": (2.5, 3.8),
    "k2": (0.4, 4.6),
    "k3": (1.5, 4.1),  # fish "hope" fits (REFERENCES)
    "tau": (0.078, 0.149),
    "k4": (0.5, 6.0),
    "zeta": (0.02, 1.0),
    "gamma": (50.0, 400.0),
    "am_a": (1.0, 8.0),
    "am_b": (0.0, 16.0),
    "am_c": (1.0, 8.0),
    "q_diag": (0.3, 2.0),
    "q_offdiag": (-1.0, 1.0),
    "q_eps": (0.1, 0.1),
    "freq_hz": (0.1, 2.05),
    "amplitude": (0.3, 2.0),
    "phase": (0.0, TWO_PI),
    "theta0": (-((TWO_PI * 2.5) ** 2), 20.0),
    "r_hat0_offset": (-3.0, 3.0),
}
#: Public name of the default sampling box.
MONTE_CARLO_RANGES = DEFAULT_RANGES
_POSITIVE = ("k3", "tau", "gamma", "am_a", "am_c", "q_diag", "q_eps", "freq_hz", "amplitude")
_NONNEGATIVE = ("zeta", "am_b")
_SCALARS = tuple(k for k in DEFAULT_RANGES if k != "r_hat0_offset")


# The box coordinates that set fields of the templates (`model`, `identifier`): a
# range of None drops one (the template's own value is used). Am and Q are built from
# three coordinates each, so those are dropped (or kept) together.
_MODEL_COORDS = ("k1", "k2", "k3", "k4", "zeta", "tau")
_OSCILLATOR_COORDS = ("k4", "zeta")  # the default oscillator's; not an explicit internal model's
_GROUPS = {"Am": ("am_a", "am_b", "am_c"), "Q": ("q_diag", "q_offdiag", "q_eps")}
_DROPPABLE = _MODEL_COORDS + ("gamma",) + _GROUPS["Am"] + _GROUPS["Q"]


def check_ranges(ranges: dict | None) -> dict[str, tuple[float, float]]:
    """`DEFAULT_RANGES` updated by `ranges`, validated (ValueError naming the key); a
    coordinate whose range is `None` is dropped (the template's value is used)."""
    if ranges is not None and not isinstance(ranges, dict):
        raise TypeError(f"ranges must be a dict of (lo, hi) pairs, got {type(ranges).__name__}")
    out: dict = dict(DEFAULT_RANGES)
    for key, value in (ranges or {}).items():
        if key not in DEFAULT_RANGES:
            raise ValueError(f"unknown range {key!r}; known: {', '.join(DEFAULT_RANGES)}")
        if value is None:
            if key not in _DROPPABLE:
                raise ValueError(
                    f"ranges[{key!r}] = None: only the template coordinates "
                    f"({', '.join(_DROPPABLE)}) can be dropped"
                )
            out[key] = None
            continue
        try:
            lo, hi = (float(v) for v in value)
        except (TypeError, ValueError) as err:
            raise ValueError(f"ranges[{key!r}] must be a pair (lo, hi), got {value!r}") from err
        if not (np.isfinite(lo) and np.isfinite(hi) and lo <= hi):
            raise ValueError(f"ranges[{key!r}] must be finite with lo <= hi, got {value!r}")
        if (key in _POSITIVE and lo <= 0) or (key in _NONNEGATIVE and lo < 0):
            sign = "> 0" if key in _POSITIVE else ">= 0"
            raise ValueError(f"ranges[{key!r}] must be {sign}, got {value!r}")
        out[key] = (lo, hi)
    for field, group in _GROUPS.items():
        dropped = [k for k in group if out[k] is None]
        if dropped and len(dropped) < len(group):
            raise ValueError(
                f"ranges: {', '.join(group)} build {field} together; drop all three or none "
                f"(dropped: {', '.join(dropped)})"
            )
    return {k: v for k, v in out.items() if v is not None}


def check_templates(model, identifier, coords) -> tuple[TrackingModel, AbstractIdentifier]:
    """The templates (`TrackingModel()` / `AdaptiveIdentifier()` for None), checked to be
    one system each, of one frequency, and to have a field for every coordinate of
    `coords` that sets one (ValueError naming the coordinate)."""
    model = TrackingModel() if model is None else model
    identifier = AdaptiveIdentifier() if identifier is None else identifier
    if not isinstance(model, TrackingModel):
        raise TypeError(f"model must be a jf.TrackingModel or None, got {type(model).__name__}")
    if not isinstance(identifier, AbstractIdentifier):
        raise TypeError(
            f"identifier must be a jf.AbstractIdentifier or None, got {type(identifier).__name__}"
        )
    require_single("model", model)
    require_single("identifier", identifier)
    n = identifier.num_frequencies
    if n != 1 or not identifier.uses_r_hat0:
        raise ValueError(
            f"identifier must estimate one sine with an (r_hat, theta_hat) estimate "
            f"(jf.AdaptiveIdentifier, normalized or not), got {type(identifier).__name__} "
            f"of {n} frequencies: Props. 1-2 and the identifier error nu = |(r_hat - r, "
            "theta_hat - theta)| are defined against one sine"
        )
    model.internal(1)  # an explicit internal model must have one frequency (raises)
    if model.internal_model is not None:
        taken = [k for k in _OSCILLATOR_COORDS if k in coords]
        if taken:
            raise ValueError(
                f"the model's explicit internal_model has no {' or '.join(taken)} "
                f"(those are the default oscillator's): drop them from the box with "
                f"ranges={{{', '.join(repr(k) + ': None' for k in taken)}}} (the internal "
                "model's own fields are kept)"
            )
    for field, group in {"gamma": ("gamma",), **_GROUPS}.items():
        if not any(k in coords for k in group):
            continue
        value = getattr(identifier, field, None)
        if not (isinstance(value, jax.Array) and value.shape == _PAPER[field].shape):
            raise ValueError(
                f"the identifier {type(identifier).__name__} has no field {field} of shape "
                f"{jnp.shape(_PAPER[field])} for the sampled {', '.join(group)}: drop "
                f"{'them' if len(group) > 1 else 'it'} from the box with ranges="
                f"{{{', '.join(repr(k) + ': None' for k in group)}}}"
            )
    return model, identifier


# Field shapes of one system of the paper's identifier (read lazily: no arrays at import).
_PAPER = {"gamma": np.zeros(()), "Am": np.zeros((2, 2)), "Q": np.zeros((2, 2))}


def _check_key(key):
    return check_key("key", key)


def sample_parameters(n: int, ranges: dict | None = None, *, key) -> dict[str, np.ndarray]:
    """Draw `n` samples: scalars `(n,)`, `Am`, `Q` `(n, 2, 2)`, `r_hat0` `(n, 2)` (a
    coordinate dropped by a `None` range is absent, and so are `Am` / `Q` then).

    Sample `i` uses `fold_in(key, i)`, split once per quantity, so it does not depend on
    `n` or on chunking: the first 1024 samples of a 4096-sample run are the 1024-run.
    """
    key, ranges = _check_key(key), check_ranges(ranges)
    names = _SCALARS + ("u1", "u2")
    span = {**ranges, "u1": ranges["r_hat0_offset"], "u2": ranges["r_hat0_offset"]}
    # A dropped coordinate is still drawn (and discarded): every other keeps its stream.
    lo = jnp.array([span.get(k, (0.0, 0.0))[0] for k in names])
    hi = jnp.array([span.get(k, (0.0, 0.0))[1] for k in names])
    # Fixed blocks of sample indices: one compiled program for every n.
    draws = np.concatenate(
        [np.asarray(_draw(key, jnp.arange(i, i + _BLOCK), lo, hi)) for i in range(0, n, _BLOCK)]
    )[:n]
    s = {k: draws[:, j] for j, k in enumerate(names) if k in span}
    return {k: np.asarray(v) for k, v in complete_sample(s).items()}


_BLOCK = 256

# Longer runs than t1 extend**MAX_EXTENSIONS are never needed to see a decay.
MAX_EXTENSIONS = 16


@jax.jit
def _draw(key, idx, lo, hi):
    """Uniform draws `(len(idx), len(lo))`: sample `i`, quantity `j` from the `j`-th key of
    `split(fold_in(key, i))`."""

    def one(i):
        keys = jax.random.split(jax.random.fold_in(key, i), lo.shape[0])
        return jax.vmap(lambda k, a, b: jax.random.uniform(k, (), minval=a, maxval=b))(keys, lo, hi)

    return jax.vmap(one)(idx)


def complete_sample(c: dict) -> dict:
    """Box coordinates -> also `Am`, `Q` (`(..., 2, 2)`) and `r_hat0` (`(..., 2)`), in jnp
    (differentiable; `u1, u2` are the offsets of `r_hat0` from `r(0)` in amplitudes).
    `Am` / `Q` are built only when their coordinates are present (not dropped)."""
    c = dict(c)
    one = jnp.ones_like(c["freq_hz"])
    if "am_a" in c:
        am = jnp.stack(
            [jnp.stack([-c["am_a"], one], -1), jnp.stack([-c["am_b"], -c["am_c"]], -1)], -2
        )
        c["Am"] = am
    if "q_diag" in c:
        low = jnp.stack(
            [jnp.stack([c["q_diag"], 0 * one], -1), jnp.stack([c["q_offdiag"], c["q_diag"]], -1)],
            -2,
        )
        q = low @ jnp.swapaxes(low, -1, -2) + c["q_eps"][..., None, None] * jnp.eye(2)
        c["Q"] = 0.5 * (q + jnp.swapaxes(q, -1, -2))
    w0, a, phi = TWO_PI * c["freq_hz"], c["amplitude"], c["phase"]
    c["r_hat0"] = jnp.stack(
        [a * jnp.sin(phi) + a * c["u1"], a * w0 * jnp.cos(phi) + a * w0 * c["u2"]], -1
    )
    return c


_M = typing.TypeVar("_M", bound=eqx.Module)


def sample_modules(
    s: dict,
    *,
    model: TrackingModel | None = None,
    identifier: AbstractIdentifier | None = None,
) -> tuple[TrackingModel, AbstractIdentifier, Sine]:
    """`(model, identifier, stimulus)` batched over the samples of `s` (leading axis): the
    templates (default `TrackingModel()`, `AdaptiveIdentifier()`) broadcast to the batch,
    with each field that `s` samples (`k1`..`tau`, `gamma`, `Am`, `Q`) replaced, so their
    static configuration (`pade_order`, `normalized`, ...) and unsampled fields are kept."""
    coords = [k for k in _DROPPABLE if k in s]
    model, identifier = check_templates(model, identifier, coords)
    batch = jnp.shape(s["freq_hz"])
    model = _with_fields(model, batch, {k: s[k] for k in _MODEL_COORDS if k in s})
    identifier = _with_fields(identifier, batch, {k: s[k] for k in ("gamma", "Am", "Q") if k in s})
    stim = Sine(jnp.asarray(s["freq_hz"]), jnp.asarray(s["amplitude"]), jnp.asarray(s["phase"]))
    return model, identifier, stim


def _with_fields(module: _M, batch, fields) -> _M:
    module = typing.cast(_M, broadcast_module(module, tuple(batch)))
    if fields:
        names = tuple(fields)
        module = eqx.tree_at(
            lambda m: tuple(getattr(m, k) for k in names),
            module,
            tuple(jnp.asarray(fields[k], dtype=float) for k in names),
        )
    # tree_at bypasses __init__: rerun the template's checks on the concrete samples
    # (e.g. a normalised identifier's lambda_m <= max_lambda_m for each sampled Am, Q).
    module.__check_init__()  # pyright: ignore[reportAttributeAccessIssue]
    return module


def series_of(model, ident, stim, theta0, r_hat0, *, ts, t1, rtol, atol, max_steps) -> dict:
    """One sample simulated by `jf.simulate` (diffrax, `make_solver()`) and reduced to the
    signals the rates need (sampled at `ts`): the direct measurement the lane solve of
    the Monte Carlo is checked against."""
    traj = simulate(
        model,
        ident,
        stim,
        t1=t1,
        ts=ts,
        initial=InitialState(theta0=theta0, r_hat0=r_hat0),
        stepsize_controller=diffrax.PIDController(rtol=rtol, atol=atol),
        run=RunSettings(max_steps=max_steps),
        solver=make_solver(),
    )
    return series_of_trajectory(traj, stim)


def make_solver() -> diffrax.AbstractSolver:
    """The diffrax solver of `series_of` (the lane solve runs the same tableau,
    `LANE_METHOD`): 8th order, because at the tight tolerances the rate fits need it
    takes several times fewer steps than `simulate`'s Tsit5, which more than pays for
    its stages."""
    return STABILITY_SOLVER()


def pointwise_signals(r, r_hat, theta_hat, x, x_ideal, w0) -> dict:
    """The identifier error `|(r_hat - r, theta_hat + w0^2)|` and `|l|`, `|x|` at each
    sample (time on the axis before the states')."""
    d_r = r_hat - r
    # safe_sqrt: l(0) = 0, and the norm's gradient there must be finite.
    return dict(
        id_err=safe_sqrt(jnp.sum(d_r**2, -1) + (theta_hat + w0**2) ** 2),
        l_norm=safe_sqrt(jnp.sum((x - x_ideal) ** 2, -1)),
        x_norm=safe_sqrt(jnp.sum(x**2, -1)),
    )


def series_of_trajectory(traj, stim) -> dict:
    """The signals the rates need, from a simulated `traj` of the stimulus `stim`."""
    return dict(
        **pointwise_signals(
            traj.r, traj.r_hat, traj.theta_hat, traj.x, traj.x_ideal, stim.ideal_omega
        ),
        convergence_time=traj.convergence_time(),
        theta_hat_max=jnp.max(traj.theta_hat),
        success=traj.success,
        num_steps=traj.num_steps,
    )


# `make_solver()`'s tableau in the lane engine: the Monte Carlo, its checks and the
# search's solves (one choice, so that they measure alike).
LANE_METHOD = method_of(STABILITY_SOLVER())


def _lane_system(model, ident, stim):
    loop = model.loop(ident.num_frequencies)
    return loop, (loop, ident, stim, ident.precompute())


def _lane_signals(loop, ident, stim, y) -> dict:
    """`pointwise_signals`, `omega_hat`, `theta_hat` of lane states `y` (each `(K, N)`,
    time first so the `(N,)` module fields broadcast), returned lanes first `(N, K)`."""
    sig = observe(loop, ident, stim, y)
    w0 = stim.ideal_omega
    out = pointwise_signals(sig["r"], sig["r_hat"], sig["theta_hat"], sig["x"], sig["x_ideal"], w0)
    out.update(omega_hat=sig["omega_hat"], theta_hat=sig["theta_hat"])
    return {k: jnp.swapaxes(v, 0, 1) for k, v in out.items()}


def _state_atol(loop, ident, stim, atol):
    # `simulate`'s and `sweep`'s rule: each state's tolerance follows its own scale.
    return tuple(atol * s for s in state_scales(loop, ident, stim))


@functools.cache
def _chunk_program(devices: tuple, rtol: float, atol: float, method: str = LANE_METHOD):
    """The compiled lane solve of a chunk of samples, in two programs: `start` (initial
    states, first step) and `advance` (through the next samples of `ts`, landing a step on
    each), so every horizon reuses the same two (`_simulate_chunk` calls `advance` once
    per segment of samples)."""

    def start(model, ident, stim, theta0, r_hat0, span):
        loop, args = _lane_system(model, ident, stim)
        y0 = jax.vmap(initial_state)(loop, ident, stim, theta0, (r_hat0[:, 0], r_hat0[:, 1]))
        begin = start_lanes(
            vector_field,
            tuple(y0),
            args,
            jnp.zeros_like(span),
            span,
            method=method,
            rtol=rtol,
            atol=_state_atol(loop, ident, stim, atol),
        )
        return begin, _lane_signals(loop, ident, stim, tuple(v[None] for v in begin.y))

    def advance(model, ident, stim, begin, ts, max_steps):
        loop, args = _lane_system(model, ident, stim)
        samples, end = integrate_sampled(
            vector_field,
            begin,
            args,
            ts,
            method=method,
            rtol=rtol,
            atol=_state_atol(loop, ident, stim, atol),
            max_steps=max_steps,
        )
        return end, _lane_signals(loop, ident, stim, samples)

    if len(devices) == 1:
        return jax.jit(start), jax.jit(advance)
    lanes, shared = PartitionSpec("lanes"), PartitionSpec()
    mesh = Mesh(np.array(devices), ("lanes",))

    def sharded(fn, in_specs):
        return jax.jit(
            jax.shard_map(fn, mesh=mesh, in_specs=in_specs, out_specs=lanes, check_vma=False)
        )

    return (
        sharded(start, lanes),
        sharded(advance, (lanes, lanes, lanes, lanes, shared, shared)),
    )


@jax.jit
def _reductions(ts, omega_hat, theta_hat, omega_ref, success):
    """`Trajectory.convergence_time` (NaN where unknown or failed) and `max theta_hat`
    of each lane's whole series."""
    t, unknown = jax.vmap(convergence_time, (None, 0, 0, None))(
        ts, omega_hat, omega_ref, CONVERGENCE_BAND
    )
    return jnp.where(unknown | ~success, jnp.nan, t), jnp.max(theta_hat, axis=1)


def _simulate_chunk(s, idx, *, program, size, sample, ts, segment, max_steps):
    """Simulate the samples `idx` (padded to `size` by repeating the last) at the times
    `ts` (from 0), `segment` samples per call of the compiled `advance` -> numpy dict of
    `series_of`'s signals and the `omega_hat` series; `sample` builds the modules of a
    dict of samples."""
    start, advance = program
    take = np.concatenate([idx, np.full(size - idx.size, idx[-1])])
    sub = {k: v[take] for k, v in s.items()}
    model, ident, stim = sample(sub)
    theta0, r_hat0 = jnp.asarray(sub["theta0"]), jnp.asarray(sub["r_hat0"])
    state, first = start(model, ident, stim, theta0, r_hat0, jnp.full(size, ts[-1]))
    parts = [first]
    budget = jnp.asarray(max_steps, jnp.int32)
    for j in range(1, ts.size, segment):
        times = ts[j : j + segment]
        # The last segment is padded with its last time: empty intervals take no step.
        padded = np.concatenate([times, np.full(segment - times.size, times[-1])])
        state, sig = advance(model, ident, stim, state, jnp.asarray(padded), budget)
        parts.append({k: v[:, : times.size] for k, v in sig.items()})
    success = state.status == int(SweepStatus.OK)
    # A failed lane's series ends where it stopped: NaN, so nothing is fitted to it.
    series = {
        k: jnp.where(success[:, None], jnp.concatenate([p[k] for p in parts], axis=1), jnp.nan)
        for k in parts[0]
    }
    tc, theta_max = _reductions(
        jnp.asarray(ts), series["omega_hat"], series.pop("theta_hat"), stim.ideal_omega, success
    )
    series.update(
        convergence_time=tc,
        theta_hat_max=theta_max,
        success=success,
        num_steps=state.num_steps,
        status=state.status,
    )
    return {k: np.asarray(v)[: idx.size] for k, v in series.items()}


def _run(s, lam, idx_all, solve, size, store, progress, desc, measure, sample):
    """Simulate and measure the samples `idx_all` in chunks of `size` (resuming from
    `store`); the measurements come back in the order of `idx_all`. A chunk is stored
    measured, not as its series: a few columns per sample instead of thousands, so
    writing and resuming cost little."""
    chunks = [idx_all[i : i + size] for i in range(0, idx_all.size, size)]
    measured = {}
    for i, idx in enumerate(_bar(chunks, progress, desc)):
        part = store.load(i) if store is not None and store.has(i) else None
        if part is None:
            series = solve(s, idx, size=size, sample=sample)
            part = measure({k: v[idx] for k, v in s.items()}, lam[idx], series)
            if store is not None:
                store.save(i, idx, part)
        for k, v in part.items():
            measured.setdefault(k, np.zeros((idx_all.size,) + v.shape[1:], v.dtype))[
                i * size : i * size + idx.size
            ] = v
    return measured


def monte_carlo_stability(
    n: int,
    # A dict: the deprecated positional `ranges` (one release).
    box: ParameterBox | dict | None = None,
    *,
    key,
    t1: float = 60.0,
    solver: diffrax.AbstractSolver | None = None,
    stepsize_controller: diffrax.AbstractStepSizeController | None = None,
    decay: DecaySettings | None = None,
    run: RunSettings | None = None,
    out=None,
    **deprecated_keywords,
) -> MonteCarloResult:
    """Sample `n` random systems, simulate each, and test Prop. 2's rate `min(lambda, nu)`.

    **Arguments:**

    - `n`: number of samples.
    - `box`: a `jf.ParameterBox` (default `jf.ParameterBox()`): its `ranges`, overrides
      of `DEFAULT_RANGES` (keys and meanings documented there), and its templates
      `model`, `identifier` (see below).
    - `key`: a JAX PRNG key, keyword-only and required (results are reproducible from it).
    - `t1`: duration (s) of the saved signals.
    - `solver`, `stepsize_controller`: the lane solve, an adaptive lane-engine solver
      (default `diffrax.Dopri8()`; `diffrax.Tsit5()`, `diffrax.Dopri5()`) and a
      `diffrax.PIDController` (default `rtol=1e-10, atol=1e-12`, tight: the rates are
      fitted down to `floor`, and the identifier error's own floor is about
      `1e-13 (1 + w0^2)`; `atol` relative to each state's scale, as in `jf.sweep`).
    - `run`: a `jf.RunSettings`; its `max_steps` (default 400000), `chunk_size` (samples
      per compiled call, sharded over `devices`; default 64), `progress` (a progress bar
      on stderr) and `devices` (default: all local devices) are used, its other fields
      must stay at their defaults. The lane solve is about 3x faster with XLA's CPU
      multi-output fusion (`jf.configure()` turns it on); without it a `RuntimeWarning`
      says so.
    - `decay`: a `jf.DecaySettings`, the measurement: `sample_hz` (default 20 Hz) of the
      saved signals; `floor`, `start_fraction`, the fit-window rule of `fit_decay_rate`
      (the identifier error's floor is scaled by `1 + w0^2`, since `theta ~ -w0^2`
      carries that error); `threshold`: a sample meets Prop. 2 if its `|l|` rate >=
      `threshold min(lambda, nu)`; `extend`, `extensions`: samples without a clean fit
      window for `nu` or `|l|` within `t1` (slow identifiers) are simulated again over
      `extend * t1` and measured there, up to `extensions` times (`t1 extend^k`;
      `extend=1` turns this off). Every sample gets the same rule, whether it passes or
      not.
    - `out`: directory; each finished chunk is written there (Parquet) and a rerun with
      the same arguments resumes without recomputing it.
    - `box.model`, `box.identifier`: templates of the sampled systems (default `TrackingModel()`,
      `AdaptiveIdentifier()`). Each sample is its template with the fields the box
      samples (`k1`..`tau`, `gamma`, `Am`, `Q`) replaced, so the static configuration
      (`pade_order`, `normalized=True`, ...) and the other fields (`lambda_m`, an explicit
      `internal_model`) are kept. A coordinate the template has no field for is a
      ValueError: drop it with `ranges={"k4": None, "zeta": None}` (for a model with an
      explicit `internal_model`), and a range of `None` likewise keeps any template
      field unsampled. The identifier must estimate one sine (`r_hat`, `theta_hat`):
      `nu` and Props. 1-2 are defined against it. `nu_floquet` is NaN where the exact
      Floquet rate does not apply (the normalised law, a projection floor).

    The keywords `ranges=` (also a dict passed second, positionally), `model=`,
    `identifier=` (`box=`), `rtol=`, `atol=` (`stepsize_controller=`), `max_steps=`,
    `chunk_size=`, `progress=`, `devices=` (`run=`), `sample_hz=`, `floor=`,
    `start_fraction=`, `threshold=`, `extend=`, `extensions=` (`decay=`) are deprecated
    (one release, a `DeprecationWarning`, the same results).

    **Returns:**

    A `MonteCarloResult` (per-sample arrays, `.summary()`, `.counterexamples()`).
    """
    where = "jf.monte_carlo_stability"
    if isinstance(box, dict):  # the deprecated positional `ranges` (one release)
        if "ranges" in deprecated_keywords:
            raise TypeError(f"{where}() got multiple values for argument 'ranges'")
        deprecated_keywords["ranges"], box = box, None
    ranges, model, identifier = box_fields(where, box, deprecated_keywords)
    measure = decay_settings(where, decay, deprecated_keywords, uses=tuple(DECAY))
    sample_hz, floor = measure["sample_hz"], measure["floor"]
    start_fraction, threshold = measure["start_fraction"], measure["threshold"]
    extend, extensions = measure["extend"], measure["extensions"]
    kw = lane_settings(
        where,
        solver,
        stepsize_controller,
        run,
        deprecated_keywords,
        defaults=dict(max_steps=STABILITY_MAX_STEPS, chunk_size=64, progress=True, devices=None),
    )
    method, rtol, atol = kw["method"], kw["rtol"], kw["atol"]
    max_steps, chunk_size = kw["max_steps"], kw["chunk_size"]
    progress, devices = kw["progress"], kw["devices"]
    _check_settings(
        n,
        chunk_size,
        extend,
        extensions,
        t1=t1,
        sample_hz=sample_hz,
        rtol=rtol,
        atol=atol,
        floor=floor,
        start_fraction=start_fraction,
        threshold=threshold,
    )
    check_int("max_steps", max_steps, 1, most=MAX_STEPS_LIMIT)
    if not isinstance(progress, bool):
        raise TypeError(f"progress must be a bool, got {progress!r}")
    devices = check_devices(devices)
    check_sizes(
        "monte_carlo_stability",
        n,
        whole_shares(chunk_size, devices),
        t1,
        sample_hz,
        extend,
        extensions,
    )
    warn_untuned("monte_carlo_stability")
    coords = check_ranges(ranges)
    template = check_templates(model, identifier, coords)
    s = sample_parameters(n, ranges, key=_check_key(key))
    model_b, ident, stim = sample_modules(s, model=template[0], identifier=template[1])
    lam = -np.asarray(spectral_abscissa_batched(model_b, TWO_PI * s["freq_hz"]))
    size = whole_shares(chunk_size, devices)
    fingerprint = [
        # "status": chunks stored before the status column are not resumed from.
        "monte_carlo_stability (measured chunks, status)",
        f"lane engine, {method}, a step landing on every sample",
        np.asarray(jax.random.key_data(_check_key(key))),
        n,
        repr(sorted(coords.items())),
        *template_fingerprint(*template),
        sample_hz,
        rtol,
        atol,
        max_steps,
        size,
        floor,
        start_fraction,
        *(s[k] for k in sorted(s)),
    ]

    def run_pass(idx, duration, sub, desc):
        sample = functools.partial(sample_modules, model=template[0], identifier=template[1])
        ts = np.linspace(0.0, duration, int(round(sample_hz * duration)) + 1)
        # Every horizon runs the same compiled programs (the same chunk size, `t1`'s
        # samples per call): a longer pass costs no compilation.
        solve = functools.partial(
            _simulate_chunk,
            program=_chunk_program(devices, float(rtol), float(atol), method),
            ts=ts,
            segment=segment,
            max_steps=int(max_steps * duration / t1),  # the budget grows with the duration
        )
        store = (
            None
            if out is None
            else SweepStore(pathlib.Path(out) / sub, fingerprint + [duration, idx])
        )
        measure = functools.partial(
            measure_rates, ts=ts, floor=floor, start_fraction=start_fraction
        )
        return _run(s, lam, idx, solve, size, store, progress, desc, measure, sample)

    segment = int(round(sample_hz * t1))

    # Chunks of similar cost: the step count grows about linearly with the frequency.
    order = np.argsort(s["freq_hz"], kind="stable")
    m = run_pass(order, t1, "rates", "jaxfish monte carlo")
    m = {k: v[np.argsort(order)] for k, v in m.items()}
    m["t1_used"] = np.full(n, float(t1))
    for k in BASE_KEYS:  # the measurement within t1 itself, before any longer run
        m[k + "_base"] = m[k].copy()
    for p in range(1, extensions + 1 if extend > 1 else 1):
        slow = np.flatnonzero(m["finite"] & ~(m["nu_clean"] & m["l_clean"]))
        if not slow.size:
            break
        duration = t1 * extend**p
        longer = run_pass(
            slow, duration, f"rates-{duration:g}s", f"jaxfish monte carlo ({duration:g} s)"
        )
        for k, v in longer.items():
            m[k][slow] = v
        m["t1_used"][slow] = duration
    m["nu_floquet"] = floquet_rate_or_nan(ident, stim)
    return MonteCarloResult.build(s, m, threshold)


def template_fingerprint(model, identifier) -> list:
    """What identifies the templates for a resume: their tree structure (class, static
    configuration such as `pade_order`, `normalized`) and every array field's value."""
    out = []
    for m in (model, identifier):
        leaves, tree = jax.tree_util.tree_flatten(m)
        out += [str(tree)] + [np.asarray(v) for v in leaves]
    return out


def floquet_rate_or_nan(ident, stim) -> np.ndarray:
    """`identifier_floquet_rate`, or NaN where it does not apply (the normalised law's
    error system is not the linear periodic one; a projection floor is not linear)."""
    if not isinstance(ident, AdaptiveIdentifier) or ident.normalized or ident.omega_min is not None:
        return np.full(jnp.shape(stim.freq_hz), np.nan)
    return identifier_floquet_rate(ident, stim)


# Bytes held per sample for the whole run (its drawn coordinates, `lambda`, the
# measurements and their `_base` copies), and per saved sample of a lane's signals in
# flight (the state and the signals measured from it).
BYTES_PER_SAMPLE = 1024
BYTES_PER_SAVED = 256


def check_sizes(what: str, n: int, chunk: int, t1, sample_hz, extend=1.0, extensions=0) -> None:
    """Refuse `n` samples, or chunks of `chunk` lanes saving `sample_hz * t1 *
    extend**extensions` samples each (the longest run's), that cannot fit."""
    check_points(what, [("n", n)], BYTES_PER_SAMPLE)
    log_saved = math.log(float(sample_hz) * float(t1)) + extensions * math.log(float(extend))
    saved = int(math.exp(min(log_saved, 62 * math.log(2)))) + 1
    check_points(
        what,
        [("chunk_size (lanes)", chunk), ("sample_hz * t1 (* extend**extensions) samples", saved)],
        BYTES_PER_SAVED,
    )


def _check_settings(n, chunk_size, extend, extensions, **positive):
    if not isinstance(n, int) or isinstance(n, bool) or n < 1:
        raise ValueError(f"n must be a positive integer, got {n!r}")
    for name, v in positive.items():
        v = as_float_array(name)(v)  # TypeError naming it for a string or a bool
        if v.ndim != 0:
            raise ValueError(f"{name} must be a number, got shape {v.shape}")
        if not (np.isfinite(v) and v > 0):
            raise ValueError(f"{name} must be finite and > 0, got {float(v)!r}")
    extend = float(as_float_array("extend")(extend))
    if not (np.isfinite(extend) and extend >= 1):
        raise ValueError(f"extend must be >= 1, got {extend!r}")
    if not (isinstance(extensions, int) and 0 <= extensions <= MAX_EXTENSIONS):
        raise ValueError(
            f"extensions must be an integer in [0, {MAX_EXTENSIONS}], got {extensions!r}"
        )
    if not (isinstance(chunk_size, int) and chunk_size >= 1):
        raise ValueError(f"chunk_size must be a positive integer, got {chunk_size!r}")


def _bar(items, enabled, desc):
    if not enabled or len(items) <= 1:
        return items
    from tqdm.auto import tqdm

    return tqdm(items, desc=desc, unit="chunk", file=sys.stderr)

"""`sweep`: many trajectories at once, chunked, sharded over CPU devices, resumable."""

from __future__ import annotations

import sys

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from ._batching import batch_shape, broadcast_module
from ._config import require_dtype
from ._devices import ShardedRunner
from ._lanes import DONE, MAX_STEPS, NONFINITE
from ._simulate import DEFAULT_THETA0, _check_types
from ._sweep_kernel import SweepSettings
from ._sweep_store import SweepStore
from ._validation import check_finite, check_positive, is_concrete

# Status codes reported in SweepResult.status.
_STATUS = {0: "ok", NONFINITE: "non-finite", MAX_STEPS: "max_steps"}


class SweepResult(eqx.Module):
    """Per-trajectory results of `jf.sweep`, in input order (leading axis N).

    `x_final`, `x_ideal_final` (N, 6) and `theta_hat_final`, `r_hat_final` are the states
    at `t1`; `l_final = |x - x_ideal|` at `t1`. `gain`, `phase_deg` (and `*_ideal`) are
    the steady-state response of `y` (`y_ideal`) to `r1`, fitted by least squares over
    the last whole stimulus periods (single-sine stimuli; NaN otherwise); `rms_error`
    (`rms_error_ideal`) is the RMS of `e` (`e_ideal`) over the same window.
    `convergence_time` is the end of the first solver step from which `omega_hat`
    stays within `band` of the stimulus frequency (inf if it is outside at `t1`).
    `finite` is False for every trajectory whose solve failed (`status` says why:
    0 ok, 2 non-finite, 3 max_steps); its metrics are NaN, never silently averaged.
    """

    x_final: Float[Array, "N n"]
    x_ideal_final: Float[Array, "N n"]
    theta_hat_final: Float[Array, " N"]
    r_hat_final: Float[Array, "N 2"]
    l_final: Float[Array, " N"]
    gain: Float[Array, " N"]
    phase_deg: Float[Array, " N"]
    gain_ideal: Float[Array, " N"]
    phase_deg_ideal: Float[Array, " N"]
    rms_error: Float[Array, " N"]
    rms_error_ideal: Float[Array, " N"]
    convergence_time: Float[Array, " N"]
    finite: Bool[Array, " N"]
    status: Int[Array, " N"]
    num_steps: Int[Array, " N"]
    num_rejected: Int[Array, " N"]

    def summary(self) -> dict:
        """Counts of failures and means over the finite trajectories only."""
        finite = np.asarray(self.finite)
        status = np.asarray(self.status)
        out = {
            "n": int(finite.size),
            "n_finite": int(finite.sum()),
            "failures": {
                name: int(np.sum(status == code)) for code, name in _STATUS.items() if code != 0
            },
        }
        for key in ("l_final", "gain", "phase_deg", "rms_error", "convergence_time"):
            v = np.asarray(getattr(self, key))[finite]
            v = v[np.isfinite(v)]
            out[f"mean_{key}"] = float(v.mean()) if v.size else float("nan")
        out["mean_num_steps"] = float(np.asarray(self.num_steps).mean())
        return out


def _batch_size(model, identifier, stimulus, theta0) -> int:
    shapes = [batch_shape(m) for m in (model, identifier, stimulus)] + [np.shape(theta0)]
    names = ("model", "identifier", "stimulus", "theta0")
    for name, shape in zip(names, shapes):
        if len(shape) > 1:
            raise ValueError(
                f"{name} must have at most one batch axis, got batch shape {shape}"
                " (flatten grids, e.g. with jf.grid)"
            )
    sizes = {s[0] for s in shapes if s}
    if len(sizes) > 1:
        raise ValueError(f"batch sizes differ: {dict(zip(names, shapes))}")
    return sizes.pop() if sizes else 1


def _difficulty(stimulus) -> np.ndarray:
    """Sort key: the adaptive step count grows about linearly with stimulus frequency."""
    w, _, _ = stimulus.components()
    return np.max(np.asarray(w), axis=-1)


def _to_host(tree, dtype):
    """Array leaves as numpy arrays, floating ones cast to `dtype`: the preparation of a
    sweep then runs no eager JAX operation, each of which would compile anew for every
    new batch size."""

    def host(x):
        if not eqx.is_array(x):
            return x
        x = np.asarray(x)
        return x.astype(dtype) if np.issubdtype(x.dtype, np.floating) else x

    return jax.tree_util.tree_map(host, tree)


def _check_window(stimulus, t1, fraction):
    if not (0.0 < fraction <= 1.0):
        raise ValueError(f"window_fraction must be in (0, 1], got {fraction}")
    w = np.asarray(stimulus.ideal_omega)
    if is_concrete(stimulus.ideal_omega) and np.any(2 * np.pi / w > t1):
        raise ValueError(
            "t1 must exceed one period of every stimulus, got t1 = "
            f"{t1} s and a lowest frequency of {w.min() / (2 * np.pi):.4g} Hz"
        )


def sweep(
    model,
    identifier,
    stimulus,
    *,
    t1: float,
    theta0=DEFAULT_THETA0,
    r_hat0=(0.0, 0.0),
    out=None,
    chunk_size: int | None = None,
    progress: bool = True,
    method: str = "tsit5",
    rtol: float = 1e-7,
    atol: float = 1e-7,
    dt: float | None = None,
    max_steps: int = 200_000,
    band: float = 0.02,
    window_fraction: float = 0.5,
    sort: bool = True,
    devices=None,
    dtype=jnp.float64,
) -> SweepResult:
    """Run a batch of trajectories and reduce each to per-trajectory metrics.

    **Arguments:**

    - `model`, `identifier`, `stimulus`: modules whose fields carry a leading batch axis
      N (unbatched ones are broadcast); `theta0` may be a scalar or shape (N,).
    - `t1`: duration (s) of every trajectory.
    - `out`: directory; each finished chunk is written there atomically as a Parquet file
      (load all with `pandas.read_parquet(out)`), and a rerun with the same arguments
      resumes, recomputing nothing finished.
    - `chunk_size`: trajectories per compiled call (bounds memory); default 256 per device
      (the fastest here).
    - `method`, `rtol`, `atol`, `dt`, `max_steps`: per-trajectory adaptive `"tsit5"`
      (default) or `"dopri5"`, or fixed-step `"rk4"` with step `dt`. Measured on the
      benchmark problem (30 s, random gains): the default rtol = atol = 1e-7 leaves errors
      up to about 1e-5 on `x_final` for the hardest trajectories; 1e-8 keeps all below 1e-6.
    - `band`: relative band of the `omega_hat` convergence time; `window_fraction`: the
      steady-state window is the whole stimulus periods within this last fraction of
      `[0, t1]`.
    - `sort`: group trajectories of similar step counts (by stimulus frequency) into the
      same chunk, so no chunk waits for one hard trajectory; results keep input order.
    - `devices`: devices to shard each chunk over (default `jax.devices()`: all local
      CPU devices, or every process's under `jax.distributed`, where each process runs
      the same call and all receive the full result).
    - `dtype`: float64 (default) or float32: twice the lanes per vector instruction, about
      2x faster at equal tolerance, but a rounding floor (measured on the benchmark
      problem at rtol = atol = 1e-6: median error of `x_final` 2e-6, max 4e-4).
    """
    _check_types(model, identifier, stimulus)
    check_positive("t1", t1)
    check_finite("theta0", theta0)
    n = _batch_size(model, identifier, stimulus, theta0)
    dtype = require_dtype("dtype", dtype)
    model, identifier, stimulus = (
        broadcast_module(m, (n,)) for m in _to_host((model, identifier, stimulus), dtype)
    )
    _check_window(stimulus, float(t1), window_fraction)
    if method == "rk4" and dt is None:
        raise ValueError("dt is required with method='rk4'")
    theta0 = np.broadcast_to(np.asarray(theta0, dtype), (n,))
    r_hat0 = np.broadcast_to(np.asarray(r_hat0, dtype), (n, 2))
    settings = SweepSettings(
        *(
            jnp.asarray(v, dtype)
            for v in (t1, rtol, atol, 0.0 if dt is None else dt, band, window_fraction)
        ),
        method=method,
        max_steps=int(max_steps),
    )
    order = np.argsort(_difficulty(stimulus), kind="stable") if sort else np.arange(n)
    runner = ShardedRunner(settings, devices)
    chunk = chunk_size or 256 * runner.num_devices
    store = (
        None
        if out is None
        else SweepStore(
            out,
            _fingerprint_inputs(
                (model, identifier, stimulus, theta0, r_hat0, settings, chunk, sort)
            ),
            writer=jax.process_index() == 0,
        )
    )
    results = [None] * ((n + chunk - 1) // chunk)
    finished = _finished_chunks(store, len(results), runner.multiprocess)
    bar = _progress(len(results), progress)
    for i in range(len(results)):
        idx = order[i * chunk : (i + 1) * chunk]
        results[i] = store.load(i) if finished[i] else None
        if results[i] is None:
            lanes = _take((model, identifier, stimulus, theta0, r_hat0), idx)
            results[i] = runner.run(lanes, size=chunk if len(results) > 1 else None)
            if store is not None:
                store.save(i, idx, results[i])
        bar.update(1)
    bar.close()
    return _assemble(results, order, n)


def _finished_chunks(store, count: int, multiprocess: bool) -> np.ndarray:
    """Which chunks are on disk; under jax.distributed process 0 decides for everyone, so
    all processes enter the same sharded computations (`out` must be a shared path)."""
    if store is None:
        return np.zeros(count, bool)
    done = np.array([store.has(i) for i in range(count)], bool)
    if multiprocess:
        from jax.experimental import multihost_utils

        done = np.asarray(multihost_utils.broadcast_one_to_all(done))
    return done


def _take(tree, idx):
    return jax.tree_util.tree_map(lambda x: x[idx] if eqx.is_array(x) else x, tree)


def _fingerprint_inputs(tree) -> list:
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    return [str(treedef)] + [np.asarray(x) if eqx.is_array(x) else repr(x) for x in leaves]


def _assemble(results, order, n) -> SweepResult:
    merged = {k: np.concatenate([np.asarray(r[k]) for r in results]) for k in results[0]}
    inverse = np.empty(n, dtype=np.int64)
    inverse[order] = np.arange(n)
    merged = {k: v[inverse] for k, v in merged.items()}
    status = np.where(merged["status"] == DONE, 0, merged["status"])
    finite = status == 0
    for key in merged:
        v = merged[key]
        if np.issubdtype(v.dtype, np.floating):
            merged[key] = np.where(finite.reshape((-1,) + (1,) * (v.ndim - 1)), v, np.nan)
    merged["status"] = status
    merged["finite"] = finite
    return SweepResult(**{k: jax.device_put(v) for k, v in merged.items()})


class _NoBar:
    def update(self, n):
        pass

    def close(self):
        pass


def _progress(total, enabled):
    if not enabled or total <= 1:
        return _NoBar()
    from tqdm.auto import tqdm

    return tqdm(total=total, desc="jaxfish sweep", unit="chunk", file=sys.stderr)

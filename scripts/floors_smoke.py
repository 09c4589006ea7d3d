"""Smoke run of jaxfish on whatever versions of its dependencies are installed.

`.ci/run` installs the dependency floors (pyproject's lower bounds, pinned by the
constraints file `scripts/floors.txt`) into a fresh venv and runs this script there, so
the floors are proved to work, not only to resolve. After `jf.configure()`, each check
compares against a reference computed apart from the code under test: the ideal loop's
closed-form frequency response (`jf.frequency_response`, a 6x6 linear solve) for
`simulate` (float64 and float32) and both sweep engines, the stimulus frequency for the
identifier, the parameters a synthetic batch was made from for `fit_open_loop`, and
memory for the sweep's Parquet store. One line per check; exit status 1 if any fails
(the native engine needs a C compiler with OpenMP).

    python scripts/floors_smoke.py
"""

from __future__ import annotations

import importlib.metadata
import sys
import tempfile
import time

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd
from packaging.requirements import Requirement

import jaxfish as jf

FREQ_HZ = np.array([0.25, 0.55, 0.95])
# Synthetic open-loop data (k1, k2, k3, tau) of the kind the LIMBS fish give.
TRUE = np.array([[3.037, 1.395, 2.297, 0.0918], [1.5, 0.6, 0.7, 0.15], [2.0, 3.5, 3.0, 0.07]])
FIT_FREQ_HZ = 0.05 * np.array([2, 3, 5, 7, 11, 13, 19, 23, 29, 31, 37, 41], dtype=np.float64)

failures: list[str] = []


def check(name: str, ok: bool, detail: str) -> None:
    print(f"{'PASS' if ok else 'FAIL'}  {name}: {detail}", flush=True)
    if not ok:
        failures.append(name)


def relative_error(a, b) -> float:
    a, b = np.asarray(a), np.asarray(b)
    return float(np.max(np.abs(a - b) / np.abs(b)))


def smoke_simulate(model, ident, h, dtype) -> None:
    # A closed-form reference: once omega_hat has locked on, the adaptive loop's steady state
    # is the ideal loop's, |y / r1| = |H(j w0)|. float32 (diffrax < 0.7 cannot) to rounding.
    tol, bound = (1e-10, 1e-4) if dtype == jnp.float64 else (1e-5, 2e-3)
    traj = jf.simulate(
        model,
        ident,
        jf.Sine(0.55),
        t1=40.0,
        rtol=tol,
        atol=tol * 1e-2,
        run=jf.RunSettings(dtype=dtype),
    )
    ss = traj.steady_state()
    got = np.array([float(ss["gain"]), float(ss["gain_ideal"])])
    err = relative_error(got, np.abs(h[1]))
    w_err = abs(float(traj.omega_hat[-1]) / (2 * np.pi * 0.55) - 1)
    ok = traj.y.dtype == dtype and err < bound and w_err < bound
    check(
        f"simulate {jnp.dtype(dtype).name}",
        ok,
        f"gain vs |H(j w0)| rel err {err:.1e}, omega_hat rel err {w_err:.1e}",
    )


def smoke_sweep(model, ident, h, engine: str, out: str | None = None) -> None:
    res = jf.sweep(
        model,
        ident,
        jf.Sine(FREQ_HZ),
        t1=60.0,
        rtol=1e-10,
        atol=1e-10,
        progress=False,
        engine=engine,
        out=out,
    )
    if res.engine != engine:
        check(f"sweep engine={engine}", False, f"ran engine {res.engine!r}")
        return
    status = np.asarray(res.status)
    response = np.asarray(res.gain) * np.exp(1j * np.radians(np.asarray(res.phase_deg)))
    ideal = np.asarray(res.gain_ideal) * np.exp(1j * np.radians(np.asarray(res.phase_deg_ideal)))
    err = max(relative_error(response, h), relative_error(ideal, h))
    ok = bool(np.all(status == jf.SweepStatus.OK)) and err < 1e-4
    detail = (
        f"{len(FREQ_HZ)} lanes, statuses {status.tolist()}, response vs H(j w) rel err {err:.1e}"
    )
    if out is not None:
        # The Parquet store (pyarrow, read back with pandas) holds what is in memory.
        disk = pd.read_parquet(out).sort_values("index", ignore_index=True)
        same = np.array_equal(disk["gain"].to_numpy(), np.asarray(res.gain))
        ok = ok and same
        detail += f", Parquet store {'equals' if same else 'DIFFERS FROM'} memory"
    check(f"sweep engine={engine}", ok, detail)


def smoke_fit() -> None:
    s = 2j * np.pi * FIT_FREQ_HZ
    k1, k2, k3, tau = (TRUE[:, i, None] for i in range(4))
    cp = (k1 * s + k2) / (s * (s + k3)) * np.exp(-tau * s)
    fit = jf.fit_open_loop(FIT_FREQ_HZ, cp, n_starts=8)
    err = relative_error(fit.params, TRUE)
    ok = err < 1e-4 and bool(np.all(np.asarray(fit.converged)))
    check("fit_open_loop", ok, f"{len(TRUE)} datasets, params rel err {err:.1e}")


def main() -> int:
    # The versions of the runtime dependencies jaxfish declares, as installed here.
    # (packaging comes with matplotlib.)
    reqs = [Requirement(r) for r in importlib.metadata.requires("jaxfish") or ()]
    versions = ", ".join(
        f"{r.name} {importlib.metadata.version(r.name)}" for r in reqs if r.marker is None
    )
    print(f"python {sys.version.split()[0]}; {versions}", flush=True)
    print(f"jaxfish {importlib.metadata.version('jaxfish')} from {jf.__file__}", flush=True)
    try:
        # A dependency that computes with JAX at import starts its backend, and configure()
        # can then no longer set the device count: every command would fail.
        jf.configure()
    except RuntimeError as err:
        check("configure", False, str(err))
        return 1
    check("configure", True, f"{len(jax.devices())} CPU devices, 64-bit mode on")
    model, ident = jf.TrackingModel(), jf.AdaptiveIdentifier()
    h = np.asarray(jf.frequency_response(model, FREQ_HZ))
    start = time.perf_counter()
    store = tempfile.TemporaryDirectory()
    for name, run in (
        ("simulate float64", lambda: smoke_simulate(model, ident, h, jnp.float64)),
        ("simulate float32", lambda: smoke_simulate(model, ident, h, jnp.float32)),
        ("sweep engine=xla", lambda: smoke_sweep(model, ident, h, "xla", store.name)),
        ("sweep engine=native", lambda: smoke_sweep(model, ident, h, "native")),
        ("fit_open_loop", smoke_fit),
    ):
        try:
            run()
        except Exception as err:  # a floor that breaks an API shows up here, named
            check(name, False, f"{type(err).__name__}: {err}")
    store.cleanup()
    seconds = time.perf_counter() - start
    print(f"{len(failures)} of 6 checks failed (the last five in {seconds:.1f} s)", flush=True)
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())

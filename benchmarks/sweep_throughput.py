"""Sweep throughput: jaxfish against numba, torchode, scipy and a naive vmap of diffrax.

    python benchmarks/sweep_throughput.py [--n 4096] [--json] [--skip torchode,scipy]
        [--scaling 100,1000,10000,100000,1000000]

Problem (benchmarks/baselines.py): N trajectories of 30 s, stimulus frequencies uniform in
0.1-2.05 Hz, random stable gains and adaptive gains, float64, 17 states each.

Accuracy is matched first: on a subsample, every method's final loop state `x` is compared
with scipy DOP853 at rtol = atol = 1e-12, and each method runs at the cheapest of its
settings whose max abs error is <= 1e-6. Every method computes each trajectory
independently of the others (per-trajectory step control), so the subsample's errors are
those of the full run. Then all methods are timed in this one process (warm; compile and
first-call times reported separately) and printed as ratios to jaxfish.
"""

from __future__ import annotations

import argparse
import functools
import hashlib
import json
import os
import pathlib
import platform
import subprocess
import sys
import time

import numpy as np

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
import baselines as bl  # noqa: E402

ACCURACY = 1e-6
TOLS = (1e-7, 3e-8, 1e-8, 3e-9, 1e-9, 3e-10, 1e-10)
# The sweep's engines (jf.sweep's `engine`): the native kernel (the default where a C
# compiler exists) with its two tableaus, XLA with each adaptive one.
_XLA_METHODS = ("tsit5", "dopri5", "dopri8")
RK4_DTS = (0.005, 0.004, 0.003, 0.0025, 0.002, 0.0015, 0.001)


def machine_info() -> dict:
    import jax

    info = {
        "platform": platform.platform(),
        "python": platform.python_version(),
        "cpu_count": os.cpu_count(),
        "jax_devices": [str(d) for d in jax.devices()],
    }
    try:
        model = [ln for ln in open("/proc/cpuinfo") if ln.startswith("model name")][0]
        info["cpu"] = model.split(":", 1)[1].strip()
    except (OSError, IndexError):
        info["cpu"] = platform.processor()
    for mod in (
        "jax",
        "jaxlib",
        "diffrax",
        "equinox",
        "numpy",
        "scipy",
        "numba",
        "torch",
        "torchode",
    ):
        try:
            info[mod] = __import__(mod).__version__
        except Exception:  # noqa: BLE001 - a missing optional package is just reported
            info[mod] = None
    return info


def jaxfish_modules(p: dict):
    import jaxfish as jf

    n = p["k1"].shape[0]
    am = np.stack([np.stack([p["a11"], p["a12"]], -1), np.stack([p["a21"], p["a22"]], -1)], -2)
    model = jf.TrackingModel(p["k1"], p["k2"], p["k3"], p["k4"], p["zeta"], p["tau"])
    ident = jf.AdaptiveIdentifier(am, np.broadcast_to(np.eye(2), (n, 2, 2)), p["gamma"])
    return model, ident, jf.Sine(p["f_hz"], p["amplitude"], p["phase"]), p["theta0"]


def jaxfish_final(p: dict, setting, dtype: str = "float64", engine: str = "auto") -> np.ndarray:
    import jax

    import jaxfish as jf

    method, tol = setting
    model, ident, stim, theta0 = jaxfish_modules(p)
    kw = dict(method="rk4", dt=tol) if method == "rk4" else dict(method=method, rtol=tol, atol=tol)
    res = jf.sweep(
        model,
        ident,
        stim,
        t1=bl.T_FINAL,
        initial=jf.InitialState(theta0=theta0),
        progress=False,
        dtype=dtype,
        engine=engine,
        **kw,
    )
    if engine != "auto" and res.engine != engine:  # a fallback: not what this row names
        raise RuntimeError(f"jf.sweep ran engine={res.engine!r}, not {engine!r}")
    return np.asarray(jax.block_until_ready(res.x_final), np.float64)


def float32_rows(p, ref, repeats, log) -> dict:
    """float32 is not accuracy-matched (its rounding floor is above 1e-6): its errors
    against the reference and its times, at several tolerances, for orientation."""
    rows = {}
    for tol in (1e-4, 1e-5, 1e-6):
        fn = lambda q, s: jaxfish_final(q, s, "float32")  # noqa: E731
        timing, out = time_method(fn, p, ("tsit5", tol), repeats)
        err = np.abs(out - ref[:, bl.X_SLICE])
        rows[f"jaxfish float32 tsit5 {tol:g}"] = dict(
            timing,
            setting=("tsit5", tol),
            error=float(np.max(err)),
            median_error=float(np.median(err)),
        )
        log(
            f"  float32 tsit5 {tol:g}: max |x - ref| = {np.max(err):.2e}, median "
            f"{np.median(err):.2e}, warm {timing['warm_min_s']:.3f} s"
        )
    return rows


def vmap_diffrax_final(p: dict, tol: float) -> np.ndarray:
    """What a diffrax user writes first: `jax.vmap` over one-trajectory solves."""
    import jax
    import jax.numpy as jnp

    import jaxfish as jf

    model, ident, stim, theta0 = jaxfish_modules(p)

    @jax.jit
    def run(model, ident, stim, theta0):
        def one(m, i, s, th):
            return jf.simulate(
                m,
                i,
                s,
                t1=bl.T_FINAL,
                ts=jnp.array([bl.T_FINAL]),
                initial=jf.InitialState(theta0=th),
                rtol=tol,
                atol=tol,
            ).x[-1]

        return jax.vmap(one)(model, ident, stim, theta0)

    return np.asarray(jax.block_until_ready(run(model, ident, stim, jnp.asarray(theta0))))


def _methods(skip: set[str]) -> dict:
    """name -> (function(problem, setting) -> x_final (n, 6), candidate settings)."""
    x = bl.X_SLICE
    methods = {
        **{
            f"jaxfish sweep ({method}, {engine})": (
                functools.partial(jaxfish_final, engine=engine),
                [(method, t) for t in TOLS],
            )
            for engine, methods in (("native", ("dopri8", "tsit5")), ("xla", _XLA_METHODS))
            for method in methods
        },
        "numba dopri5": (lambda p, t: bl.numba_dopri5_final(p, t, t)[0][:, x], list(TOLS)),
        "numba rk4": (lambda p, dt: bl.numba_rk4_final(p, dt)[:, x], list(RK4_DTS)),
        "torchode dopri5": (lambda p, t: bl.torchode_final(p, t, t)[:, x], list(TOLS)),
        "jax.vmap(diffrax)": (vmap_diffrax_final, list(TOLS)),
    }
    return {k: v for k, v in methods.items() if not any(s in k for s in skip)}


def _cached(name: str, key_arrays, compute):
    key = hashlib.sha256(np.concatenate([np.ravel(a) for a in key_arrays]).tobytes())
    cache = HERE / ".cache" / f"{name}-{key.hexdigest()[:16]}.npy"
    if cache.exists():
        return np.load(cache)
    value = compute()
    cache.parent.mkdir(exist_ok=True)
    np.save(cache, value)
    return value


def reference(p: dict, idx: np.ndarray, log) -> np.ndarray:
    """The "truth" for all N: numba Dopri5 at rtol = atol = 1e-13, itself checked against
    scipy DOP853 at 1e-12 on the subsample `idx` (both cached on disk)."""
    arrays = list(p.values())
    ref = _cached("numba-1e-13", arrays, lambda: bl.numba_dopri5_final(p, 1e-13, 1e-13)[0])
    dop = _cached("dop853-1e-12", [a[idx] for a in arrays], lambda: bl.reference_final(p, idx))
    gap = float(np.max(np.abs(ref[idx] - dop)))
    log(
        f"reference: numba Dopri5 1e-13 on all {ref.shape[0]}; vs DOP853 1e-12 on "
        f"{idx.size}: max |diff| = {gap:.1e}"
    )
    return ref, gap


def hard_subsample(p: dict, m: int) -> np.ndarray:
    """Half the highest-frequency trajectories (the hardest for every method), half spread."""
    hardest = np.argsort(p["f_hz"])[-(m // 2) :]
    spread = np.linspace(0, p["f_hz"].size - 1, m - m // 2).astype(int)
    return np.unique(np.concatenate([hardest, spread]))


def choose_and_time(methods, p, idx, ref, repeats, log) -> dict:
    """Cheapest setting meeting the accuracy on the subsample, confirmed on all N."""
    sub = bl.subset_problem(p, idx)
    results = {}
    for name, (fn, settings) in methods.items():
        for s in settings:
            err = float(np.max(np.abs(fn(sub, s) - ref[idx][:, bl.X_SLICE])))
            log(f"  {name:24s} setting {s!s:22s} subsample max |x - ref| = {err:.2e}")
            if err > ACCURACY:
                continue
            timing, out = time_method(fn, p, s, repeats)
            full = float(np.max(np.abs(out - ref[:, bl.X_SLICE])))
            log(
                f"  {name:24s} setting {s!s:22s} all-N max |x - ref| = {full:.2e}, "
                f"warm {timing['warm_min_s']:.3f} s"
            )
            if full <= ACCURACY:
                results[name] = dict(timing, setting=s, error=full)
                break
        else:
            log(f"  {name}: no setting reached {ACCURACY:g}")
    return results


def time_method(fn, p, setting, repeats: int) -> tuple[dict, np.ndarray]:
    t0 = time.perf_counter()
    out = fn(p, setting)
    first = time.perf_counter() - t0
    walls, cpus = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        fn(p, setting)
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    best = int(np.argmin(walls))
    return {
        "first_call_s": first,
        "warm_min_s": walls[best],
        "warm_median_s": float(np.median(walls)),
        "cpu_per_wall": cpus[best] / walls[best],
        "compile_s": max(first - float(np.median(walls)), 0.0),
    }, out


def scipy_time(p, setting_tol, n_sub: int, fn=bl.scipy_final) -> dict:
    idx = np.arange(n_sub)
    t0 = time.perf_counter()
    fn(p, idx, method="RK45", rtol=setting_tol, atol=setting_tol)
    per = (time.perf_counter() - t0) / n_sub
    return {
        "per_trajectory_s": per,
        "warm_min_s": per * p["k1"].shape[0],
        "extrapolated_from": n_sub,
    }


def choose_scipy(p, idx, ref, log):
    for tol in (1e-7, 1e-8, 1e-9, 1e-10):
        out = bl.scipy_final(p, idx, method="RK45", rtol=tol, atol=tol)
        err = float(np.max(np.abs(out[:, bl.X_SLICE] - ref[:, bl.X_SLICE])))
        log(f"  {'scipy RK45 loop':24s} setting {tol!s:22s} max |x - ref| = {err:.2e}")
        if err <= ACCURACY:
            return tol, err
    return None, None


_SCALING_CHILD = """
import json, resource, sys, time
sys.path.insert(0, {here!r})
import numpy as np, jax
import sweep_throughput as st, baselines as bl
n = {n}
p = bl.sample_problem(min(n, 8192), 1)
reps = -(-n // p["k1"].shape[0])
p = {{k: np.tile(v, reps)[:n] for k, v in p.items()}}
import jaxfish as jf
jf.configure()
def run(q):
    model, ident, stim, theta0 = st.jaxfish_modules(q)
    res = jf.sweep(model, ident, stim, t1=bl.T_FINAL, theta0=theta0, rtol={tol}, atol={tol},
                   method={method!r}, progress=False, engine={engine!r})
    return jax.block_until_ready(res.x_final)
t0 = time.perf_counter()
# compiles the programs for the chunk shapes of the full run: a full chunk (the engine's
# default size) and the last, shorter one
chunk = 4096 if {engine!r} == "native" else 512
run(bl.subset_problem(p, np.arange(min(n, chunk))))
if n > chunk and n % chunk:
    run(bl.subset_problem(p, np.arange(n % chunk)))
first = time.perf_counter() - t0
t0 = time.perf_counter()
run(p)
warm = time.perf_counter() - t0
print(json.dumps(dict(n=n, first_call_s=first, warm_s=warm,
                      peak_rss_mb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)))
"""


def scaling(ns, setting, engine, log) -> list[dict]:
    """Time and peak memory of jaxfish sweeps of growing size, each in a fresh process."""
    method, tol = setting
    rows = []
    for n in ns:
        code = _SCALING_CHILD.format(here=str(HERE), n=n, tol=tol, method=method, engine=engine)
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
        if out.returncode != 0:
            log(out.stderr[-2000:])
            continue
        row = json.loads(out.stdout.strip().splitlines()[-1])
        row["us_per_trajectory"] = 1e6 * row["warm_s"] / n
        rows.append(row)
        log(
            f"  N = {n:>8}: compile+first chunk {row['first_call_s']:.2f} s, then all N "
            f"{row['warm_s']:.2f} s "
            f"({row['us_per_trajectory']:.0f} us/trajectory), peak RSS "
            f"{row['peak_rss_mb']:.0f} MB"
        )
    return rows


def _table(results: dict, base: str) -> str:
    ref = results[base]["warm_min_s"]
    lines = [
        f"{'method':32s} {'setting':>20s} {'max err x':>10s} {'warm (s)':>10s} "
        f"{'first (s)':>10s} {'CPU/wall':>8s} {'time / jaxfish':>15s}"
    ]
    for name, r in sorted(results.items(), key=lambda kv: kv[1]["warm_min_s"]):
        lines.append(
            f"{name:32s} {r['setting']!s:>20s} {r['error']:10.2e} "
            f"{r['warm_min_s']:10.3f} {r.get('first_call_s', float('nan')):10.2f} "
            f"{r.get('cpu_per_wall', float('nan')):8.2f} {r['warm_min_s'] / ref:15.2f}"
        )
    return "\n".join(lines)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=4096)
    ap.add_argument("--subsample", type=int, default=64)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--skip", default="", help="comma-separated method name parts to skip")
    ap.add_argument("--scaling", default="", help="comma-separated N for the scaling study")
    ap.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    args = ap.parse_args(argv)
    import jaxfish

    jaxfish.configure()  # float64, one CPU device per core, XLA CPU tuning

    def log(msg):
        print(msg, file=sys.stderr if args.json else sys.stdout, flush=True)

    skip = {s for s in args.skip.split(",") if s}
    p = bl.sample_problem(args.n, 0)
    idx = hard_subsample(p, min(args.subsample, args.n))
    ref, gap = reference(p, idx[:32], log)
    methods = _methods(skip)
    log("accuracy matching (cheapest setting with max |x - ref| <= 1e-6 on all N):")
    results = choose_and_time(methods, p, idx, ref, args.repeats, log)
    if "scipy" not in skip:
        hard = np.argsort(p["f_hz"])[-16:]
        tol, err = choose_scipy(p, hard, ref[hard], log)
        if tol is not None:
            results["scipy RK45 loop"] = dict(scipy_time(p, tol, 16), setting=tol, error=err)
            # The same algorithm with the paper's matrix form (same results to 1e-13).
            results["scipy RK45 loop, matrix form"] = dict(
                scipy_time(p, tol, 8, bl.scipy_matrix_final), setting=tol, error=err
            )
    jax_names = [k for k in results if k.startswith("jaxfish")]
    log("float32 (for orientation; not accuracy-matched):")
    f32 = float32_rows(p, ref, args.repeats, log)
    base = min(jax_names, key=lambda k: results[k]["warm_min_s"])
    numba = [results[k]["warm_min_s"] for k in results if k.startswith("numba")]
    summary = {"jaxfish": base, "jaxfish_warm_s": results[base]["warm_min_s"]}
    if numba:
        summary["ratio_to_fastest_numba"] = results[base]["warm_min_s"] / min(numba)
    for key, name in (
        ("speedup_vs_scipy", "scipy RK45 loop"),
        ("speedup_vs_scipy_matrix_form", "scipy RK45 loop, matrix form"),
    ):
        if name in results:
            summary[key] = results[name]["warm_min_s"] / results[base]["warm_min_s"]
    out = {
        "machine": machine_info(),
        "n": args.n,
        "accuracy": ACCURACY,
        "results": results,
        "float32": f32,
        "reference_vs_dop853": gap,
        "summary": summary,
    }
    if args.scaling:
        log("scaling (jaxfish sweep, fresh process per N):")
        engine = base.rstrip(")").rsplit(", ", 1)[-1]
        out["scaling"] = scaling(
            [int(v) for v in args.scaling.split(",")], results[base]["setting"], engine, log
        )
    log("\n" + _table(results, base))
    log(
        "\nfloat32, not accuracy-matched (max error shown):\n"
        + _table(dict(f32, **{base: results[base]}), base)
    )
    log(json.dumps(summary))
    if args.json:
        print(json.dumps(out, default=str))
    return out


if __name__ == "__main__":
    main()

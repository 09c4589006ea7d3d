"""The defaults table in one run: the sweep's defaults against every method,
accuracy-matched (is the default the fastest accurate choice?), `jaxfish stability` at its
defaults cold, and the 52-dataset open-loop fit's first call against scipy's loop.

    python benchmarks/defaults.py [--n 4096] [--repeats 3] [--data DIR] [--json]
        [--no-stability] [--no-fit]

Problem (benchmarks/baselines.py, as benchmarks/sweep_throughput.py): N trajectories of 30 s,
stimulus frequencies uniform in 0.1-2.05 Hz, random stable gains and adaptive gains, float64.
The reference is numba's Dopri5 at rtol = atol = 1e-13 on all N, itself checked against
scipy DOP853 at 1e-12 (the gap is reported). Each method and engine of `jf.sweep` runs at
the loosest of its settings whose max |x - ref| over all N is <= 1e-6 (tried on a hard
subsample first); the default row is `jf.sweep` called with no solver options at all,
whatever the library's defaults are. All rows are timed warm in this one process
(block_until_ready; the first call, with compilation, reported apart). Reported: each row's
time over the best row's, and whether the default is within 1.1x of the best.

Then, each in a fresh process of its own: `jaxfish --no-cache stability --json` (cold: no
persistent compilation cache, its wall time and the CPU time of the process), and
benchmarks/fit_open_loop.py (jf.fit_open_loop's first call on all LIMBS datasets,
compilation included, against scipy's least_squares loop over the same datasets; the
data from --data or $JAXFISH_DATA, skipped without it).
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import resource
import subprocess
import sys
import tempfile
import time

import numpy as np

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(1, str(HERE.parent))  # a checkout's jaxfish, without installing
import baselines as bl  # noqa: E402
import sweep_throughput as st  # noqa: E402

ACCURACY = st.ACCURACY
# Looser than sweep_throughput's ladder: a high-order method may meet 1e-6 far above 1e-7.
TOLS = (1e-5, 3e-6, 1e-6, 3e-7, 1e-7, 3e-8, 1e-8, 3e-9, 1e-9, 3e-10, 1e-10)
RK4_DTS = (0.01, 0.008, 0.006, 0.005, 0.004, 0.003, 0.0025, 0.002, 0.0015, 0.001)
WITHIN = 1.1
DEFAULT = "jf.sweep defaults"


def default_final(p: dict, setting=None) -> np.ndarray:
    """`jf.sweep` with no solver, tolerance or engine argument."""
    import jax

    import jaxfish as jf

    model, ident, stim, theta0 = st.jaxfish_modules(p)
    res = jf.sweep(
        model, ident, stim, t1=bl.T_FINAL, initial=jf.InitialState(theta0=theta0), progress=False
    )
    default_final.engine = res.engine
    return np.asarray(jax.block_until_ready(res.x_final), np.float64)


def methods() -> dict:
    rows = {
        f"{method}, {engine}": (
            lambda p, s, engine=engine: st.jaxfish_final(p, s, engine=engine),
            [(method, t) for t in TOLS],
        )
        for engine, names in (("native", ("tsit5", "dopri8")), ("xla", st._XLA_METHODS))
        for method in names
    }
    rows["rk4, xla"] = (
        lambda p, s: st.jaxfish_final(p, s, engine="xla"),
        [("rk4", dt) for dt in RK4_DTS],
    )
    return rows


def loosest_accurate(name, fn, settings, p, idx, ref, repeats, log) -> dict | None:
    """The first (loosest) setting whose error is <= ACCURACY on the subsample and then on
    all N, timed; None if none is."""
    sub = bl.subset_problem(p, idx)
    for s in settings:
        err = float(np.max(np.abs(fn(sub, s) - ref[idx][:, bl.X_SLICE])))
        if err > ACCURACY:
            log(f"  {name:16s} {s!s:22s} subsample error {err:.2e} > {ACCURACY:g}")
            continue
        timing, out = st.time_method(fn, p, s, repeats)
        full = float(np.max(np.abs(out - ref[:, bl.X_SLICE])))
        log(
            f"  {name:16s} {s!s:22s} all-N error {full:.2e}, warm {timing['warm_min_s']:.3f} s"
            f", first call {timing['first_call_s']:.2f} s"
        )
        if full <= ACCURACY:
            return dict(timing, setting=list(s) if isinstance(s, tuple) else s, error=full)
    log(f"  {name}: no setting met {ACCURACY:g}")
    return None


def table(results: dict, best: str) -> str:
    t = results[best]["warm_min_s"]
    lines = [
        f"{'sweep':22s} {'setting':>18s} {'max err x':>10s} {'warm (s)':>9s} "
        f"{'first (s)':>9s} {'/ best':>7s}"
    ]
    for name, r in sorted(results.items(), key=lambda kv: kv[1]["warm_min_s"]):
        setting = "(defaults)" if name == DEFAULT else str(r["setting"])
        lines.append(
            f"{name:22s} {setting:>18s} {r['error']:10.2e} {r['warm_min_s']:9.3f} "
            f"{r['first_call_s']:9.2f} {r['warm_min_s'] / t:7.2f}"
        )
    return "\n".join(lines)


def _child(cmd: list[str], env: dict | None = None) -> tuple[subprocess.CompletedProcess, dict]:
    """Run `cmd` (from the checkout, its jaxfish first on the path); its wall time and CPU
    time (user + system of the child)."""
    env = dict(os.environ if env is None else env)
    env["PYTHONPATH"] = os.pathsep.join([str(HERE.parent), env.get("PYTHONPATH", "")])
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=HERE.parent)
    wall = time.perf_counter() - t
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed ({proc.returncode}): {proc.stderr[-2000:]}")
    return proc, {"wall_s": wall, "cpu_s": cpu}


def stability_cold(log) -> dict:
    """`jaxfish --no-cache stability` at its defaults, in a fresh process: wall and CPU
    time, the command's own phase times and its findings' summary."""
    with tempfile.TemporaryDirectory(prefix="jaxfish-defaults-") as tmp:
        cmd = [sys.executable, "-m", "jaxfish", "--no-cache", "stability", "--quiet"]
        proc, times = _child(cmd + ["--json", "--out", str(pathlib.Path(tmp) / "out")])
    r = json.loads(proc.stdout)
    out = {
        **times,
        "limit_s": STABILITY_LIMIT_S,
        "within_limit": times["wall_s"] <= STABILITY_LIMIT_S,
        "map_s": r["stability_map"].get("time_s"),
        "monte_carlo_s": r["monte_carlo"].get("time_s"),
        "monte_carlo_summary": r["monte_carlo"].get("summary"),
        "errors": r["errors"],
    }
    log(f"  jaxfish stability (cold): {times['wall_s']:.1f} s wall, {times['cpu_s']:.1f} s CPU")
    return out


def fit_first_call(data, log) -> dict | None:
    """benchmarks/fit_open_loop.py in a fresh process: jf.fit_open_loop's first call (all
    datasets, compilation included) against scipy's least_squares loop."""
    if data is None or not pathlib.Path(data).is_dir():
        log(f"  open-loop fit: no LIMBS data at {data} (--data or $JAXFISH_DATA): skipped")
        return None
    cmd = [sys.executable, str(HERE / "fit_open_loop.py"), "--data", str(data), "--json"]
    proc, times = _child(cmd + ["--repeats", "1"])
    r = json.loads(proc.stdout)
    t = r["times_s"]
    out = {
        "n_datasets": r["n_datasets"],
        "first_call_s": t["jaxfish_first_call"],
        "warm_s": t["jaxfish_warm_min"],
        "scipy_loop_s": t["scipy_loop_total"],
        "first_over_scipy": t["jaxfish_first_call"] / t["scipy_loop_total"],
        "first_call_no_slower": t["jaxfish_first_call"] <= t["scipy_loop_total"],
        "cost_ratio_max": r["ratio_max"],
        "process": times,
    }
    log(
        f"  open-loop fit, {out['n_datasets']} datasets: first call {out['first_call_s']:.2f} s"
        f" vs scipy loop {out['scipy_loop_s']:.2f} s (x{out['first_over_scipy']:.2f})"
    )
    return out


STABILITY_LIMIT_S = 30.0


def sweep_table(args, log) -> dict:
    """Every method and engine at its loosest accurate setting, and the defaults."""
    p = bl.sample_problem(args.n, 0)
    idx = st.hard_subsample(p, args.subsample)
    ref, gap = st.reference(p, idx[:32], log)
    log(f"accuracy matching: the loosest setting with max |x - ref| <= {ACCURACY:g} on all N")
    results = {}
    timing, out = st.time_method(default_final, p, None, args.repeats)
    err = float(np.max(np.abs(out - ref[:, bl.X_SLICE])))
    results[DEFAULT] = dict(timing, setting=None, error=err, engine=default_final.engine)
    log(f"  {DEFAULT}: error {err:.2e}, warm {timing['warm_min_s']:.3f} s")
    for name, (fn, settings) in methods().items():
        r = loosest_accurate(name, fn, settings, p, idx, ref, args.repeats, log)
        if r is not None:
            results[name] = r
    accurate = {k: v for k, v in results.items() if v["error"] <= ACCURACY}
    best = min(accurate, key=lambda k: accurate[k]["warm_min_s"])
    best_t = accurate[best]["warm_min_s"]
    default = results[DEFAULT]
    summary = {
        "best": best,
        "best_setting": accurate[best]["setting"],
        "best_warm_s": best_t,
        "default_engine": default["engine"],
        "default_error": default["error"],
        "default_accurate": default["error"] <= ACCURACY,
        "default_warm_s": default["warm_min_s"],
        "default_over_best": default["warm_min_s"] / best_t,
        "default_within_1.1x_of_best": bool(
            default["error"] <= ACCURACY and default["warm_min_s"] <= WITHIN * best_t
        ),
        "within_1.1x_of_best": sorted(
            k for k, v in accurate.items() if v["warm_min_s"] <= WITHIN * best_t
        ),
    }
    log("\n" + table(results, best))
    log(json.dumps(summary, default=str))
    return {"reference_vs_dop853": gap, "results": results, "summary": summary}


def summary_table(result: dict) -> str:
    """The defaults table: one line per default, its measure and its target."""
    lines = [f"{'default':34s} {'measured':>28s}  target", "-" * 78]
    s = result.get("summary")
    if s:
        lines.append(
            f"{'sweep (' + str(s['default_engine']) + ')':34s} "
            f"{s['default_warm_s']:8.3f} s = {s['default_over_best']:5.2f} x best  "
            f"<= {WITHIN} x best ({s['best']}, {s['best_setting']})"
        )
    c = result.get("stability_cold")
    if c:
        lines.append(
            f"{'jaxfish stability, cold':34s} {c['wall_s']:8.1f} s ({c['cpu_s']:.0f} s CPU)   "
            f"<= {c['limit_s']:g} s"
        )
    f = result.get("fit_open_loop_first_call")
    if f:
        lines.append(
            f"{'fit_open_loop first call':34s} {f['first_call_s']:8.2f} s = "
            f"{f['first_over_scipy']:5.2f} x scipy  <= 1 x scipy's loop "
            f"({f['scipy_loop_s']:.2f} s, {f['n_datasets']} datasets)"
        )
    m = result["machine"]
    lines.append(
        f"machine: {m.get('cpu')}, {m.get('cpu_count')} CPUs; jax {m.get('jax')}, "
        f"numpy {m.get('numpy')}, scipy {m.get('scipy')}; load average "
        f"{result['load_average_start'][0]:.1f} -> {result['load_average_end'][0]:.1f}"
    )
    return "\n".join(lines)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=4096)
    ap.add_argument("--subsample", type=int, default=64)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    ap.add_argument("--data", default=os.environ.get("JAXFISH_DATA"), help="LIMBS data")
    ap.add_argument("--no-stability", action="store_true", help="skip `jaxfish stability`")
    ap.add_argument("--no-fit", action="store_true", help="skip the open-loop fit")
    ap.add_argument("--no-sweep", action="store_true", help="skip the sweep's table")
    args = ap.parse_args(argv)
    if not 1 <= args.n <= 1_000_000 or not 1 <= args.subsample <= args.n:
        ap.error("need 1 <= --subsample <= --n <= 1000000")
    if not 1 <= args.repeats <= 100:
        ap.error("need 1 <= --repeats <= 100")
    import jaxfish

    jaxfish.configure()  # float64, one CPU device per core, XLA's CPU tuning

    def log(msg):
        print(msg, file=sys.stderr if args.json else sys.stdout, flush=True)

    result = {
        "machine": st.machine_info(),
        "load_average_start": list(os.getloadavg()),
        "n": args.n,
        "t1": bl.T_FINAL,
        "accuracy": ACCURACY,
    }
    if not args.no_sweep:
        result.update(sweep_table(args, log))
    log("other defaults (each in a fresh process):")
    if not args.no_stability:
        result["stability_cold"] = stability_cold(log)
    if not args.no_fit:
        result["fit_open_loop_first_call"] = fit_first_call(args.data, log)
    result["load_average_end"] = list(os.getloadavg())
    log("\n" + summary_table(result))
    if args.json:
        print(json.dumps(result, default=str))
    return result


if __name__ == "__main__":
    main()

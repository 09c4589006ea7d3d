"""Cost of forward sensitivities through `jf.sweep`: the 6-parameter sensitivity sweep
against the primal sweep.

    python benchmarks/sweep_sensitivity.py [--n 4096] [--t1 30] [--repeats 3]
        [--engines xla,native] [--json]

Problem (benchmarks/baselines.py): N trajectories of `t1` s, stimulus frequencies uniform
in 0.1-2.05 Hz, random stable gains and adaptive gains, float64 (the throughput
benchmark's). The sensitivities are `jax.jacfwd` of the gains and phases with respect to
a factor on each of the six loop parameters (k1, k2, k3, tau, k4, zeta) of every
trajectory: six tangent directions, (N, 6) Jacobians. The primal sweep is timed on each
engine that runs here (XLA; the native kernel where a C compiler is found), and so are
the sensitivities (on the native engine the kernel's own tangents: the variational
equations generated into C, all six directions in one kernel call). The cost ratio
reported per engine is the 6-direction `jacfwd` over that engine's primal sweep (at most
1 + p = 7 is the target). Times are warm
(the minimum of `--repeats` calls, results ready: `jax.block_until_ready`); the first
call, which compiles, is reported apart.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import warnings

import numpy as np

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
import baselines as bl  # noqa: E402
from sweep_throughput import machine_info  # noqa: E402
from timing import timed  # noqa: E402

NAMES = ("k1", "k2", "k3", "tau", "k4", "zeta")


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=(__doc__ or "").split("\n\n")[0])
    ap.add_argument("--n", type=int, default=4096)
    ap.add_argument("--t1", type=float, default=30.0)
    ap.add_argument("--rtol", type=float, default=1e-8)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument(
        "--engines",
        default="xla,native",
        help="comma-separated engines to time (default xla,native; the native engine where "
        "a C compiler is found)",
    )
    ap.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    args = ap.parse_args(argv)
    wanted = [e.strip() for e in args.engines.split(",") if e.strip()]
    if not wanted or not set(wanted) <= {"xla", "native"}:
        ap.error("--engines must name xla and/or native")
    if not 1 <= args.n <= 10**6:
        ap.error("--n must be in [1, 10^6]")
    if not 1 <= args.repeats <= 100:
        ap.error("--repeats must be in [1, 100]")
    import jax
    import jax.numpy as jnp

    import jaxfish as jf

    jf.configure()  # float64, one CPU device per core, XLA CPU tuning

    def log(msg):
        print(msg, file=sys.stderr if args.json else sys.stdout, flush=True)

    p = bl.sample_problem(args.n, 0)
    am = np.broadcast_to([[-4.0, 1.0], [-4.0, -4.0]], (args.n, 2, 2))
    ident = jf.AdaptiveIdentifier(am, np.broadcast_to(np.eye(2), (args.n, 2, 2)), p["gamma"])
    stim = jf.Sine(p["f_hz"], p["amplitude"], p["phase"])
    base = np.stack([p[k] for k in NAMES], axis=-1)
    kw = dict(t1=args.t1, rtol=args.rtol, atol=args.rtol, progress=False)

    def metrics(scale, engine="xla"):
        model = jf.TrackingModel(**{k: base[:, i] * scale[i] for i, k in enumerate(NAMES)})
        r = jf.sweep(model, ident, stim, engine=engine, **kw)
        return r.gain, r.phase_deg

    ones = jnp.ones(6)
    rows = {}
    engines = ["xla"] if "xla" in wanted else []
    if "native" in wanted:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", RuntimeWarning)
            probe = jf.sweep(jf.TrackingModel(), jf.AdaptiveIdentifier(), jf.Sine(1.0), t1=5.0,
                             engine="native", progress=False)  # fmt: skip
        if probe.engine == "native":
            engines.append("native")
        else:
            log(f"native engine not available here: {[str(w.message) for w in caught]}")
    if not engines:
        ap.error("none of --engines runs here")
    for engine in engines:
        log(f"primal sweep, {engine} ...")
        rows[f"primal sweep ({engine})"] = timed(
            lambda e=engine: metrics(np.ones(6), e), args.repeats
        )
    for engine in engines:
        log(f"jax.jvp, 1 direction ({engine}) ...")
        rows[f"jvp, 1 direction ({engine})"] = timed(
            lambda e=engine: jax.jvp(lambda s: metrics(s, e), (ones,), (jnp.eye(6)[0],)),
            args.repeats,
        )
        log(f"jax.jacfwd, 6 directions ({engine}) ...")
        rows[f"jacfwd, 6 parameters ({engine})"] = timed(
            lambda e=engine: jax.jacfwd(lambda s: metrics(s, e))(ones), args.repeats
        )
    finite = {}
    for engine in engines:
        jac = rows[f"jacfwd, 6 parameters ({engine})"]["out"]
        finite[engine] = int(np.all(np.isfinite(np.asarray(jac[0])), axis=1).sum())
    if "native" in engines and "xla" in engines:
        # The two engines' tangents, lane by lane (to the solver's tolerance).
        a = np.asarray(rows["jacfwd, 6 parameters (native)"]["out"][0])
        b = np.asarray(rows["jacfwd, 6 parameters (xla)"]["out"][0])
        both = np.all(np.isfinite(a), axis=1) & np.all(np.isfinite(b), axis=1)
        scale = np.max(np.abs(b[both]), axis=0)
        agreement = float(np.max(np.abs(a[both] - b[both]) / scale))
    else:
        agreement = None
    for row in rows.values():
        row.pop("out")
    if "primal sweep (xla)" in rows:
        primal = rows["primal sweep (xla)"]["warm_min_s"]
        for row in rows.values():
            row["ratio_to_primal_xla"] = row["warm_min_s"] / primal
    if "primal sweep (native)" in rows:
        nat = rows["primal sweep (native)"]["warm_min_s"]
        for row in rows.values():
            row["ratio_to_primal_native"] = row["warm_min_s"] / nat
    # The cost of the 6-parameter sensitivity sweep over the primal, engine by engine.
    ratios = {
        e: rows[f"jacfwd, 6 parameters ({e})"]["warm_min_s"]
        / rows[f"primal sweep ({e})"]["warm_min_s"]
        for e in engines
    }
    lines = [
        f"N = {args.n}, t1 = {args.t1} s, rtol = atol = {args.rtol}, tsit5, "
        f"{len(jax.devices())} devices; lanes with finite tangents: "
        + ", ".join(f"{e} {finite[e]}/{args.n}" for e in engines),
        f"{'run':34s} {'first call s':>12s} {'warm s':>9s}"
        + (f" {'/ primal xla':>12s}" if "primal sweep (xla)" in rows else "")
        + (f" {'/ primal native':>15s}" if "primal sweep (native)" in rows else ""),
    ]
    for name, row in rows.items():
        line = f"{name:34s} {row['first_call_s']:12.2f} {row['warm_min_s']:9.3f}"
        if "ratio_to_primal_xla" in row:
            line += f" {row['ratio_to_primal_xla']:12.2f}"
        if "ratio_to_primal_native" in row:
            line += f" {row['ratio_to_primal_native']:15.2f}"
        lines.append(line)
    lines.append(
        "sensitivity (jacfwd, 6 parameters) / primal, same engine: "
        + ", ".join(f"{e} {r:.2f}x" for e, r in ratios.items())
        + " (target <= 7x)"
    )
    if agreement is not None:
        lines.append(f"gain tangents, native against xla: max relative difference {agreement:.2g}")
    log("\n".join(lines))
    out = {
        "machine": machine_info(),
        "n": args.n,
        "t1": args.t1,
        "rtol": args.rtol,
        "method": "tsit5",
        "lanes_with_finite_tangents": finite,
        "sensitivity_over_primal": ratios,
        "native_against_xla_gain_tangents": agreement,
        "results": rows,
    }
    if args.json:
        print(json.dumps(out, default=str))
    return out


if __name__ == "__main__":
    main()

"""Nothing slower: the sweep and the 52-dataset fits of two source trees, in one run.

    python benchmarks/old_vs_new.py --old OLD_TREE [--new NEW_TREE] [--data DIR]
        [--repeats 3] [--json]

`OLD_TREE` and `NEW_TREE` are checkouts of jaxfish (e.g. `git worktree add /tmp/old <commit>`);
`NEW_TREE` defaults to this checkout. Each workload runs in a fresh subprocess per tree, the
trees alternating (old, new, old, new, ...), so both see the same machine load. Each run times
one first call (compile included) and then `--inner` warm calls, of which the fastest counts;
the table gives the median over runs of each tree, the ratio new / old, and how far the results
differ (max abs difference of the arrays saved by each run; 0 means bitwise equal).
Workloads, public API only so any two commits run them:

- `sweep`: `jf.sweep` of N = 2048 trajectories of 30 s (frequencies 0.1-2.05 Hz, gains k4 in
  0.5-3, default identifier), default settings;
- `fit_open_loop`: `jf.fit_open_loop` of the 52 LIMBS datasets at once;
- `fit_imp`: `jf.fit_imp` of the 52 datasets' closed loops (`jf.BodeData` from each record).

The data come from `--data` or `$JAXFISH_DATA`; without them the fit workloads are skipped.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import platform
import statistics
import subprocess
import sys
import tempfile

import numpy as np

WORKER = r"""
import json, os, sys, time
import numpy as np
import jax
import jaxfish as jf

jf.configure()
workload, out, data = sys.argv[1], sys.argv[2], sys.argv[3]


def records():
    recs = []
    for name in ("hope", "doris", "finn", "len", "ruby"):
        recs += jf.load_limbs(os.path.join(data, f"{name}Original.mat"))
    return recs


if workload == "sweep":
    rng = np.random.default_rng(0)
    n = 2048
    freq = rng.uniform(0.1, 2.05, n)
    k4 = rng.uniform(0.5, 3.0, n)

    def run():
        res = jf.sweep(jf.TrackingModel(k4=k4), jf.AdaptiveIdentifier(), jf.Sine(freq),
                       t1=30.0, progress=False)
        return {"x_final": np.asarray(res.x_final), "gain": np.asarray(res.gain)}
elif workload == "fit_open_loop":
    recs = records()
    freq = recs[0].freq_hz
    cp = np.stack([r.cp for r in recs])

    def run():
        fit = jf.fit_open_loop(freq, cp)
        return {"params": np.asarray(jax.block_until_ready(fit.params)),
                "cost": np.asarray(fit.cost)}
elif workload == "fit_imp":
    recs = records()
    data_ = jf.BodeData(recs[0].freq_hz, np.stack([r.gain for r in recs]),
                        np.stack([r.phase_deg for r in recs]))

    def run():
        fit = jf.fit_imp(data_)
        return {"cost": np.asarray(jax.block_until_ready(fit.cost))}
else:
    raise SystemExit(f"unknown workload {workload}")

t0 = time.perf_counter()
run()
first = time.perf_counter() - t0
warm = float("inf")
for _ in range(int(sys.argv[4])):
    t0 = time.perf_counter()
    arrays = run()
    warm = min(warm, time.perf_counter() - t0)
np.savez(out, **arrays)
print(json.dumps({"first": first, "warm": warm}))
"""


def _run(tree: pathlib.Path, workload: str, out: str, data: str, inner: int) -> dict:
    env = dict(os.environ, PYTHONPATH=str(tree))
    proc = subprocess.run(
        [sys.executable, "-c", WORKER, workload, out, data, str(inner)],
        env=env,
        capture_output=True,
        text=True,
        check=False,
    )
    if proc.returncode != 0:
        raise RuntimeError(f"{workload} in {tree} failed:\n{proc.stderr[-2000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def _max_diff(a: str, b: str) -> float:
    x, y = np.load(a), np.load(b)
    worst = 0.0
    for k in x.files:
        u, v = x[k], y[k]
        if u.shape != v.shape:
            return float("inf")
        same_nan = np.array_equal(np.isnan(u), np.isnan(v))
        if not same_nan:
            return float("inf")
        d = np.abs(np.nan_to_num(u) - np.nan_to_num(v))
        worst = max(worst, float(d.max(initial=0.0)))
    return worst


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--old", required=True, type=pathlib.Path, help="the old source tree")
    p.add_argument("--new", type=pathlib.Path, default=pathlib.Path(__file__).parents[1])
    p.add_argument("--data", default=os.environ.get("JAXFISH_DATA"), help="LIMBS data directory")
    p.add_argument("--repeats", type=int, default=3, help="runs per tree and workload")
    p.add_argument("--inner", type=int, default=3, help="warm calls per run (the fastest counts)")
    p.add_argument("--workloads", default="sweep,fit_open_loop,fit_imp")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    args = p.parse_args(argv)
    if args.repeats < 1 or args.inner < 1:
        p.error("--repeats and --inner must be >= 1")
    for name in ("old", "new"):
        tree = getattr(args, name)
        if not (tree / "jaxfish" / "__init__.py").is_file():
            p.error(f"--{name} {tree} is not a jaxfish source tree")
    workloads = [w for w in args.workloads.split(",") if w]
    if args.data is None or not pathlib.Path(args.data).is_dir():
        workloads = [w for w in workloads if w == "sweep"]
        print("no --data / $JAXFISH_DATA: fit workloads skipped", file=sys.stderr)
    rows = {}
    with tempfile.TemporaryDirectory() as tmp:
        for w in workloads:
            times = {"old": [], "new": [], "old_first": [], "new_first": []}
            for i in range(args.repeats):
                for name in ("old", "new"):
                    t = _run(
                        getattr(args, name), w, f"{tmp}/{w}_{name}.npz", str(args.data), args.inner
                    )
                    times[name].append(t["warm"])
                    times[f"{name}_first"].append(t["first"])
                    print(f"{w} {name} run {i + 1}: warm {t['warm']:.3f} s", file=sys.stderr)
            old, new = statistics.median(times["old"]), statistics.median(times["new"])
            rows[w] = {
                "old_warm_s": old,
                "new_warm_s": new,
                "ratio": new / old,
                "old_first_s": statistics.median(times["old_first"]),
                "new_first_s": statistics.median(times["new_first"]),
                "max_abs_diff": _max_diff(f"{tmp}/{w}_old.npz", f"{tmp}/{w}_new.npz"),
                "runs": times,
            }
    import jax

    info = {
        "machine": platform.platform(),
        "cpu_count": os.cpu_count(),
        "python": platform.python_version(),
        "jax": jax.__version__,
        "old": str(args.old),
        "new": str(args.new),
    }
    if args.json:
        print(json.dumps({"machine": info, "workloads": rows}, indent=1))
        return 0
    print(f"{'workload':>14} {'old (s)':>9} {'new (s)':>9} {'new/old':>8} {'max |diff|':>11}")
    for w, r in rows.items():
        print(
            f"{w:>14} {r['old_warm_s']:9.3f} {r['new_warm_s']:9.3f} {r['ratio']:8.3f} "
            f"{r['max_abs_diff']:11.2e}"
        )
    print(json.dumps(info))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Peak memory and time of large sweeps that keep nothing in memory (issue 13).

    python benchmarks/sweep_memory.py [--sizes 10000,100000,1000000] [--t1 30]
        [--chunk-size 4096] [--collect] [--engine xla|native] [--json]

Each size runs in its own subprocess (so each peak is its own): `jf.sweep` of N
single-sine trajectories (the paper's model and identifier, frequencies spread over
0.1-2.05 Hz, the only per-trajectory input: 8 bytes each) with `out=` a temporary
directory and `collect=False`, so each chunk goes to Parquet and is dropped. Reported:
wall time (compile included, one call), trajectories per second, the peak resident set
size of the process (`ru_maxrss`) and its growth per trajectory between sizes, which is
what "flat in N" means here, and the bytes on disk. `--collect` runs the same sweeps
collecting the results in memory, for comparison.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time


def worker(n: int, t1: float, chunk_size: int, collect: bool, engine: str) -> dict:
    import jax
    import numpy as np

    import jaxfish as jf

    jf.configure()
    out = tempfile.mkdtemp(prefix="jaxfish-sweep-memory-")
    try:
        freq = np.linspace(0.1, 2.05, n)
        baseline = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        t = time.perf_counter()
        result = jf.sweep(
            jf.TrackingModel(),
            jf.AdaptiveIdentifier(),
            jf.Sine(freq),
            t1=t1,
            out=out,
            collect=collect,
            chunk_size=chunk_size,
            progress=False,
            engine=engine,
        )
        if collect:
            jax.block_until_ready(result.x_final)
        wall = time.perf_counter() - t
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        disk = sum(os.path.getsize(os.path.join(out, f)) for f in os.listdir(out))
        import pandas as pd

        status = pd.read_parquet(out, columns=["status"])["status"].to_numpy()
        return {
            "n": n,
            "collect": collect,
            "engine": engine,
            "wall_s": wall,
            "trajectories_per_s": n / wall,
            "peak_rss_mib": peak / 1024,
            "rss_before_sweep_mib": baseline / 1024,
            "disk_mib": disk / 2**20,
            "rows_on_disk": int(status.size),
            "ok_fraction": float(np.mean(status == 0)),
        }
    finally:
        shutil.rmtree(out, ignore_errors=True)


def machine_info() -> dict:
    """The machine and versions, as benchmarks/fit_open_loop.py reports them."""
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    from fit_open_loop import machine_info as report

    return report()


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--sizes", default="10000,100000,1000000")
    p.add_argument("--t1", type=float, default=30.0)
    p.add_argument("--chunk-size", type=int, default=4096)
    p.add_argument("--collect", action="store_true", help="collect in memory instead")
    p.add_argument("--engine", choices=("xla", "native"), default="xla", help="jf.sweep's engine")
    p.add_argument("--json", action="store_true")
    p.add_argument("--worker", type=int, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.worker is not None:
        print(json.dumps(worker(args.worker, args.t1, args.chunk_size, args.collect, args.engine)))
        return {}
    rows = []
    for n in (int(v) for v in args.sizes.split(",")):
        cmd = [sys.executable, __file__, "--worker", str(n), "--t1", str(args.t1)]
        cmd += ["--chunk-size", str(args.chunk_size), "--engine", args.engine]
        cmd += ["--collect"] if args.collect else []
        done = subprocess.run(cmd, capture_output=True, text=True)
        if done.returncode:
            sys.exit(f"N = {n} failed:\n{done.stderr}")
        rows.append(json.loads(done.stdout.strip().splitlines()[-1]))
        print(f"N = {n}: done", file=sys.stderr)
    for a, b in zip(rows, rows[1:]):
        b["rss_growth_bytes_per_trajectory"] = (
            (b["peak_rss_mib"] - a["peak_rss_mib"]) * 2**20 / (b["n"] - a["n"])
        )
    result = {
        "machine": machine_info(),
        "t1": args.t1,
        "chunk_size": args.chunk_size,
        "engine": args.engine,
        "rows": rows,
    }
    if args.json:
        print(json.dumps(result, indent=1))
        return result
    m = result["machine"]
    print(f"machine: {m['platform']}, {m['cpu_count']} CPUs; jax {m['versions']['jax']}")
    print(
        f"sweep, t1 = {args.t1} s, chunk {args.chunk_size}, collect={args.collect}, "
        f"engine={args.engine}"
    )
    print("| N | wall (s) | traj/s | peak RSS (MiB) | growth (B/traj) | disk (MiB) | OK |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        growth = r.get("rss_growth_bytes_per_trajectory")
        g = "" if growth is None else f"{growth:.1f}"
        print(
            f"| {r['n']} | {r['wall_s']:.1f} | {r['trajectories_per_s']:.0f} | "
            f"{r['peak_rss_mib']:.0f} | {g} | {r['disk_mib']:.1f} | {r['ok_fraction']:.3f} |"
        )
    return result


if __name__ == "__main__":
    main()

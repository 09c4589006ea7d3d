"""Sweep throughput: two `jax.distributed` processes against one process (issue 13).

    python benchmarks/distributed_throughput.py [--n 8192] [--t1 30] [--rounds 3]
        [--engine xla|native|auto] [--json]

The same sweep (N single-sine trajectories of the paper's model, 0.1-2.05 Hz, Tsit5,
the default tolerances) runs

- in one process with two CPU devices (`jf.configure(num_cpu_devices=2)`), and
- in two processes of one CPU device each, joined by `jax.distributed` (gloo
  collectives on 127.0.0.1): one SPMD program over both, as on two hosts.

Each run compiles with a first call and then times `--repeats` warm calls
(`block_until_ready`); the runs alternate one-process / two-process for `--rounds`
rounds, so a drift of the machine hits both alike. Reported: the fastest warm call per
run, its median over the rounds, trajectories per second, the two-process / one-process
ratio, and whether the two results are bitwise equal (they must be: the same lanes land
on the same devices). With `--engine native` each process runs the generated C kernel
on its own device's share, one OpenMP thread per local device (2 in the one process,
1 in each of the two).
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
import textwrap

import numpy as np

_COMMON = """
import sys, time, json
import numpy as np
import jax
n, t1, repeats, out = int(sys.argv[1]), float(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
engine = sys.argv[5]
"""

_ONE = (
    _COMMON
    + """
import jaxfish as jf
jf.configure(num_cpu_devices=2)
"""
)

_TWO = (
    _COMMON
    + """
pid, port = int(sys.argv[6]), sys.argv[7]
jax.config.update("jax_cpu_collectives_implementation", "gloo")
import jaxfish as jf
# The same settings as the one process (64-bit, XLA's CPU tuning), one device each.
jf.configure(num_cpu_devices=1)
jax.distributed.initialize(coordinator_address=f"127.0.0.1:{port}", num_processes=2,
                           process_id=pid, initialization_timeout=300)
assert jax.device_count() == 2
"""
)

_RUN = """
args = (jf.TrackingModel(), jf.AdaptiveIdentifier(), jf.Sine(np.linspace(0.1, 2.05, n)))
t = time.perf_counter()
res = jf.sweep(*args, t1=t1, progress=False, engine=engine)
jax.block_until_ready(res.x_final)
first = time.perf_counter() - t
warm = []
for _ in range(repeats):
    t = time.perf_counter()
    res = jf.sweep(*args, t1=t1, progress=False, engine=engine)
    jax.block_until_ready(res.x_final)
    warm.append(time.perf_counter() - t)
if jax.process_index() == 0:
    np.save(out + ".npy", np.asarray(res.x_final))
    with open(out + ".json", "w") as f:
        json.dump({"first_s": first, "warm_s": min(warm)}, f)
"""


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _one(n, t1, repeats, out, engine):
    code = textwrap.dedent(_ONE + _RUN)
    cmd = [sys.executable, "-c", code, str(n), str(t1), str(repeats), out, engine]
    subprocess.run(cmd, check=True)
    return _read(out)


def _two(n, t1, repeats, out, engine):
    port = str(_port())
    code = textwrap.dedent(_TWO + _RUN)
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", code, str(n), str(t1), str(repeats), out, engine, str(i), port]
        )
        for i in range(2)
    ]
    for p in procs:
        if p.wait(timeout=3600):
            raise RuntimeError("a distributed worker failed")
    return _read(out)


def _read(out):
    with open(out + ".json") as f:
        timing = json.load(f)
    return timing, np.load(out + ".npy")


def machine_info() -> dict:
    """The machine and versions, as benchmarks/fit_open_loop.py reports them."""
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    from fit_open_loop import machine_info as report

    return report()


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--n", type=int, default=8192)
    p.add_argument("--t1", type=float, default=30.0)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument(
        "--engine",
        choices=("auto", "xla", "native"),
        default="xla",
        help="jf.sweep's engine (default xla, one SPMD program over the devices; native: "
        "each process runs its kernel with one thread per local device)",
    )
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    rows = {"one process, 2 devices": [], "two processes (jax.distributed)": []}
    equal, max_diff, lanes_differing = True, 0.0, 0
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.rounds):
            one, x_one = _one(args.n, args.t1, args.repeats, f"{tmp}/one{r}", args.engine)
            two, x_two = _two(args.n, args.t1, args.repeats, f"{tmp}/two{r}", args.engine)
            equal &= bool(np.array_equal(x_one, x_two, equal_nan=True))
            diff = np.abs(x_one - x_two)
            max_diff = max(max_diff, float(np.nanmax(diff)))
            lanes_differing = max(lanes_differing, int(np.sum(np.any(diff > 0, axis=1))))
            rows["one process, 2 devices"].append(one)
            rows["two processes (jax.distributed)"].append(two)
            print(f"round {r + 1}/{args.rounds} done", file=sys.stderr)
    table = {
        name: {
            "warm_s": float(np.median([t["warm_s"] for t in runs])),
            "first_s": float(np.median([t["first_s"] for t in runs])),
        }
        for name, runs in rows.items()
    }
    for v in table.values():
        v["trajectories_per_s"] = args.n / v["warm_s"]
    base = table["one process, 2 devices"]["warm_s"]
    result = {
        "machine": machine_info(),
        "n": args.n,
        "t1": args.t1,
        "engine": args.engine,
        "table": table,
        "two_over_one_throughput": base / table["two processes (jax.distributed)"]["warm_s"],
        "bitwise_equal": equal,
        "max_abs_diff_x_final": max_diff,
        "lanes_differing": lanes_differing,
        "runs": rows,
    }
    if args.json:
        print(json.dumps(result, indent=1))
        return result
    m = result["machine"]
    print(f"machine: {m['platform']}, {m['cpu_count']} CPUs; jax {m['versions']['jax']}")
    print(
        f"sweep N = {args.n}, t1 = {args.t1} s, engine {args.engine}; "
        f"median over {args.rounds} rounds"
    )
    print("| setting | first call (s) | warm (s) | traj/s |")
    print("|---|---|---|---|")
    for name, v in table.items():
        print(
            f"| {name} | {v['first_s']:.2f} | {v['warm_s']:.3f} | {v['trajectories_per_s']:.0f} |"
        )
    print(f"two-process / one-process throughput: {result['two_over_one_throughput']:.2f}")
    print(
        f"results bitwise equal: {equal} (max |x_final| difference {max_diff:.3g}, "
        f"{lanes_differing} of {args.n} lanes differ)"
    )
    return result


if __name__ == "__main__":
    main()

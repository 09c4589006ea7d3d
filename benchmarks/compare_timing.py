"""Where `jaxfish compare`'s time goes: each model's joint fit (bounded, then unbounded)
timed in one process, cold (no persistent compilation cache: every program compiled in
the run, as a first `jaxfish --no-cache compare`).

    python benchmarks/compare_timing.py [--data DIR] [--models pathway,imp,...]
        [--polish-steps 15] [--limit N] [--json]

The data from --data or $JAXFISH_DATA (the LIMBS illumination datasets). Reported: the
seconds from one model's start to the next (`jf.compare_models`' progress messages), the
total, the machine's load average before and after (the time is an upper bound when other
work shares the cores) and the machine and versions.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import resource
import sys
import time

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(1, str(HERE.parent))  # a checkout's jaxfish, without installing
from sweep_throughput import machine_info  # noqa: E402


def _cpu_seconds() -> float:
    own = resource.getrusage(resource.RUSAGE_SELF)
    children = resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=os.environ.get("JAXFISH_DATA"), help="LIMBS data")
    ap.add_argument("--models", default=None, help="comma-separated names (default: all)")
    ap.add_argument("--polish-steps", type=int, default=15)
    ap.add_argument("--limit", type=int, default=None, help="at most this many datasets")
    ap.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    args = ap.parse_args(argv)
    if not args.data:
        ap.error("the LIMBS data: pass --data DIR or set JAXFISH_DATA")
    import jax

    jax.config.update("jax_enable_x64", True)
    import jaxfish as jf

    models = jf.COMPARE_MODELS if args.models is None else tuple(args.models.split(","))
    load0 = os.getloadavg()
    t0 = time.perf_counter()
    data = jf.comparison_data(args.data, limit=args.limit)
    stamps = [("load data", time.perf_counter() - t0)]

    def progress(message: str) -> None:
        stamps.append((message, time.perf_counter() - t0))
        if not args.json:
            print(f"{stamps[-1][1] - stamps[-2][1]:8.1f} s  {message}", flush=True)

    result = jf.compare_models(data, models, polish_steps=args.polish_steps, progress=progress)
    total = time.perf_counter() - t0
    cpu = _cpu_seconds()
    steps = [
        {"step": m, "seconds": t - (stamps[i - 1][1] if i else 0.0)}
        for i, (m, t) in enumerate(stamps)
    ]
    out = {
        "models": list(models),
        "datasets": len(data.fish),
        "polish_steps": args.polish_steps,
        "steps": steps,
        "total_s": total,
        # The process's and its compilers' CPU seconds: less sensitive than the wall
        # time to other work on the cores (but not immune to it).
        "cpu_s": cpu,
        "skipped": [list(s) for s in result.skipped],
        "load_before": load0,
        "load_after": os.getloadavg(),
        "machine": machine_info(),
    }
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        print(f"{total:8.1f} s  total, {cpu:.1f} s CPU ({len(data.fish)} datasets; load "
              f"{load0[0]:.1f} -> {out['load_after'][0]:.1f})")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

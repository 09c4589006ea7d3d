"""Benchmark `jaxfish.fit_open_loop` against `scipy.optimize.least_squares` on the LIMBS data.

For each of the 52 datasets (5 fish x 9-14 illuminations), scipy fits the same model with the same
cost (residuals: real and imaginary parts of the principal log(CP_model / cp)), from a grid of
starts, with positivity by bounds and tolerances xtol = ftol = gtol = 1e-12, one dataset at a time.
jaxfish fits all 52 at once. Reported: the per-dataset cost ratio (jaxfish / best scipy; the check
is ratio <= 1.01 everywhere) and wall times (jaxfish's first call including compilation, jaxfish
warm, scipy's loop).

    python benchmarks/fit_open_loop.py [--data DIR] [--repeats 5] [--json]
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np
import scipy
import scipy.optimize

# Run from a checkout without installing: the package is one directory up.
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

# The LIMBS data: --data, else $JAXFISH_DATA (never a path of one machine).
DEFAULT_DATA = os.environ.get("JAXFISH_DATA")
FISH = ("hope", "doris", "finn", "len", "ruby")
# Starts for scipy: a plain grid over plausible values (tau in seconds).
SCIPY_STARTS = np.array(
    list(itertools.product((1.0, 3.0), (0.5, 3.0), (0.5, 2.0, 8.0), (0.05, 0.12, 0.25)))
)
RATIO_LIMIT = 1.01


def log_ratio(params, w, cp):
    k1, k2, k3, tau = params
    s = 1j * w
    return np.log((k1 * s + k2) / (s * (s + k3)) * np.exp(-tau * s) / cp)


def residuals(params, w, cp):
    r = log_ratio(params, w, cp)
    return np.concatenate([r.real, r.imag])


def jacobian(params, w, cp):
    k1, k2, k3, _ = params
    s = 1j * w
    # d log CP / d(k1, k2, k3, tau); the log's branch offset is constant, so it drops out.
    d = np.stack([s / (k1 * s + k2), 1 / (k1 * s + k2), -1 / (s + k3), -s], axis=1)
    return np.concatenate([d.real, d.imag])


def scipy_fit(w, cp):
    best_cost, best_x = np.inf, None
    for x0 in SCIPY_STARTS:
        sol = scipy.optimize.least_squares(
            residuals,
            x0,
            jac=jacobian,
            args=(w, cp),
            bounds=(0.0, np.inf),
            xtol=1e-12,
            ftol=1e-12,
            gtol=1e-12,
            max_nfev=2000,
        )
        cost = float(np.sum(np.abs(log_ratio(sol.x, w, cp)) ** 2))
        if cost < best_cost:
            best_cost, best_x = cost, sol.x
    return best_cost, best_x


def machine_info():
    import jax
    import optax

    return {
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "python": platform.python_version(),
        "cpu_count": os.cpu_count(),
        "jax_backend": jax.default_backend(),
        "versions": {
            "jax": jax.__version__,
            "numpy": np.__version__,
            "scipy": scipy.__version__,
            "optax": optax.__version__,
        },
    }


def run(data: Path, repeats: int) -> dict:
    import jax

    import jaxfish as jf

    paths = [data / f"{name}Original.mat" for name in FISH]
    batch = jf.stack_limbs(paths)
    freq, cp = batch.freq_hz, batch.cp
    w = 2 * np.pi * freq

    t0 = time.perf_counter()
    fit = jf.fit_open_loop(freq, cp)
    jax.block_until_ready(fit.params)
    first = time.perf_counter() - t0
    warm = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fit = jf.fit_open_loop(freq, cp)
        jax.block_until_ready(fit.params)
        warm.append(time.perf_counter() - t0)

    t0 = time.perf_counter()
    scipy_results = [scipy_fit(w, cp[i]) for i in range(cp.shape[0])]
    scipy_time = time.perf_counter() - t0

    params = np.asarray(fit.params)
    rows = []
    for i, (s_cost, s_x) in enumerate(scipy_results):
        # Recompute jaxfish's cost here in numpy, so the ratio does not trust the fitter.
        j_cost = float(np.sum(np.abs(log_ratio(params[i], w, cp[i])) ** 2))
        rows.append(
            {
                "fish": str(batch.fish[i]),
                "lux": float(batch.lux[i]),
                "jaxfish_cost": j_cost,
                "scipy_cost": s_cost,
                "ratio": j_cost / s_cost,
                "jaxfish_params": params[i].tolist(),
                "scipy_params": s_x.tolist(),
                "converged": bool(fit.converged[i]),
            }
        )
    ratios = np.array([r["ratio"] for r in rows])
    return {
        "machine": machine_info(),
        "n_datasets": len(rows),
        "jaxfish": {"n_starts": fit.n_starts, "steps": fit.steps, "polish_steps": fit.polish_steps},
        "scipy": {"n_starts": len(SCIPY_STARTS), "tol": 1e-12},
        "times_s": {
            "jaxfish_first_call": first,
            "jaxfish_warm_median": float(np.median(warm)),
            "jaxfish_warm_min": float(np.min(warm)),
            "scipy_loop_total": scipy_time,
            "scipy_per_least_squares": scipy_time / (len(rows) * len(SCIPY_STARTS)),
        },
        "warm_faster_than_scipy": bool(np.median(warm) < scipy_time),
        "ratio_max": float(ratios.max()),
        "ratio_min": float(ratios.min()),
        "all_within_limit": bool(np.all(ratios <= RATIO_LIMIT)),
        "datasets": rows,
    }


def print_table(result: dict) -> None:
    m = result["machine"]
    print(f"machine: {m['platform']}, {m['cpu_count']} CPUs, backend {m['jax_backend']}")
    print("versions: " + ", ".join(f"{k} {v}" for k, v in m["versions"].items()))
    print(
        f"{'fish':<6}{'lux':>8}{'jaxfish cost':>15}{'scipy cost':>15}{'ratio - 1':>11}  "
        f"{'k1':>8}{'k2':>9}{'k3':>9}{'tau':>8}"
    )
    for r in result["datasets"]:
        k1, k2, k3, tau = r["jaxfish_params"]
        print(
            f"{r['fish']:<6}{r['lux']:>8.2f}{r['jaxfish_cost']:>15.8f}{r['scipy_cost']:>15.8f}"
            f"{r['ratio'] - 1:>11.1e}  {k1:>8.3g}{k2:>9.3g}{k3:>9.3g}{tau:>8.4f}"
        )
    t = result["times_s"]
    print(
        f"cost ratio jaxfish/scipy: min {result['ratio_min']:.12f}, "
        f"max {result['ratio_max']:.12f}"
        f" (limit {RATIO_LIMIT}: {'ok' if result['all_within_limit'] else 'FAILED'})"
    )
    print(f"jaxfish first call (with compile): {t['jaxfish_first_call']:.3f} s")
    print(
        f"jaxfish warm: median {t['jaxfish_warm_median']:.4f} s, "
        f"min {t['jaxfish_warm_min']:.4f} s ({result['jaxfish']['n_starts']} starts)"
    )
    print(
        f"scipy least_squares loop: {t['scipy_loop_total']:.3f} s "
        f"({result['scipy']['n_starts']} starts per dataset, "
        f"{1e3 * t['scipy_per_least_squares']:.2f} ms per least_squares call)"
    )


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--data",
        type=Path,
        default=DEFAULT_DATA,
        help="LIMBS data directory (default $JAXFISH_DATA)",
    )
    parser.add_argument("--repeats", type=int, default=5, help="warm jaxfish repeats")
    parser.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    args = parser.parse_args(argv)
    import jaxfish

    jaxfish.configure()  # float64, one CPU device per core, XLA CPU tuning
    if args.data is None or not Path(args.data).is_dir():
        parser.error(f"data directory not found: {args.data}")
    result = run(args.data, args.repeats)
    if args.json:
        json.dump(result, sys.stdout)
        sys.stdout.write("\n")
    else:
        print_table(result)
    return 0 if result["all_within_limit"] and result["warm_faster_than_scipy"] else 1


if __name__ == "__main__":
    sys.exit(main())

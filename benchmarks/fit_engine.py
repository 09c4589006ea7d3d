"""Compare the least-squares engine of two checkouts on the 52 LIMBS datasets.

Runs `jf.fit_open_loop` and `jf.fit_imp` (default options, all datasets in one call each) in
worker subprocesses, alternating the baseline checkout (`--baseline-path`, put first on
PYTHONPATH) and this one, `--rounds` times. Each worker times the first call (compilation
included) and `--warm` further calls (`block_until_ready`). Reported: the medians over rounds,
the ratio new / baseline, and how far the optima agree (relative cost difference, largest
parameter difference), plus a check of the new optimum against `scipy.optimize.least_squares`
started from it (it must not find a lower cost by more than 1e-9 relative).

    python benchmarks/fit_engine.py --baseline-path /path/to/old/checkout [--data DIR] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import scipy
import scipy.optimize

HERE = Path(__file__).resolve().parents[1]
FISH = ("hope", "doris", "finn", "len", "ruby")
TIME_LIMIT = 1.2
COST_RTOL = 1e-9


def _load(data: Path):
    import jaxfish as jf

    batch = jf.stack_limbs([data / f"{name}Original.mat" for name in FISH])
    bode = jf.BodeData(batch.freq_hz, batch.gain, batch.phase_deg, source="limbs")
    return batch, bode


def worker(data: Path, warm: int, out: Path) -> None:
    """One process: fit both, time them, save the results to `out` (.npz and .json)."""
    import jaxfish as jf

    jf.configure()
    batch, bode = _load(data)
    from timing import timed  # benchmarks/, this script's directory

    t_ol = timed(lambda: jf.fit_open_loop(batch.freq_hz, batch.cp), warm)
    t_imp = timed(lambda: jf.fit_imp(bode), warm)
    ol, ol_first, ol_warm = t_ol["out"], t_ol["first_call_s"], t_ol["warm_median_s"]
    imp, imp_first, imp_warm = t_imp["out"], t_imp["first_call_s"], t_imp["warm_median_s"]
    np.savez(
        out.with_suffix(".npz"),
        ol_params=np.asarray(ol.params),
        ol_cost=np.asarray(ol.cost),
        ol_status=np.asarray(ol.status),
        imp_shared=np.asarray(imp.shared),
        imp_k4=np.asarray(imp.k4),
        imp_cost=np.asarray(imp.cost),
        imp_status=np.asarray(imp.status),
        imp_z=np.asarray(imp.z),
    )
    times = dict(ol_first=ol_first, ol_warm=ol_warm, imp_first=imp_first, imp_warm=imp_warm)
    out.with_suffix(".json").write_text(json.dumps({"times": times, "jaxfish": jf.__file__}))


def _run_worker(path: str, data: Path, warm: int, out: Path) -> dict:
    env = dict(os.environ, PYTHONPATH=path)
    cmd = [sys.executable, __file__, "--worker", str(out), "--data", str(data)]
    subprocess.run(cmd + ["--warm", str(warm)], env=env, check=True, cwd=path)
    return json.loads(out.with_suffix(".json").read_text())


def _scipy_open_loop(params, w, cp):
    """The lowest cost scipy finds from `params` (positive bounds, tight tolerances)."""

    def res(p):
        k1, k2, k3, tau = p
        s = 1j * w
        r = np.log((k1 * s + k2) / (s * (s + k3)) * np.exp(-tau * s) / cp)
        return np.concatenate([r.real, r.imag])

    x0 = np.maximum(params, 1e-12)
    sol = scipy.optimize.least_squares(
        res, x0, bounds=(0.0, np.inf), xtol=1e-15, ftol=1e-15, gtol=1e-15, max_nfev=2000
    )
    return float(np.sum(sol.fun**2))


def _scipy_imp(z, freq, gain, phase_deg):
    """The lowest cost scipy finds from `fit_imp`'s internal `z` (default variant: log k1..tau,
    log k4 linear in log frequency, zeta fixed at 0.1), with the closed loop written in numpy
    (order-2 Pade delay)."""
    s, w = 2j * np.pi * freq, 2 * np.pi * freq
    u = np.log(freq) - np.log(freq).mean()

    def res(v):
        k1, k2, k3, tau = np.exp(v[:4])
        k4, zeta = np.exp(v[4] + v[5] * u), 0.1
        x = tau * s
        pade = (1 - x / 2 + x**2 / 12) / (1 + x / 2 + x**2 / 12)
        loop = ((k1 * s + k2) / (s * (s + k3)) + k4 / (s * s + 2 * zeta * w * s + w * w)) * pade
        t = loop / (1 + loop)
        d = np.angle(t) - np.deg2rad(phase_deg)
        return np.concatenate([np.log(np.abs(t) / gain), d - 2 * np.pi * np.round(d / (2 * np.pi))])

    sol = scipy.optimize.least_squares(res, z, xtol=1e-15, ftol=1e-15, gtol=1e-15, max_nfev=2000)
    return float(np.sum(res(z) ** 2)), float(np.sum(sol.fun**2))


def compare(old: dict, new: dict, batch) -> dict:
    out = {}
    for fit, cost, params in (
        ("fit_open_loop", "ol_cost", "ol_params"),
        ("fit_imp", "imp_cost", "imp_shared"),
    ):
        rel = np.abs(new[cost] - old[cost]) / np.maximum(np.abs(old[cost]), 1e-300)
        # Parameters at the floor of a log parametrisation (below 1e-12) are compared absolutely.
        prel = np.abs(new[params] - old[params]) / np.maximum(np.abs(old[params]), 1e-12)
        ok = (new[cost.replace("cost", "status")] == 0) & (old[cost.replace("cost", "status")] == 0)
        out[fit] = {
            "cost_rel_diff_max": float(rel.max()),
            "cost_rel_diff_max_converged": float(rel[ok].max()) if ok.any() else None,
            "params_rel_diff_max": float(prel.max()),
            "params_rel_diff_max_converged": float(prel[ok].max()) if ok.any() else None,
            "n_converged_old_new": [
                int(np.sum(old[cost.replace("cost", "status")] == 0)),
                int(np.sum(new[cost.replace("cost", "status")] == 0)),
            ],
            "n_cost_within_rtol": int(np.sum(rel <= COST_RTOL)),
            "new_lower_by_more_than_rtol": int(np.sum(new[cost] < old[cost] * (1 - COST_RTOL))),
            "old_lower_by_more_than_rtol": int(np.sum(old[cost] < new[cost] * (1 - COST_RTOL))),
        }
    w = 2 * np.pi * batch.freq_hz
    sp = np.array([_scipy_open_loop(p, w, c) for p, c in zip(new["ol_params"], batch.cp)])
    out["fit_open_loop"]["scipy_from_new_lower_by_rel_max"] = float(
        np.max((new["ol_cost"] - sp) / new["ol_cost"])
    )
    # Only where the fit converged: elsewhere a parameter runs to a bound or is not
    # identified, and scipy keeps creeping along it.
    ok = new["imp_status"] == 0
    imp = [
        _scipy_imp(new["imp_z"][i], batch.freq_hz, batch.gain[i], batch.phase_deg[i])
        for i in np.flatnonzero(ok)
    ]
    ours = np.array([c for c, _ in imp])
    out["fit_imp"]["numpy_cost_rel_diff_max_converged"] = float(
        np.max(np.abs(ours - new["imp_cost"][ok]) / new["imp_cost"][ok])
    )
    out["fit_imp"]["scipy_from_new_lower_by_rel_max_converged"] = float(
        np.max([(c - c_sp) / c for c, c_sp in imp])
    )
    return out


def machine_info() -> dict:
    """The machine and versions, as benchmarks/fit_open_loop.py reports them."""
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from fit_open_loop import machine_info as report

    return report()


def run(data: Path, baseline: str, rounds: int, warm: int) -> dict:
    sides = {"old": baseline, "new": str(HERE)}
    times = {side: [] for side in sides}
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(rounds):
            # Alternate which side goes first, so a drift of the machine hits both alike.
            for side in ("old", "new") if i % 2 == 0 else ("new", "old"):
                info = _run_worker(sides[side], data, warm, Path(tmp) / side)
                times[side].append(info["times"])
        results = {side: dict(np.load(Path(tmp) / f"{side}.npz")) for side in sides}
    sys.path.insert(0, str(HERE))
    batch, _ = _load(data)
    median = {
        side: {k: float(np.median([t[k] for t in times[side]])) for k in times[side][0]}
        for side in sides
    }
    ratio = {k: median["new"][k] / median["old"][k] for k in median["new"]}
    return {
        "machine": machine_info(),
        "rounds": rounds,
        "warm_calls_per_round": warm,
        "times_s_median": median,
        "times_s_all": times,
        "ratio_new_over_old": ratio,
        "warm_within_limit": bool(
            ratio["ol_warm"] <= TIME_LIMIT and ratio["imp_warm"] <= TIME_LIMIT
        ),
        "optima": compare(results["old"], results["new"], batch),
    }


def print_table(result: dict) -> None:
    m = result["machine"]
    print(f"machine: {m['platform']}, {m['cpu_count']} CPUs, backend {m['jax_backend']}")
    print("versions: " + ", ".join(f"{k} {v}" for k, v in m["versions"].items()))
    med, ratio = result["times_s_median"], result["ratio_new_over_old"]
    print(f"median of {result['rounds']} rounds (s)   {'old':>9}{'new':>9}{'new/old':>9}")
    for key, label in (
        ("ol_first", "fit_open_loop first call"),
        ("ol_warm", "fit_open_loop warm"),
        ("imp_first", "fit_imp first call"),
        ("imp_warm", "fit_imp warm"),
    ):
        print(f"{label:<28}{med['old'][key]:>9.3f}{med['new'][key]:>9.3f}{ratio[key]:>9.3f}")
    print(f"warm new/old <= {TIME_LIMIT}: {'ok' if result['warm_within_limit'] else 'FAILED'}")
    for fit, o in result["optima"].items():
        print(f"{fit}: " + ", ".join(f"{k} {v}" for k, v in o.items()))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=os.environ.get("JAXFISH_DATA"))
    parser.add_argument("--baseline-path", help="checkout of the baseline (its PYTHONPATH)")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--warm", type=int, default=3)
    parser.add_argument("--json", action="store_true", help="print JSON instead of a table")
    parser.add_argument("--worker", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.data is None:
        parser.error("give --data DIR or set $JAXFISH_DATA")
    if args.worker is not None:
        worker(args.data, args.warm, args.worker)
        return 0
    if args.baseline_path is None:
        parser.error("give --baseline-path (a checkout of the baseline)")
    result = run(args.data, args.baseline_path, args.rounds, args.warm)
    if args.json:
        print(json.dumps(result, indent=1))
    else:
        print_table(result)
    return 0


if __name__ == "__main__":
    sys.exit(main())

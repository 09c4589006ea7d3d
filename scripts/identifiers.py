"""The identifier checks of issue 12: the normalised law over amplitudes 0.01-100, the
n-frequency identifier's lock-on for n = 2 and n = 3, and agreement with the independent
scipy references (tests/reference_identifiers.py).

    python scripts/identifiers.py [--json]

Prints a table, or one JSON object with `--json`. Uses the public API, and the scipy
references of the test suite for the agreement columns.
"""

import argparse
import json
import pathlib
import sys
import time

import numpy as np

import jaxfish as jf

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "tests"))
import reference_identifiers as ref  # noqa: E402

AMPLITUDES = (0.01, 0.1, 1.0, 10.0, 100.0)
F0 = 0.55
T_NORMALIZED = 10.0
CASES = {"n2": ((0.25, 0.85), 120.0, 0.01), "n3": ((0.15, 0.55, 1.15), 300.0, 0.02)}


def relative_spread(omegas):
    """Per sample, (max - min) / max over the runs (0 where all are 0)."""
    om = np.stack(omegas)
    hi, lo = om.max(0), om.min(0)
    return np.where(hi > 0, (hi - lo) / np.where(hi > 0, hi, 1.0), 0.0)


def normalized_checks():
    ident = jf.NormalizedIdentifier()
    w0 = 2 * np.pi * F0
    runs = {}
    for a in AMPLITUDES:
        stim = jf.Sine(F0, a)
        runs[a] = jf.simulate_identifier(ident, stim, T_NORMALIZED)
    ts = np.asarray(runs[1.0].ts)
    spread = relative_spread([np.asarray(runs[a].omega_hat) for a in AMPLITUDES])
    # The paper's law (same scipy code without the division by m, gamma = 200).
    paper = [
        ref.normalized_trajectory(F0, a, ts, gamma=200.0, normalize=False)["omega_hat"]
        for a in (0.1, 1.0, 10.0)
    ]
    paper_spread = relative_spread(paper)
    paper_lock = {str(a): ref.lock_time(ts, om, w0, 0.02) for a, om in zip((0.1, 1.0, 10.0), paper)}
    want = ref.normalized_trajectory(F0, 1.0, ts)
    lock = {str(a): float(runs[a].lock_time(w0, 0.02)) for a in AMPLITUDES}
    return {
        "amplitudes": list(AMPLITUDES),
        "t0": 0.0,
        "max_relative_spread_t_ge_t0": float(spread.max()),
        "paper_law_max_relative_spread_amplitudes_0.1_to_10": float(paper_spread.max()),
        "paper_law_max_relative_spread_t_ge_5s": float(paper_spread[ts >= 5.0].max()),
        "lock_time_2pct_s": lock,
        "paper_law_lock_time_2pct_s": paper_lock,
        "final_omega_hat_hz": float(runs[1.0].omega_hat[-1] / (2 * np.pi)),
        "max_abs_diff_vs_scipy_theta_hat": float(
            np.max(np.abs(np.asarray(runs[1.0].states[:, 2]) - want["theta_hat"]))
        ),
        "max_abs_diff_vs_scipy_omega_hat": float(
            np.max(np.abs(np.asarray(runs[1.0].omega_hat) - want["omega_hat"]))
        ),
        "lock_time_scipy_s": ref.lock_time(ts, want["omega_hat"], w0, 0.02),
    }


def multisine_checks(freqs, t1, band):
    n = len(freqs)
    w = 2 * np.pi * np.asarray(freqs)
    stim = jf.SumOfSines(freqs, np.ones(n))
    ident = jf.MultiSineIdentifier(n)
    start = time.perf_counter()
    traj = jf.simulate_identifier(ident, stim, t1)
    seconds = time.perf_counter() - start
    ts = np.asarray(traj.ts)
    want = ref.multisine_trajectory(freqs, np.ones(n), ts)
    om = np.asarray(traj.omega_hat)
    return {
        "freqs_hz": list(freqs),
        "t1_s": t1,
        "band": band,
        "lock_time_s": float(traj.lock_time(w, band)),
        "final_relative_error": float(np.max(np.abs(om[-1] - w) / w)),
        "final_omega_hat_hz": (om[-1] / (2 * np.pi)).tolist(),
        "lock_time_scipy_s": ref.lock_time(ts, want["omega_hat"], w, band),
        "max_abs_diff_vs_scipy_omega_hat": float(np.max(np.abs(om - want["omega_hat"]))),
        "solver_steps": int(traj.num_steps),
        "wall_s_with_compile": seconds,
    }


def finite_or_none(x):
    """JSON has no infinity: a lock time that never came (inf) is written as null."""
    if isinstance(x, dict):
        return {k: finite_or_none(v) for k, v in x.items()}
    if isinstance(x, list):
        return [finite_or_none(v) for v in x]
    if isinstance(x, float) and not np.isfinite(x):
        return None
    return x


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args()
    jf.configure()
    out = {"normalized": normalized_checks()}
    out.update({k: multisine_checks(*v) for k, v in CASES.items()})
    if args.json:
        print(json.dumps(finite_or_none(out), indent=2, allow_nan=False))
        return
    nz = out["normalized"]
    print("Normalised identifier, 0.55 Hz, amplitudes", nz["amplitudes"])
    print(
        f"  max relative spread of omega_hat(t), t >= {nz['t0']} s: "
        f"{nz['max_relative_spread_t_ge_t0']:.3g}"
    )
    paper = nz["paper_law_max_relative_spread_amplitudes_0.1_to_10"]
    late = nz["paper_law_max_relative_spread_t_ge_5s"]
    print(f"  the paper's law, amplitudes 0.1-10: {paper:.3g} (t >= 5 s: {late:.3g})")
    for name, key in (
        ("normalised", "lock_time_2pct_s"),
        ("paper's", "paper_law_lock_time_2pct_s"),
    ):
        locks = ", ".join(f"{a}: {t:.2f}" for a, t in nz[key].items())
        print(f"  lock time (2%) of the {name} law per amplitude [s]: {locks}")
    print(
        f"  vs scipy: max |d theta_hat| {nz['max_abs_diff_vs_scipy_theta_hat']:.2g}, "
        f"max |d omega_hat| {nz['max_abs_diff_vs_scipy_omega_hat']:.2g} rad/s, "
        f"scipy lock time {nz['lock_time_scipy_s']:.2f} s"
    )
    print()
    header = (
        "case",
        "freqs [Hz]",
        "band",
        "lock [s]",
        "scipy lock [s]",
        "final err",
        "max |d om| vs scipy",
    )
    print("{:<5} {:<18} {:>5} {:>9} {:>14} {:>10} {:>20}".format(*header))
    for k in CASES:
        c = out[k]
        print(
            f"{k:<5} {str(c['freqs_hz']):<18} {c['band']:>5} {c['lock_time_s']:>9.2f} "
            f"{c['lock_time_scipy_s']:>14.2f} {c['final_relative_error']:>10.2e} "
            f"{c['max_abs_diff_vs_scipy_omega_hat']:>20.2e}"
        )


if __name__ == "__main__":
    main()

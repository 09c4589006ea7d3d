"""`jf.stability_margins` and `jf.to_control` against python-control, as a table.

For the default model (tuned to 0.1, 0.55, 1.05 and 2.05 Hz) and `--n` random stable models
(fields drawn uniformly in the box below, redrawn until the ideal loop's spectral abscissa
at the tuned frequency is below -0.05/s), the largest relative difference per margin
between jaxfish (one batched call) and `control.stability_margins` of
`jf.to_control(model, tuned_hz=f, part="open")` (one call per model; the delay margin from
its list of every gain crossover), and how many entries are infinite or NaN on both sides
(no crossover: they must agree exactly). Then the poles of `jf.to_control(model,
tuned_hz=f)` against the eigenvalues of `jf.closed_loop_matrix(model, 2 pi f)`. Run from
the repository root (needs python-control: `pip install '.[control]'`):

    python benchmarks/margins_check.py [--n 100] [--seed 22] [--json]
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import numpy as np

import jaxfish as jf

FIELDS = (
    "gain_margin",
    "phase_crossover_hz",
    "phase_margin_deg",
    "gain_crossover_hz",
    "delay_margin_s",
    "delay_crossover_hz",
)
DEFAULT_TUNED_HZ = (0.1, 0.55, 1.05, 2.05)
# The box of the random models (the tests' box: the range of the fits to the fish data).
BOX = {
    "k1": (2.5, 3.8),
    "k2": (0.4, 4.6),
    "k3": (1.5, 4.1),
    "k4": (0.5, 6.0),
    "zeta": (0.05, 1.0),
    "tau": (0.078, 0.149),
}


def control_margins(control, model, tuned_hz) -> dict:
    """python-control's margins of the open loop, in jaxfish's units (Hz, s, degrees)."""
    sys_open = jf.to_control(model, tuned_hz=tuned_hz, part="open")
    gm, pm, _, wpc, wgc, _ = control.stability_margins(sys_open)
    _, pm_all, _, _, wc_all, _ = control.stability_margins(sys_open, returnall=True)
    if len(wc_all):
        delays = np.deg2rad(np.remainder(pm_all, 360.0)) / wc_all
        i = int(np.argmin(delays))
        dm, wdm = delays[i], wc_all[i]
    else:
        dm, wdm = np.inf, np.nan
    two_pi = 2 * np.pi
    return dict(
        gain_margin=gm,
        phase_crossover_hz=wpc / two_pi,
        phase_margin_deg=pm,
        gain_crossover_hz=wgc / two_pi,
        delay_margin_s=dm,
        delay_crossover_hz=wdm / two_pi,
    )


def random_stable(n: int, seed: int) -> tuple[list, np.ndarray]:
    rng = np.random.default_rng(seed)
    models, tuned = [], []
    while len(models) < n:
        fields = {k: float(rng.uniform(*v)) for k, v in BOX.items()}
        f = float(rng.uniform(0.1, 2.05))
        model = jf.TrackingModel(**fields)
        if float(jf.spectral_abscissa(model, 2 * np.pi * f)) < -0.05:
            models.append(model)
            tuned.append(f)
    return models, np.array(tuned)


def compare(control, models, tuned) -> dict:
    """Per field: max relative difference over the finite entries, and how many entries
    are non-finite on both sides (a disagreement in finiteness is counted apart)."""
    batch = jax.tree_util.tree_map(lambda *xs: np.stack(xs), *models)
    t = time.perf_counter()
    ours = jf.stability_margins(batch, tuned_hz=tuned)
    jax.block_until_ready(ours)
    t_ours = time.perf_counter() - t
    t = time.perf_counter()
    refs = [control_margins(control, m, f) for m, f in zip(models, tuned)]
    t_ref = time.perf_counter() - t
    out = {}
    for name in FIELDS:
        a = np.asarray(getattr(ours, name), dtype=float).reshape(-1)
        b = np.array([r[name] for r in refs], dtype=float)
        both = np.isfinite(a) & np.isfinite(b)
        same_nonfinite = (
            ~np.isfinite(a) & ~np.isfinite(b) & ((a == b) | (np.isnan(a) & np.isnan(b)))
        )
        out[name] = {
            "max_rel_diff": float(np.max(np.abs(a[both] - b[both]) / np.abs(b[both]), initial=0)),
            "finite": int(both.sum()),
            "nonfinite_agreeing": int(same_nonfinite.sum()),
            "disagreeing_finiteness": int(len(a) - both.sum() - same_nonfinite.sum()),
        }
    return {"n": len(models), "fields": out, "seconds_jaxfish": t_ours, "seconds_control": t_ref}


def poles_check(models, tuned) -> dict:
    worst = 0.0
    for model, f in zip(models, tuned):
        poles = np.sort_complex(jf.to_control(model, tuned_hz=f).poles())
        eig = np.sort_complex(np.linalg.eigvals(jf.closed_loop_matrix(model, 2 * np.pi * f)))
        worst = max(worst, float(np.max(np.abs(poles - eig) / np.abs(eig))))
    return {"n": len(models), "max_rel_diff": worst}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=100, help="random stable models (default 100)")
    parser.add_argument("--seed", type=int, default=22, help="seed of the draws (default 22)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args()
    if not 1 <= args.n <= 100_000:
        parser.error("--n must be in 1..100000")
    try:
        import control
    except ImportError:
        parser.error("needs python-control: pip install '.[control]'")
    jf.configure()
    default = jf.TrackingModel()
    models, tuned = random_stable(args.n, args.seed)
    at = jf.stability_margins(default, tuned_hz=np.array(DEFAULT_TUNED_HZ))
    values = {k: np.asarray(getattr(at, k)).tolist() for k in FIELDS}
    result = {
        "default_margins": dict(tuned_hz=list(DEFAULT_TUNED_HZ), **values),
        "control_version": control.__version__,
        "jaxfish_version": jf.__version__,
        "default": compare(control, [default] * len(DEFAULT_TUNED_HZ), np.array(DEFAULT_TUNED_HZ)),
        "random": compare(control, models, tuned),
        "poles_vs_closed_loop_matrix": poles_check([default, *models], np.array([0.55, *tuned])),
    }
    if args.json:
        print(json.dumps(result, indent=2))
        return
    d, r = result["default"], result["random"]
    print(f"jaxfish {result['jaxfish_version']} against python-control {result['control_version']}")
    print("max relative difference (finite entries; non-finite entries must agree exactly)")
    random_label = f"{r['n']} random stable"
    head = f"{'field':<20} {'default model (4 freqs)':>24} {random_label:>20}"
    print(head + f" {'non-finite, agreeing':>21} {'disagreeing':>12}")
    for name in FIELDS:
        a, b = d["fields"][name], r["fields"][name]
        print(
            f"{name:<20} {a['max_rel_diff']:24.2e} {b['max_rel_diff']:20.2e}"
            f" {a['nonfinite_agreeing'] + b['nonfinite_agreeing']:21d}"
            f" {a['disagreeing_finiteness'] + b['disagreeing_finiteness']:12d}"
        )
    print(
        "the default model's margins (jaxfish), tuned to",
        ", ".join(map(str, DEFAULT_TUNED_HZ)),
        "Hz:",
    )
    for name in ("gain_margin", "phase_margin_deg", "delay_margin_s"):
        print(f"  {name:<18}", " ".join(f"{v:8.4g}" for v in values[name]))
    p = result["poles_vs_closed_loop_matrix"]
    print(
        f"to_control poles vs closed_loop_matrix eigenvalues ({p['n']} models):"
        f" max relative difference {p['max_rel_diff']:.2e}"
    )
    print(
        f"time for {r['n']} models: jaxfish (one batched call, with compilation)"
        f" {r['seconds_jaxfish']:.2f} s, python-control {r['seconds_control']:.2f} s"
    )


if __name__ == "__main__":
    main()

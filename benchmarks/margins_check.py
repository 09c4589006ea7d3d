"""`jf.stability_margins` and `jf.to_control` against python-control, as a table.

For the default model (tuned to 0.1, 0.55, 1.05 and 2.05 Hz) and `--n` random stable models
(fields drawn uniformly in the box below, redrawn until the ideal loop's spectral abscissa
at the tuned frequency is below -0.05/s), the largest relative difference per margin
between jaxfish (one batched call) and the tests' python-control reference
(`tests/control_reference.py`: `control.stability_margins` of `jf.to_control(model,
tuned_hz=f, part="open")`, one call per model, the delay margin from its list of every gain
crossover), and how many entries are infinite or NaN on both sides (no crossover: they
must agree exactly). Then the poles of `jf.to_control(model, tuned_hz=f)` against the
eigenvalues of `jf.closed_loop_matrix(model, 2 pi f)`. Run from the repository root
(needs python-control: `pip install '.[control]'`):

    python benchmarks/margins_check.py [--n 100] [--seed 22] [--json]
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time

import jax
import numpy as np

import jaxfish as jf

# The box of the random models (the tests' box: the range of the fits to the fish data).
BOX = {
    "k1": (2.5, 3.8),
    "k2": (0.4, 4.6),
    "k3": (1.5, 4.1),
    "k4": (0.5, 6.0),
    "zeta": (0.05, 1.0),
    "tau": (0.078, 0.149),
}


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


def _reference():
    """The tests' python-control reference (`tests/control_reference.py`), imported from
    the checkout's tests (it imports python-control)."""
    sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "tests"))
    import control_reference

    return control_reference


def compare(ref, models, tuned) -> dict:
    """Per field: max relative difference over the finite entries, and how many entries
    are non-finite on both sides (a disagreement in finiteness is counted apart)."""
    batch = jax.tree_util.tree_map(lambda *xs: np.stack(xs), *models)
    t = time.perf_counter()
    ours = jf.stability_margins(batch, tuned_hz=tuned)
    jax.block_until_ready(ours)
    t_ours = time.perf_counter() - t
    t = time.perf_counter()
    refs = [ref.control_margins(m, f) for m, f in zip(models, tuned)]
    t_ref = time.perf_counter() - t
    out = {}
    for name in ref.FIELDS:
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
    ref = _reference()
    fields, tuned_hz = ref.FIELDS, ref.DEFAULT_TUNED_HZ
    default = jf.TrackingModel()
    models, tuned = random_stable(args.n, args.seed)
    at = jf.stability_margins(default, tuned_hz=np.array(tuned_hz))
    values = {k: np.asarray(getattr(at, k)).tolist() for k in fields}
    result = {
        "default_margins": dict(tuned_hz=list(tuned_hz), **values),
        "control_version": control.__version__,
        "jaxfish_version": jf.__version__,
        "default": compare(ref, [default] * len(tuned_hz), np.array(tuned_hz)),
        "random": compare(ref, models, tuned),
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
    for name in fields:
        a, b = d["fields"][name], r["fields"][name]
        print(
            f"{name:<20} {a['max_rel_diff']:24.2e} {b['max_rel_diff']:20.2e}"
            f" {a['nonfinite_agreeing'] + b['nonfinite_agreeing']:21d}"
            f" {a['disagreeing_finiteness'] + b['disagreeing_finiteness']:12d}"
        )
    print(
        "the default model's margins (jaxfish), tuned to",
        ", ".join(map(str, tuned_hz)),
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

"""Held-out model comparison in two units of the refuge: is the answer unit-dependent?

    python scripts/compare_models.py --data DIR [--limit K] [--json]

DIR (or $JAXFISH_DATA) holds the LIMBS `*Original.mat` files and `shuttle.mat`. Fits the
"imp" and "imp_normalized" models (`jf.compare_models`: even trials train, odd trials test)
once with the refuge in metres (as recorded) and once in centimetres (x 100), and prints the
held-out cost per model and unit (median and range over the datasets) and the per-dataset
change. A linear model cannot tell the units apart; the paper's identifier adapts at a rate
proportional to `gamma * amplitude^2`, the normalised law should not. Public API only.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import pathlib
import sys
import time

import numpy as np

MODELS = ("imp", "imp_normalized")
SCALES = {"m": 1.0, "cm": 100.0}


def summary(values) -> dict:
    v = np.asarray(values, float)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return {"median": None, "min": None, "max": None, "n_finite": 0}
    return {
        "median": float(np.median(v)),
        "min": float(v.min()),
        "max": float(v.max()),
        "n_finite": int(v.size),
    }


def identifier_check(jf, stimulus) -> dict:
    """omega_hat (Hz) over the analysis window [20, 40] s under the recorded refuge, per unit.

    The identifier is driven by the refuge alone, so this is what the IMP models' oscillators
    are tuned to in either unit: the paper's law through `jf.simulate`, the normalised law
    through `jf.simulate_identifier` (it is not yet accepted by `jf.simulate`).
    """
    ts = np.arange(20.0, 40.0, 0.04)
    out = {}
    for unit, scale in SCALES.items():
        stim = jf.SumOfSines(stimulus.freqs_hz, scale * stimulus.amplitudes, stimulus.phases)
        paper = jf.simulate(
            jf.TrackingModel(), jf.AdaptiveIdentifier(), stim, t1=40.0, ts=ts, rtol=1e-8
        ).omega_hat
        normalized = jf.simulate_identifier(jf.NormalizedIdentifier(), stim, 40.0, ts=ts).omega_hat
        for law, w in (("paper", paper), ("normalized", normalized)):
            hz = np.asarray(w) / (2 * np.pi)
            out.setdefault(law, {})[unit] = {
                "mean_hz": float(hz.mean()),
                "min_hz": float(hz.min()),
                "max_hz": float(hz.max()),
                "samples": hz,
            }
    for law, e in out.items():
        a, b = e["m"].pop("samples"), e["cm"].pop("samples")
        e["max_abs_difference_hz_m_cm"] = float(np.max(np.abs(a - b)))
    return out


def run(data_dir: pathlib.Path, limit) -> dict:
    import jaxfish as jf

    jf.configure()
    data = jf.comparison_data(data_dir, limit=limit)
    out: dict = {"n_datasets": len(data.fish), "models": {}}
    out["omega_hat_in_window"] = identifier_check(jf, data.stimulus)
    for unit, scale in SCALES.items():
        start = time.perf_counter()
        result = jf.compare_models(
            data, MODELS, scale=scale, progress=lambda m: print(m, file=sys.stderr)
        )
        for name in MODELS:
            entry = out["models"].setdefault(name, {})
            if name in result.scores:
                s = result.scores[name]
                entry[unit] = {
                    "cost_test": np.asarray(s.cost_test).tolist(),
                    "summary": summary(s.cost_test),
                    "k4_zeta": np.asarray(s.params)[:, 4:].tolist(),
                }
            else:
                entry[unit] = {"skipped": dict(result.skipped)[name]}
        out[f"time_{unit}_s"] = round(time.perf_counter() - start, 1)
    for name, entry in out["models"].items():
        if all("cost_test" in entry[u] for u in SCALES):
            m, cm = (np.asarray(entry[u]["cost_test"], float) for u in SCALES)
            rel = np.abs(cm - m) / m
            entry["relative_change_m_to_cm"] = summary(rel)
            entry["changed_by_more_than_1pct"] = int(np.sum(rel > 0.01))
    return out


def strict(obj):
    if isinstance(obj, dict):
        return {k: strict(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [strict(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def print_table(out: dict) -> None:
    print("omega_hat over the analysis window [20, 40] s under the recorded refuge (Hz):")
    for law, e in out["omega_hat_in_window"].items():
        cells = "  ".join(
            f"{u}: mean {e[u]['mean_hz']:.3g} [{e[u]['min_hz']:.3g}, {e[u]['max_hz']:.3g}]"
            for u in SCALES
        )
        print(f"  {law:10s} {cells}  max abs. diff m/cm {e['max_abs_difference_hz_m_cm']:.2g} Hz")
    print(f"{out['n_datasets']} datasets; held-out cost sum |log(T_model / T_test)|^2")
    print(f"{'model':16s} {'unit':4s} {'median':>8s} {'min':>8s} {'max':>8s} {'n':>3s}")
    for name, entry in out["models"].items():
        for unit in SCALES:
            e = entry[unit]
            if "skipped" in e:
                print(f"{name:16s} {unit:4s} skipped: {e['skipped']}")
                continue
            s = e["summary"]
            print(
                f"{name:16s} {unit:4s} {s['median']:8.3g} {s['min']:8.3g} {s['max']:8.3g} "
                f"{s['n_finite']:3d}"
            )
        if "relative_change_m_to_cm" in entry:
            r = entry["relative_change_m_to_cm"]
            print(
                f"{name:16s} m -> cm: relative change of cost_test median {r['median']:.3g}, "
                f"max {r['max']:.3g}; {entry['changed_by_more_than_1pct']} datasets change > 1%"
            )


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--data", type=pathlib.Path, default=os.environ.get("JAXFISH_DATA"))
    parser.add_argument("--limit", type=int, default=None, help="first K datasets only")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args(argv)
    if args.data is None or not pathlib.Path(args.data).is_dir():
        print("error: give --data DIR (a directory) or set JAXFISH_DATA", file=sys.stderr)
        return 2
    if args.limit is not None and args.limit < 1:
        print(f"error: --limit must be >= 1, got {args.limit}", file=sys.stderr)
        return 2
    out = run(pathlib.Path(args.data), args.limit)
    if args.json:
        print(json.dumps(strict(out), allow_nan=False))
    else:
        print_table(out)
    return 0


if __name__ == "__main__":
    sys.exit(main())

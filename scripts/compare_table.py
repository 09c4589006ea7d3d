"""The held-out comparison table of `jaxfish compare --json` as Markdown.

    jaxfish compare --data DIR --json > compare.json
    python scripts/compare_table.py compare.json

One row per model (and variant: the loop-on-r1 model, the unbounded refits): datasets in
the summary (those every model finished), median and total held-out cost over them, the
paired comparison with the pathway (median log cost ratio with its fish-cluster bootstrap
interval, wins/losses over datasets, fish whose median favours the model, the exact sign
test over fish) and the median fitted k4 and zeta with how many fits ended on a bound.
"""

from __future__ import annotations

import argparse
import json
import math

import numpy as np


def _fmt(x, digits=3) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "-"
    return f"{x:.{digits}g}"


def without(result: dict, names: list[str]) -> dict:
    """`result` as if `names` had not been compared: every summary and paired comparison
    over the datasets the remaining models finished, recomputed by the library."""
    import jax.numpy as jnp

    import jaxfish as jf
    from jaxfish._cli.compare import comparison_json

    entries = {**result["models"], **result.get("variants", {})}
    keep = {m: e for m, e in entries.items() if m not in names and e["status"] == "ok"}
    first = next(iter(keep.values()))["datasets"]
    scores = {}
    for m, e in keep.items():
        ds = e["datasets"]

        def col(key, ds=ds):
            return jnp.asarray([np.nan if d[key] is None else d[key] for d in ds], float)

        scores[m] = jf.ModelScores(
            cost_train=col("cost_train"),
            cost_test=col("cost_test"),
            n_params=jnp.asarray([d["n_params"] for d in ds]),
            params=jnp.asarray(
                [[np.nan if v is None else v for v in d["params"]] for d in ds], float
            ),
            status=jnp.asarray([int(jf.FitStatus[d["status"]]) for d in ds], jnp.int32),
            n_residuals=2 * len(jf.LIMBS_FREQ_HZ),
        )
    comparison = jf.ModelComparison(
        fish=tuple(d["fish"] for d in first),
        lux=jnp.asarray([d["lux"] for d in first], float),
        scores=scores,
        skipped=(),
        scale=float(result.get("refuge_scale", 1.0)),
        method=tuple((m, keep[m]["method"]) for m in keep),
    )
    return comparison_json(comparison)


def rows(result: dict) -> list[str]:
    entries = {**result["models"], **result.get("variants", {})}
    out = [
        "| model | datasets | median test | total test | vs pathway: median log ratio [95% CI] "
        "| wins/losses | fish wins (p) | median k4 | median zeta | at bound |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, e in entries.items():
        if e["status"] != "ok":
            out.append(f"| {name} | skipped: {e['reason']} | | | | | | | | |")
            continue
        ds = [d for d in e["datasets"] if d["in_summary"]]
        test = np.array([d["cost_test"] for d in ds])
        k4 = zeta = "-"
        if len(e["datasets"][0]["params"]) == 6:
            p = np.array([d["params"] for d in ds], dtype=float)
            k4, zeta = _fmt(float(np.nanmedian(p[:, 4]))), _fmt(float(np.nanmedian(p[:, 5])))
        bound = sum(d["status"] == "AT_BOUND" for d in e["datasets"])
        ap = e.get("against_pathway")
        if ap is None:
            vs = wl = fw = "-"
        else:
            lo, hi = ap["interval_95"]
            vs = f"{_fmt(ap['median_difference'])} [{_fmt(lo)}, {_fmt(hi)}]"
            wl = f"{ap['wins']}/{ap['losses']}"
            fw = f"{ap['fish_wins']}/{ap['n_fish']} ({_fmt(ap['p_sign_test_fish'], 2)})"
        out.append(
            f"| {name} | {len(ds)} | {_fmt(float(np.median(test)))} | "
            f"{_fmt(float(np.sum(test)))} | {vs} | {wl} | {fw} | {k4} | {zeta} | {bound} |"
        )
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("json", help="the output of `jaxfish compare --json`")
    p.add_argument(
        "--without",
        default="",
        help="models to leave out (comma-separated): the summaries are then over the "
        "datasets the others finished",
    )
    args = p.parse_args()
    with open(args.json) as f:
        result = json.load(f)
    names = [m for m in args.without.split(",") if m]
    if names:
        result = without(result, names)
    print("\n".join(rows(result)))
    excluded = result.get("excluded", [])
    if excluded:
        print(f"\nLeft out of every summary ({len(excluded)}):")
        for e in excluded:
            print(f"- {e['fish']} {e['lux']:g} lx: {e['reason']}")


if __name__ == "__main__":
    main()

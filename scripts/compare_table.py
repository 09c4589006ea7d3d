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
    args = p.parse_args()
    with open(args.json) as f:
        result = json.load(f)
    print("\n".join(rows(result)))
    excluded = result.get("excluded", [])
    if excluded:
        print(f"\nLeft out of every summary ({len(excluded)}):")
        for e in excluded:
            print(f"- {e['fish']} {e['lux']:g} lx: {e['reason']}")


if __name__ == "__main__":
    main()

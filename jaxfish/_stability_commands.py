"""`jaxfish stability`: stability maps, the Monte Carlo test of Props. 1-2, the worst-case
search and the assumption-failure measurements, with figures and data in `--out`."""

from __future__ import annotations

import json
import math
import pathlib
import sys
import time

import jax
import numpy as np

MAP_FREQS_HZ = (0.1, 0.25, 0.55, 0.95, 1.45, 1.85, 2.05)


def add_stability_parser(subparsers) -> None:
    """Register `jaxfish stability` on the `subparsers` of the main parser."""
    s = subparsers.add_parser(
        "stability", help="stability maps, Monte Carlo test of Props. 1-2, worst case"
    )
    s.add_argument("--n", type=int, default=1024, help="Monte Carlo samples (default 1024)")
    s.add_argument("--seed", type=int, default=0, help="PRNG seed (default 0)")
    s.add_argument("--t1", type=float, default=60.0, help="duration of each sample (s)")
    s.add_argument("--chunk-size", type=int, default=64, help="samples per compiled call")
    s.add_argument("--map-size", type=int, default=256, help="k4 x zeta grid side (256)")
    s.add_argument(
        "--search-starts", type=int, default=4, help="worst-case search starts (0 skips the search)"
    )
    s.add_argument("--search-steps", type=int, default=30, help="Adam steps per start")
    s.add_argument(
        "--no-assumptions", action="store_true", help="skip the assumption-failure measurements"
    )
    s.add_argument(
        "--out",
        type=pathlib.Path,
        default=pathlib.Path("jaxfish-out/stability"),
        help="directory for figures and data (default ./jaxfish-out/stability); "
        "the Monte Carlo run resumes from it",
    )
    s.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    s.set_defaults(run=stability_command)


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _clean(value):
    """JSON-able: numpy scalars to Python, non-finite floats to None."""
    if isinstance(value, dict):
        return {str(k): _clean(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_clean(v) for v in value]
    if isinstance(value, (np.generic, np.ndarray)):
        return _clean(value.tolist())
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def _map_section(out: pathlib.Path, size: int) -> dict:
    from ._model import TrackingModel
    from ._stability import stability_map
    from ._stability_figures import stability_map_figure

    axes = dict(
        freq_hz=np.array(MAP_FREQS_HZ),
        k4=np.linspace(0.0, 40.0, size),
        zeta=np.linspace(0.0, 1.0, size),
    )
    t = time.perf_counter()
    smap = jax.block_until_ready(stability_map(**axes).abscissa)
    first = time.perf_counter() - t
    warm = []
    for _ in range(3):
        t = time.perf_counter()
        smap = stability_map(**axes)
        jax.block_until_ready(smap.abscissa)
        warm.append(time.perf_counter() - t)
    # The reference: LAPACK on every matrix of the same grid.
    t = time.perf_counter()
    ref = stability_map(method="eigvals", **axes)
    jax.block_until_ready(ref.abscissa)
    lapack = time.perf_counter() - t
    diff = np.abs(np.asarray(smap.abscissa) - np.asarray(ref.abscissa))
    data = smap.save(out / "stability_map_k4_zeta.npz")
    d = TrackingModel()
    fig = stability_map_figure(
        smap,
        out / "stability_maps.png",
        box=((0.5, 6.0), (0.02, 1.0)),
        mark=(float(d.k4), float(d.zeta)),
        title="Ideal loop, default k1-k3, tau: dashed = Monte Carlo box, "
        "star = defaults, black = stability boundary",
    )
    a = np.asarray(smap.abscissa)
    return {
        "shape": list(a.shape),
        "matrices": int(a.size),
        "first_call_s": round(first, 3),
        "warm_s": round(min(warm), 3),
        "lapack_eigvals_s": round(lapack, 3),
        "max_abs_diff_vs_eigvals": float(diff.max()),
        "hurwitz_fraction_per_freq": {
            str(f): float(np.mean(a[i] < 0)) for i, f in enumerate(MAP_FREQS_HZ)
        },
        "data": data,
        "figure": str(fig),
    }


def _mc_section(args, out: pathlib.Path):
    from ._monte_carlo import monte_carlo_stability
    from ._stability_figures import convergence_figure, rate_scatter_figure

    t = time.perf_counter()
    res = monte_carlo_stability(
        jax.random.key(args.seed),
        args.n,
        t1=args.t1,
        chunk_size=args.chunk_size,
        out=out / "monte_carlo",
        progress=not args.json,
    )
    elapsed = time.perf_counter() - t
    data = res.to_csv(out / "monte_carlo_samples.csv")
    figs = [
        rate_scatter_figure(res, out / "rate_scatter.png"),
        convergence_figure(res, out / "convergence_time.png"),
    ]
    return res, {
        "seed": args.seed,
        "t1": args.t1,
        "time_s": round(elapsed, 1),
        "summary": res.summary(),
        "counterexamples": res.counterexamples(),
        "counterexamples_before_extension": res.counterexamples(before_extension=True),
        "data": data,
        "figures": [str(f) for f in figs],
    }


def _search_section(args, res) -> dict:
    """Two searches: the slowest |l| decay in the box from random starts, and the thinnest
    Prop. 2 margin (ratio) refined from the Monte Carlo's lowest-ratio samples."""
    from ._worst_case import worst_case_search

    m = {k: np.asarray(v) for k, v in res.metrics.items()}
    usable = m["finite"] & m["hurwitz"] & np.isfinite(m["ratio"])
    ratio = m["ratio"][usable]
    seeds = np.flatnonzero(usable)[np.argsort(ratio)[: args.search_starts]]
    out = {}
    for name, kwargs in (
        ("slowest_rate", dict(objective="rate", starts=args.search_starts)),
        ("thinnest_margin", dict(objective="ratio", init=[res.row(int(i)) for i in seeds])),
    ):
        rep = worst_case_search(
            jax.random.key(args.seed + 1), steps=args.search_steps, t1=args.t1, **kwargs
        )
        check = rep["check"]
        check["mc_fraction_with_lower_ratio"] = float(np.mean(ratio < check["ratio"]))
        check["mc_fraction_with_lower_rate"] = float(np.mean(m["rate_l"][usable] < check["rate_l"]))
        rep["history_best_per_step"] = [float(np.nanmin(h)) for h in rep.pop("history")]
        if name == "thinnest_margin":
            rep["seeds"] = seeds.tolist()
        out[name] = rep
    return out


def _assumption_section() -> dict:
    from ._assumptions import amplitude_scaling, non_hurwitz_study, theta_positive_study

    return {
        "theta_hat_positive": theta_positive_study(),
        "amplitude_scaling": amplitude_scaling([0.01, 0.02, 0.04, 0.08]),
        "non_hurwitz": non_hurwitz_study(),
    }


def stability_command(args) -> dict:
    """Run every part of the study; figures (PNG) and data go to `args.out`."""
    if args.n < 1:
        raise SystemExit("--n must be >= 1")
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    _log(f"stability maps: {len(MAP_FREQS_HZ)} x {args.map_size} x {args.map_size} ...")
    result = {"stability_map": _map_section(out, args.map_size)}
    _log(f"Monte Carlo: {args.n} samples (seed {args.seed}) ...")
    res, result["monte_carlo"] = _mc_section(args, out)
    if args.search_starts > 0:
        _log("worst-case search ...")
        result["worst_case"] = _search_section(args, res)
    if not args.no_assumptions:
        _log("assumption failures ...")
        result["assumptions"] = _assumption_section()
    result["figures"] = [result["stability_map"]["figure"]] + result["monte_carlo"]["figures"]
    result = _clean(result)
    (out / "stability.json").write_text(json.dumps(result, indent=1))
    return result

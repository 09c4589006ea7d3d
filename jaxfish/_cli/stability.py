"""`jaxfish stability`: stability maps, the Monte Carlo test of Props. 1-2, the worst-case
search and the assumption-failure measurements, with figures and data in `--out`."""

from __future__ import annotations

import inspect
import math
import pathlib
import time
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import jax
import numpy as np

from .json_output import clean, dumps
from .options import log
from .progress import Progress

MAP_FREQS_HZ = (0.1, 0.25, 0.55, 0.95, 1.45, 1.85, 2.05)
# The stimulus amplitudes of the slow-excitation study.
AMPLITUDES = (0.01, 0.02, 0.04, 0.08)


def add_stability_arguments(s) -> None:
    """Add the options of `jaxfish stability` to its parser `s`."""
    s.add_argument("--n", type=int, default=1024, help="Monte Carlo samples (default 1024)")
    s.add_argument("--seed", type=int, default=0, help="PRNG seed (default 0)")
    s.add_argument("--t1", type=float, default=60.0, help="duration of each sample (s)")
    s.add_argument("--chunk-size", type=int, default=64, help="samples per compiled call")
    s.add_argument("--map-size", type=int, default=256, help="k4 x zeta grid side")
    s.add_argument(
        "--search-starts", type=int, default=4, help="worst-case search starts (0 skips the search)"
    )
    s.add_argument("--search-steps", type=int, default=30, help="Adam steps per start (at most)")
    s.add_argument(
        "--search-patience",
        type=int,
        default=0,
        help="stop a search once no start improved by 0.1%% for this many steps "
        "(0, the default: run every step; the thinnest-margin search improves late)",
    )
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


def _map_section(out: pathlib.Path, size: int, seed: int, bar: Progress) -> dict:
    from .._model import TrackingModel
    from .._stability.maps import stability_map
    from .stability_figures import stability_map_figure

    freq_hz, k4, zeta = (
        np.array(MAP_FREQS_HZ),
        np.linspace(0.0, 40.0, size),
        np.linspace(0.0, 1.0, size),
    )
    del seed  # the map has nothing random (the signature is every section's)
    t = time.perf_counter()
    bar.note("stability maps: compiles and runs")
    smap = stability_map(freq_hz=freq_hz, k4=k4, zeta=zeta)
    a = np.asarray(smap.abscissa)  # (checked against LAPACK by tests/test_stability.py)
    elapsed = time.perf_counter() - t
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
    return {
        "shape": list(a.shape),
        "matrices": int(a.size),
        "time_s": round(elapsed, 3),
        "hurwitz_fraction_per_freq": {
            str(f): float(np.mean(a[i] < 0)) for i, f in enumerate(MAP_FREQS_HZ)
        },
        "data": data,
        "figure": str(fig),
    }


def _mc_section(args, out: pathlib.Path):
    from .._options import RunSettings
    from .._stability.monte_carlo import monte_carlo_stability
    from .stability_figures import convergence_figure, rate_scatter_figure
    from .stability_reports import counterexample_reports

    t = time.perf_counter()
    res = monte_carlo_stability(
        args.n,
        key=jax.random.key(args.seed),
        t1=args.t1,
        out=out / "monte_carlo",
        # The progress bar is on stderr, so it never mixes with --json on stdout.
        run=RunSettings(chunk_size=args.chunk_size, progress=not args.quiet),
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
        "counterexamples": counterexample_reports(res),
        "counterexamples_before_extension": counterexample_reports(res, before_extension=True),
        "data": data,
        "figures": [str(f) for f in figs],
    }


def _search_section(args, res, bar) -> dict:
    """Two searches: the slowest |l| decay in the box from random starts, and the thinnest
    Prop. 2 margin (ratio) refined from the Monte Carlo's lowest-ratio samples. Each search
    is its own sub-phase: a failure in one is reported and the other still runs."""
    from .._options import OptimizerSettings, RunSettings, SearchSettings
    from .._stability.worst_case import worst_case_search
    from .stability_reports import search_report

    out = {}
    if res is None:
        m, usable, seeds = None, None, np.zeros(0, int)
    else:
        m = {k: np.asarray(v) for k, v in res.metrics.items()}
        usable = m["finite"] & m["hurwitz"] & np.isfinite(m["ratio"])
        seeds = np.flatnonzero(usable)[np.argsort(m["ratio"][usable])[: args.search_starts]]
    searches: list[tuple[str, dict[str, Any]]] = [
        ("slowest_rate", dict(objective="rate", n_starts=args.search_starts))
    ]
    if seeds.size and res is not None:
        searches.append(
            ("thinnest_margin", dict(objective="ratio", init=[res.row(int(i)) for i in seeds]))
        )
    else:
        why = "the Monte Carlo failed" if res is None else "no usable Monte Carlo sample"
        out["thinnest_margin"] = {"skipped": f"{why}: nothing to start from"}
    for name, kwargs in searches:
        bar.note(f"worst case ({name}): {args.search_steps} Adam steps")

        def progress(step, steps, best, name=name):
            bar.note(f"worst case ({name}): step {step}/{steps}, best surrogate {best:.4g}")

        def run(kwargs=kwargs):
            found = worst_case_search(
                key=jax.random.key(args.seed + 1),
                optimizer=OptimizerSettings(
                    steps=args.search_steps, patience=args.search_patience or None
                ),
                t1=args.t1,
                search=SearchSettings(callback=progress, **kwargs),
                run=RunSettings(chunk_size=args.chunk_size),  # the Monte Carlo's compiled solve
            )
            rep = search_report(found, _search_settings(worst_case_search, t1=args.t1))
            check = rep["check"]
            if m is not None:
                ratio, rate = m["ratio"][usable], m["rate_l"][usable]
                check["mc_fraction_with_lower_ratio"] = _fraction(ratio < check["ratio"])
                check["mc_fraction_with_lower_rate"] = _fraction(rate < check["rate_l"])
            rep["history_best_per_step"] = [_nanmin(h) for h in rep.pop("history")]
            if kwargs.get("init") is not None:
                rep["seeds"] = seeds.tolist()
            return rep

        out[name] = _guarded(f"worst case ({name})", bar, run)
    return out


def _search_settings(search, **given) -> dict:
    """The measurement settings a search ran with: its own defaults, updated by `given`."""
    from .. import _options as o

    names = ("t1", "sample_hz", "rtol", "atol", "max_steps", "floor", "band")
    params = inspect.signature(search).parameters
    # The solve's and the measurement's defaults live in the options module (the search
    # takes them as `stepsize_controller=`, `run=`, `search=`).
    option = dict(
        rtol=o.STABILITY_RTOL,
        atol=o.STABILITY_ATOL,
        max_steps=o.SEARCH_MAX_STEPS,
        band=o.BAND,
        sample_hz=o.DECAY["sample_hz"],
        floor=o.DECAY["floor"],
    )
    return {k: given.get(k, params[k].default if k in params else option.get(k)) for k in names}


def _fraction(mask) -> float | None:
    return float(np.mean(mask)) if np.size(mask) else None


def _nanmin(values) -> float | None:
    v = np.asarray(values, dtype=float)
    return float(np.nanmin(v)) if np.any(np.isfinite(v)) else None


def _assumption_section(bar: Progress | _Silent) -> dict:
    from .._stability import assumptions as a
    from . import stability_reports as r

    # The amplitude study first: it compiles the Floquet program, which the Monte Carlo
    # (running beside it) then finds compiled. Reported in the studies' usual order.
    studies = (
        ("amplitude_scaling", lambda: r.amplitude_report(a.amplitude_scaling(AMPLITUDES))),
        ("theta_hat_positive", lambda: r.theta_positive_report(a.theta_positive_study())),
        ("non_hurwitz", lambda: r.non_hurwitz_report(a.non_hurwitz_study())),
    )
    out = {}
    for name, study in studies:
        bar.note(f"assumptions: {name}")
        out[name] = _guarded(f"assumptions ({name})", bar, study)
    return {k: out[k] for k in ("theta_hat_positive", "amplitude_scaling", "non_hurwitz")}


class _Silent:
    """A progress bar that shows nothing (for a phase run beside the others)."""

    def note(self, message: str) -> None:
        del message


def _guarded(phase: str, bar: Progress | _Silent, fn, *args):
    """`fn(*args)`, or `{"error": ...}` if it raises: one failed phase must not lose the
    others' results (the error is also logged on stderr, its time beside the bar)."""
    t = time.perf_counter()
    try:
        value = fn(*args)
    except Exception as err:  # noqa: BLE001 -- any failure of a phase is reported, not fatal
        msg = f"{type(err).__name__}: {err}"
        log(f"{phase} failed after {time.perf_counter() - t:.1f} s: {msg}")
        return {"error": msg}
    bar.note(f"{phase} done in {time.perf_counter() - t:.1f} s")
    return value


def _check_args(args) -> None:
    for name, least in (
        ("n", 1),
        ("chunk_size", 1),
        ("map_size", 2),
        ("search_starts", 0),
        ("search_patience", 0),
    ):
        value = getattr(args, name)
        if not isinstance(value, int) or value < least:
            raise ValueError(
                f"--{name.replace('_', '-')} must be an integer >= {least}, got {value}"
            )
    if not isinstance(args.search_steps, int) or args.search_steps < 1:
        raise ValueError(f"--search-steps must be an integer >= 1, got {args.search_steps}")
    if not (math.isfinite(args.t1) and args.t1 > 0):
        raise ValueError(f"--t1 must be finite and > 0, got {args.t1}")


def stability_command(args) -> dict:
    """Run every part of the study; figures (PNG) and data go to `args.out`.

    Each phase (maps, Monte Carlo, worst case, assumptions) logs its progress on stderr and
    runs guarded: a failure is reported inside the result as `{"error": "..."}` and the
    later phases still run. `stability.json` in `args.out` is rewritten after every phase,
    so an interrupted run keeps what it computed."""
    _check_args(args)
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    result: dict = {}

    def save():
        (out / "stability.json").write_text(dumps(result, indent=1))

    phases = 2 + (args.search_starts > 0) + (not args.no_assumptions)
    size = args.map_size
    with Progress("stability", phases, quiet=args.quiet) as bar, ThreadPoolExecutor(1) as pool:
        # The assumption studies need nothing from the other phases and spend most of
        # their time compiling, on one core: started first, beside the maps and the Monte
        # Carlo (which leave the second core idle while they compile), they cost the
        # command little of its wall time. Their notes would overwrite the bar's, so they
        # keep to their own stage (the results are the same computed either way).
        studies = None
        if not args.no_assumptions:
            studies = pool.submit(
                _guarded, "assumptions", _Silent(), _assumption_section, _Silent()
            )
        bar.stage(f"stability maps: {len(MAP_FREQS_HZ)} x {size} x {size}")
        result["stability_map"] = _guarded(
            "stability maps", bar, _map_section, out, size, args.seed, bar
        )
        save()
        bar.stage(f"Monte Carlo: {args.n} samples (seed {args.seed})")
        mc = _guarded("Monte Carlo", bar, _mc_section, args, out)
        res, result["monte_carlo"] = (None, mc) if isinstance(mc, dict) else mc
        save()
        if args.search_starts > 0:
            bar.stage(f"worst-case search ({args.search_starts} starts)")
            result["worst_case"] = _guarded(
                "worst-case search", bar, _search_section, args, res, bar
            )
            save()
        if not args.no_assumptions:
            bar.stage("assumption failures")
            assert studies is not None
            result["assumptions"] = studies.result()
            save()
    figures = [result["stability_map"].get("figure")]
    figures += result["monte_carlo"].get("figures", [])
    result["figures"] = [f for f in figures if f]
    result["errors"] = _errors(result)
    result = clean(result)
    save()
    return result


def _errors(result: dict, prefix: str = "") -> list[str]:
    """Paths of every phase that failed, e.g. `worst_case.slowest_rate`."""
    found = []
    for key, value in result.items():
        if isinstance(value, dict):
            failed_check = value.get("success") is False  # a solve flagged, not raised
            if ("error" in value and len(value) == 1) or failed_check:
                found.append(prefix + key)
            else:
                found += _errors(value, prefix + key + ".")
    return found

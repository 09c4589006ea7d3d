"""`jaxfish compare`: every model fitted on half of each dataset's trials, scored on the other."""

from __future__ import annotations

import pathlib
import time

import numpy as np

from .._fit.compare import (
    COMPARE_MODELS,
    LIMBS_FISH,
    VARIANT_MODELS,
    ModelComparison,
    compare_models,
    comparison_data,
)
from .._plotting import legend_beside, log_axis, pyplot, save, styled
from .options import DATA_ENV, data_path, number, output_dir
from .progress import Progress


def add_compare_arguments(p) -> None:
    """Add the options of `jaxfish compare` to its parser `p`."""
    p.add_argument(
        "--data",
        type=pathlib.Path,
        default=None,
        help=f"LIMBS data directory with FISHOriginal.mat and shuttle.mat (default ${DATA_ENV})",
    )
    p.add_argument(
        "--models",
        default=",".join(COMPARE_MODELS),
        help="models to compare, comma-separated (default: all of them)",
    )
    p.add_argument(
        "--fish",
        action="append",
        default=None,
        metavar="NAME",
        help=f"only this fish (repeatable; default all of {', '.join(LIMBS_FISH)})",
    )
    p.add_argument(
        "--limit",
        type=number("limit", kind="positive", integer=True),
        default=None,
        help="use only the first K datasets (default all)",
    )
    p.add_argument(
        "--scale",
        type=number("scale", kind="positive"),
        default=1.0,
        help="factor on the refuge for the IMP simulations (1: metres, 100: cm)",
    )
    p.add_argument(
        "--t1",
        type=number("t1", kind="positive"),
        default=40.0,
        help="simulated seconds per IMP simulation (the last 20 s are analysed)",
    )
    p.add_argument(
        "--polish-steps",
        type=number("polish-steps", kind="positive", integer=True),
        default=15,
        help="Levenberg-Marquardt iterations of each adaptive model's joint fit",
    )
    p.add_argument(
        "--bounded-only",
        action="store_true",
        help="fit the adaptive models within their physical ranges only (no unbounded refit)",
    )
    p.add_argument(
        "--figure",
        type=pathlib.Path,
        default=None,
        help="write a PNG of the held-out cost per model and dataset here (default: none)",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.set_defaults(run=compare_command)


def _models(text: str) -> list[str]:
    names = [m.strip() for m in text.split(",") if m.strip()]
    unknown = [m for m in names if m not in COMPARE_MODELS]
    if unknown or not names:
        raise ValueError(
            f"--models {text!r}: unknown model(s) {unknown or '(none given)'}; "
            f"choose from {', '.join(COMPARE_MODELS)}"
        )
    return list(dict.fromkeys(names))


def _figure_path(arg) -> pathlib.Path:
    path = pathlib.Path(arg)
    if path.suffix.lower() != ".png":
        raise ValueError(f"--figure {path}: must end in .png")
    if path.is_dir():
        raise ValueError(f"--figure {path}: is a directory")
    try:
        output_dir(path.parent, option="--figure", create=False)
    except ValueError as err:
        raise ValueError(f"--figure {path}: {str(err).split(': ', 1)[1]}") from None
    return path


def _summary(values) -> dict:
    v = np.asarray(values, dtype=float)
    ok = v[np.isfinite(v)]
    if ok.size == 0:
        return {"median": None, "min": None, "max": None, "n_finite": 0}
    return {
        "median": float(np.median(ok)),
        "min": float(ok.min()),
        "max": float(ok.max()),
        "n_finite": int(ok.size),
    }


def comparison_json(result: ModelComparison) -> dict:
    """The `models` object of the command's JSON (strict JSON is made by `json_output.py`).

    Every summary is over the datasets every model that ran fitted usably
    (`jf.common_datasets`); each dataset left out is named with its reason. Each adaptive
    model is compared with the pathway dataset by dataset (`jf.paired_comparison`, fish
    as the unit of replication)."""
    import jax

    from .._fit.diagnostics import FitStatus
    from .._fit.statistics import common_datasets, paired_comparison

    out: dict = {}
    method = dict(result.method)
    lux = np.asarray(result.lux)
    common, excluded = common_datasets(result)
    strict, _ = common_datasets(result, degenerate=False)
    for name, s in result.scores.items():
        train, test = np.asarray(s.cost_train), np.asarray(s.cost_test)
        k, aic, bic = np.asarray(s.n_params), np.asarray(s.aic), np.asarray(s.bic)
        status, params = np.asarray(s.status), np.asarray(s.params)
        datasets = [
            {
                "fish": fish,
                "lux": float(lux[i]),
                "cost_train": float(train[i]),
                "cost_test": float(test[i]),
                "n_params": int(k[i]),
                "aic": float(aic[i]),
                "bic": float(bic[i]),
                "status": FitStatus(int(status[i])).name,
                "params": [float(v) for v in params[i]],
                "in_summary": bool(common[i]),
            }
            for i, fish in enumerate(result.fish)
        ]
        per_fish = {}
        for fish in dict.fromkeys(result.fish):
            sel = common & (np.asarray(result.fish, dtype=object) == fish)
            per_fish[fish] = {
                "n_datasets": int(sel.sum()),
                "cost_test_median": float(np.median(test[sel])) if sel.any() else None,
                "aic_median": float(np.median(aic[sel])) if sel.any() else None,
            }
        out[name] = {
            "status": "ok",
            "method": method[name],
            "datasets": datasets,
            "cost_test": _summary(test[common]),
            "cost_train": _summary(train[common]),
            "n_datasets_in_summary": int(common.sum()),
            "cost_test_without_degenerate": _summary(test[strict]),
            "status_counts": {
                st.name: int(np.sum(status == int(st))) for st in FitStatus if np.any(status == st)
            },
            # The datasets of one fish are not independent: per fish, not a sum over all.
            "per_fish": per_fish,
            "information_criterion": "AIC = n log(cost_train / n) + 2 k, BIC = n log(cost_train "
            "/ n) + k log n, n = 2 x frequencies real residuals, k = n_params",
        }
    if "pathway" in result.scores and common.any():
        for name in result.scores:
            if name == "pathway":
                continue
            pc = paired_comparison(result, name, "pathway", key=jax.random.key(0))
            n_strict = paired_comparison(
                result, name, "pathway", key=jax.random.key(0), degenerate=False
            )
            out[name]["against_pathway_without_degenerate"] = {
                "n_datasets": int(n_strict.datasets.size),
                "median_difference": float(n_strict.median_difference),
                "wins": int(n_strict.wins),
                "losses": int(n_strict.losses),
            }
            out[name]["against_pathway"] = {
                "difference": "log(cost_test / cost_test of the pathway) per dataset; "
                "negative: this model predicts the held-out half better",
                "n_datasets": int(pc.datasets.size),
                "median_difference": float(pc.median_difference),
                "cost_ratio": float(pc.ratio),
                "interval_95": [float(v) for v in pc.interval],
                "interval": "cluster bootstrap over fish (2000 resamples, key 0)",
                "wins": int(pc.wins),
                "losses": int(pc.losses),
                "p_wilcoxon_datasets": float(pc.p_datasets),
                "fish_wins": int(pc.fish_wins),
                "n_fish": len(pc.fish),
                "p_sign_test_fish": float(pc.p_fish),
            }
    for name, reason in result.skipped:
        out[name] = {
            "status": "skipped",
            "reason": reason,
            "method": method[name],
            "datasets": None,
        }
    ordered = {m: out[m] for m, _ in result.method}
    # The contract's `models` holds one fit per model (bounded); the loop-on-r1 variant of
    # the paper's law and every unbounded fit are beside it, in the same form.
    variants = {m: v for m, v in ordered.items() if m in VARIANT_MODELS or m.endswith("_unbounded")}
    return {
        "models": {m: v for m, v in ordered.items() if m not in variants},
        "variants": variants,
        "excluded": [{"index": i, "fish": f, "lux": x, "reason": r} for i, f, x, r in excluded],
    }


def compare_command(args) -> dict:
    models = _models(args.models)
    figure = None if args.figure is None else _figure_path(args.figure)
    if args.t1 <= 20.0:
        raise ValueError(f"--t1 {args.t1:g}: must exceed the 20 s analysis window")
    data_dir = data_path(args.data, directory=True)
    fish = LIMBS_FISH if args.fish is None else tuple(dict.fromkeys(args.fish))
    for name in fish:
        if not (data_dir / f"{name}Original.mat").is_file():
            raise ValueError(f"--fish {name}: no file {name}Original.mat in {data_dir}")
    if not (data_dir / "shuttle.mat").is_file():
        raise ValueError(f"--data {data_dir}: no file shuttle.mat")
    start = time.perf_counter()
    with Progress("compare", None, quiet=args.quiet) as bar:
        bar.note("load data")
        data = comparison_data(data_dir, fish=fish, limit=args.limit)
        bar.note(f"{len(data.fish)} datasets split into even (train) and odd (test) trials")
        result = compare_models(
            data,
            models,
            scale=args.scale,
            t1=args.t1,
            polish_steps=args.polish_steps,
            unbounded=not args.bounded_only,
            progress=bar.step,
        )
    out = {
        **comparison_json(result),
        "data": str(data_dir),
        "n_datasets": len(data.fish),
        "split": "train = mean of the even-indexed kept trials (0, 2, ...), test = the "
        "odd-indexed ones, each against the nominal refuge shuttle.mat",
        "cost": "sum_f |log(T_model(f) / T_half(f))|^2 of the closed loop at the 12 LIMBS "
        "frequencies",
        "refuge_scale": args.scale,
        "compare_time_s": round(time.perf_counter() - start, 1),
    }
    if figure is not None:
        output_dir(figure.parent, option="--figure")
        out["figure"] = str(comparison_figure(result, figure))
    return out


@styled
def comparison_figure(result: ModelComparison, path: pathlib.Path) -> pathlib.Path:
    """Held-out cost per model (marker) and dataset (x, grouped by fish, lux ascending);
    the legend's medians are over the datasets every model finished, as in the JSON."""
    from .._fit.statistics import common_datasets

    plt = pyplot()
    common, _ = common_datasets(result)
    fish = list(result.fish)
    lux = np.asarray(result.lux)
    order = sorted(range(len(fish)), key=lambda i: (fish[i], lux[i]))
    x = np.arange(len(order))
    fig, ax = plt.subplots(figsize=(max(7.0, 0.2 * len(order) + 3), 4.8), layout="constrained")
    markers: dict[str, str] = dict(zip(COMPARE_MODELS, "osD^v"))
    for name, s in result.scores.items():
        cost = np.asarray(s.cost_test)[order]
        both = np.asarray(s.cost_test)[common]
        med = float(np.median(both)) if both.size else np.nan
        label = f"{name} (median {med:.3g} over {int(common.sum())})"
        ax.plot(x, cost, markers.get(name, "x"), ms=5, alpha=0.8, label=label)
    for name, _ in result.skipped:
        ax.plot([], [], " ", label=f"{name}: skipped")
    # Fish boundaries and names along the top.
    for j, name in enumerate(dict.fromkeys(fish[i] for i in order)):
        idx = [k for k, i in enumerate(order) if fish[i] == name]
        if j:
            ax.axvline(idx[0] - 0.5, color="0.7", lw=0.8)
        ax.text(float(np.mean(idx)), 1.02, name, transform=ax.get_xaxis_transform(), ha="center")
    log_axis(ax, "y")
    ax.set_xticks(x, [f"{lux[i]:g}" for i in order], rotation=90, fontsize=7)
    ax.set_xlabel("dataset: illumination (lux), grouped by fish")
    ax.set_ylabel(r"held-out cost $\sum_f |\log(T_{model} / T_{test})|^2$ (dimensionless)")
    ax.grid(True, which="both", axis="y", alpha=0.3)
    legend_beside(ax, fontsize=7)
    return save(fig, path)

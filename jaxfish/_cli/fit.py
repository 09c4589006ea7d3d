"""`jaxfish fit`: fit one dataset (open loop, IMP of Fig. 3B or time domain); its Bode PNG."""

from __future__ import annotations

import argparse
import pathlib
import warnings

import numpy as np

from .._data.bode_csv import BodeData, load_bode_csv
from .._data.limbs import load_limbs
from .._fit.diagnostics import FitStatus, open_loop_uncertainty
from .._fit.imp import IMP_VARIANTS, fit_imp
from .._fit.open_loop import fit_open_loop, open_loop_response
from .._fit.time_domain import fit_time_domain, record_trials, time_domain_cost
from .._model import TrackingModel
from .._validation import check_nonnegative
from .figures import bode_figure
from .json_output import clean
from .options import DATA_ENV, data_path, log, number, output_dir
from .progress import Progress

_DENSE_HZ = np.geomspace(0.05, 3.0, 200)
_SHARED = ("k1", "k2", "k3", "tau")


def add_fit_arguments(f: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add the options of `jaxfish fit` to its parser `f`."""
    f.add_argument(
        "--data",
        type=pathlib.Path,
        default=None,
        help="a LIMBS *Original.mat file, a directory of them (default "
        f"${DATA_ENV}), or for --kind imp a Bode CSV (freq_hz,gain,phase_deg"
        "[,gain_sd,phase_sd_deg])",
    )
    f.add_argument("--fish", default="hope", help="fish name, when --data is a directory")
    f.add_argument(
        "--lux",
        type=number("lux", kind="positive"),
        default=None,
        help="illumination: the nearest level is used (default the brightest)",
    )
    f.add_argument(
        "--kind",
        choices=("open", "imp", "time"),
        default="open",
        help="open: second-order open loop to cp; imp: tuned IMP loop to gain/phase; "
        "time: loop to the raw trials through the diffrax simulation",
    )
    f.add_argument(
        "--variant",
        choices=IMP_VARIANTS,
        default="smooth",
        help="--kind imp: how k4, zeta vary with frequency",
    )
    f.add_argument(
        "--degree",
        type=number("degree", kind="nonnegative", integer=True),
        default=1,
        help="--variant smooth: polynomial degree",
    )
    f.add_argument(
        "--zeta",
        default="0.1",
        help="--kind imp: fixed zeta, or 'fit' (only k4/zeta is identifiable)",
    )
    f.add_argument(
        "--oscillator-hz",
        type=number("oscillator_hz", kind="positive"),
        default=None,
        help="--kind time: freeze the oscillator here (default: pathway + delay)",
    )
    f.add_argument(
        "--out",
        type=pathlib.Path,
        default=pathlib.Path("jaxfish-out"),
        help="output directory for the PNG",
    )
    f.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    f.set_defaults(run=fit_command)
    return f


def fit_command(args) -> dict:
    """Run `jaxfish fit`; returns a JSON-able dict (non-finite numbers become null).

    Bad options or data raise `ValueError` naming the option or the file."""
    zeta = _zeta(args.zeta)
    output_dir(args.out, create=False)
    kinds = {"open": _fit_open, "imp": _fit_imp, "time": _fit_time}
    with Progress("fit", 4 if args.kind == "time" else 2, quiet=args.quiet) as bar:
        bar.stage("load data")
        source, record, bode = _load(args)
        out_dir = output_dir(args.out)
        bar.stage(f"{args.kind} fit")
        result = kinds[args.kind](args, record, bode, out_dir, zeta, bar)
    return {"kind": args.kind, "data": source} | result


def _load(args):
    """`(description, LimbsRecord or None, BodeData or None)` for the arguments."""
    path = data_path(args.data)
    if path.suffix.lower() == ".csv":
        if args.kind != "imp":
            raise ValueError(f"a Bode CSV holds gain/phase only: use --kind imp, not {args.kind}")
        bode = load_bode_csv(path)
        return {"file": str(path), "note": "Bode CSV"}, None, bode
    if path.is_dir():
        path = path / f"{args.fish}Original.mat"
        if not path.is_file():
            raise ValueError(f"--data {path.parent}: no file {path.name} (see --fish)")
    records = load_limbs(path)
    lux = np.array([r.lux for r in records])
    i = int(np.argmax(lux) if args.lux is None else np.argmin(np.abs(np.log(lux / args.lux))))
    record = records[i]
    if args.lux is not None and not np.isclose(record.lux, args.lux, rtol=0.1):
        log(
            f"jaxfish fit: no {args.lux:g} lx level, using {record.lux:g} lx "
            f"(levels: {sorted(set(lux.tolist()))})"
        )
    source = {
        "file": str(path),
        "fish": record.fish,
        "lux": record.lux,
        "lux_requested": args.lux,
        "trials": int(record.fish_x.shape[0]),
    }
    return source, record, BodeData.from_limbs(record)


def _figure(out_dir, args, record, curves, points, title):
    name = "csv" if record is None else f"{record.fish}_{record.lux:g}lx"
    return str(bode_figure(curves, points, out_dir / f"fit_{args.kind}_{name}.png", title=title))


def _data_points(label, freq, response):
    """Markers for the data (`bode_figure` puts their phases on the fitted curve's branch)."""
    h = np.asarray(response)
    return label, np.asarray(freq), np.abs(h), np.degrees(np.angle(h)), dict(color="tab:orange")


def _numbers(x):
    """Floats or nested lists, with non-finite values as None (strict JSON)."""
    return clean(np.asarray(x, dtype=np.float64))


def _zeta(text: str) -> float | None:
    """`--zeta`: a damping ratio >= 0, or `fit` (None)."""
    if str(text).lower() == "fit":
        return None
    try:
        zeta = float(text)
        check_nonnegative("zeta", zeta)
    except ValueError as err:
        raise ValueError(f"--zeta {text!r}: expected a number >= 0 or 'fit' ({err})") from None
    return zeta


def _outcome(fit, names=None) -> dict:
    """The fit's status in words and a warning when it found no model (one dataset)."""
    status = FitStatus(int(np.asarray(fit.status).reshape(-1)[0]))
    out = {"converged": bool(np.all(fit.converged)), "status": status.name.lower()}
    if hasattr(fit, "identifiable"):
        out["identifiable"] = bool(np.all(fit.identifiable))
    if names is not None and hasattr(fit, "at_bound"):
        out["at_bound"] = [n for n, b in zip(names, np.asarray(fit.at_bound).reshape(-1)) if b]
    if status != FitStatus.CONVERGED:
        warnings.warn(
            f"the fit found no reliable model (status {status.name.lower()})",
            RuntimeWarning,
            stacklevel=2,
        )
    return out


def _fit_open(args, record, bode, out_dir, zeta, bar):
    fit = fit_open_loop(record.freq_hz, record.cp)
    stderr, _ = open_loop_uncertainty(fit, record.freq_hz, record.cp)
    cp = open_loop_response(fit.params, _DENSE_HZ)
    title = f"{record.fish}, {record.lux:g} lx: second-order open-loop fit (closed loop shown)"
    fig = _figure(
        out_dir,
        args,
        record,
        [("fit: CP/(1+CP), exact delay", _DENSE_HZ, cp / (1 + cp), dict(color="0.3"))],
        [
            _data_points(
                "data: cp/(1+cp)",
                record.freq_hz,
                record.cp / (1 + record.cp),
            )
        ],
        title,
    )
    return {
        "params": dict(zip(_SHARED, _numbers(fit.params))),
        "stderr": dict(zip(_SHARED, _numbers(stderr))),
        "cost": _numbers(fit.cost),
        **_outcome(fit, _SHARED),
        "figure": fig,
    }


def _fit_imp(args, record, bode, out_dir, zeta, bar):
    fit = fit_imp(bode, variant=args.variant, degree=args.degree, zeta=zeta)
    what = "Bode CSV" if record is None else f"{record.fish}, {record.lux:g} lx (sum-of-sines)"
    fig = _figure(
        out_dir,
        args,
        record,
        [(f"IMP fit ({args.variant})", _DENSE_HZ, fit.response(_DENSE_HZ), dict(color="0.3"))],
        [_data_points("data", bode.freq_hz, bode.response)],
        f"{what}: IMP fit, {args.variant}, $\\zeta$ {'fitted' if zeta is None else f'= {zeta:g}'}",
    )
    return {
        "variant": args.variant,
        "zeta_fixed": zeta,
        "note": None
        if record is None
        else "LIMBS gainMeanClean/phaseMeanClean: sum-of-sines "
        "data, not the single-sine data of the paper's Fig. 3B",
        "freq_hz": _numbers(fit.freq_hz),
        "shared": dict(zip(_SHARED, _numbers(fit.shared))),
        "stderr_shared": dict(zip(_SHARED, _numbers(fit.stderr_shared))),
        "k4": _numbers(fit.k4),
        "stderr_k4": _numbers(fit.stderr_k4),
        "zeta": _numbers(fit.zeta),
        "stderr_zeta": _numbers(fit.stderr_zeta),
        "k4_over_zeta": _numbers(fit.k4 / fit.zeta),
        "stderr_k4_over_zeta": _numbers(fit.stderr_ratio),
        "stderr_null_means": "not identified by the data (infinite) or pinned at 0",
        "n_params": int(fit.z.shape[-1]),
        "jacobian_rank": int(fit.jacobian_rank),
        "condition_number": _numbers(fit.condition_number),
        "cost": _numbers(fit.cost),
        **_outcome(fit),
        "figure": fig,
    }


def _closed_loop(params, freq_hz, oscillator_hz):
    """Closed loop of the time-domain model (oscillator frozen, not tuned) at `freq_hz`."""
    p = np.asarray(params)
    k4, zeta = (p[4], p[5]) if oscillator_hz is not None else (0.0, 0.0)
    model = TrackingModel(p[0], p[1], p[2], k4, zeta, p[3])
    w = 2 * np.pi * (0.0 if oscillator_hz is None else oscillator_hz) + 0 * freq_hz
    loop = np.asarray(model.open_loop(2j * np.pi * np.asarray(freq_hz), w))
    return loop / (1 + loop)


def _fit_time(args, record, bode, out_dir, zeta, bar):
    fish, refuge = record_trials(record)
    bar.note(f"time-domain fit to {fish.shape[0]} trials (compiles, then Adam and LM)")
    fit = fit_time_domain(fish, refuge, oscillator_hz=args.oscillator_hz)
    bar.stage("frequency-domain fit of cp, for comparison")
    freq = fit_open_loop(record.freq_hz, record.cp)
    freq_stderr, _ = open_loop_uncertainty(freq, record.freq_hz, record.cp)
    bar.stage("figure")
    cp = open_loop_response(freq.params, _DENSE_HZ)
    curve = _closed_loop(fit.params, _DENSE_HZ, args.oscillator_hz)
    fig = _figure(
        out_dir,
        args,
        record,
        [
            ("time-domain fit (Pade delay)", _DENSE_HZ, curve, dict(color="0.3")),
            (
                "frequency-domain fit of cp",
                _DENSE_HZ,
                cp / (1 + cp),
                dict(color="tab:blue", ls="-."),
            ),
        ],
        [
            _data_points(
                "data: cp/(1+cp)",
                record.freq_hz,
                record.cp / (1 + record.cp),
            )
        ],
        f"{record.fish}, {record.lux:g} lx: time-domain fit to {fish.shape[0]} trials",
    )
    model_cp = open_loop_response(np.asarray(fit.params)[:4], record.freq_hz)
    return {
        "oscillator_hz": args.oscillator_hz,
        "params": dict(zip(fit.names, _numbers(fit.params))),
        "stderr": dict(zip(fit.names, _numbers(fit.stderr))),
        "stderr_note": "Gauss-Newton, assumes independent samples: optimistic for real trials",
        "cost_fvu": _numbers(fit.cost),
        **_outcome(fit, fit.names),
        "spectral_abscissa": _numbers(fit.spectral_abscissa),
        "frequency_domain": {
            "params": dict(zip(_SHARED, _numbers(freq.params))),
            "stderr": dict(zip(_SHARED, _numbers(freq_stderr))),
            "cost_open_loop": _numbers(freq.cost),
            "cost_fvu": _numbers(time_domain_cost(freq.params, fish, refuge)),
        },
        "time_params_cost_open_loop": None
        if args.oscillator_hz is not None
        else _numbers(np.sum(np.abs(np.log(np.asarray(model_cp) / record.cp)) ** 2)),
        "figure": fig,
    }

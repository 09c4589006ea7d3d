"""`jaxfish sumofsines`: the adaptive-IMP model under the fish's sum-of-sines stimulus.

Compares, on the same axes and with the log-complex cost of the open-loop fit: the
model's single-sine Bode curve (oscillator tuned to each frequency), the model's
response to the 13-sine refuge (identifier running), the second-order pathway alone,
and the fish's measured sum-of-sines closed loop.
"""

from __future__ import annotations

import pathlib
from typing import Any, cast

import jax
import jax.numpy as jnp
import numpy as np

from .._data.limbs import load_limbs
from .._fit.open_loop import fit_open_loop
from .._frequency import frequency_response
from .._identifier import AdaptiveIdentifier
from .._model import TrackingModel
from .._simulate import Trajectory
from .._sum_of_sines import (
    LIMBS_STIMULUS_HZ,
    fit_sum_of_sines,
    limbs_stimulus,
    load_shuttle,
    log_complex_cost,
    sum_of_sines_response,
)
from .._validation import check_positive
from .figures import bode_figure, sos_identifier_figure
from .options import DATA_ENV, data_path, log, number, output_dir
from .progress import Progress


def add_sos_arguments(p) -> None:
    """Add the options of `jaxfish sumofsines` to its parser `p`."""
    p.add_argument(
        "--data",
        type=pathlib.Path,
        default=None,
        help=f"LIMBS data directory holding FISHOriginal.mat and shuttle.mat (default ${DATA_ENV})",
    )
    p.add_argument(
        "--no-data",
        action="store_true",
        help="use the embedded defaults instead of data (no fish comparison)",
    )
    p.add_argument("--fish", default="hope", help="fish name (its FISHOriginal.mat is read)")
    p.add_argument(
        "--lux",
        type=number("lux", kind="positive"),
        default=210.0,
        help="illumination (the closest level is used)",
    )
    p.add_argument("--k4", type=number("k4"), default=2.0, help="oscillator gain")
    p.add_argument(
        "--zeta",
        type=number("zeta", kind="nonnegative"),
        default=0.1,
        help="oscillator damping ratio",
    )
    p.add_argument("--gammas", default="20,200,2000", help="adaptive gains, comma-separated")
    p.add_argument(
        "--t1",
        type=number("t1", kind="positive"),
        default=60.0,
        help="simulated seconds (last 20 s used)",
    )
    p.add_argument(
        "--out",
        type=pathlib.Path,
        default=pathlib.Path("jaxfish-out"),
        help="output directory for the PNG figures",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.set_defaults(run=sos_command)


def _gammas(text: str) -> list[float]:
    try:
        gammas = [float(g) for g in text.split(",")]
        check_positive("gammas", np.asarray(gammas))
    except ValueError as err:
        raise ValueError(f"--gammas {text!r}: {err}") from None
    return gammas


def _setup(args):
    """Model, stimulus (cm) and fish data (or None) for the chosen dataset."""
    if args.no_data:
        if args.data is not None:
            raise ValueError("--data and --no-data exclude each other")
        log("--no-data: embedded defaults, no fish comparison")
        base = TrackingModel()
        return (
            TrackingModel(base.k1, base.k2, base.k3, args.k4, args.zeta, base.tau),
            limbs_stimulus(),
            None,
            {"source": "embedded defaults"},
        )
    data = data_path(args.data, directory=True)
    for name in (f"{args.fish}Original.mat", "shuttle.mat"):
        if not (data / name).is_file():
            raise ValueError(f"--data {data}: no file {name} (see --fish)")
    rec = min(load_limbs(data / f"{args.fish}Original.mat"), key=lambda r: abs(r.lux - args.lux))
    fit = fit_open_loop(rec.freq_hz, rec.cp)
    k1, k2, k3, tau = (float(v) for v in np.asarray(fit.params))
    # Positions in cm: the identifier's adaptation rate grows with gamma * amplitude^2.
    stim, resid = fit_sum_of_sines(*_cm(load_shuttle(data / "shuttle.mat")), LIMBS_STIMULUS_HZ)
    fish = {"freq_hz": rec.freq_hz, "response": rec.cp / (1 + rec.cp)}
    info = {
        "source": str(data),
        "fish": rec.fish,
        "lux": float(rec.lux),
        "open_loop_fit": {"k1": k1, "k2": k2, "k3": k3, "tau": tau, "cost": float(fit.cost)},
        "shuttle_fit_residual_cm": resid,
    }
    return TrackingModel(k1, k2, k3, args.k4, args.zeta, tau), stim, fish, info


def _cm(ts_x):
    ts, x = ts_x
    return ts, 100.0 * x


def _responses(model, stim, gammas, t1):
    import diffrax

    def one(gamma):
        out = sum_of_sines_response(
            model,
            AdaptiveIdentifier(gamma=gamma),
            stim,
            t1=t1,
            stepsize_controller=diffrax.PIDController(rtol=1e-8, atol=1e-10),
            max_steps=400_000,
        )
        traj = cast(Trajectory, out["traj"])  # the one non-array entry
        return out["response"], out["response_ideal"], traj.omega_hat, traj.ts

    return jax.vmap(one)(jnp.asarray(gammas))


def sos_command(args) -> dict:
    gammas = _gammas(args.gammas)
    output_dir(args.out, create=False)
    with Progress("sumofsines", 3, quiet=args.quiet) as bar:
        bar.stage("load data")
        model, stim, fish, info = _setup(args)
        bar.stage(f"simulate {len(gammas)} adaptive gains")
        responses = _responses(model, stim, gammas, args.t1)
        bar.stage("costs and figures")
        return _sos_result(args, gammas, model, stim, fish, info, responses)


def _sos_result(args, gammas, model, stim, fish, info, responses) -> dict:
    freqs = np.asarray(stim.freqs_hz)
    h_sos, h_ideal, omega, ts = (np.asarray(v) for v in responses)
    pathway = TrackingModel(model.k1, model.k2, model.k3, 0.0, model.zeta, model.tau)
    f = np.geomspace(0.08, 2.5, 200)
    curves = [
        (
            "model, single sine (oscillator tuned)",
            f,
            frequency_response(model, f),
            dict(color="0.3", lw=2),
        ),
        (
            "second-order pathway only",
            f,
            frequency_response(pathway, f),
            dict(color="tab:blue", lw=1.2, ls="-."),
        ),
    ]
    points = [
        (
            f"model, sum of sines, $\\gamma$ = {g:g}",
            freqs,
            np.abs(h),
            np.degrees(np.angle(h)),
            dict(marker=m, color=c, ms=5),
        )
        for g, h, m, c in zip(
            gammas, h_sos, "os^v", ("tab:orange", "tab:red", "tab:purple", "tab:brown")
        )
    ]
    result: dict[str, Any] = dict(  # JSON values of mixed types
        info, k4=args.k4, zeta=args.zeta, gammas=gammas, freq_hz=freqs.tolist()
    )
    if fish is not None:
        points.append(
            (
                "fish, sum of sines (cp/(1+cp))",
                fish["freq_hz"],
                np.abs(fish["response"]),
                np.degrees(np.angle(fish["response"])),
                dict(marker="D", color="k", ms=5),
            )
        )
        result["costs"] = _costs(model, pathway, freqs, h_sos, gammas, fish)
    result["omega_hat_hz_in_window"] = {
        f"{g:g}": {
            "mean": float(w.mean() / (2 * np.pi)),
            "min": float(w.min() / (2 * np.pi)),
            "max": float(w.max() / (2 * np.pi)),
        }
        for g, w in zip(gammas, omega)
    }
    out_dir = output_dir(args.out)
    result["figures"] = [
        str(
            bode_figure(
                curves,
                points,
                out_dir / "sos_bode.png",
                title="Single sine vs sum of sines: adaptive-IMP model and fish",
            )
        ),
        str(sos_identifier_figure(ts[0], omega, gammas, freqs, out_dir / "sos_identifier.png")),
    ]
    return result


def _costs(model, pathway, freqs, h_sos, gammas, fish) -> dict:
    idx = np.array([int(np.argmin(np.abs(freqs - f))) for f in fish["freq_hz"]])
    data = fish["response"]
    costs = {
        "single_sine_model": float(
            log_complex_cost(frequency_response(model, fish["freq_hz"]), data)
        ),
        "pathway_only": float(log_complex_cost(frequency_response(pathway, fish["freq_hz"]), data)),
    }
    for g, h in zip(gammas, h_sos):
        costs[f"sum_of_sines_model_gamma_{g:g}"] = float(log_complex_cost(h[idx], data))
    return costs

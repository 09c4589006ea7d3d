"""`jaxfish simulate`, `sweep` and `reproduce` (each returns a JSON-able dict)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from .._frequency import frequency_response, spectral_abscissa
from .._identifier import AdaptiveIdentifier
from .._model import TrackingModel
from .._options import (
    SIMULATE_ATOL,
    SIMULATE_RTOL,
    SWEEP_ATOL,
    SWEEP_RTOL,
    InitialState,
    RunSettings,
)
from .._simulate import DEFAULT_THETA0, simulate
from .._stimulus import Sine
from .._validation import check_int, check_real
from .figures import bode_figure, identifier_figure
from .options import output_dir
from .progress import Progress

BODE_FREQS_HZ = (0.1, 0.25, 0.55, 0.95, 1.45, 2.05)


def _summary(model, traj) -> dict:
    ss = {k: float(v) for k, v in traj.steady_state().items()}
    h = complex(frequency_response(model, float(traj.omega_ref) / (2 * np.pi)))
    return {
        "convergence_time_s": float(traj.convergence_time()),
        "final_abs_l": float(jnp.linalg.norm(traj.l[-1])),
        "adaptive": {"gain": ss["gain"], "phase_deg": ss["phase_deg"]},
        "ideal": {"gain": ss["gain_ideal"], "phase_deg": ss["phase_deg_ideal"]},
        "analytic": {"gain": abs(h), "phase_deg": float(np.degrees(np.angle(h)))},
        "spectral_abscissa": float(spectral_abscissa(model, traj.omega_ref)),
        "num_steps": int(traj.num_steps),
    }


def controller(args, rtol: float, atol: float):
    """The `diffrax.PIDController` of `--rtol`, `--atol`, each defaulting to the library's
    (`rtol`, `atol`: the command's function's defaults from `jaxfish._options`)."""
    import diffrax

    return diffrax.PIDController(
        rtol=rtol if args.rtol is None else args.rtol,
        atol=atol if args.atol is None else args.atol,
    )


def simulate_command(args) -> dict:
    ident = AdaptiveIdentifier() if args.gamma is None else AdaptiveIdentifier(gamma=args.gamma)
    model = TrackingModel()
    theta0 = DEFAULT_THETA0 if args.theta0 is None else args.theta0
    with Progress("simulate", 2, quiet=args.quiet) as bar:
        bar.stage("solve (compiled first)")
        traj = simulate(
            model,
            ident,
            Sine(args.freq_hz, args.amplitude, args.phase),
            t1=args.t1,
            initial=InitialState(theta0=theta0),
            stepsize_controller=controller(args, SIMULATE_RTOL, SIMULATE_ATOL),
            run=RunSettings(max_steps=args.max_steps),
        )
        bar.stage("steady state and analytic response")
        out = {"freq_hz": args.freq_hz, "t1": args.t1, "theta0": theta0}
        out.update(_summary(model, traj))
    return out


def parse_axis(spec: str) -> tuple[str, np.ndarray]:
    """`NAME=start:stop:num` or `NAME=v1,v2,...` -> (name, values); `ValueError` naming
    `--grid` and the spec otherwise."""
    name, sep, values = spec.partition("=")
    name = name.strip()
    if not sep or not name or not values:
        raise ValueError(f"--grid {spec!r}: expected NAME=start:stop:num or NAME=v1,v2,...")
    try:
        if ":" in values:
            parts = values.split(":")
            if len(parts) != 3:
                raise ValueError("expected start:stop:num")
            start, stop, num = float(parts[0]), float(parts[1]), int(parts[2])
            check_int("num", num, 1)
            out = np.linspace(start, stop, num)
        else:
            out = np.array([float(v) for v in values.split(",")])
        check_real(name, out)
    except (ValueError, TypeError) as err:
        raise ValueError(f"--grid {spec!r}: {err}") from None
    return name, out


def sweep_command(args) -> dict:
    import time

    from .._sweep.grid import grid
    from .._sweep.sweep import sweep_stored

    axes = {}
    for spec in args.grid:
        name, values = parse_axis(spec)
        if name in axes:
            raise ValueError(f"--grid {spec!r}: axis {name!r} given twice")
        axes[name] = values
    axes = axes or {"freq_hz": np.linspace(0.1, 2.05, 64)}
    try:
        g = grid(**axes)
    except (ValueError, TypeError) as err:
        raise ValueError(f"--grid: {err}") from None
    if args.out is not None:
        # Created now, so an unwritable --out fails before the sweep, naming the option.
        output_dir(args.out)
    # XLA's tracing and compilation inside the sweep, from JAX's own monitoring events (the
    # CLI owns its process, so it may listen): throughput is reported without it too.
    compile_s = [0.0]

    def on_duration(event: str, duration_secs: float, **_: str | int) -> None:
        if event.startswith("/jax/core/compile/"):
            compile_s[0] += duration_secs

    jax.monitoring.register_event_duration_secs_listener(on_duration)
    start = time.perf_counter()
    res = sweep_stored(
        args.out,
        g.model,
        g.identifier,
        g.stimulus,
        t1=args.t1,
        initial=InitialState(theta0=g.theta0),
        stepsize_controller=controller(args, SWEEP_RTOL, SWEEP_ATOL),
        run=RunSettings(chunk_size=args.chunk_size, progress=not args.quiet, engine=args.engine),
    )
    jax.block_until_ready(res.x_final)
    elapsed = time.perf_counter() - start
    jax.monitoring.unregister_event_duration_listener(on_duration)
    run_s = max(elapsed - compile_s[0], 1e-9)
    out = {
        "axes": {
            k: {"min": float(v.min()), "max": float(v.max()), "count": int(v.size)}
            for k, v in axes.items()
        },
        "t1": args.t1,
        "devices": len(jax.devices()),
        "engine_asked": args.engine,
        "sweep_time_s": round(elapsed, 3),
        "compile_time_s": round(compile_s[0], 3),
        "run_time_s": round(run_s, 3),
        "trajectories_per_s": round(g.size / run_s, 1),
        "trajectories_per_s_including_compile": round(g.size / elapsed, 1),
        "timing_note": "compile_time_s: XLA tracing and compilation during the sweep "
        "(jax.monitoring); run_time_s = sweep_time_s - compile_time_s, the basis of "
        "trajectories_per_s",
    }
    out.update(res.summary())
    if args.out is not None:
        out["out"] = str(args.out)
        import pyarrow.dataset

        table = pyarrow.dataset.dataset(str(args.out), format="parquet")
        out["table"] = {  # what is on disk, read back: every row, every column
            "rows": table.count_rows(),
            "columns": table.schema.names,
            "read_with": f"pandas.read_parquet({str(args.out)!r}).sort_values('index')",
        }
    return out


def _bode_points(model, ident, freqs_hz, t1):
    """Steady-state gain/phase of the adaptive loop simulated at each frequency (a sweep)."""
    import diffrax

    from .._sweep.sweep import sweep

    res = sweep(
        model,
        ident,
        Sine(jnp.asarray(freqs_hz)),
        t1=t1,
        stepsize_controller=diffrax.PIDController(rtol=1e-9, atol=1e-9),
        run=RunSettings(progress=False),
    )
    return res.gain, res.phase_deg, res.convergence_time


def reproduce_command(args) -> dict:
    out_dir = output_dir(args.out)
    model, ident = TrackingModel(), AdaptiveIdentifier()
    with Progress("reproduce", 2, quiet=args.quiet) as bar:
        bar.stage("Fig. 3A: identifier at 0.55 Hz")
        traj = simulate(model, ident, Sine(0.55), t1=10.0, ts=jnp.linspace(0.0, 10.0, 2001))
        bar.stage("Fig. 3B: adaptive loop at six frequencies")
        return _reproduce_figures(out_dir, model, ident, traj)


def _reproduce_figures(out_dir, model, ident, traj) -> dict:
    fig_a = identifier_figure(
        traj,
        out_dir / "fig3a_identifier.png",
        title="Adaptive identifier, 0.55 Hz refuge (jaxfish defaults)",
    )
    gain, phase, tconv = _bode_points(model, ident, BODE_FREQS_HZ, t1=150.0)
    f = np.geomspace(0.05, 3.0, 200)
    pathway_only = TrackingModel(model.k1, model.k2, model.k3, 0.0, model.zeta, model.tau)
    fig_b = bode_figure(
        [
            (
                "adaptive-IMP model, ideal loop",
                f,
                frequency_response(model, f),
                dict(color="0.4", lw=2),
            ),
            (
                "second-order pathway only (k4 = 0)",
                f,
                frequency_response(pathway_only, f),
                dict(color="tab:blue", lw=1.2, ls="-."),
            ),
        ],
        [
            (
                "adaptive loop, simulated (steady state)",
                np.array(BODE_FREQS_HZ),
                np.asarray(gain),
                np.asarray(phase),
                dict(marker="o", color="tab:orange"),
            )
        ],
        out_dir / "fig3b_bode.png",
        title="Closed-loop Bode plot of the adaptive-IMP model (defaults)",
    )
    analytic = frequency_response(model, np.array(BODE_FREQS_HZ))
    return {
        "figures": [str(fig_a), str(fig_b)],
        "fig3a": {
            "freq_hz": 0.55,
            "convergence_time_s": float(traj.convergence_time()),
            "final_omega_hat_hz": float(traj.omega_hat[-1] / (2 * np.pi)),
        },
        "fig3b": {
            str(fr): {
                "gain": float(g),
                "phase_deg": float(p),
                "analytic_gain": float(abs(h)),
                "analytic_phase_deg": float(np.degrees(np.angle(h))),
                "convergence_time_s": float(tc),
            }
            for fr, g, p, h, tc in zip(BODE_FREQS_HZ, gain, phase, np.asarray(analytic), tconv)
        },
    }

"""The `jaxfish` command line."""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time

from . import _commands
from ._fit_commands import add_fit_parser
from ._sos_commands import add_sos_parser
from ._stability_commands import add_stability_parser


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="jaxfish",
        description="Simulate, fit and stress-test adaptive internal-model tracking models "
        "of the weakly electric fish Eigenmannia virescens.",
    )
    p.add_argument(
        "--no-cache", action="store_true", help="do not use JAX's persistent compilation cache"
    )
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    s = sub.add_parser("simulate", help="one trajectory: convergence, |l|, steady-state gain")
    s.add_argument("--freq-hz", type=float, default=0.55, help="stimulus frequency (Hz)")
    s.add_argument("--t1", type=float, default=30.0, help="duration (s)")
    s.add_argument("--amplitude", type=float, default=1.0)
    s.add_argument("--phase", type=float, default=0.0, help="stimulus phase (rad)")
    s.add_argument("--theta0", type=float, default=None, help="initial theta_hat")
    s.add_argument("--gamma", type=float, default=None, help="adaptive gain")
    s.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    s.set_defaults(run=_commands.simulate_command)

    w = sub.add_parser("sweep", help="a cartesian grid of trajectories, summarised")
    w.add_argument(
        "--grid",
        action="append",
        default=[],
        metavar="NAME=SPEC",
        help="an axis: NAME=start:stop:num (linspace) or NAME=v1,v2,... over a "
        "field of TrackingModel, AdaptiveIdentifier or Sine, or theta0 "
        "(repeatable; default freq_hz=0.1:2.05:64)",
    )
    w.add_argument("--t1", type=float, default=30.0, help="duration (s)")
    w.add_argument("--rtol", type=float, default=1e-8)
    w.add_argument("--atol", type=float, default=1e-8)
    w.add_argument("--chunk-size", type=int, default=None)
    w.add_argument(
        "--out", type=pathlib.Path, default=None, help="directory for resumable Parquet results"
    )
    w.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    w.set_defaults(run=_commands.sweep_command)

    add_sos_parser(sub)
    add_fit_parser(sub)
    add_stability_parser(sub)

    r = sub.add_parser("reproduce", help="the paper's Fig. 3 on the default parameter set")
    r.add_argument(
        "--out",
        type=pathlib.Path,
        default=pathlib.Path("jaxfish-out"),
        help="output directory for the PNG figures (default ./jaxfish-out)",
    )
    r.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    r.set_defaults(run=_commands.reproduce_command)
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    # The command line is a program of its own: it chooses JAX's settings for its process.
    from ._config import configure

    configure()
    if not args.no_cache:
        from ._cache import enable_compilation_cache

        enable_compilation_cache()
    start = time.perf_counter()
    result = args.run(args)
    result["wall_time_s"] = round(time.perf_counter() - start, 3)
    if args.json:
        json.dump(result, sys.stdout, indent=2, default=_jsonable)
        sys.stdout.write("\n")
    else:
        _print_human(result)
    return 0


def _jsonable(value):
    try:
        return float(value)
    except (TypeError, ValueError):
        return str(value)


def _print_human(result: dict, indent: str = "") -> None:
    for key, value in result.items():
        if isinstance(value, dict):
            print(f"{indent}{key}:")
            _print_human(value, indent + "  ")
        elif isinstance(value, float):
            print(f"{indent}{key}: {value:.6g}")
        else:
            print(f"{indent}{key}: {value}")

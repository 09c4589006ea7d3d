"""The `jaxfish` command line.

A user error (a bad option, a missing file, a `ValueError`/`TypeError`/`OSError` from the
library) prints one line `jaxfish <command>: error: ...` on stderr and exits with status 2;
a solve that did not finish prints one such line and exits with 1; any other exception is a
bug and shows its traceback (exit 1). `--debug` shows the traceback of every error.
"""

from __future__ import annotations

import argparse
import importlib
import pathlib
import sys
import time
import warnings

from .options import Parser, number, one_line

# Every command: (help in the command list, description atop its own --help, the function
# that adds its options, as "module:function" of this package when it lives in a module
# that imports JAX). Only the chosen command's options are built (and its module
# imported), so `jaxfish --help` and `--version` answer without importing JAX.
COMMANDS = {
    "simulate": (
        "one trajectory: convergence, |l|, steady-state gain",
        "Simulate one trajectory of the default model under a sine refuge.",
        "main:_simulate_arguments",
    ),
    "sweep": (
        "a cartesian grid of trajectories, summarised",
        "Simulate a cartesian grid of trajectories in one batch and summarise it.",
        "main:_sweep_arguments",
    ),
    "sumofsines": (
        "the model under the fish's sum-of-sines stimulus",
        "The adaptive-IMP model under the LIMBS 13-sine refuge, against the fish.",
        "sum_of_sines:add_sos_arguments",
    ),
    "fit": (
        "fit one dataset (open loop, IMP of Fig. 3B, time domain); Bode PNG",
        "Fit one LIMBS dataset or Bode CSV: the second-order open loop to its open-loop "
        "response (--kind open), the tuned internal-model loop to its closed-loop gain and "
        "phase (--kind imp), or the loop to the raw trials through the simulation "
        "(--kind time); writes a Bode PNG of the fit.",
        "fit:add_fit_arguments",
    ),
    "stability": (
        "stability maps, Monte Carlo test of Props. 1-2, worst case",
        "The stability study: maps of the ideal loop's spectral abscissa, a Monte Carlo "
        "test of the convergence rates of Props. 1-2, an adversarial search for the worst "
        "case and the assumption-failure measurements; figures and data go to --out.",
        "stability:add_stability_arguments",
    ),
    "compare": (
        "held-out comparison of the models against the fish",
        "Fit each model on the even trials of every LIMBS dataset and score its "
        "log-complex cost on the odd trials.",
        "compare:add_compare_arguments",
    ),
    "reproduce": (
        "the paper's Fig. 3 on the default parameter set",
        "Reproduce the paper's Fig. 3 (identifier and Bode plot) as PNG figures.",
        "main:_reproduce_arguments",
    ),
}


def _deferred(module: str, name: str):
    """A command's `run`: `jaxfish._cli.<module>.<name>`, imported when it runs."""

    def run(args):
        return getattr(importlib.import_module(f".{module}", __package__), name)(args)

    return run


def _simulate_arguments(s: Parser) -> None:
    s.add_argument(
        "--freq-hz",
        type=number("freq_hz", kind="positive"),
        default=0.55,
        help="stimulus frequency (Hz)",
    )
    s.add_argument("--t1", type=number("t1", kind="positive"), default=30.0, help="duration (s)")
    s.add_argument(
        "--amplitude", type=number("amplitude"), default=1.0, help="stimulus amplitude (nonzero)"
    )
    s.add_argument("--phase", type=number("phase"), default=0.0, help="stimulus phase (rad)")
    s.add_argument(
        "--theta0",
        type=number("theta0"),
        default=None,
        help="initial theta_hat (default -(2 pi 0.1)^2, i.e. 0.1 Hz)",
    )
    s.add_argument(
        "--gamma",
        type=number("gamma", kind="positive"),
        default=None,
        help="adaptive gain (default the identifier's, 200)",
    )
    s.add_argument(
        "--rtol",
        type=number("rtol", kind="positive"),
        default=None,
        help="relative tolerance (default: jf.simulate's)",
    )
    s.add_argument(
        "--atol",
        type=number("atol", kind="positive"),
        default=None,
        help="absolute tolerance, relative to each state's scale (default: jf.simulate's)",
    )
    s.add_argument(
        "--max-steps",
        type=number("max_steps", kind="positive", integer=True),
        default=200_000,
        help="solver step limit",
    )
    s.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    s.set_defaults(run=_deferred("simulate_sweep", "simulate_command"))


def _sweep_arguments(w: Parser) -> None:
    w.add_argument(
        "--grid",
        action="append",
        default=[],
        metavar="NAME=SPEC",
        help="an axis: NAME=start:stop:num (linspace) or NAME=v1,v2,... over a "
        "field of TrackingModel, AdaptiveIdentifier or Sine, or theta0 "
        "(repeatable; default freq_hz=0.1:2.05:64)",
    )
    w.add_argument("--t1", type=number("t1", kind="positive"), default=30.0, help="duration (s)")
    w.add_argument(
        "--rtol",
        type=number("rtol", kind="positive"),
        default=None,
        help="relative tolerance (default: jf.sweep's)",
    )
    w.add_argument(
        "--atol",
        type=number("atol", kind="positive"),
        default=None,
        help="absolute tolerance, relative to each state's scale (default: jf.sweep's)",
    )
    w.add_argument(
        "--chunk-size",
        type=number("chunk_size", kind="positive", integer=True),
        default=None,
        help="trajectories per compiled call (default chosen by the sweep)",
    )
    w.add_argument(
        "--engine",
        choices=("auto", "xla", "native"),
        default="auto",
        help="the sweep's engine (default auto: the native C kernel where a compiler is "
        "found, else XLA; see jf.sweep)",
    )
    w.add_argument(
        "--out",
        type=pathlib.Path,
        default=None,
        help="directory for resumable Parquet results (default: none, results in memory)",
    )
    w.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    w.set_defaults(run=_deferred("simulate_sweep", "sweep_command"))


def _reproduce_arguments(r: Parser) -> None:
    r.add_argument(
        "--out",
        type=pathlib.Path,
        default=pathlib.Path("jaxfish-out"),
        help="output directory for the PNG figures",
    )
    r.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    r.set_defaults(run=_deferred("simulate_sweep", "reproduce_command"))


class _Version(argparse.Action):
    """`--version`: the installed metadata is read only when it is asked for."""

    def __call__(self, parser, namespace, values, option_string=None):
        from .._version import __version__

        print(f"jaxfish {__version__}")
        parser.exit()


def _chosen(argv: list[str]) -> str | None:
    """The command named in `argv`: its first word that is not an option (the top-level
    options take no value)."""
    return next((a for a in argv if not a.startswith("-")), None)


def _parser(argv: list[str] | None = None) -> Parser:
    """The parser, with the options of the command `argv` names (every command's when
    `argv` is None)."""
    p = Parser(
        prog="jaxfish",
        description="Simulate, fit and stress-test adaptive internal-model tracking models "
        "of the weakly electric fish Eigenmannia virescens.",
    )
    p.add_argument("--version", action=_Version, nargs=0, help="print the version")
    p.add_argument(
        "--no-cache", action="store_true", help="do not use JAX's persistent compilation cache"
    )
    p.add_argument("--debug", action="store_true", help="show the Python traceback of every error")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    chosen = None if argv is None else _chosen(argv)
    for name, (summary, description, arguments) in COMMANDS.items():
        c = sub.add_parser(name, help=summary, description=description)
        if argv is not None and name != chosen:
            continue
        module, function = arguments.split(":")
        if module == "main":
            globals()[function](c)
        else:
            getattr(importlib.import_module(f".{module}", __package__), function)(c)
        c.add_argument(
            "--quiet", action="store_true", help="no progress bar on stderr (warnings still are)"
        )
    p.commands = dict(sub.choices)
    return p


def main(argv: list[str] | None = None, *, configure_jax: bool = True) -> int:
    """Run the command line on `argv` (default `sys.argv[1:]`); returns the exit status.

    `configure_jax=False` leaves JAX's settings alone (for a caller that set them up).
    """
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = _parser(argv)
    args, extra = parser.parse_known_args(argv)  # usage errors exit 2 here, with one line
    if extra:
        parser.commands[args.command].error(f"unrecognized arguments: {' '.join(extra)}")
    prefix = f"jaxfish {args.command}: error:"
    try:
        if configure_jax:
            # The command line is a program of its own: it chooses JAX's settings.
            from .._config import configure

            configure()
        # `compare` runs uncached: twice, on a cache other processes were writing at the
        # same time, its joint fit stalled inside the first program it ran (not
        # understood; the same run uncached finished), and its programs compile in seconds.
        if not args.no_cache and args.command != "compare":
            from .compilation_cache import enable_compilation_cache

            try:
                enable_compilation_cache()
            except OSError as err:  # a cache is a speed-up: run without it
                print(
                    f"jaxfish {args.command}: warning: no compilation cache ({one_line(err)})",
                    file=sys.stderr,
                )
        start = time.perf_counter()
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            warnings.filterwarnings("ignore", category=DeprecationWarning)
            try:
                result = args.run(args)
            finally:
                notes = _notes(caught)
                for note in notes:
                    print(f"jaxfish {args.command}: warning: {note}", file=sys.stderr)
        if notes:
            result["warnings"] = notes
        result["wall_time_s"] = round(time.perf_counter() - start, 3)
    except (ValueError, TypeError, OSError) as err:
        return _fail(args, prefix, err, 2)
    except SystemExit as err:
        if isinstance(err.code, str):  # a command's own refusal
            return _fail(args, prefix, err, 2, err.code)
        raise
    except KeyboardInterrupt:
        print(f"jaxfish {args.command}: interrupted", file=sys.stderr)
        return 130
    except RuntimeError as err:
        from .._simulate import SolverError

        if isinstance(err, SolverError):
            return _fail(args, prefix, err, 1)
        raise
    from .json_output import write, write_text

    (write if args.json else write_text)(result)
    return 0


def _notes(caught) -> list[str]:
    """The distinct warning messages raised by a command, in order, one line each."""
    notes = []
    for w in caught:
        text = one_line(w.message)
        if text not in notes:
            notes.append(text)
    return notes


def _fail(args, prefix: str, err: BaseException, status: int, message=None) -> int:
    if args.debug:
        import traceback

        traceback.print_exc()
    message = one_line(err if message is None else message)
    if message.startswith(prefix.removesuffix(" error:")):  # already prefixed by the command
        message = message.split(":", 1)[1].strip()
    print(f"{prefix} {message}", file=sys.stderr)
    return status

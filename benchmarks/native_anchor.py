"""Native SIMD anchor for the sweep benchmark (issue 13), timed beside jaxfish's sweep.

    python benchmarks/native_anchor.py [--n 4096] [--repeats 3] [--rounds 2] [--threads 2]
        [--methods tsit5,dopri8] [--scalar] [--no-jaxfish] [--no-check] [--json]

Needs gcc (or `$CC`) with OpenMP, and numba from the `bench` extra for the reference that
`sweep_throughput.py` computes (cached in `benchmarks/.cache`).

The workload is that of `sweep_throughput.py` (`baselines.sample_problem`: N trajectories
of 30 s, 17 states, float64, random stable gains and identifiers, 0.1-2.05 Hz). The anchor
is a C kernel generated from `native/anchor.c.in` and compiled here at run time
(`gcc -O3 -march=native -fopenmp`, into a temporary directory, loaded with ctypes; `$CC`
overrides the compiler). It runs jaxfish's own per-lane algorithm (`jaxfish/_sweep/runge_kutta.py`:
explicit FSAL Runge-Kutta, diffrax's RMS error norm, I-controller with safety 0.9 and
factors in [0.2, 10], Hairer's initial step, last step landing on `t1`), with one
trajectory per SIMD lane (8 float64 lanes with AVX-512, 4 with AVX, 2 otherwise), each with
its own step size and masked accept, lanes refilled as soon as their trajectory is done,
and OpenMP threads over the cores. The tableaus are diffrax's (`diffrax.Tsit5.tableau`,
`diffrax.Dopri8.tableau`), written into the C source as exact hex floats.

Before timing, the C vector field is checked against `jaxfish._system.vector_field` on
random states, and each C kernel against `jaxfish._sweep.runge_kutta.integrate` (the sweep's engine)
with the same tableau on a few lanes (final states and step counts). Each method then
runs at the cheapest tolerance whose final loop state `x` is within 1e-6 of the reference
on all N (the criterion and reference of `sweep_throughput.py`), and is timed warm (minimum
of `--repeats`, then `--rounds` more rounds of all methods in turn) against jaxfish's sweep
in the same process. `--scalar` adds the same kernels built with one trajectory per
register, which shows what the SIMD lanes give.

Flops are counted, per lane and step, from the vector field and the tableau: additions,
subtractions, multiplications, divisions and square roots of double values (negations,
`abs`, `max`, comparisons, selects and the controller's scalar work are not counted).
GFLOP/s divide the flops of all attempted steps (and of the initial-step heuristic) by
the warm wall time. For jaxfish's sweep the same per-step count of the 17-state system
is used with its own step counts; its window quadratures (6 more states over the last
stimulus periods) are not counted, so its figure is a lower bound.
"""

from __future__ import annotations

import argparse
import ctypes
import enum
import functools
import json
import os
import pathlib
import platform
import subprocess
import sys
import time
from dataclasses import dataclass

import numpy as np

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
import baselines as bl  # noqa: E402
import sweep_throughput as st  # noqa: E402

from jaxfish._sweep.native.build import (  # noqa: E402
    BuildError,
    compile_library,
    compiler,
    cpu_flags,
)

TEMPLATE = HERE / "native" / "anchor.c.in"
JAXFISH_METHODS = ("tsit5", "dopri8")
NATIVE_TOLS = (1e-6, 3e-7, 1e-7, 3e-8, 1e-8, 3e-9, 1e-9, 3e-10, 1e-10)
N_CONST = 18  # columns of baselines._constants


class LaneStatus(enum.IntEnum):
    """Per-trajectory outcome of the C kernel (the codes of `anchor.c.in` and of
    `jaxfish/_sweep/runge_kutta.py`)."""

    RUNNING = 0
    DONE = 1
    NONFINITE = 2
    MAX_STEPS = 3


# Flops of one evaluation of the 17-state vector field, per lane, counted on
# native/anchor.c.in::field (the same expressions as jaxfish/_system.py):
#   identifier: d1, d2 (2), sqrt (1), ds2 (1), drh1 (4), drh2 (5), dth (5)    = 18
#   each loop:  u (5), e (3), dz12 (2), dz22 (5), dv2 (5)                      = 20
FIELD_FLOPS = 18 + 2 * 20
N_STATES = bl.N_STATES


@dataclass(frozen=True)
class Tableau:
    """An explicit FSAL Runge-Kutta tableau: `a[s]` are the coefficients of stage `s + 1`
    (the last row is the solution, evaluated again as the next step's first stage),
    `b_error` those of the error estimate, `order` the controller's exponent order."""

    name: str
    a: tuple[tuple[float, ...], ...]
    b_error: tuple[float, ...]
    order: int

    @property
    def stages(self) -> int:
        return len(self.a) + 1


def tableau(method: str) -> Tableau:
    """diffrax's tableau of `"tsit5"` or `"dopri8"`, checked to be FSAL."""
    import diffrax

    solvers = {"tsit5": diffrax.Tsit5, "dopri8": diffrax.Dopri8}
    if method not in solvers:
        raise ValueError(f"method must be one of {sorted(solvers)}, got {method!r}")
    solver = solvers[method]()
    t = solver.tableau
    a = tuple(tuple(float(v) for v in row) for row in t.a_lower)
    b_sol = tuple(float(v) for v in t.b_sol)
    if not (t.fsal and b_sol[-1] == 0.0 and a[-1] == b_sol[:-1]):
        raise ValueError(f"{method}: the anchor needs an FSAL tableau whose last row is b_sol")
    # diffrax's controller exponent is 1 / error_order (the method's order for an ODE).
    order = int(solver.error_order(None))
    return Tableau(method, a, tuple(float(v) for v in t.b_error), order)


def flops_per_step(tab: Tableau) -> int:
    """Flops of one attempted step per lane (see the module docstring for what counts).

    `stages - 1` field evaluations (FSAL); each stage input `y + h sum_j a_j k_j` over
    `m` nonzero coefficients costs `2 m + 1` per state; the error estimate over `e`
    nonzero coefficients `2 e` per state, its scaled RMS norm 5 per state, and 6 per
    lane (mean, sqrt, the controller's power and two products, the `t + h` of the step).
    """
    stage_inputs = sum(2 * sum(v != 0.0 for v in row) + 1 for row in tab.a)
    nonzero_err = sum(v != 0.0 for v in tab.b_error)
    per_state = stage_inputs + 2 * nonzero_err + 5
    return (tab.stages - 1) * FIELD_FLOPS + N_STATES * per_state + 6


# Hairer's initial step per lane: two field evaluations; per state the scale (2), three
# scaled squares summed (3 each), the Euler step (2) and the difference of slopes (1);
# per lane 14 (means, square roots, the step formulas).
INITIAL_STEP_FLOPS = 2 * FIELD_FLOPS + N_STATES * (2 + 3 * 3 + 2 + 1) + 14


def _hex(v: float) -> str:
    return float(v).hex()


def _comb(coeffs, k: str, i: str) -> str:
    terms = [f"{_hex(c)} * {k}[{j}][{i}]" for j, c in enumerate(coeffs) if c != 0.0]
    return " + ".join(terms) if terms else "0.0"


def c_source(tab: Tableau) -> str:
    """The C kernel for `tab`: the template with the tableau written in."""
    calls = []
    for s, row in enumerate(tab.a, start=1):
        out = "y1" if s == len(tab.a) else "yt"
        # Coefficient by coefficient over all states: 17 independent accumulators, rather
        # than one chain of fused multiply-adds per state (the same sums, a few % faster).
        terms = [(j, v) for j, v in enumerate(row) if v != 0.0]
        loops = [f"acc[i] = {_hex(terms[0][1])} * k[{terms[0][0]}][i];"]
        loops += [f"acc[i] += {_hex(v)} * k[{j}][i];" for j, v in terms[1:]]
        loops.append(f"{out}[i] = y[i] + hu * acc[i];")
        calls += [f"            for (int i = 0; i < NS; i++) {ln}" for ln in loops]
        calls.append(f"            field({out}, c, k[{s}]);")
    src = TEMPLATE.read_text()
    for key, val in (
        ("@STAGES@", str(tab.stages)),
        ("@ORDER@", str(tab.order)),
        ("@ERROR_COMB@", _comb(tab.b_error, "k", "i")),
        ("@STAGE_CALLS@", "\n".join(calls)),
    ):
        src = src.replace(key, val)
    return src


class NativeKernel:
    """The anchor kernel for one tableau, compiled on construction and loaded with ctypes.

    **Arguments:**

    - `tab`: the tableau (see `tableau`).
    - `lanes`: trajectories per register; `None` lets the compiler's target decide (8 with
      AVX-512); `1` builds the same kernel one trajectory at a time.

    **Raises:**

    `RuntimeError` when no C compiler is found or the build fails.
    """

    def __init__(self, tab: Tableau, lanes: int | None = None):
        if lanes is not None and lanes not in (1, 2, 4, 8):
            raise ValueError(f"lanes must be None, 1, 2, 4 or 8, got {lanes!r}")
        self.tableau = tab
        # -fno-math-errno lets sqrt compile to the vector instruction (no errno to set for
        # negative input); it changes no result.
        flags = ["-O3", "-march=native", "-fopenmp", "-fno-math-errno", "-fPIC", "-shared"]
        if "avx512f" in cpu_flags():
            # GCC prefers 256-bit vectors on AVX-512 CPUs unless told otherwise.
            flags.append("-mprefer-vector-width=512")
        if lanes is not None:
            flags.append(f"-DW={lanes}")
        variants = [(["-DANCHOR_MVEC"], ["-lmvec", "-lm"]), ([], ["-lm"])]
        try:
            # jaxfish's private, checked build directory and hash-verified load.
            built = compile_library(
                c_source(tab),
                f"anchor_{tab.name}_{lanes or 'auto'}",
                flags,
                variants,
                ("anchor_lanes", "anchor_field", "anchor_run"),
            )
        except BuildError as err:
            raise RuntimeError(f"the native anchor needs a C compiler with OpenMP: {err}") from err
        self.build_s = built.build_s
        cmd = built.command.split()
        self.cc = cmd[0]
        kept = [a for a in cmd[1:] if a.startswith("-") and a != "-o"]
        self.command = " ".join([os.path.basename(cmd[0])] + kept)
        self.vector_pow = "-DANCHOR_MVEC" in cmd
        self.lib = built.lib
        dp = np.ctypeslib.ndpointer(np.float64, flags="C_CONTIGUOUS")
        ip = np.ctypeslib.ndpointer(np.int32, flags="C_CONTIGUOUS")
        self.lib.anchor_lanes.restype = ctypes.c_int
        self.lib.anchor_field.argtypes = [ctypes.c_int, dp, dp, dp]
        self.lib.anchor_field.restype = None
        self.lib.anchor_run.argtypes = [ctypes.c_int, dp, dp] + [ctypes.c_double] * 3
        self.lib.anchor_run.argtypes += [ctypes.c_int, ctypes.c_int, dp, ip, ip, ip]
        self.lib.anchor_run.restype = ctypes.c_int
        self.lanes = int(self.lib.anchor_lanes())
        self.last_stats: dict = {}

    def field(self, y: np.ndarray, consts: np.ndarray) -> np.ndarray:
        """The C vector field at states `y` (n, 17) with constants (n, 18)."""
        y = np.ascontiguousarray(y, np.float64)
        consts = np.ascontiguousarray(consts, np.float64)
        if y.ndim != 2 or y.shape[1] != N_STATES:
            raise ValueError(f"y must have shape (n, {N_STATES}), got {y.shape}")
        if consts.shape != (y.shape[0], N_CONST):
            raise ValueError(
                f"consts must have shape ({y.shape[0]}, {N_CONST}), got {consts.shape}"
            )
        dy = np.empty_like(y)
        self.lib.anchor_field(y.shape[0], y, consts, dy)
        return dy

    def final(
        self,
        problem: dict,
        tol: float,
        *,
        threads: int = 2,
        max_steps: int = 100_000,
        y0: np.ndarray | None = None,
    ) -> np.ndarray:
        """Integrate every trajectory of `problem` from 0 to `bl.T_FINAL`.

        **Arguments:**

        - `problem`: a `baselines.sample_problem` dict.
        - `tol`: `rtol = atol = tol`.
        - `threads`: OpenMP threads.
        - `max_steps`: attempted steps after which a trajectory stops as `MAX_STEPS`.
        - `y0`: initial states (n, 17); default `baselines.initial_state(problem)`.

        **Returns:**

        Final states (n, 17); trajectories that did not finish (`LaneStatus`) are NaN.
        Step counts, status codes and the number of failures are in `last_stats`.
        """
        if not (isinstance(tol, float) and np.isfinite(tol) and tol > 0):
            raise ValueError(f"tol must be a positive finite float, got {tol!r}")
        if not (isinstance(threads, int) and threads >= 1):
            raise ValueError(f"threads must be a positive int, got {threads!r}")
        if not (isinstance(max_steps, int) and max_steps >= 1):
            raise ValueError(f"max_steps must be a positive int, got {max_steps!r}")
        n = problem["k1"].shape[0]
        if y0 is None:
            y0 = bl.initial_state(problem)
        y0 = np.ascontiguousarray(y0, np.float64)
        if y0.shape != (n, N_STATES):
            raise ValueError(f"y0 must have shape ({n}, {N_STATES}), got {y0.shape}")
        consts = bl._constants(problem)
        out = np.full_like(y0, np.nan)
        nsteps = np.zeros(n, np.int32)
        nrej = np.zeros(n, np.int32)
        status = np.zeros(n, np.int32)
        used = self.lib.anchor_run(
            n, y0, consts, bl.T_FINAL, tol, tol, max_steps, threads, out, nsteps, nrej, status
        )
        failed = status != LaneStatus.DONE
        out[failed] = np.nan
        self.last_stats = {
            "threads": int(used),
            "num_steps": nsteps,
            "num_rejected": nrej,
            "status": status,
            "num_failed": int(failed.sum()),
            "status_counts": {s.name: int(np.sum(status == s)) for s in LaneStatus},
            "mean_steps": float(nsteps.mean()),
            "mean_rejected": float(nrej.mean()),
        }
        return out


# --------------------------------------------------------------------------------------------
# Checks against jaxfish itself
# --------------------------------------------------------------------------------------------


def _jaxfish_args(p: dict):
    model, ident, stim, theta0 = st.jaxfish_modules(p)
    # The arguments run_chunk builds: the loop for one frequency and the identifier's cache.
    return (model.loop(ident.num_frequencies), ident, stim, ident.precompute()), theta0


def check_field(kernel: NativeKernel, p: dict, seed: int = 1) -> float:
    """Max relative difference of the C field and `jaxfish._system.vector_field` at random
    states (theta_hat of both signs, so both branches of omega_hat are exercised)."""
    import jax.numpy as jnp

    from jaxfish._system import vector_field

    rng = np.random.default_rng(seed)
    n = p["k1"].shape[0]
    y = rng.normal(size=(n, N_STATES))
    y[:, 4] = rng.uniform(-30.0, 5.0, n)
    args, _ = _jaxfish_args(p)
    ref = np.stack(
        [np.asarray(v) for v in vector_field(tuple(jnp.asarray(y[:, i]) for i in range(17)), args)],
        axis=1,
    )
    got = kernel.field(y, bl._constants(p))
    return float(np.max(np.abs(got - ref) / (1.0 + np.abs(ref))))


def check_algorithm(kernel: NativeKernel, p: dict, tol: float) -> dict:
    """The C kernel against `jaxfish._sweep.runge_kutta.integrate` (the sweep's engine) with
    the same method on the same problem: max |y_final difference| and how many lanes took a
    different step count. The tableaus are checked equal first."""
    import jax.numpy as jnp

    from jaxfish._sweep import runge_kutta
    from jaxfish._system import vector_field

    name = kernel.tableau.name
    engine = runge_kutta.tableau_of(name)
    if engine.a != kernel.tableau.a or engine.b_error != kernel.tableau.b_error:
        raise AssertionError(f"{name}: the anchor's tableau is not the engine's")
    args, _ = _jaxfish_args(p)
    y0 = bl.initial_state(p)
    n = y0.shape[0]
    res = runge_kutta.integrate(
        vector_field,
        runge_kutta.as_lanes(jnp.asarray(y0)),
        args,
        jnp.zeros(n),
        jnp.full(n, bl.T_FINAL),
        method=name,
        rtol=tol,
        atol=tol,
    )
    ref = np.stack([np.asarray(v) for v in res.y], axis=1)
    got = kernel.final(p, tol)
    steps = kernel.last_stats["num_steps"]
    return {
        "lanes": n,
        "tol": tol,
        "jaxfish_all_done": bool(np.all(np.asarray(res.status) == runge_kutta.SweepStatus.OK)),
        "max_abs_diff": float(np.max(np.abs(got - ref))),
        "lanes_with_other_step_count": int(np.sum(steps != np.asarray(res.num_steps))),
        "mean_steps_native": float(steps.mean()),
        "mean_steps_jaxfish_lanes": float(np.asarray(res.num_steps).mean()),
    }


def check_invariance(kernel: NativeKernel, p: dict, threads: int) -> bool:
    """Whether each trajectory's result is bitwise independent of the lanes and threads it
    ran on: one thread against `threads`, and the batch against its reverse."""
    one = kernel.final(p, 1e-8, threads=1)
    many = kernel.final(p, 1e-8, threads=threads)
    rev = kernel.final(bl.subset_problem(p, np.arange(one.shape[0])[::-1]), 1e-8, threads=threads)
    return bool(np.array_equal(one, many) and np.array_equal(one, rev[::-1]))


# --------------------------------------------------------------------------------------------
# Benchmark
# --------------------------------------------------------------------------------------------


def machine(kernels: dict) -> dict:
    info = st.machine_info()
    flags = cpu_flags()
    info["avx512f"] = "avx512f" in flags
    info["avx2"] = "avx2" in flags
    info["affinity_cores"] = (
        len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    )
    cc = compiler()
    ver = subprocess.run([*cc, "--version"], capture_output=True, text=True).stdout
    info["cc"] = ver.splitlines()[0] if ver else " ".join(cc)
    if kernels:
        k = next(iter(kernels.values()))
        info["cc_command"] = k.command
        info["simd_lanes_float64"] = k.lanes
        info["vector_pow_libmvec"] = k.vector_pow
    info["platform_machine"] = platform.machine()
    return info


def _row_flops(tab: Tableau, stats: dict) -> float:
    n = stats["num_steps"].shape[0]
    return flops_per_step(tab) * float(stats["num_steps"].sum()) + INITIAL_STEP_FLOPS * n


def _sweep(p: dict, setting, engine: str):
    import jax

    import jaxfish as jf

    method, tol = setting
    model, ident, stim, theta0 = st.jaxfish_modules(p)
    res = jf.sweep(
        model, ident, stim, t1=bl.T_FINAL, initial=jf.InitialState(theta0=theta0),
        progress=False, method=method, rtol=tol, atol=tol, engine=engine,
    )  # fmt: skip
    if res.engine != engine:  # a fallback would time the other engine under this name
        raise RuntimeError(f"jf.sweep ran engine={res.engine!r}, not {engine!r}")
    return jax.block_until_ready(res)


def jaxfish_steps(p: dict, setting, engine: str = "xla") -> np.ndarray:
    return np.asarray(_sweep(p, setting, engine).num_steps)


def jaxfish_final(p: dict, setting, engine: str) -> np.ndarray:
    """The final loop states of jaxfish's sweep with this `engine` (`"native"`: the C
    kernel generated from the model)."""
    return np.asarray(_sweep(p, setting, engine).x_final, np.float64)


def jaxfish_compile_s(p: dict, setting, engine: str = "xla") -> tuple[float, float]:
    """Compile time of jaxfish's sweep program for this workload's chunk shape: with JAX's
    caches cleared, the first call on one chunk (512 lanes, the shape every chunk of the
    full run has) minus a warm call on it. Includes tracing; no persistent cache is used
    (the benchmark never turns it on). With `engine="native"` the generated kernel's own
    cache is cleared too, and the C compiler's share is returned second (0 for XLA)."""
    import jax

    sub = bl.subset_problem(p, np.arange(min(512, p["k1"].shape[0])))
    jax.clear_caches()
    build_s = 0.0
    if engine == "native":
        from jaxfish._sweep.native import build

        build._cache.clear()
    t0 = time.perf_counter()
    _sweep(sub, setting, engine)
    first = time.perf_counter() - t0
    if engine == "native":
        build_s = sum(k.build_s for k in build._cache.values() if isinstance(k, build.Kernel))
    t0 = time.perf_counter()
    _sweep(sub, setting, engine)
    return max(first - (time.perf_counter() - t0), 0.0), build_s


def _table(results: dict, base: str | None) -> str:
    """One row per method; times relative to the native anchor `base` (wall and CPU)."""
    ref = results[base]["warm_min_s"] if base else float("nan")
    ref_cpu = results[base]["cpu_s"] if base else float("nan")
    head = (
        f"{'method':34s} {'setting':>18s} {'max err':>9s} {'warm (s)':>9s} {'compile (s)':>11s} "
        f"{'CPU/wall':>8s} {'GFLOP/s':>8s} {'steps/traj':>10s} {'/ anchor':>9s} "
        f"{'CPU / anchor':>12s}"
    )
    lines = [head]
    for name, r in sorted(results.items(), key=lambda kv: kv[1]["warm_min_s"]):
        lines.append(
            f"{name:34s} {r['setting']!s:>18s} {r['error']:9.2e} {r['warm_min_s']:9.3f} "
            f"{r['compile_s']:11.2f} {r['cpu_per_wall']:8.2f} {r['gflops']:8.1f} "
            f"{r['mean_steps']:10.0f} {r['warm_min_s'] / ref:9.2f} "
            f"{r['cpu_s'] / ref_cpu:12.2f}"
        )
    return "\n".join(lines)


def retime(results: dict, candidates: dict, p: dict, repeats: int, rounds: int) -> None:
    """Time every chosen method again, `rounds` times in turn, so that a change of the
    machine's load during the run hits all of them alike; keep the minimum."""
    for r in results.values():
        r["warm_all_s"] = []
    for _ in range(rounds):
        for name, r in results.items():
            fn = candidates[name][0]
            for _ in range(repeats):
                t0, c0 = time.perf_counter(), time.process_time()
                fn(p, r["setting"])
                wall, cpu = time.perf_counter() - t0, time.process_time() - c0
                r["warm_all_s"].append(wall)
                if wall < r["warm_min_s"]:
                    r["warm_min_s"], r["cpu_per_wall"] = wall, cpu / wall


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=4096)
    ap.add_argument("--subsample", type=int, default=64)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument(
        "--rounds", type=int, default=2, help="extra interleaved timing rounds (default 2)"
    )
    ap.add_argument("--threads", type=int, default=None, help="OpenMP threads (default: cores)")
    ap.add_argument("--methods", default="tsit5,dopri8")
    ap.add_argument(
        "--scalar", action="store_true", help="also time the kernels built with one lane"
    )
    ap.add_argument("--no-jaxfish", action="store_true", help="skip jaxfish's sweep")
    ap.add_argument(
        "--jaxfish-engines",
        default="xla,native",
        help="jaxfish sweep engines to time (default xla,native; see jf.sweep's engine)",
    )
    ap.add_argument("--no-check", action="store_true", help="skip the checks against jaxfish")
    ap.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    args = ap.parse_args(argv)
    for name in ("n", "subsample", "repeats"):
        if getattr(args, name) < 1:
            ap.error(f"--{name} must be >= 1")
    if args.rounds < 0:
        ap.error("--rounds must be >= 0")
    if args.threads is not None and args.threads < 1:
        ap.error("--threads must be >= 1")
    methods = [m for m in args.methods.split(",") if m]
    if not set(args.jaxfish_engines.split(",")) <= {"xla", "native"}:
        ap.error("--jaxfish-engines must be a comma-separated subset of xla,native")
    import jaxfish

    jaxfish.configure()  # float64, one CPU device per core, XLA CPU tuning

    def log(msg):
        print(msg, file=sys.stderr if args.json else sys.stdout, flush=True)

    load_start = os.getloadavg()
    threads = args.threads or (
        len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    )
    kernels, scalar = {}, {}
    for m in methods:
        try:
            kernels[m] = NativeKernel(tableau(m))
        except (RuntimeError, ValueError) as err:
            print(f"native_anchor: {err}", file=sys.stderr)
            sys.exit(2)
        log(f"built native {m}: {kernels[m].build_s:.2f} s, {kernels[m].lanes} lanes")
        if args.scalar:
            scalar[m] = NativeKernel(tableau(m), lanes=1)
    p = bl.sample_problem(args.n, 0)
    checks = {}
    if not args.no_check:
        small = bl.subset_problem(p, st.hard_subsample(p, min(32, args.n)))
        for m, k in kernels.items():
            checks[f"{m} field vs jaxfish"] = check_field(k, small)
            log(f"check {m}: C field vs jaxfish vector_field, max rel diff "
                f"{checks[f'{m} field vs jaxfish']:.1e}")  # fmt: skip
        for m, k in kernels.items():
            checks[f"{m} bitwise invariant to lanes and threads"] = ok = check_invariance(
                k, small, threads
            )
            log(f"check {m}: results bitwise invariant to lanes and threads: {ok}")
        for m, k in kernels.items():
            checks[f"{m} vs jaxfish lanes"] = c = check_algorithm(k, small, 1e-8)
            log(
                f"check {m} vs jaxfish._sweep.runge_kutta.integrate on {c['lanes']} lanes "
                "at 1e-8: max "
                f"|y diff| {c['max_abs_diff']:.1e}, {c['lanes_with_other_step_count']} lanes "
                f"with another step count (mean {c['mean_steps_native']:.1f} vs "
                f"{c['mean_steps_jaxfish_lanes']:.1f})"
            )
    idx = st.hard_subsample(p, min(args.subsample, args.n))
    ref, gap = st.reference(p, idx[:32], log)
    candidates, kernel_of = {}, {}
    for kind, ks in (("SIMD", kernels), ("scalar", scalar)):
        for m, k in ks.items():
            name = f"C {kind} {m} ({k.lanes} lane{'s' if k.lanes > 1 else ''}, {threads} thr)"
            fn = lambda q, tol, k=k: k.final(q, tol, threads=threads)[:, bl.X_SLICE]  # noqa: E731
            candidates[name] = (fn, list(NATIVE_TOLS))
            kernel_of[name] = k
    if not args.no_jaxfish:
        for engine in args.jaxfish_engines.split(","):
            fn = functools.partial(jaxfish_final, engine=engine)
            for m in JAXFISH_METHODS:
                name = f"jaxfish {'native' if engine == 'native' else 'sweep'} ({m})"
                candidates[name] = (fn, [(m, t) for t in st.TOLS])
    log("accuracy matching (cheapest setting with max |x - ref| <= 1e-6 on all N):")
    results = st.choose_and_time(candidates, p, idx, ref, args.repeats, log)
    if args.rounds:
        log(f"{args.rounds} more interleaved timing rounds of {args.repeats} calls each")
        retime(results, candidates, p, args.repeats, args.rounds)
    for name, r in results.items():
        if name in kernel_of:
            k = kernel_of[name]
            m = k.tableau.name
            k.final(p, r["setting"], threads=threads)
            stats = k.last_stats
            r["compile_s"] = r["c_build_s"] = k.build_s
            r["first_call_s"] += k.build_s  # the build is this kernel's compile step
            r["flops_per_step"] = flops_per_step(k.tableau)
            r["threads"] = stats["threads"]
            r["failed"] = stats["num_failed"]
        else:
            m = r["setting"][0]
            engine = "native" if name.startswith("jaxfish native") else "xla"
            steps = jaxfish_steps(p, r["setting"], engine)
            stats = {"num_steps": steps, "num_rejected": None}
            r["flops_per_step"] = flops_per_step(tableau(m))
            r["compile_s"], r["c_build_s"] = jaxfish_compile_s(p, r["setting"], engine)
        r["gflops"] = _row_flops(tableau(m), stats) / r["warm_min_s"] / 1e9
        r["mean_steps"] = float(stats["num_steps"].mean())
    # The anchor: the fastest native SIMD kernel (Dopri8 where it was built).
    simd = [k for k in results if k.startswith("C SIMD")]
    base = min(simd, key=lambda k: results[k]["warm_min_s"]) if simd else None
    for r in results.values():
        # CPU seconds of the fastest call: less sensitive than wall time to other processes
        # taking the cores, which favours short runs (they more often catch a quiet moment).
        r["cpu_s"] = r["cpu_per_wall"] * r["warm_min_s"]
    for r in results.values():
        r["ratio_to_anchor"] = r["warm_min_s"] / results[base]["warm_min_s"] if base else None
        r["cpu_ratio_to_anchor"] = r["cpu_s"] / results[base]["cpu_s"] if base else None
    native_rows = [k for k in results if k.startswith("jaxfish native")]
    jax_rows = [k for k in results if k.startswith("jaxfish sweep")]
    summary = {"anchor": base}
    if jax_rows:
        best = min(jax_rows, key=lambda k: results[k]["warm_min_s"])
        summary.update(
            jaxfish=best,
            jaxfish_warm_s=results[best]["warm_min_s"],
            jaxfish_compile_s=results[best]["compile_s"],
            ratio_to_anchor=results[best]["ratio_to_anchor"],
            cpu_ratio_to_anchor=results[best]["cpu_ratio_to_anchor"],
        )
    if native_rows:
        best = min(native_rows, key=lambda k: results[k]["warm_min_s"])
        summary.update(
            jaxfish_native=best,
            jaxfish_native_warm_s=results[best]["warm_min_s"],
            jaxfish_native_compile_s=results[best]["compile_s"],
            jaxfish_native_c_build_s=results[best]["c_build_s"],
            native_ratio_to_anchor=results[best]["ratio_to_anchor"],
            native_cpu_ratio_to_anchor=results[best]["cpu_ratio_to_anchor"],
        )
    out = {
        "machine": machine(kernels),
        "load_average_start": load_start,
        "load_average_end": os.getloadavg(),
        "n": args.n,
        "accuracy": st.ACCURACY,
        "reference_vs_dop853": gap,
        "checks": checks,
        "results": results,
        "summary": summary,
    }
    if results:
        log("\n" + _table(results, base))
        log(json.dumps(summary))
    log(f"load average (1, 5, 15 min): start {load_start}, end {out['load_average_end']}")
    if args.json:
        print(json.dumps(out, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o)))
    return out


if __name__ == "__main__":
    main()

"""The solver vocabulary shared by `simulate`, `sweep`, the Monte Carlo and the worst-case
search, and every default of it, defined once.

A solve is named as diffrax names it: `solver=` a diffrax solver object
(`diffrax.Tsit5()`, `diffrax.Dopri5()`, `diffrax.Dopri8()`, or `jf.RK4()`, the classical
fixed-step method) and `stepsize_controller=` a `diffrax.PIDController(rtol=, atol=)`
(adaptive) or `diffrax.ConstantStepSize()` with `dt0=` (fixed step). The lane engines
(`jf.sweep`, the Monte Carlo, the search) read the solver's tableau and the controller's
numbers (`LaneSolve`); `jf.simulate` hands both to `diffrax.diffeqsolve`. What a sweep
measures is a `MetricSettings`, how it runs a `RunSettings`.

The keywords these replace (`method=`, `rtol=`, `atol=`, `dt=`, `band=`, ...,
`collect=False`) keep working for one release with a `DeprecationWarning` naming the new
spelling (`deprecated`), and give bitwise the same results.
"""

from __future__ import annotations

import dataclasses
import os
import sys
import warnings
from collections.abc import Callable
from typing import Any, ClassVar, TypeVar

import diffrax
import equinox as eqx
import jax
import numpy as np

from ._sweep.runge_kutta import STEP
from ._validation import real_number

# -- Defaults (the one place they are written) ----------------------------------------
# The sweep's default solver and tolerances (`atol` relative to each state's scale, see
# docs/conventions.md): the fastest accurate choice measured by benchmarks/defaults.py
# (the eighth-order method takes the fewest right-hand sides per trajectory at the 1e-6
# accuracy of the sweep's gains and phases).
SWEEP_SOLVER: Callable[[], diffrax.AbstractSolver] = diffrax.Dopri8
SWEEP_RTOL = 1e-8
SWEEP_ATOL = 1e-8
SWEEP_MAX_STEPS = 200_000
# `jf.simulate`'s (diffrax's own solve, tighter: it is the reference of the lane engine).
SIMULATE_SOLVER: Callable[[], diffrax.AbstractSolver] = diffrax.Tsit5
SIMULATE_RTOL = 1e-8
SIMULATE_ATOL = 1e-10
SIMULATE_MAX_STEPS = 200_000
# The Monte Carlo's and the worst-case search's lane solve (tight: decay rates are fitted
# down to 1e-10).
STABILITY_SOLVER: Callable[[], diffrax.AbstractSolver] = diffrax.Dopri8
STABILITY_RTOL = 1e-10
STABILITY_ATOL = 1e-12
STABILITY_MAX_STEPS = 400_000
# The worst-case search's budget per solve (each Adam step solves every start and its
# neighbours: a smaller budget than the Monte Carlo's).
SEARCH_MAX_STEPS = 100_000
# The lane engines' I-controller: `h_next = h * clip(SAFETY * err^(-1/order),
# FACTORMIN, FACTORMAX)`, diffrax's `PIDController` defaults; the step control's
# constants live with it (`runge_kutta.STEP`, which the C kernel is generated from).
SAFETY = STEP.safety
FACTORMIN = STEP.factormin
FACTORMAX = STEP.factormax
# How the Monte Carlo and the search measure a sample's decay rates.
DECAY = dict(
    sample_hz=20.0, floor=1e-10, start_fraction=1e-2, threshold=0.9, extend=4.0, extensions=2
)
# What a sweep measures.
BAND = 0.02
WINDOW_FRACTION = 0.5
DIVERGENCE_BOUND = 1e6
ENGINES = ("auto", "xla", "native")
# The gradient fits' optimiser (Adam, then Levenberg-Marquardt), per fitting function.
OPEN_LOOP_OPTIMIZER = dict(steps=200, polish_steps=30, learning_rate=0.05, gtol=1e-6)
IMP_OPTIMIZER = dict(steps=200, polish_steps=60, learning_rate=0.05, gtol=1e-6)
TIME_DOMAIN_OPTIMIZER = dict(steps=40, polish_steps=20, learning_rate=0.05, gtol=1e-6)
# `jf.fit_sum_of_sines_model`'s (Levenberg-Marquardt only: each iteration one
# sensitivity sweep).
SUM_OF_SINES_OPTIMIZER = dict(polish_steps=20, gtol=1e-6)
# The worst-case search's Adam (no early stop by default).
SEARCH_OPTIMIZER = dict(steps=30, learning_rate=0.2, patience=None, min_improvement=1e-3)


class RK4(diffrax.AbstractERK):
    """The classical fourth-order Runge-Kutta method, fixed step: use it with
    `stepsize_controller=diffrax.ConstantStepSize()` and `dt0=` (the step, in s), in
    `jf.sweep` (the lane engine's `rk4`) and in `jf.simulate` (through diffrax).

    It has no embedded error estimate (its `b_error` is zero), so an adaptive
    controller cannot control it: `jf.sweep` and `jf.simulate` refuse one.

    **Arguments:** None
    """

    # As diffrax's own tableaus (e.g. `diffrax.Tsit5.tableau`) are declared.
    tableau: ClassVar[diffrax.ButcherTableau] = diffrax.ButcherTableau(  # pyright: ignore[reportIncompatibleVariableOverride]
        c=np.array([0.5, 0.5, 1.0]),
        b_sol=np.array([1 / 6, 1 / 3, 1 / 3, 1 / 6]),
        b_error=np.zeros(4),
        a_lower=(np.array([0.5]), np.array([0.0, 0.5]), np.array([0.0, 0.0, 1.0])),
    )
    interpolation_cls: ClassVar[Callable[..., Any]] = (
        diffrax.ThirdOrderHermitePolynomialInterpolation.from_k
    )

    def order(self, terms):
        del terms
        return 4


# The lane engines' methods, by solver class (exact types: a subclass may change the
# tableau the lanes would not read).
_LANE_METHODS: dict[type, str] = {
    diffrax.Tsit5: "tsit5",
    diffrax.Dopri5: "dopri5",
    diffrax.Dopri8: "dopri8",
    RK4: "rk4",
}


def method_of(solver: diffrax.AbstractSolver) -> str:
    """The lane method name of a lane-engine solver object (`diffrax.Tsit5()` -> `"tsit5"`)."""
    return _LANE_METHODS[type(solver)]


def solver_of(method: str) -> diffrax.AbstractSolver:
    """The solver object of a lane method name (`"tsit5"` -> `diffrax.Tsit5()`, ...)."""
    for cls, name in _LANE_METHODS.items():
        if name == method:
            return cls()
    raise ValueError(f"method must be 'tsit5', 'dopri5', 'dopri8' or 'rk4', got {method!r}")


class LaneSolve(eqx.Module):
    """What the lane engines read from `solver=` and `stepsize_controller=` (`lane_solve`):
    the method's name, the tolerances (`None` for a fixed step), the fixed step `dt`
    (`None` for an adaptive one) and the I-controller's numbers."""

    method: str = eqx.field(static=True)
    rtol: Any
    atol: Any
    dt: Any
    safety: float = SAFETY
    factormin: float = FACTORMIN
    factormax: float = FACTORMAX


def check_pid(controller: diffrax.PIDController, where: str) -> None:
    """The part of a `diffrax.PIDController` the lane engines implement: an I-controller
    (`pcoeff = dcoeff = 0`, `icoeff = 1`) with diffrax's default RMS norm, no `dtmin`/`dtmax`
    and the method's own `error_order`; a `ValueError` naming the field otherwise."""
    for name, want in (("pcoeff", 0.0), ("icoeff", 1.0), ("dcoeff", 0.0)):
        value = real_number(f"stepsize_controller.{name}", getattr(controller, name))
        if value != want:
            raise ValueError(
                f"{where}: stepsize_controller.{name} = {value:g} is not supported: the lane "
                f"engine's controller is diffrax's I-controller (pcoeff=0, icoeff=1, dcoeff=0)"
            )
    for name in ("dtmin", "dtmax", "error_order"):
        if getattr(controller, name) is not None:
            raise ValueError(
                f"{where}: stepsize_controller.{name} is not supported by the lane engine "
                "(leave it None)"
            )
    # diffrax's default norm (optimistix's `rms_norm`), read from a default controller.
    default_norm = diffrax.PIDController(rtol=1.0, atol=1.0).norm
    if controller.norm is not default_norm:
        raise ValueError(
            f"{where}: stepsize_controller.norm must be diffrax's default RMS norm (the "
            f"lane engine's norm), got {controller.norm!r}"
        )


def lane_solve(solver, stepsize_controller, dt0, *, where: str) -> LaneSolve:
    """`solver=`, `stepsize_controller=` and `dt0=` of a lane-engine function (`where`,
    e.g. `"jf.sweep"`), read into a `LaneSolve`. The numbers are returned as given (the
    caller checks their ranges with its own messages); the types and the combination are
    checked here, with a `TypeError`/`ValueError` naming the argument."""
    method = _LANE_METHODS.get(type(solver))
    if method is None:
        names = ", ".join(
            f"{'jf' if c is RK4 else 'diffrax'}.{c.__name__}()" for c in _LANE_METHODS
        )
        raise TypeError(f"{where}: solver must be one of {names}, got {solver!r}")
    if isinstance(stepsize_controller, diffrax.PIDController):
        if method == "rk4":
            raise ValueError(
                f"{where}: jf.RK4() has no error estimate, so a PIDController cannot "
                "control it: use stepsize_controller=diffrax.ConstantStepSize() and dt0="
            )
        if dt0 is not None:
            raise ValueError(
                f"{where}: dt0 is only used with stepsize_controller="
                "diffrax.ConstantStepSize(); the adaptive controller chooses each lane's "
                "first step itself (leave dt0=None)"
            )
        check_pid(stepsize_controller, where)
        c = stepsize_controller
        return LaneSolve(
            method,
            c.rtol,
            c.atol,
            None,
            real_number("stepsize_controller.safety", c.safety),
            real_number("stepsize_controller.factormin", c.factormin),
            real_number("stepsize_controller.factormax", c.factormax),
        )
    if isinstance(stepsize_controller, diffrax.ConstantStepSize):
        if method != "rk4":
            raise ValueError(
                f"{where}: the lane engine's fixed-step method is jf.RK4(): "
                f"{type(solver).__name__} runs with a diffrax.PIDController"
            )
        if dt0 is None:
            raise ValueError(
                f"{where}: dt0 (the fixed step, in s) is required with "
                "stepsize_controller=diffrax.ConstantStepSize()"
            )
        return LaneSolve(method, None, None, dt0)
    raise TypeError(
        f"{where}: stepsize_controller must be a diffrax.PIDController or "
        f"diffrax.ConstantStepSize, got {stepsize_controller!r}"
    )


def require_default_controller(solve: LaneSolve, where: str) -> None:
    """Refuse controller factors other than `SAFETY`, `FACTORMIN`, `FACTORMAX` where the
    lane solve does not take them as run-time values (the Monte Carlo's and the search's
    sampled solve; a `ValueError` naming the field)."""
    for name, default in (
        ("safety", SAFETY),
        ("factormin", FACTORMIN),
        ("factormax", FACTORMAX),
    ):
        value = getattr(solve, name)
        if value != default:
            raise ValueError(
                f"{where}: stepsize_controller.{name} = {value:g} is not supported yet: the "
                f"lane engines use {name} = {default:g} (leave it at diffrax's default)"
            )


# -- Deprecation of the old keywords --------------------------------------------------

_M = TypeVar("_M")
_PACKAGE = os.path.dirname(os.path.abspath(__file__)) + os.sep
# Packages whose frames wrap jaxfish's functions (type checking, equinox's jit).
_WRAPPERS = ("jaxtyping", "beartype", "equinox", "typeguard")


def deprecated(
    where: str, old: str, new: str, *, stacklevel: int = 3, attribute: bool = False
) -> None:
    """The `DeprecationWarning` of an old keyword `old` of `where` (or, `attribute=True`,
    of its attribute `old`), naming `new`."""
    spelling = f"{where}.{old}" if attribute else f"{where}({old}=...)"
    del stacklevel  # found below instead
    # The warning points at the caller's line: the first frame outside the package and
    # its type-checking wrappers (the jaxtyping hook of the tests adds frames, so a fixed
    # `stacklevel` would point into jaxfish).
    level, frame = 1, sys._getframe(0)
    while frame is not None and (
        frame.f_code.co_filename.startswith((_PACKAGE, "<"))
        or frame.f_globals.get("__name__", "").partition(".")[0] in _WRAPPERS
    ):
        frame, level = frame.f_back, level + 1
    warnings.warn(
        f"{spelling} is deprecated and will be removed in the next release: use {new}",
        DeprecationWarning,
        stacklevel=level,
    )


def refuse_unknown(where: str, kwargs: dict, known: tuple[str, ...]) -> None:
    """Python's own `TypeError` for a keyword that is neither new nor an old spelling."""
    unknown = sorted(set(kwargs) - set(known))
    if unknown:
        raise TypeError(f"{where}() got an unexpected keyword argument {unknown[0]!r}")


def refuse_both(where: str, old: str, new: str) -> None:
    raise TypeError(f"{where}: pass {new} or the deprecated {old}, not both")


def old_fields(where: str, old: dict, fields, name: str, cls: type, module: Any) -> list[str]:
    """The deprecated keywords among `fields` that `old` holds, which an options module
    `name=jf.cls(...)` replaces: each warned about, naming its new spelling; a
    `TypeError` if `module` (the new spelling) is given too."""
    given = [k for k in fields if k in old]
    if given and module is not None:
        refuse_both(where, "/".join(given), f"{name}=jf.{cls.__name__}(...)")
    for k in given:
        deprecated(where, k, f"{name}=jf.{cls.__name__}({k}=...)")
    return given


# -- Option modules -------------------------------------------------------------------


# A number of an option module: a float64 NumPy scalar array once checked (a pytree leaf
# that keeps its value whatever JAX's precision mode when the module is made).
Real = Any


def _as_array(value: Any) -> Any:
    # Real numbers become float64 arrays; anything else is kept for `__check_init__` to
    # name (a TypeError, not numpy's own error from the conversion).
    if isinstance(value, (bool, np.bool_, str, bytes)) or value is None:
        return value
    if isinstance(value, (int, float, np.integer, np.floating)):
        return np.asarray(value, np.float64)
    return value


def plain(value: Any) -> Any:
    """An option module's number as the Python float it was given as (other values as
    they are)."""
    return value.item() if isinstance(value, np.ndarray) and value.ndim == 0 else value


class MetricSettings(eqx.Module):
    """What a sweep measures on each trajectory (`jf.sweep(..., metrics=...)`).

    **Arguments:**

    - `band`: relative half-width (in (0, 1)) of the band of `convergence_time`: the
      estimate `omega_hat` is converged while `|omega_hat - w0| <= band * w0`.
    - `window_fraction` (in (0, 1]): the steady-state window is the whole stimulus
      periods within this last fraction of `[0, t1]`.
    - `divergence_bound` (> 0): a trajectory whose state exceeds `divergence_bound` times
      its scale after an accepted step is stopped there with status `DIVERGED` (the scale
      is described in `jf.sweep`).
    """

    band: Real = eqx.field(default=BAND, converter=_as_array)
    window_fraction: Real = eqx.field(default=WINDOW_FRACTION, converter=_as_array)
    divergence_bound: Real = eqx.field(default=DIVERGENCE_BOUND, converter=_as_array)

    def __check_init__(self):
        band = real_number("band", self.band)
        if not 0 < band < 1:
            raise ValueError(f"band must be in (0, 1) (relative to the frequency), got {band}")
        fraction = real_number("window_fraction", self.window_fraction)
        if not 0 < fraction <= 1:
            raise ValueError(f"window_fraction must be in (0, 1], got {fraction}")
        bound = real_number("divergence_bound", self.divergence_bound)
        if bound <= 0:
            raise ValueError(f"divergence_bound must be > 0, got {bound}")


def _check_count(name: str, value: Any, least: int, most: int | None = None) -> None:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        raise TypeError(f"{name} must be an int, got {value!r}")
    if value < least or (most is not None and value > most):
        bound = f">= {least}" if most is None else f"in [{least}, {most}]"
        raise ValueError(f"{name} must be {bound}, got {value}")


def _device_tuple(devices: Any) -> Any:
    # A list of devices is kept as a tuple (hashable, as static configuration must be);
    # anything else as it is, for `check_devices` to name.
    return tuple(devices) if isinstance(devices, list) else devices


class RunSettings(eqx.Module):
    """How a batched computation runs (`jf.sweep`, `jf.monte_carlo_stability`,
    `jf.worst_case_search`: `run=...`); none of it changes a result beyond rounding.

    **Arguments:**

    - `chunk_size`: trajectories per compiled call (bounds memory); `None`: the
      function's default (`jf.sweep`: 4096 with the native engine, 256 per device with
      `"xla"`).
    - `devices`: a non-empty sequence of distinct JAX devices to shard the chunks over;
      `None`: `jax.devices()`.
    - `dtype`: `jnp.float64` (default) or `jnp.float32` (XLA engine only).
    - `engine`: `"auto"` (default), `"xla"` or `"native"` (see `jf.sweep`).
    - `progress`: a progress bar on stderr.
    - `sort`: group trajectories of similar step counts into the same chunk.
    - `max_steps`: each trajectory's step attempts (>= 1); `None`: the function's default
      (`jf.sweep`: 200000).
    - `adjoint`: how `jf.simulate` is differentiated, a `diffrax.AbstractAdjoint`;
      `None`: `diffrax.RecursiveCheckpointAdjoint()` (reverse mode, for `jax.grad`);
      `diffrax.ForwardMode()` for `jax.jvp`, `jax.jacfwd` (`jf.simulate` only).

    A field the function does not use must stay at its default (a `ValueError`
    otherwise); `jf.simulate` uses `dtype`, `max_steps` and `adjoint`.
    """

    chunk_size: int | None = eqx.field(static=True, default=None)
    devices: tuple | None = eqx.field(static=True, default=None, converter=_device_tuple)
    dtype: Any = eqx.field(static=True, default=np.float64)
    engine: str = eqx.field(static=True, default="auto")
    progress: bool = eqx.field(static=True, default=True)
    sort: bool = eqx.field(static=True, default=True)
    max_steps: int | None = eqx.field(static=True, default=None)
    adjoint: Any = eqx.field(static=True, default=None)

    def __check_init__(self):
        from ._sweep.runge_kutta import MAX_STEPS_LIMIT
        from ._validation import check_devices

        if self.chunk_size is not None:
            _check_count("chunk_size", self.chunk_size, 1)
        if self.max_steps is not None:
            _check_count("max_steps", self.max_steps, 1, MAX_STEPS_LIMIT)
        check_devices(self.devices)
        try:
            dt = np.dtype(self.dtype)
        except TypeError as err:
            raise TypeError(f"dtype must be a floating dtype, got {self.dtype!r}") from err
        if dt not in (np.dtype(np.float32), np.dtype(np.float64)):
            raise TypeError(f"dtype must be float32 or float64, got {dt}")
        if not isinstance(self.engine, str):
            raise TypeError(
                f"engine must be a str ('auto', 'xla' or 'native'), got {self.engine!r}"
            )
        if self.engine not in ENGINES:
            raise ValueError(f"engine must be 'auto', 'xla' or 'native', got {self.engine!r}")
        for name in ("progress", "sort"):
            if not isinstance(getattr(self, name), (bool, np.bool_)):
                raise TypeError(f"{name} must be a bool, got {getattr(self, name)!r}")
        if self.adjoint is not None and not isinstance(self.adjoint, diffrax.AbstractAdjoint):
            raise TypeError(
                f"adjoint must be a diffrax.AbstractAdjoint or None, got {self.adjoint!r}"
            )

    def steps(self, default: int) -> int:
        """`max_steps`, or the calling function's `default` where it is `None`."""
        return default if self.max_steps is None else int(self.max_steps)


def check_module(name: str, value: Any, cls: type[_M]) -> _M:
    """`value` (`None` -> `cls()`) as a `cls`; `TypeError` naming `name` otherwise."""
    if value is None:
        return cls()
    if not isinstance(value, cls):
        raise TypeError(f"{name} must be a jf.{cls.__name__}, got {value!r}")
    return value


# The old keywords of the Monte Carlo and the search, by the object that replaces them.
_OLD_TOLERANCES = ("rtol", "atol")
_RUN_FIELDS = (
    "chunk_size", "devices", "dtype", "engine", "progress", "sort", "max_steps", "adjoint",
)  # fmt: skip


def lane_settings(
    where: str,
    solver,
    stepsize_controller,
    run,
    old: dict,
    *,
    defaults: dict[str, Any],
) -> dict[str, Any]:
    """The adaptive lane solve of the Monte Carlo or the search (`where`) and the
    `RunSettings` fields it uses (the keys of `defaults`, with the function's defaults
    for those `None` in `run`), from the new spelling or the deprecated keywords `old`
    (`rtol=`, `atol=` and the old keywords among those fields; each a
    `DeprecationWarning`). Returns `method`, `rtol`, `atol` and the fields, the values
    as given (the caller checks them, with its own messages). A field of `run` the
    function does not use, set to other than its default, is a `ValueError`."""
    uses = tuple(defaults)
    refuse_unknown(where, old, _OLD_TOLERANCES + uses)
    out: dict[str, Any] = {}
    tolerances = [k for k in _OLD_TOLERANCES if k in old]
    if tolerances:
        if stepsize_controller is not None:
            refuse_both(where, "/".join(tolerances), "stepsize_controller=")
        for k in tolerances:
            deprecated(
                where, k, "stepsize_controller=diffrax.PIDController(rtol=, atol=)", stacklevel=4
            )
    if stepsize_controller is None:
        stepsize_controller = diffrax.PIDController(
            rtol=old.get("rtol", STABILITY_RTOL), atol=old.get("atol", STABILITY_ATOL)
        )
    solver = STABILITY_SOLVER() if solver is None else solver
    if isinstance(solver, RK4) or isinstance(stepsize_controller, diffrax.ConstantStepSize):
        raise ValueError(
            f"{where}: the lane solve is adaptive (its rates are fitted down to 1e-10): pass "
            "an adaptive solver (diffrax.Dopri8(), Tsit5(), Dopri5()) and a "
            "diffrax.PIDController"
        )
    solve = lane_solve(solver, stepsize_controller, None, where=where)
    require_default_controller(solve, where)
    out.update(method=solve.method, rtol=solve.rtol, atol=solve.atol)
    fields = old_fields(where, old, uses, "run", RunSettings, run)
    if fields:
        out.update({k: old.get(k, defaults[k]) for k in uses})
        return out
    out.update(run_fields(where, run, **defaults))
    return out


def run_fields(where: str, run: Any, **defaults: Any) -> dict[str, Any]:
    """The `RunSettings` fields a function `where` uses (the keys of `defaults`), each
    field left `None` in `run` (or `run=None`) the function's default; a field it does
    not use, set to other than its default, is a `ValueError`."""
    run = check_module("run", run, RunSettings)
    unset = RunSettings()
    for k in _RUN_FIELDS:
        if k not in defaults and getattr(run, k) != getattr(unset, k):
            raise ValueError(f"{where}: run.{k} is not used here (leave it at its default)")
    return {k: defaults[k] if getattr(run, k) is None else getattr(run, k) for k in defaults}


class OptimizerSettings(eqx.Module):
    """The optimiser of the gradient fits (`jf.fit_open_loop`, `jf.fit_imp`,
    `jf.fit_time_domain`: `optimizer=...`): Adam, then Levenberg-Marquardt. A field left
    `None` takes the fitting function's own default (its docstring says which).

    **Arguments:**

    - `steps`: Adam steps (an int >= 0).
    - `polish_steps`: Levenberg-Marquardt steps after Adam (an int >= 0).
    - `learning_rate`: Adam's step size (> 0).
    - `gtol`: gradient tolerance of the convergence test (> 0).
    - `patience`, `min_improvement` (`jf.worst_case_search`'s Adam only): stop early once
      no start has lowered its best surrogate by more than the fraction
      `min_improvement` (> 0) for `patience` (an int >= 1) steps in a row.

    A field the function does not use must stay `None` (a `ValueError` otherwise).
    """

    steps: int | None = eqx.field(static=True, default=None)
    polish_steps: int | None = eqx.field(static=True, default=None)
    learning_rate: Real | None = eqx.field(default=None, converter=_as_array)
    gtol: Real | None = eqx.field(default=None, converter=_as_array)
    patience: int | None = eqx.field(static=True, default=None)
    min_improvement: Real | None = eqx.field(default=None, converter=_as_array)

    def __check_init__(self):
        for name in ("steps", "polish_steps"):
            if getattr(self, name) is not None:
                _check_count(name, getattr(self, name), 0)
        if self.patience is not None:
            _check_count("patience", self.patience, 1)
        for name in ("learning_rate", "gtol", "min_improvement"):
            value = getattr(self, name)
            if value is not None and real_number(name, value) <= 0:
                raise ValueError(f"{name} must be > 0, got {value}")


def optimizer_settings(where: str, optimizer, old: dict, **defaults) -> tuple:
    """`steps`, `polish_steps`, `learning_rate`, `gtol` of a fitting function `where`:
    from `optimizer` (a `OptimizerSettings`, its `None` fields the function's `defaults`)
    or from the deprecated keywords `old` (each a `DeprecationWarning`). The values are
    returned as given: the function checks them with its own messages, as before."""
    fields = tuple(defaults)
    given = old_fields(where, old, fields, "optimizer", OptimizerSettings, optimizer)
    if given:
        return tuple(old.pop(k, defaults[k]) for k in fields)
    optimizer = check_module("optimizer", optimizer, OptimizerSettings)
    for f in dataclasses.fields(OptimizerSettings):
        if f.name not in fields and getattr(optimizer, f.name) is not None:
            raise ValueError(f"{where}: optimizer.{f.name} is not used here (leave it None)")
    return tuple(
        defaults[k] if getattr(optimizer, k) is None else plain(getattr(optimizer, k))
        for k in fields
    )


def renamed(where: str, kwargs: dict, old: str, new: str, value: Any, default: Any) -> Any:
    """The value of a renamed keyword: `kwargs[old]` (popped, with a `DeprecationWarning`
    naming `new`) if given, else `value`; both given is a `TypeError`."""
    if old not in kwargs:
        return value
    if value is not default and value != default:
        refuse_both(where, old, f"{new}=")
    deprecated(where, old, f"{new}=", stacklevel=4)
    return kwargs.pop(old)


class DecaySettings(eqx.Module):
    """How `jf.monte_carlo_stability` and `jf.worst_case_search` measure a sample's decay
    rates (`decay=...`).

    **Arguments:**

    - `sample_hz` (> 0): the solve's samples per second, each landed on by a step.
    - `floor`, `start_fraction` (in (0, 1)): the fit-window rule of `fit_decay_rate` (the
      identifier error's floor is scaled by `1 + w0^2`).
    - `threshold` (> 0): a sample meets Prop. 2 if its `|l|` rate >= `threshold min(lambda,
      nu)`.
    - `extend` (>= 1), `extensions` (an int >= 0): samples whose windows are cut short
      at `t1` are simulated again over `extend * t1`, up to `extensions` times.

    The search measures with `sample_hz` and `floor` (its check as the Monte Carlo
    does); its other fields must stay at their defaults there.
    """

    sample_hz: Real = eqx.field(default=DECAY["sample_hz"], converter=_as_array)
    floor: Real = eqx.field(default=DECAY["floor"], converter=_as_array)
    start_fraction: Real = eqx.field(default=DECAY["start_fraction"], converter=_as_array)
    threshold: Real = eqx.field(default=DECAY["threshold"], converter=_as_array)
    extend: Real = eqx.field(default=DECAY["extend"], converter=_as_array)
    extensions: int = eqx.field(static=True, default=DECAY["extensions"])

    def __check_init__(self):
        for name in ("sample_hz", "floor", "threshold"):
            if real_number(name, getattr(self, name)) <= 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if not 0 < real_number("start_fraction", self.start_fraction) < 1:
            raise ValueError(f"start_fraction must be in (0, 1), got {self.start_fraction}")
        if real_number("extend", self.extend) < 1:
            raise ValueError(f"extend must be >= 1, got {self.extend}")
        _check_count("extensions", self.extensions, 0)


def decay_settings(where: str, decay, old: dict, uses: tuple[str, ...]) -> dict[str, Any]:
    """The `DecaySettings` fields `uses` of `where` as Python numbers: from `decay` or
    from the deprecated keywords in `old` (popped, each a `DeprecationWarning`). A field
    the function does not use, set to other than its default, is a `ValueError`."""
    given = old_fields(where, old, DECAY, "decay", DecaySettings, decay)
    if given:
        values = {k: old.pop(k, DECAY[k]) for k in DECAY}
    else:
        decay = check_module("decay", decay, DecaySettings)
        values = {k: getattr(decay, k) for k in DECAY}
        values = {k: plain(v) for k, v in values.items()}
    for k in DECAY:
        if k not in uses and values[k] != DECAY[k]:
            raise ValueError(f"{where}: decay.{k} is not used here (leave it at its default)")
    return {k: values[k] for k in uses}


def _as_real(value: Any) -> Any:
    # Real numbers and sequences of them become float64 NumPy arrays; JAX arrays (and
    # tracers, under `jax.vmap`/`jax.jvp`) and anything else are kept as they are, for
    # `__check_init__` to name (a TypeError, not numpy's own error from the conversion).
    if value is None or isinstance(value, (str, bytes, bool, np.bool_, jax.Array)):
        return value
    try:
        v = np.asarray(value)
    except (TypeError, ValueError):
        return value
    return v.astype(np.float64) if v.dtype.kind in "iuf" else value


class InitialState(eqx.Module):
    """The initial state of a simulation (`jf.simulate`, `jf.sweep`,
    `jf.sweep_to_parquet`: `initial=...`).

    **Arguments:**

    - `theta0`: the identifier's initial parameter, read by its `initial_state`; `None`
      (default): the identifier's own default (`jf.AdaptiveIdentifier`: `theta_hat(0) =
      -(2 pi 0.1)^2`, i.e. 0.1 Hz; `jf.MultiSineIdentifier(n)`: the initial frequency
      guesses in Hz, `(n,)`). Shape: the identifier's `theta0_shape`; in a sweep also
      with a leading batch axis N.
    - `r_hat0`: the initial state estimate, `(2,)` (default zeros; in a sweep also
      `(N, 2)`); it must be zeros for an identifier without one.
    - `x0`, `x_ideal0`: the initial loop and ideal-loop states, `loop.num_states` entries
      each; `None` (default): zeros. `jf.simulate` only (a sweep starts its loops at
      rest: a `ValueError` otherwise).

    Each is a real array (a `TypeError` naming it otherwise); the shapes are checked by
    the function against its identifier and loop.
    """

    theta0: Any = eqx.field(default=None, converter=_as_real)
    r_hat0: Any = eqx.field(default=(0.0, 0.0), converter=_as_real)
    x0: Any = eqx.field(default=None, converter=_as_real)
    x_ideal0: Any = eqx.field(default=None, converter=_as_real)

    def __check_init__(self):
        from ._validation import check_real

        for name in INITIAL_FIELDS:
            value = getattr(self, name)
            if name == "theta0" and isinstance(value, (bool, np.bool_, str, bytes)):
                raise TypeError(f"theta0 must be a real number or array, got {value!r}")
            if value is not None or name == "r_hat0":
                check_real(name, value)


INITIAL_FIELDS = ("theta0", "r_hat0", "x0", "x_ideal0")


def initial_fields(where: str, initial, old: dict, uses: tuple[str, ...]) -> dict[str, Any]:
    """The `InitialState` fields `uses` of `where`: from `initial` (a `jf.InitialState`,
    `None` for the defaults) or from the deprecated keywords in `old` (popped, each a
    `DeprecationWarning` naming `initial=jf.InitialState(...)`), the old values as given
    (the function checks both spellings with the same messages). A field the function
    does not use, set, is a `ValueError`."""
    given = old_fields(where, old, uses, "initial", InitialState, initial)
    if given:
        unset = {f.name: f.default for f in dataclasses.fields(InitialState)}
        return {k: old.pop(k) if k in old else unset[k] for k in uses}
    initial = check_module("initial", initial, InitialState)
    for k in INITIAL_FIELDS:
        if k not in uses and getattr(initial, k) is not None:
            raise ValueError(
                f"{where}: initial.{k} is not used here (the loops start at rest: leave it None)"
            )
    return {k: getattr(initial, k) for k in uses}


class ParameterBox(eqx.Module):
    """The systems `jf.monte_carlo_stability` samples and `jf.worst_case_search` searches
    (`box=...`): the box of coordinates and the templates they are filled into.

    **Arguments:**

    - `ranges`: overrides of `DEFAULT_RANGES` (`jaxfish._stability.monte_carlo`; keys
      and meanings documented there), a dict of `(lo, hi)` pairs; `None` for a template
      coordinate drops it from the box (the template's own field is used).
    - `model`, `identifier`: the templates (default `jf.TrackingModel()`,
      `jf.AdaptiveIdentifier()`). Each sample is its template with the fields the box
      sets (`k1`..`tau`, `gamma`, `Am`, `Q`) replaced, so the static configuration and
      the other fields are kept. A coordinate the template has no field for is a
      `ValueError` (drop it with a `None` range); the identifier must estimate one sine.
    """

    ranges: Any = None
    model: Any = None
    identifier: Any = None

    def __check_init__(self):
        from ._stability.monte_carlo import check_ranges, check_templates

        check_templates(self.model, self.identifier, check_ranges(self.ranges))


BOX_FIELDS = ("ranges", "model", "identifier")


def box_fields(where: str, box, old: dict) -> tuple[Any, Any, Any]:
    """`ranges`, `model`, `identifier` of `where`: from `box` (a `jf.ParameterBox`,
    `None` for the defaults) or from the deprecated keywords in `old` (popped, each a
    `DeprecationWarning` naming `box=jf.ParameterBox(...)`), the old values as given."""
    given = old_fields(where, old, BOX_FIELDS, "box", ParameterBox, box)
    if given:
        return tuple(old.pop(k, None) for k in BOX_FIELDS)  # type: ignore[return-value]
    box = check_module("box", box, ParameterBox)
    return box.ranges, box.model, box.identifier


def _name_tuple(value: Any) -> Any:
    # A list of names is kept as a tuple (hashable, as static configuration must be).
    return tuple(value) if isinstance(value, list) else value


class SearchSettings(eqx.Module):
    """What `jf.worst_case_search` minimises, over which coordinates, from where
    (`search=...`).

    **Arguments:**

    - `objective`: `"rate"` (default: minimise the `|l|` decay rate), `"ratio"`
      (minimise it over `min(lambda, nu)`) or `"convergence_time"` (maximise the smoothed
      time outside the band). All keep `lambda >= 0.02` by a penalty.
    - `band` (in (0, 1)): the relative half-width of the `"convergence_time"`
      objective's band (the band of `convergence_time`, as `jf.MetricSettings.band`;
      default 0.02).
    - `names`: the box coordinates searched (keys of `DEFAULT_RANGES`; `None`, default:
      `SEARCH_NAMES` less any the box drops); the others keep the templates' values.
    - `n_starts`: random starts (an int >= 1, default 4), uniform in the inner 90% of
      the box; `init`: instead, a non-empty list of coordinate dicts (e.g. Monte Carlo
      samples' `row(i)`), whose unsearched coordinates are also kept.
    - `callback`: called as `callback(step, steps, best)` after every Adam step with the
      best surrogate so far (e.g. to show progress); `None` (default) for none.
    """

    objective: str = eqx.field(static=True, default="rate")
    band: Real = eqx.field(default=BAND, converter=_as_array)
    # `Any`: the checks below name a wrong type (the run-time type hook would not).
    names: Any = eqx.field(static=True, default=None, converter=_name_tuple)
    n_starts: Any = eqx.field(static=True, default=4)
    init: Any = None
    callback: Any = eqx.field(static=True, default=None)

    def __check_init__(self):
        from ._limits import MAX_STARTS

        if not isinstance(self.objective, str):
            raise TypeError(f"objective must be a str, got {self.objective!r}")
        if self.objective not in SEARCH_OBJECTIVES:
            raise ValueError(
                f"objective must be 'rate', 'ratio' or 'convergence_time', got {self.objective!r}"
            )
        band = real_number("band", self.band)
        if not 0 < band < 1:
            raise ValueError(f"band must be in (0, 1) (relative to the frequency), got {band}")
        if self.names is not None and (
            not isinstance(self.names, tuple) or not all(isinstance(k, str) for k in self.names)
        ):
            raise TypeError(f"names must be a tuple of str or None, got {self.names!r}")
        _check_count("n_starts", self.n_starts, 1, MAX_STARTS)
        if self.init is not None and (
            not isinstance(self.init, (list, tuple))
            or len(self.init) == 0
            or not all(isinstance(p, dict) for p in self.init)
        ):
            raise ValueError("init must be a non-empty list of coordinate dicts (or None)")
        if self.callback is not None and not callable(self.callback):
            raise TypeError(f"callback must be callable or None, got {self.callback!r}")


SEARCH_OBJECTIVES = ("rate", "ratio", "convergence_time")
SEARCH_FIELDS = ("objective", "band", "names", "n_starts", "init", "callback")

"""One vocabulary from `jf.simulate` to `jf.sweep` (issue 23): diffrax's solver objects and
step-size controllers, the option modules, `jf.sweep_to_parquet`, one name per idea, one
meaning of `convergence_time`, and the deprecated keywords (each warns, naming its
replacement, and gives bitwise the same results)."""

import warnings
from typing import Any

import diffrax
import jax
import numpy as np
import pandas as pd
import pytest

import jaxfish as jf
from jaxfish import _options
from jaxfish._simulate import convergence_unknown

MODEL, IDENT = jf.TrackingModel(), jf.AdaptiveIdentifier()
FREQS = np.array([0.3, 0.55, 0.9, 1.4])
QUIET = jf.RunSettings(progress=False)


def _fields(res):
    keys = ("x_final", "theta_hat_final", "gain", "phase_deg", "convergence_time", "status")
    return {k: np.asarray(getattr(res, k)) for k in keys} | {"num_steps": np.asarray(res.num_steps)}


def _assert_bitwise(a: dict, b: dict):
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def _deprecated(match, f, *args, **kwargs):
    with pytest.warns(DeprecationWarning, match=match) as record:
        out = f(*args, **kwargs)
    assert any(issubclass(w.category, DeprecationWarning) for w in record)
    return out


# -- solver= and stepsize_controller= ----------------------------------------------------


@pytest.mark.parametrize(
    "solver, method",
    [(diffrax.Tsit5(), "tsit5"), (diffrax.Dopri5(), "dopri5"), (diffrax.Dopri8(), "dopri8")],
)
def test_solver_objects_run_their_own_tableau(solver, method):
    """`solver=diffrax.X()` is bitwise the deprecated `method="x"`, and the methods differ
    from each other (so the mapping is not all one tableau)."""
    stim = jf.Sine(FREQS)
    ctrl = diffrax.PIDController(rtol=1e-7, atol=1e-7)
    new = jf.sweep(MODEL, IDENT, stim, t1=8.0, solver=solver, stepsize_controller=ctrl, run=QUIET)
    old = _deprecated(
        "method=",
        jf.sweep,
        MODEL,
        IDENT,
        stim,
        t1=8.0,
        method=method,
        rtol=1e-7,
        atol=1e-7,
        progress=False,
    )
    _assert_bitwise(_fields(new), _fields(old))
    assert _options.lane_solve(solver, ctrl, None, where="t").method == method
    other = "dopri8" if method != "dopri8" else "tsit5"
    steps = jf.sweep(
        MODEL, IDENT, stim, t1=8.0, solver=_options.solver_of(other), run=QUIET
    ).num_steps
    assert not np.array_equal(np.asarray(steps), np.asarray(new.num_steps))


def test_rk4_is_a_constant_step_solver():
    stim = jf.Sine(FREQS)
    new = jf.sweep(
        MODEL,
        IDENT,
        stim,
        t1=8.0,
        solver=jf.RK4(),
        stepsize_controller=diffrax.ConstantStepSize(),
        dt0=0.005,
        run=QUIET,
    )
    old = _deprecated("dt=", jf.sweep, MODEL, IDENT, stim, t1=8.0, method="rk4", dt=0.005,
                      progress=False)  # fmt: skip
    _assert_bitwise(_fields(new), _fields(old))
    # 8 s / 5 ms, fixed (the last step lands on t1 after rounding: one more, tiny)
    assert np.all(np.abs(np.asarray(new.num_steps) - 1600) <= 1)
    # jf.RK4 is the classical method for diffrax too: its solve of y' = -y at h = 0.1
    # matches the closed form to RK4's local error (h^5 / 120 per step).
    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(lambda t, y, a: -y), jf.RK4(), 0.0, 1.0, 0.1, 1.0,
        stepsize_controller=diffrax.ConstantStepSize(),
    )  # fmt: skip
    assert abs(float(sol.ys[-1]) - np.exp(-1.0)) < 1e-6  # type: ignore[index]
    with pytest.raises(ValueError, match="PIDController cannot control it"):
        pid = diffrax.PIDController(rtol=1e-6, atol=1e-6)
        jf.sweep(MODEL, IDENT, stim, t1=8.0, solver=jf.RK4(), stepsize_controller=pid, run=QUIET)
    with pytest.raises(ValueError, match="dt0"):
        jf.sweep(MODEL, IDENT, stim, t1=8.0, solver=jf.RK4(), run=QUIET)


@pytest.mark.parametrize("solver", [diffrax.Bosh3(), diffrax.Heun(), diffrax.Kvaerno5()])
def test_unsupported_solver_is_named(solver):
    with pytest.raises(TypeError, match=type(solver).__name__):
        jf.sweep(MODEL, IDENT, jf.Sine(0.5), t1=5.0, solver=solver, run=QUIET)


@pytest.mark.parametrize(
    "controller, field",
    [
        (diffrax.PIDController(rtol=1e-7, atol=1e-7, pcoeff=0.3, icoeff=0.3), "pcoeff"),
        (diffrax.PIDController(rtol=1e-7, atol=1e-7, dcoeff=0.1), "dcoeff"),
        (diffrax.PIDController(rtol=1e-7, atol=1e-7, icoeff=0.5), "icoeff"),
        (diffrax.PIDController(rtol=1e-7, atol=1e-7, dtmin=1e-6), "dtmin"),
        (diffrax.PIDController(rtol=1e-7, atol=1e-7, dtmax=0.1), "dtmax"),
        (diffrax.PIDController(rtol=1e-7, atol=1e-7, error_order=3), "error_order"),
        (
            diffrax.PIDController(rtol=1e-7, atol=1e-7, norm=lambda x: jax.numpy.max(x)),
            "norm",
        ),
        (diffrax.PIDController(rtol=1e-7, atol=1e-7, safety=1.5), "safety"),
        (diffrax.PIDController(rtol=1e-7, atol=1e-7, factormin=1.2), "factormin"),
        (diffrax.PIDController(rtol=1e-7, atol=1e-7, factormax=0.5), "factormax"),
    ],
)
def test_pid_controller_fields_are_checked(controller, field):
    for f in (jf.sweep, jf.monte_carlo_stability):
        args: tuple[Any, ...] = (MODEL, IDENT, jf.Sine(0.5)) if f is jf.sweep else (4,)
        kw: dict[str, Any] = dict(t1=5.0) if f is jf.sweep else dict(key=jax.random.key(0))
        with pytest.raises(ValueError, match=f"stepsize_controller.{field}"):
            f(*args, stepsize_controller=controller, **kw)


@pytest.mark.parametrize("field, value", [("safety", 0.7), ("factormin", 0.9), ("factormax", 1.2)])
def test_pid_controller_factors_reach_both_engines(field, value):
    """`safety`, `factormin`, `factormax` are the lane engines' run-time values: another
    value changes the steps, alike on both engines (the same statuses, step counts
    within a few, gains to the tolerance); the Monte Carlo's sampled solve refuses them."""
    stim = jf.Sine(FREQS)
    ctrl = diffrax.PIDController(rtol=1e-7, atol=1e-7, **{field: value})
    runs = {
        e: jf.sweep(MODEL, IDENT, stim, t1=10.0, stepsize_controller=ctrl,
                    run=jf.RunSettings(progress=False, engine=e))
        for e in ("native", "xla")
    }  # fmt: skip
    default = jf.sweep(MODEL, IDENT, stim, t1=10.0, run=QUIET)
    assert runs["native"].engine == "native"
    steps = {e: np.asarray(r.num_steps) + np.asarray(r.num_rejected) for e, r in runs.items()}
    assert not np.array_equal(steps["xla"], np.asarray(default.num_steps) + default.num_rejected)
    np.testing.assert_array_equal(runs["native"].status, runs["xla"].status)
    assert np.all(np.abs(steps["native"] - steps["xla"]) <= 3)
    np.testing.assert_allclose(runs["native"].gain, runs["xla"].gain, rtol=1e-5)
    np.testing.assert_allclose(runs["xla"].gain, default.gain, rtol=1e-5)
    with pytest.raises(ValueError, match=f"stepsize_controller.{field}"):
        jf.monte_carlo_stability(4, key=jax.random.key(0), stepsize_controller=ctrl)


def test_other_controllers_and_mixed_spellings_are_refused():
    clip = diffrax.ClipStepSizeController(
        diffrax.PIDController(rtol=1e-7, atol=1e-7), step_ts=[1.0]
    )
    with pytest.raises(TypeError, match="stepsize_controller"):
        jf.sweep(MODEL, IDENT, jf.Sine(0.5), t1=5.0, stepsize_controller=clip, run=QUIET)
    with pytest.raises(TypeError, match="not both"):
        jf.sweep(MODEL, IDENT, jf.Sine(0.5), t1=5.0, rtol=1e-6, solver=diffrax.Tsit5())
    with pytest.raises(TypeError, match="not both"):
        jf.sweep(MODEL, IDENT, jf.Sine(0.5), t1=5.0, progress=False, run=QUIET)
    with pytest.raises(TypeError, match="unexpected keyword argument 'rtoll'"):
        jf.sweep(MODEL, IDENT, jf.Sine(0.5), t1=5.0, rtoll=1e-6)


# -- the option modules --------------------------------------------------------------


@pytest.mark.parametrize(
    "cls, kwargs, err, match",
    [
        (jf.MetricSettings, dict(band=0.0), ValueError, "band"),
        (jf.MetricSettings, dict(band=1.5), ValueError, "band"),
        (jf.MetricSettings, dict(band="a"), TypeError, "band"),
        (jf.MetricSettings, dict(window_fraction=1.2), ValueError, "window_fraction"),
        (jf.MetricSettings, dict(divergence_bound=-1.0), ValueError, "divergence_bound"),
        (jf.MetricSettings, dict(divergence_bound=np.inf), ValueError, "divergence_bound"),
        (jf.RunSettings, dict(chunk_size=0), ValueError, "chunk_size"),
        (jf.RunSettings, dict(chunk_size=2.5), TypeError, "chunk_size"),
        (jf.RunSettings, dict(max_steps=0), ValueError, "max_steps"),
        (jf.RunSettings, dict(engine="gpu"), ValueError, "engine"),
        (jf.RunSettings, dict(dtype=np.int32), TypeError, "dtype"),
        (jf.RunSettings, dict(progress="yes"), TypeError, "progress"),
        (jf.RunSettings, dict(devices=[]), ValueError, "devices"),
        (jf.OptimizerSettings, dict(steps=-1), ValueError, "steps"),
        (jf.OptimizerSettings, dict(learning_rate=0.0), ValueError, "learning_rate"),
        (jf.OptimizerSettings, dict(gtol=np.nan), ValueError, "gtol"),
    ],
)
def test_option_modules_validate(cls, kwargs, err, match):
    with pytest.raises(err, match=match):
        cls(**kwargs)


def test_option_modules_are_equinox_modules_with_array_numbers():
    m = jf.MetricSettings(band=0.05)
    leaves = jax.tree_util.tree_leaves(m)
    assert [float(x) for x in leaves] == [0.05, 0.5, 1e6]  # the numbers are leaves
    assert jax.tree_util.tree_leaves(jf.RunSettings(chunk_size=8)) == []  # all static
    with pytest.raises(TypeError, match="metrics"):
        jf.sweep(MODEL, IDENT, jf.Sine(0.5), t1=5.0, metrics=dict(band=0.1))  # type: ignore[arg-type]


def test_metrics_and_run_settings_equal_the_old_keywords():
    stim = jf.Sine(FREQS)
    new = jf.sweep(
        MODEL,
        IDENT,
        stim,
        t1=10.0,
        metrics=jf.MetricSettings(band=0.05, window_fraction=0.4, divergence_bound=1e5),
        run=jf.RunSettings(chunk_size=2, progress=False, sort=False, max_steps=9000),
    )
    old = _deprecated(
        "band=", jf.sweep, MODEL, IDENT, stim, t1=10.0, band=0.05, window_fraction=0.4,
        divergence_bound=1e5, chunk_size=2, progress=False, sort=False,
        max_steps=9000,
    )  # fmt: skip
    assert new.engine == old.engine
    _assert_bitwise(_fields(new), _fields(old))


# -- sweep_to_parquet ------------------------------------------------------------------


def test_sweep_to_parquet_writes_what_sweep_returns(tmp_path):
    stim = jf.Sine(FREQS)
    kw: dict[str, Any] = dict(t1=8.0, run=jf.RunSettings(progress=False, chunk_size=2))
    res = jf.sweep(MODEL, IDENT, stim, **kw)
    path = jf.sweep_to_parquet(tmp_path / "store", MODEL, IDENT, stim, **kw)
    assert path == tmp_path / "store"
    disk: Any = pd.read_parquet(path).sort_values("index", ignore_index=True)
    mem = res.to_dataframe()
    pd.testing.assert_frame_equal(disk[mem.columns], mem, check_dtype=False, check_exact=True)
    # the deprecated collect=False: the same store, a DeprecationWarning
    again = _deprecated(
        "collect=", jf.sweep, MODEL, IDENT, stim, t1=8.0, out=tmp_path / "old", collect=False,
        progress=False, chunk_size=2,
    )  # fmt: skip
    old: Any = pd.read_parquet(again).sort_values("index", ignore_index=True)
    pd.testing.assert_frame_equal(old[mem.columns], mem, check_dtype=False, check_exact=True)
    with pytest.raises(TypeError, match="out"):
        jf.sweep_to_parquet(None, MODEL, IDENT, stim, **kw)  # type: ignore[arg-type]


# -- one meaning of convergence_time ---------------------------------------------------


def test_convergence_time_is_the_same_rule_in_simulate_and_sweep():
    """The same lanes: a converged one per frequency, one still outside its band at t1
    (inf in both) and one that entered less than a period before t1 (NaN in both); the
    times agree to the resolution of the two grids (the samples, the step ends)."""
    freqs = np.array([0.35, 0.55, 1.0, 1.88])  # 1.88 Hz enters its band < 1 period before t1
    t1 = 10.0
    res = jf.sweep(MODEL, IDENT, jf.Sine(freqs), t1=t1, run=QUIET)
    sample_hz = 200.0
    ts = np.linspace(0.0, t1, int(t1 * sample_hz) + 1)
    conv_sweep = np.asarray(res.convergence_time)
    h = t1 / np.asarray(res.num_steps)  # the mean step: the step-end grid's resolution
    for k, f in enumerate(freqs):
        traj = jf.simulate(MODEL, IDENT, jf.Sine(f), t1=t1, ts=ts)
        conv = float(traj.convergence_time())
        if np.isfinite(conv):
            assert abs(conv - conv_sweep[k]) <= 3 * h[k] + 1 / sample_hz, (f, conv, conv_sweep[k])
        else:
            assert np.isnan(conv) == np.isnan(conv_sweep[k]), (f, conv, conv_sweep[k])
    assert np.isnan(conv_sweep[-1]) and np.all(np.isfinite(conv_sweep[:-1]))
    # short runs: not yet in the band at t1 (inf) in both
    short = jf.sweep(MODEL, IDENT, jf.Sine(1.88), t1=6.0, run=QUIET)
    traj = jf.simulate(MODEL, IDENT, jf.Sine(1.88), t1=6.0)
    assert np.isinf(float(traj.convergence_time())) and np.isinf(float(short.convergence_time[0]))
    # the unknown rule: a time less than one slowest period before the end
    period = 1 / 0.5
    t = np.array([1.0, 7.9, 8.5, np.inf])
    np.testing.assert_array_equal(convergence_unknown(t, 10.0, period), [False, False, True, False])


# -- old keywords of simulate, the Monte Carlo, the search, the fits -----------------------


def test_simulate_old_tolerances_warn_and_match():
    stim = jf.Sine(0.7)
    new = jf.simulate(
        MODEL, IDENT, stim, t1=5.0, stepsize_controller=diffrax.PIDController(rtol=1e-6, atol=1e-9)
    )
    old = _deprecated("stepsize_controller", jf.simulate, MODEL, IDENT, stim, t1=5.0, rtol=1e-6,
                      atol=1e-9)  # fmt: skip
    np.testing.assert_array_equal(np.asarray(new.x), np.asarray(old.x))
    default = jf.simulate(MODEL, IDENT, stim, t1=5.0)
    tight = jf.simulate(
        MODEL, IDENT, stim, t1=5.0,
        stepsize_controller=diffrax.PIDController(
            rtol=_options.SIMULATE_RTOL, atol=_options.SIMULATE_ATOL
        ),
    )  # fmt: skip
    np.testing.assert_array_equal(np.asarray(default.x), np.asarray(tight.x))


def test_monte_carlo_old_keywords_warn_and_match():
    kw: dict[str, Any] = dict(key=jax.random.key(5), t1=20.0)
    new = jf.monte_carlo_stability(
        4,
        **kw,
        stepsize_controller=diffrax.PIDController(rtol=1e-9, atol=1e-11),
        run=jf.RunSettings(chunk_size=4, progress=False, max_steps=300_000),
    )
    old = _deprecated("rtol=", jf.monte_carlo_stability, 4, **kw, rtol=1e-9, atol=1e-11,
                      chunk_size=4, progress=False, max_steps=300_000)  # fmt: skip
    for k, v in new.metrics.items():
        np.testing.assert_array_equal(np.asarray(v), np.asarray(old.metrics[k]), err_msg=k)
    with pytest.raises(ValueError, match="run.engine is not used"):
        jf.monte_carlo_stability(4, **kw, run=jf.RunSettings(engine="xla"))
    with pytest.raises(ValueError, match="adaptive"):
        jf.monte_carlo_stability(4, **kw, solver=jf.RK4())


def test_renamed_names_warn_and_match():
    fit = _deprecated(
        "optimizer=", jf.fit_open_loop, jf.LIMBS_FREQ_HZ, _open_loop_data(), steps=40,
        polish_steps=5,
    )  # fmt: skip
    new = jf.fit_open_loop(
        jf.LIMBS_FREQ_HZ,
        _open_loop_data(),
        optimizer=jf.OptimizerSettings(steps=40, polish_steps=5),
    )
    np.testing.assert_array_equal(np.asarray(fit.params), np.asarray(new.params))
    with pytest.raises(TypeError, match="not both"):
        jf.fit_open_loop(jf.LIMBS_FREQ_HZ, _open_loop_data(), steps=4,
                         optimizer=jf.OptimizerSettings())  # fmt: skip
    z, trials = np.zeros(12), np.zeros((1, 50))
    rec = jf.LimbsRecord("f", 1.0, z, z + 0j, z, z, trials, trials)
    assert _deprecated("sample_hz", getattr, rec, "sample_rate_hz") == rec.sample_hz == 25.0
    with pytest.raises(DeprecationWarning, match="starts="):
        with warnings.catch_warnings():
            warnings.simplefilter("error", DeprecationWarning)
            jf.worst_case_search(key=jax.random.key(0), starts=2, steps=0)


# -- initial=, run= in simulate, box=, search= ---------------------------------------------


def _tree_bitwise(a, b):
    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    assert len(la) == len(lb)
    for x, y in zip(la, lb):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_simulate_initial_state_and_run_equal_the_old_keywords():
    stim = jf.Sine(0.7)
    x0 = np.linspace(-0.1, 0.1, 6)
    new = jf.simulate(
        MODEL,
        IDENT,
        stim,
        t1=4.0,
        initial=jf.InitialState(theta0=-5.0, r_hat0=(0.2, -0.1), x0=x0, x_ideal0=-x0),
        run=jf.RunSettings(max_steps=50_000, dtype=np.float32),
    )
    old = _deprecated(
        "initial=jf.InitialState", jf.simulate, MODEL, IDENT, stim, t1=4.0, theta0=-5.0,
        r_hat0=(0.2, -0.1), x0=x0, x_ideal0=-x0, max_steps=50_000, dtype=np.float32,
    )  # fmt: skip
    assert new.x.dtype == np.float32
    _tree_bitwise(new, old)
    # the initial state is used: another theta0 moves the trajectory
    other = jf.simulate(MODEL, IDENT, stim, t1=4.0, initial=jf.InitialState(theta0=-2.0))
    assert float(other.theta_hat[0]) == -2.0 and float(new.theta_hat[0]) == -5.0
    np.testing.assert_array_equal(np.asarray(new.x[0]), x0.astype(np.float32))
    with pytest.warns(DeprecationWarning, match=r"run=jf.RunSettings\(adjoint=\.\.\.\)"):
        jf.simulate(MODEL, IDENT, stim, t1=1.0, adjoint=diffrax.RecursiveCheckpointAdjoint())
    with pytest.raises(TypeError, match="not both"):
        jf.simulate(MODEL, IDENT, stim, t1=1.0, theta0=-1.0, initial=jf.InitialState())
    with pytest.raises(TypeError, match="not both"):
        jf.simulate(MODEL, IDENT, stim, t1=1.0, max_steps=10, run=jf.RunSettings())
    with pytest.raises(ValueError, match="run.chunk_size is not used"):
        jf.simulate(MODEL, IDENT, stim, t1=1.0, run=jf.RunSettings(chunk_size=4))
    with pytest.raises(TypeError, match="initial"):
        jf.simulate(MODEL, IDENT, stim, t1=1.0, initial=dict(theta0=-1.0))  # type: ignore[arg-type]


def test_simulate_forward_mode_through_run_adjoint():
    """`run=jf.RunSettings(adjoint=diffrax.ForwardMode())` reaches diffrax: `jax.jvp` in
    `theta0` (through `initial=`) runs and matches a central difference (fixed steps: the
    discretisation does not move with `theta0`)."""
    stim = jf.Sine(0.7)
    run = jf.RunSettings(adjoint=diffrax.ForwardMode())

    def x_end(theta0):
        traj = jf.simulate(
            MODEL, IDENT, stim, t1=2.0, ts=np.array([2.0]),
            initial=jf.InitialState(theta0=theta0), run=run, solver=diffrax.Tsit5(),
            stepsize_controller=diffrax.ConstantStepSize(), dt0=0.01,
        )  # fmt: skip
        return traj.x[-1, 0]

    _, tangent = jax.jvp(x_end, (-3.0,), (1.0,))
    h = 1e-4
    fd = (x_end(-3.0 + h) - x_end(-3.0 - h)) / (2 * h)
    np.testing.assert_allclose(float(tangent), float(fd), rtol=1e-4)


def test_sweep_initial_state_equals_the_old_keywords(tmp_path):
    stim = jf.Sine(FREQS)
    theta0 = -((2 * np.pi * np.array([0.2, 0.4, 0.6, 0.8])) ** 2)
    initial = jf.InitialState(theta0=theta0, r_hat0=(0.3, 0.0))
    new = jf.sweep(MODEL, IDENT, stim, t1=8.0, initial=initial, run=QUIET)
    old = _deprecated(
        "initial=", jf.sweep, MODEL, IDENT, stim, t1=8.0, theta0=theta0, r_hat0=(0.3, 0.0),
        run=QUIET,
    )  # fmt: skip
    _assert_bitwise(_fields(new), _fields(old))
    np.testing.assert_array_equal(np.asarray(new.inputs["theta0"]), theta0)
    path = jf.sweep_to_parquet(
        tmp_path / "s", MODEL, IDENT, stim, t1=8.0, initial=initial, run=QUIET
    )
    disk: Any = pd.read_parquet(path).sort_values("index", ignore_index=True)
    np.testing.assert_array_equal(disk["gain"].to_numpy(), np.asarray(new.gain))
    with pytest.raises(ValueError, match="initial.x0 is not used"):
        jf.sweep(MODEL, IDENT, stim, t1=8.0, initial=jf.InitialState(x0=np.zeros(6)), run=QUIET)
    with pytest.raises(ValueError, match="initial.x_ideal0 is not used"):
        jf.sweep_to_parquet(
            tmp_path / "t", MODEL, IDENT, stim, t1=8.0,
            initial=jf.InitialState(x_ideal0=np.zeros(6)), run=QUIET,
        )  # fmt: skip
    with pytest.raises(ValueError, match="run.adjoint is not used"):
        jf.sweep(
            MODEL, IDENT, stim, t1=8.0,
            run=jf.RunSettings(progress=False, adjoint=diffrax.ForwardMode()),
        )  # fmt: skip


@pytest.mark.parametrize(
    "cls, kwargs, err, match",
    [
        (jf.InitialState, dict(theta0="a"), TypeError, "theta0"),
        (jf.InitialState, dict(theta0=True), TypeError, "theta0"),
        (jf.InitialState, dict(r_hat0=(np.nan, 0.0)), ValueError, "r_hat0"),
        (jf.InitialState, dict(r_hat0=None), TypeError, "r_hat0"),
        (jf.InitialState, dict(x0=[1j, 0.0]), TypeError, "x0"),
        (jf.InitialState, dict(x_ideal0="zeros"), TypeError, "x_ideal0"),
        (jf.RunSettings, dict(adjoint="forward"), TypeError, "adjoint"),
        (jf.ParameterBox, dict(ranges=[(0, 1)]), TypeError, "ranges"),
        (jf.ParameterBox, dict(ranges={"k9": (0, 1)}), ValueError, "k9"),
        (jf.ParameterBox, dict(ranges={"k1": (2.0, 1.0)}), ValueError, "k1"),
        (jf.ParameterBox, dict(model="paper"), TypeError, "model"),
        (jf.ParameterBox, dict(identifier=jf.MultiSineIdentifier(2)), ValueError, "identifier"),
        (jf.SearchSettings, dict(objective="fast"), ValueError, "objective"),
        (jf.SearchSettings, dict(objective=1), TypeError, "objective"),
        (jf.SearchSettings, dict(band=1.0), ValueError, "band"),
        (jf.SearchSettings, dict(names="k1"), TypeError, "names"),
        (jf.SearchSettings, dict(n_starts=0), ValueError, "n_starts"),
        (jf.SearchSettings, dict(n_starts=2.0), TypeError, "n_starts"),
        (jf.SearchSettings, dict(init=[]), ValueError, "init"),
        (jf.SearchSettings, dict(init={"k1": 3.0}), ValueError, "init"),
        (jf.SearchSettings, dict(callback=3), TypeError, "callback"),
    ],
)
def test_new_option_modules_validate(cls, kwargs, err, match):
    with pytest.raises(err, match=match):
        cls(**kwargs)


def test_new_option_modules_are_equinox_modules_with_array_numbers():
    initial = jf.InitialState(theta0=-3, r_hat0=[1, 0])
    assert initial.theta0.dtype == np.float64 and initial.r_hat0.dtype == np.float64
    leaves = jax.tree_util.tree_leaves(initial)  # the numbers are leaves, None is no leaf
    assert [np.asarray(x).tolist() for x in leaves] == [-3.0, [1.0, 0.0]]
    search = jf.SearchSettings(names=["k1", "k2"], band=0.05)
    assert search.names == ("k1", "k2")  # static configuration, hashable
    assert [float(x) for x in jax.tree_util.tree_leaves(search)] == [0.05]
    hash(jf.RunSettings(adjoint=diffrax.ForwardMode()))


def test_monte_carlo_box_equals_the_old_keywords():
    kw: dict[str, Any] = dict(key=jax.random.key(5), t1=10.0, run=jf.RunSettings(progress=False))
    ranges = {"k1": (2.0, 3.0), "k4": None, "zeta": None}
    model = jf.TrackingModel(internal_model=jf.DampedOscillator(k4=2.0, zeta=0.2))
    ident = jf.AdaptiveIdentifier(gamma=300.0)
    box = jf.ParameterBox(ranges=ranges, model=model, identifier=ident)
    new = jf.monte_carlo_stability(4, box, **kw)
    old = _deprecated(
        "box=jf.ParameterBox", jf.monte_carlo_stability, 4, ranges=ranges, model=model,
        identifier=ident, **kw,
    )  # fmt: skip
    positional = _deprecated(
        r"box=jf.ParameterBox\(ranges=", jf.monte_carlo_stability, 4, ranges, model=model,
        identifier=ident, **kw,
    )  # fmt: skip
    _tree_bitwise(new, old)
    _tree_bitwise(new, positional)
    k1 = np.asarray(new.params["k1"])  # the box is used: k1 drawn from its range
    assert np.all((k1 >= 2.0) & (k1 <= 3.0)) and "k4" not in new.params
    with pytest.raises(TypeError, match="not both"):
        jf.monte_carlo_stability(4, box, model=model, **kw)
    with pytest.raises(TypeError, match="box"):
        jf.monte_carlo_stability(4, "paper", **kw)  # type: ignore[arg-type]


def test_search_modules_equal_the_old_keywords():
    kw: dict[str, Any] = dict(key=jax.random.key(0), t1=8.0)
    model = jf.TrackingModel(pade_order=4)
    seen = []
    new = jf.worst_case_search(
        **kw,
        box=jf.ParameterBox(model=model),
        search=jf.SearchSettings(
            objective="convergence_time",
            band=0.03,
            names=("k1", "gamma"),
            n_starts=1,
            callback=lambda *a: seen.append(a),
        ),
        optimizer=jf.OptimizerSettings(steps=1),
    )
    assert [a[:2] for a in seen] == [(0, 1), (1, 1)]
    old = _deprecated(
        "search=jf.SearchSettings", jf.worst_case_search, **kw, model=model,
        objective="convergence_time", metrics=jf.MetricSettings(band=0.03),
        names=("k1", "gamma"), starts=1, steps=1,
    )  # fmt: skip
    _tree_bitwise(new, old)
    assert new.names == ("k1", "gamma") and new.objective == "convergence_time"
    with pytest.raises(TypeError, match="not both"):
        jf.worst_case_search(**kw, objective="rate", search=jf.SearchSettings())
    with pytest.raises(TypeError, match="not both"):
        jf.worst_case_search(**kw, band=0.1, metrics=jf.MetricSettings(band=0.1))
    with pytest.raises(TypeError, match="search"):
        jf.worst_case_search(**kw, search=dict(objective="rate"))  # type: ignore[arg-type]


def _open_loop_data():
    s = 2j * np.pi * jf.LIMBS_FREQ_HZ
    cp = (2.0 * s + 4.0) / (s * (s + 1.5)) * np.exp(-0.12 * s)
    rng = np.random.default_rng(1)
    return cp[None] * np.exp(0.05 * rng.normal(size=(3, s.size)))


def test_public_functions_take_at_most_ten_parameters():
    """Issue 23: no public function wider than about 10 parameters (counting
    `**deprecated_keywords`). The ones still wider are listed with their counts (so none
    grows unnoticed): `simulate`, `sweep` and `sweep_to_parquet` (11: the system, `t1`,
    diffrax's `solver=`, `stepsize_controller=`, `dt0=`, and `ts`/`metrics=`, `initial=`,
    `run=`; `out` for the store); `fit_sum_of_sines_model` (its data, model and starts;
    11 with `optimizer=` and `run=`)."""
    import inspect

    wide = {}
    for name in jf.__all__:
        obj = getattr(jf, name)
        if inspect.isfunction(obj):
            n = len(inspect.signature(obj).parameters)
            if n > 10:
                wide[name] = n
    assert wide == {
        "sweep": 11,
        "sweep_to_parquet": 11,
        "simulate": 11,
        "fit_sum_of_sines_model": 11,
    }

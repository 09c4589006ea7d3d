"""The Monte Carlo layer over Props. 1-2: sampling, rate fits, resume, worst-case search."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import assert_allclose
from reference import reference_P
from scipy.integrate import solve_ivp

import jaxfish as jf
from jaxfish._cli.stability_figures import convergence_figure, rate_scatter_figure
from jaxfish._cli.stability_reports import counterexample_reports, search_report
from jaxfish._stability import monte_carlo as _monte_carlo
from jaxfish._stability.floquet import identifier_floquet_rate
from jaxfish._stability.monte_carlo import (
    DEFAULT_RANGES,
    monte_carlo_stability,
    sample_modules,
    sample_parameters,
    series_of,
)
from jaxfish._stability.monte_carlo_result import fit_decay_rate, two_mode_rate
from jaxfish._stability.worst_case import window_rate, worst_case_search

RUN = dict(
    n=8,
    t1=30.0,
    chunk_size=8,
    extend=2.0,
    extensions=1,
    progress=False,
    ranges={"amplitude": (0.8, 2.0)},
)


@pytest.fixture(scope="module")
def mc_out(tmp_path_factory):
    return tmp_path_factory.mktemp("mc")


@pytest.fixture(scope="module")
def mc(mc_out):
    return monte_carlo_stability(key=jax.random.key(7), out=str(mc_out), **RUN)


def test_fit_decay_rate_on_known_signals():
    t = np.linspace(0, 60, 1201)
    # Oscillating decay down to a floor of rounding noise: the envelope fit is unbiased.
    v = np.exp(-0.3 * t) * (1.5 + np.cos(2.1 * t)) + 1e-14
    rate, t0, t1, clean = fit_decay_rate(t, v, floor=1e-10)
    assert clean and 14 < t0 < 17 and t1 == 60.0  # from 1e-2 of the max to the end
    assert_allclose(rate, 0.3, rtol=0.01, atol=0)
    # Too slow for a clean window: fallback over the second half.
    rate, t0, _, clean = fit_decay_rate(t, np.exp(-0.02 * t), floor=1e-10)
    assert not clean and t0 == 30.0
    assert_allclose(rate, 0.02, rtol=1e-6, atol=0)
    # Growth is measured as a negative rate (envelope staircase: bias ~ period / window).
    rate, *_ = fit_decay_rate(t, np.exp(0.1 * t) * (2 + np.sin(3 * t)), floor=1e-10)
    assert_allclose(rate, -0.1, rtol=0.02, atol=0)
    # The resonant two-mode response is slower than min(lam, nu) over a finite window.
    assert two_mode_rate(0.2, 0.2, 10.0, 60.0) < 0.2 - 1.0 / 60


def test_window_rate_in_jax_matches_numpy(mc):
    res = mc
    ts = np.linspace(0.0, RUN["t1"], int(20 * RUN["t1"]) + 1)
    w0 = np.asarray(res.metrics["omega0"])
    for i in range(3):
        s = {k: np.asarray(v)[i] for k, v in res.params.items()}
        model, ident, stim = sample_modules(s)
        series = series_of(
            model,
            ident,
            stim,
            s["theta0"],
            s["r_hat0"],
            ts=ts,
            t1=RUN["t1"],
            rtol=1e-10,
            atol=1e-12,
            max_steps=400_000,
        )
        for name, floor in (("l_norm", 1e-10), ("id_err", 1e-10 * (1 + w0[i] ** 2))):
            v = np.asarray(series[name])
            ref = fit_decay_rate(ts, v, floor=floor)[0]
            assert_allclose(window_rate(ts, v, floor), ref, rtol=1e-9, atol=1e-12)


def test_sampling_is_reproducible_prefix_stable_and_in_range():
    key = jax.random.key(3)
    a, b = sample_parameters(64, key=key), sample_parameters(300, key=key)
    for k in a:
        assert_allclose(a[k], b[k][:64], rtol=0, atol=0, err_msg=k)
    # Sample i is drawn from fold_in(key, i) split once per quantity, independently.
    names = list(DEFAULT_RANGES)[:-1] + ["u1", "u2"]
    keys = jax.random.split(jax.random.fold_in(key, 280), len(names))
    lo, hi = DEFAULT_RANGES["k4"]
    k4 = jax.random.uniform(keys[names.index("k4")], (), minval=lo, maxval=hi)
    assert_allclose(b["k4"][280], k4, rtol=0, atol=0)
    c = sample_parameters(64, key=jax.random.key(4))
    assert not np.allclose(a["k4"], c["k4"])
    for k, (lo, hi) in DEFAULT_RANGES.items():
        if k in b:
            assert lo <= b[k].min() and b[k].max() <= hi, k
    assert (b["theta0"] > 0).any() and (b["theta0"] < 0).any()
    assert np.all(np.linalg.eigvals(b["Am"]).real < 0)
    assert np.all(np.linalg.eigvalsh(b["Q"]) > 0)
    # r_hat0 starts "a few amplitudes" from r(0).
    r0 = b["amplitude"] * np.sin(b["phase"])
    assert np.median(np.abs(b["r_hat0"][:, 0] - r0) / b["amplitude"]) > 0.5


@pytest.mark.parametrize(
    "kwargs,err,match",
    [
        (dict(ranges={"k9": (0, 1)}), ValueError, "unknown range"),
        (dict(ranges={"tau": (-0.1, 0.2)}), ValueError, "tau"),
        (dict(ranges={"k4": (3.0, 1.0)}), ValueError, "k4"),
        (dict(ranges={"gamma": 5.0}), ValueError, "gamma"),
        (dict(n=0), ValueError, "n must"),
        (dict(t1=-1.0), ValueError, "t1"),
        (dict(key=0), TypeError, "key"),
        (dict(t1="60"), TypeError, "t1"),
        (dict(rtol=np.nan), ValueError, "rtol"),
        (dict(max_steps=0), ValueError, "max_steps"),
        (dict(max_steps=1.5), TypeError, "max_steps"),
        (dict(max_steps=2**31), ValueError, "max_steps"),
        (dict(chunk_size=0), ValueError, "chunk_size"),
        (dict(threshold=np.inf), ValueError, "threshold"),
        (dict(extend=0.5), ValueError, "extend"),
        (dict(devices=[]), ValueError, "devices"),
        (dict(devices=["cpu"]), TypeError, "devices"),
        (dict(progress="yes"), TypeError, "progress"),
    ],
)
def test_monte_carlo_rejects_bad_input(kwargs, err, match):
    args = dict(key=jax.random.key(0), n=4, progress=False)
    args.update(kwargs)
    with pytest.raises(err, match=match):
        monte_carlo_stability(**args)


def test_keys_are_keyword_only_and_required():
    # A positional key would silently become `n` or a range: refused by the signature.
    with pytest.raises(TypeError):
        monte_carlo_stability(  # type: ignore[misc]
            jax.random.key(0), 4, run=jf.RunSettings(progress=False)
        )
    with pytest.raises(TypeError, match="key"):
        monte_carlo_stability(4, run=jf.RunSettings(progress=False))  # type: ignore[call-arg]
    with pytest.raises(TypeError):
        worst_case_search(jax.random.key(0), optimizer=jf.OptimizerSettings(steps=1))  # type: ignore[misc]  # noqa: E501
    with pytest.raises(TypeError, match="key"):
        worst_case_search(optimizer=jf.OptimizerSettings(steps=1))  # type: ignore[call-arg]


def test_floquet_rate_matches_scipy_monodromy():
    rng = np.random.default_rng(5)
    for _ in range(3):
        am = np.array([[-rng.uniform(1, 8), 1.0], [-rng.uniform(0, 16), -rng.uniform(1, 8)]])
        q = np.diag(rng.uniform(0.5, 2, 2))
        gamma, f, amp, phi = (
            rng.uniform(50, 400),
            rng.uniform(0.1, 2.05),
            rng.uniform(0.3, 2),
            rng.uniform(0, 6),
        )
        p, w = reference_P(am, q), 2 * np.pi * f

        def rhs(t, y):
            r1 = amp * np.sin(w * t + phi)
            a = np.array(
                [
                    [am[0, 0], am[0, 1], 0],
                    [am[1, 0], am[1, 1], r1],
                    [-gamma * r1 * p[0, 1], -gamma * r1 * p[1, 1], 0],
                ]
            )
            return (a @ y.reshape(3, 3)).ravel()

        period = 2 * np.pi / w
        sol = solve_ivp(
            rhs, (0, period), np.eye(3).ravel(), method="DOP853", rtol=1e-12, atol=1e-14
        )
        rho = np.abs(np.linalg.eigvals(sol.y[:, -1].reshape(3, 3))).max()
        nu = identifier_floquet_rate(jf.AdaptiveIdentifier(am, q, gamma), jf.Sine(f, amp, phi))
        assert_allclose(nu, -np.log(rho) / period, rtol=1e-6, atol=1e-8)


def test_monte_carlo_matches_direct_simulation_and_floquet(mc):
    res = mc
    m = {k: np.asarray(v) for k, v in res.metrics.items()}
    assert m["finite"].all()
    # nu from the fits agrees with the exact Floquet rate.
    assert_allclose(m["nu"], m["nu_floquet"], rtol=0.03, atol=0)
    # One sample again, directly (no vmap, no sharding), measured independently.
    i = int(np.argmax(m["lam"]))
    s = {k: np.asarray(v)[i] for k, v in res.params.items()}
    model, ident, stim = sample_modules({k: v[None] for k, v in s.items()})
    one = jax.tree_util.tree_map(lambda x: x[0], (model, ident, stim))
    duration = float(m["t1_used"][i])
    ts = np.linspace(0, duration, int(20 * duration) + 1)
    traj = jf.simulate(
        *one,
        t1=duration,
        ts=ts,
        initial=jf.InitialState(theta0=float(s["theta0"]), r_hat0=s["r_hat0"]),
        rtol=1e-11,
        atol=1e-13,
    )
    rate, *_ = fit_decay_rate(ts, np.linalg.norm(np.asarray(traj.l), axis=1))
    assert_allclose(m["rate_l"][i], rate, rtol=1e-3, atol=0)
    lam = -float(jf.spectral_abscissa(one[0], 2 * np.pi * float(s["freq_hz"])))
    assert_allclose(m["lam"][i], lam, rtol=0, atol=1e-10)
    summary = res.summary()
    assert summary["n"] == RUN["n"] and summary["failed"] == []
    assert summary["fraction_meeting"] == np.mean(m["meets"][m["hurwitz"]])
    assert res.counterexamples().tolist() == np.flatnonzero(m["counterexample"]).tolist()
    reports = counterexample_reports(res) + counterexample_reports(res, before_extension=True)
    assert all(r["reason"] for r in reports)
    json.dumps(reports)


def test_monte_carlo_resumes_from_out(mc, mc_out, monkeypatch):
    assert any((mc_out / "rates").glob("chunk-*.parquet"))

    def boom(*args, **kwargs):
        raise AssertionError("a finished chunk was recomputed")

    monkeypatch.setattr(_monte_carlo, "_simulate_chunk", boom)
    again = monte_carlo_stability(key=jax.random.key(7), out=str(mc_out), **RUN)
    for k in ("rate_l", "nu", "lam", "convergence_time", "t1_used"):
        assert_allclose(again.metrics[k], mc.metrics[k], rtol=0, atol=0, err_msg=k)
    with pytest.raises(ValueError, match="different"):
        monte_carlo_stability(key=jax.random.key(8), out=str(mc_out), **RUN)


def test_monte_carlo_figures_and_csv(mc, tmp_path):
    res = mc
    for fig in (
        rate_scatter_figure(res, tmp_path / "a.png"),
        convergence_figure(res, tmp_path / "b.png"),
    ):
        assert fig.read_bytes()[:4] == b"\x89PNG"
    path = res.to_csv(tmp_path / "samples.csv")
    rows = open(path).read().splitlines()
    assert len(rows) == RUN["n"] + 1 and "Am_01" in rows[0] and "rate_l" in rows[0]


@pytest.mark.slow
def test_worst_case_search_improves_and_is_checked():
    found = worst_case_search(
        key=jax.random.key(2),
        search=jf.SearchSettings(
            objective="rate", names=("k4", "zeta", "gamma", "amplitude"), n_starts=2
        ),
        optimizer=jf.OptimizerSettings(steps=4),
        t1=30.0,
    )
    i = int(found.best_start)
    assert float(found.best_loss[i]) <= float(np.min(found.initial_loss))
    assert found.history.shape == (5, 2) and found.params.shape == (2, 4)
    # The surrogate is the Monte Carlo measurement: the direct check reproduces it (unless
    # the check needed a longer run for a clean window).
    check = found.check
    assert float(check.horizons[0]) == 30.0 and float(check.lam) > 0.02  # no penalty
    assert_allclose(check.horizon_rate_l[0], found.best_loss[i], rtol=1e-6, atol=0)
    assert np.isfinite(check.ratio)
    # The best point's searched coordinates are the ones the check simulated.
    for j, k in enumerate(found.names):
        assert float(found.point[k]) == float(found.best_params[j])
    json.dumps(search_report(found, {}))


def test_adam_stops_early_once_no_start_improves():
    """Patience: a surrogate that stops improving ends the search `patience` steps later;
    without patience every step runs (a python loop over a quadratic is the reference)."""
    from jaxfish._stability.worst_case import _adam

    target = np.array([0.3, -0.2])

    def evaluate(u):
        u = np.asarray(u)
        # Improves until u reaches the plateau |u - target| < 0.5, then is flat there.
        d = np.maximum(np.sum((u - target) ** 2, axis=1), 0.25)
        return d, np.where(d[:, None] > 0.25, 2 * (u - target), 0.0)

    u0 = jnp.asarray(np.array([[3.0, 3.0], [-3.0, 2.0]]))
    args = (evaluate, u0, 40, 0.2)
    _, best, _, history = _adam(*args, (None, 1e-3))
    assert len(history) == 41
    _, best_early, step, early = _adam(*args, (3, 1e-3))
    k = len(early)
    assert k < 41 and early == history[:k]  # the same path, cut short
    assert_allclose(best_early, np.min(history[:k], axis=0), rtol=0, atol=0)
    # Stopped because the last 3 steps gained less than 0.1% on every start's best.
    runs = np.minimum.accumulate(np.asarray(history[:k]), axis=0)
    assert np.all(runs[-4] - runs[-1] <= 1e-3 * 3 * np.abs(runs[-1]))
    assert np.any(runs[-5] - runs[-4] > 1e-3 * np.abs(runs[-4]))


@pytest.mark.slow
def test_search_gradient_is_reverse_mode_through_diffrax():
    """The search's finite differences on the lane solve against `jax.grad` through
    `jf.simulate` (diffrax's Dopri8, reverse mode) of the same surrogate, window held fixed
    (`window_rate` chooses it on stop-gradient values): a different solver and a
    different derivative."""
    import diffrax

    from jaxfish._frequency import closed_loop_matrix
    from jaxfish._stability.monte_carlo import (
        check_ranges,
        check_templates,
        complete_sample,
        series_of_trajectory,
    )
    from jaxfish._stability.worst_case import _evaluator, default_point

    names = ("k1", "k4", "zeta", "gamma", "freq_hz")
    box = check_ranges(None)
    lo = jnp.array([box[k][0] for k in names])
    hi = jnp.array([box[k][1] for k in names])
    base = default_point()
    settings = dict(
        t1=30.0, sample_hz=20.0, rtol=1e-10, atol=1e-12, max_steps=100_000, floor=1e-10, band=0.02
    )
    templates = check_templates(None, None, box)
    u0 = np.array([[0.3, -0.2, 0.5, 0.1, -0.4]])
    loss, grad = _evaluator(
        names, lo, hi, [base], "rate", templates, settings, tuple(jax.devices()), 16
    )(u0)
    ts = jnp.linspace(0.0, 30.0, 601)

    def reference(u):
        c = {k: jnp.asarray(v) for k, v in base.items()}
        c.update({k: lo[i] + (hi[i] - lo[i]) * jax.nn.sigmoid(u[i]) for i, k in enumerate(names)})
        s = complete_sample(c)
        model, ident, stim = sample_modules(s)
        traj = jf.simulate(
            model,
            ident,
            stim,
            t1=30.0,
            ts=ts,
            initial=jf.InitialState(theta0=s["theta0"], r_hat0=s["r_hat0"]),
            solver=diffrax.Dopri8(),
            stepsize_controller=diffrax.PIDController(rtol=1e-10, atol=1e-12),
            run=jf.RunSettings(max_steps=100_000),
        )
        w0 = 2 * jnp.pi * s["freq_hz"]
        lam = -jnp.max(jnp.linalg.eigvals(closed_loop_matrix(model, w0)).real)
        l_norm = series_of_trajectory(traj, stim)["l_norm"]
        return window_rate(ts, l_norm, 1e-10) + 100.0 * jax.nn.relu(0.02 - lam)

    value, ref = jax.jit(jax.value_and_grad(reference))(jnp.asarray(u0[0]))
    assert_allclose(loss[0], value, rtol=1e-6, atol=0)
    assert_allclose(grad[0], ref, rtol=1e-2, atol=1e-3 * float(jnp.max(jnp.abs(ref))))


def test_failed_samples_have_a_status_nan_measurements_and_the_same_table_on_disk(
    mc, tmp_path, monkeypatch
):
    """A step budget that the slower half of `mc`'s samples exceed: those are `MAX_STEPS`
    (`jf.SweepStatus`), `finite = False`, NaN in every measurement of their solve, and
    in no statistic; the others are `mc`'s own, bitwise (a budget they stay within
    changes nothing). The chunks on disk (`out=`) hold the same status and metrics, and
    a resume from them gives the same result."""
    m = {k: np.asarray(v) for k, v in mc.metrics.items()}
    assert (m["status"] == jf.SweepStatus.OK).all() and m["status"].dtype == np.int32
    base = m["t1_used"] == RUN["t1"]  # not extended: one solve of t1, its steps known
    budget = int(np.median(m["num_steps"][base]))
    run = dict(RUN, max_steps=budget)
    res = monte_carlo_stability(key=jax.random.key(7), out=str(tmp_path), **run)
    r = {k: np.asarray(v) for k, v in res.metrics.items()}
    failed = r["status"] != jf.SweepStatus.OK
    assert failed.any() and not failed.all()
    assert (r["status"][failed] == jf.SweepStatus.MAX_STEPS).all()
    assert np.array_equal(r["finite"], ~failed)
    # Failed where `mc`'s solve took more steps than the budget, and only there.
    assert np.array_equal(failed[base], m["num_steps"][base] > budget)
    assert (r["num_steps"][failed] == budget).all()
    solve_measured = (
        "nu", "rate_l", "nu_t0", "nu_t1", "l_t0", "l_t1", "ratio", "predicted",
        "convergence_time", "theta_hat_max", "x_growth", "theta_error_in_window",
    )  # fmt: skip
    for k in solve_measured:
        assert np.isnan(r[k][failed]).all(), k
    assert not (r["meets"] | r["counterexample"] | r["nu_clean"] | r["l_clean"])[failed].any()
    summary = res.summary()
    assert summary["failed"] == np.flatnonzero(failed).tolist()
    assert summary["n_finite"] == int((~failed).sum())
    same = ~failed & base & (r["t1_used"] == RUN["t1"])
    assert same.any()
    for k in ("rate_l", "nu", "num_steps", "convergence_time", "lam"):
        assert np.array_equal(r[k][same], m[k][same]), k
    # On disk: the chunks' status and metrics are the result's, row for row.
    import pyarrow.parquet as pq

    table = pq.read_table(tmp_path / "rates").to_pandas().sort_values("index")
    assert table["status"].dtype == np.int32
    assert np.array_equal(table["index"].to_numpy(), np.arange(RUN["n"]))
    extended = r["t1_used"] > RUN["t1"]
    on_disk = table["status"].to_numpy()
    assert np.array_equal(on_disk[~extended], r["status"][~extended])
    assert list(table["status_name"][failed & ~extended]) == ["MAX_STEPS"] * int(
        (failed & ~extended).sum()
    )
    row = res.row(int(np.flatnonzero(failed)[0]))
    assert row["status"] == int(jf.SweepStatus.MAX_STEPS) and isinstance(row["status"], int)

    def boom(*args, **kwargs):
        raise AssertionError("a finished chunk was recomputed")

    monkeypatch.setattr(_monte_carlo, "_simulate_chunk", boom)
    again = monte_carlo_stability(key=jax.random.key(7), out=str(tmp_path), **run)
    for k, v in again.metrics.items():
        assert np.array_equal(np.asarray(v), r[k], equal_nan=r[k].dtype.kind == "f"), k

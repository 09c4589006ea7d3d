"""Hostile inputs, third round (issue 21, items 3, 5 and 7).

Each case asserts the exception type and that the message names the argument (or the
axes and the size), or checks the correct result against an independent reference.
Cases per class (counted by `test_case_counts`):

- `sizes` (item 3, bounded resources, never an abort): 29
- `pade` (item 5, orders that cannot be integrated, and the verified boundary): 6
- `rk4` (item 5, a stable but inaccurate fixed step): 2
- `lock` (item 5, a `.lock` that is a directory): 1
- `keys` (item 5, an array of PRNG keys where one is expected): 6
- `scale` (item 5, responses of 1e-300 and 1e300 to the scale-invariant fits): 7
- `loewner` (item 5, samples that are not conjugate consistent): 1
- `forward` (item 7, forward-mode differentiation through `simulate`): 3

Total: 55.
"""

import cmath
import math
import re
import warnings

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxfish as jf
import jaxfish._limits as limits
import jaxfish._stability.maps as maps
from jaxfish._pade import MAX_ORDER
from jaxfish._simulate import MAX_SAMPLES
from jaxfish._sweep.runge_kutta import MAX_STEPS_LIMIT

BIG = 10**5
KEY = jax.random.key(0)
_TRIALS = np.sin(np.linspace(0, 2 * np.pi, 16, endpoint=False))[None].repeat(2, 0)
FREQ_HZ = np.array([0.05, 0.1, 0.15, 0.25, 0.35, 0.55, 0.85, 1.15, 1.55, 2.05])


def _lin(n, lo=0.5, hi=2.0):
    return np.linspace(lo, hi, n)


# --- sizes: every size refused before anything is allocated -----------------------------

_K1_COL = jf.TrackingModel(k1=np.full((BIG, 1), 3.0))
_OMEGA_ROW = np.full(BIG, 2.0)

SIZE_CASES = {
    "map-2-axes": (
        lambda: jf.stability_map(freq_hz=_lin(BIG), k4=_lin(BIG)),
        ["freq_hz (100,000)", "k4 (100,000)"],
    ),
    "map-3-axes": (
        lambda: jf.stability_map(freq_hz=_lin(3000), zeta=_lin(3000), k1=_lin(3000)),
        ["freq_hz (3,000)", "zeta (3,000)", "k1 (3,000)"],
    ),
    "map-multi-oscillator": (
        lambda: jf.stability_map(
            jf.TrackingModel(internal_model=jf.MultiOscillator(2, 1.0, 0.1)),
            freq_hz_1=_lin(BIG),
            freq_hz_2=_lin(BIG),
        ),
        ["freq_hz_1", "freq_hz_2"],
    ),
    "abscissa-batched-broadcast": (
        lambda: jf.spectral_abscissa_batched(_K1_COL, _OMEGA_ROW),
        ["spectral_abscissa_batched", "axis 0 (100,000)", "axis 1 (100,000)"],
    ),
    "frequency-response-broadcast": (
        lambda: jf.frequency_response(jf.TrackingModel(k1=np.full(BIG, 3.0)), _lin(BIG)[:, None]),
        ["freq_hz", "100,000"],
    ),
    "frequency-response-tuned-broadcast": (
        lambda: jf.frequency_response(jf.TrackingModel(), _lin(BIG)[:, None], tuned_hz=_lin(BIG)),
        ["tuned_hz", "100,000"],
    ),
    "closed-loop-matrix-broadcast": (
        lambda: jf.closed_loop_matrix(_K1_COL, _OMEGA_ROW),
        ["omega", "100,000"],
    ),
    "spectral-abscissa-broadcast": (
        lambda: jf.spectral_abscissa(_K1_COL, _OMEGA_ROW),
        ["omega", "100,000"],
    ),
    "grid-2-axes": (
        lambda: jf.grid(freq_hz=_lin(BIG), k4=_lin(BIG)),
        ["grid", "freq_hz (100,000)", "k4 (100,000)"],
    ),
    "grid-4-axes": (
        lambda: jf.grid(freq_hz=_lin(300), k4=_lin(300), zeta=_lin(300, 0.1, 0.9), k1=_lin(300)),
        ["freq_hz (300)", "k4 (300)", "zeta (300)", "k1 (300)"],
    ),
    "mc-n": (lambda: jf.monte_carlo_stability(10**12, key=KEY), ["n (1,000,000,000,000)"]),
    "mc-horizon": (
        lambda: jf.monte_carlo_stability(4, key=KEY, t1=1e15, run=jf.RunSettings(progress=False)),
        ["sample_hz * t1"],
    ),
    "mc-extensions": (
        lambda: jf.monte_carlo_stability(
            4, key=KEY, extensions=10**6, run=jf.RunSettings(progress=False)
        ),
        ["extensions"],
    ),
    "mc-extend-overflow": (
        lambda: jf.monte_carlo_stability(
            4, key=KEY, extend=1e300, extensions=16, run=jf.RunSettings(progress=False)
        ),
        ["extend**extensions"],
    ),
    "wc-starts": (
        lambda: jf.worst_case_search(key=KEY, search=jf.SearchSettings(n_starts=10**9)),
        ["starts"],
    ),
    "wc-steps": (
        lambda: jf.worst_case_search(key=KEY, optimizer=jf.OptimizerSettings(steps=10**12)),
        ["steps"],
    ),
    "wc-init": (
        lambda: jf.worst_case_search(
            key=KEY, search=jf.SearchSettings(init=[{}] * (limits.MAX_STARTS + 1))
        ),
        ["init", str(limits.MAX_STARTS)],
    ),
    "wc-horizon": (lambda: jf.worst_case_search(key=KEY, t1=1e15), ["sample_hz * t1"]),
    "open-loop-starts": (
        lambda: jf.fit_open_loop(FREQ_HZ, np.ones(10) + 0j, n_starts=10**9),
        ["n_starts"],
    ),
    "open-loop-steps": (
        lambda: jf.fit_open_loop(FREQ_HZ, np.ones(10) + 0j, steps=10**12),
        ["steps"],
    ),
    "imp-polish-steps": (
        lambda: jf.fit_imp(jf.BodeData(FREQ_HZ, np.ones(10), -np.ones(10)), polish_steps=10**12),
        ["polish_steps"],
    ),
    "time-domain-substeps": (
        lambda: jf.fit_time_domain(_TRIALS, _TRIALS, substeps=10**9),
        ["substeps"],
    ),
    "bootstrap-resamples": (
        lambda: jf.bootstrap_time_domain(_TRIALS, _TRIALS, key=KEY, n_resamples=10**9),
        ["n_resamples"],
    ),
    "floquet-pieces": (
        lambda: jf.identifier_floquet_rate(jf.AdaptiveIdentifier(), jf.Sine(0.55), pieces=10**9),
        ["pieces"],
    ),
    "simulate-max-steps": (
        lambda: jf.simulate(
            jf.TrackingModel(),
            jf.AdaptiveIdentifier(),
            jf.Sine(0.55),
            t1=1.0,
            run=jf.RunSettings(max_steps=2**40),
        ),
        ["max_steps", str(MAX_STEPS_LIMIT)],
    ),
    "identifier-max-steps": (
        lambda: jf.simulate_identifier(
            jf.AdaptiveIdentifier(), jf.Sine(0.55), 1.0, max_steps=2**40
        ),
        ["max_steps"],
    ),
    "identifier-ts": (
        lambda: jf.simulate_identifier(
            jf.AdaptiveIdentifier(), jf.Sine(0.55), 1.0, ts=np.linspace(0, 1, MAX_SAMPLES + 1)
        ),
        ["ts", "MAX_SAMPLES"],
    ),
}


@pytest.mark.parametrize("case", list(SIZE_CASES))
def test_sizes_are_refused_naming_them(case):
    call, words = SIZE_CASES[case]
    with pytest.raises(ValueError) as info:
        call()
    for word in words:
        assert word in str(info.value), (word, str(info.value))


def test_sweep_refuses_an_n_that_cannot_fit(monkeypatch):
    """The sweep's N against the memory budget (made small here: a real 10^10-lane batch
    could not even be built as modules), before any lane runs."""
    monkeypatch.setattr(limits, "memory_budget", lambda: 10_000)
    stim = jf.Sine(np.linspace(0.2, 1.0, 100))
    with pytest.raises(ValueError, match=r"sweep: N \(100\)"):
        jf.sweep(jf.TrackingModel(), jf.AdaptiveIdentifier(), stim, t1=20.0, progress=False)


def test_maps_are_chunked_and_exact(monkeypatch):
    """A map computed in many small blocks (gathered from the axes, never broadcast
    whole) equals LAPACK on every point, for a 2-D broadcast of model and omega too."""
    monkeypatch.setattr(maps, "BLOCK_POINTS", 64)
    f, k4, zeta = np.linspace(0.1, 2.0, 9), np.linspace(0.5, 6.0, 7), np.array([0.05, 0.4, 1.0])
    chunked = jf.stability_map(freq_hz=f, k4=k4, zeta=zeta)
    model = jf.TrackingModel(k4=k4[None, :, None], zeta=zeta[None, None, :])
    ref = jf.spectral_abscissa(model, 2 * np.pi * f[:, None, None])
    np.testing.assert_allclose(chunked.abscissa, ref, rtol=0, atol=1e-11)
    batch = jf.TrackingModel(k1=np.linspace(2.5, 3.8, 11)[:, None])
    omega = 2 * np.pi * np.linspace(0.1, 2.0, 13)
    np.testing.assert_allclose(
        jf.spectral_abscissa_batched(batch, omega),
        jf.spectral_abscissa(batch, omega),
        rtol=0,
        atol=1e-11,
    )


# --- pade: orders that cannot be integrated are refused, with the reason ----------------

PADE_CASES = {
    "model-11": (lambda: jf.TrackingModel(pade_order=MAX_ORDER + 1), "pade_order"),
    "model-12": (lambda: jf.TrackingModel(pade_order=12), "pade_order"),
    "delay-16": (lambda: jf.PadeDelay(0.1, 16), "order"),
    "time-domain-12": (
        lambda: jf.fit_time_domain(_TRIALS, _TRIALS, pade_order=12),
        "pade_order",
    ),
}


@pytest.mark.parametrize("case", list(PADE_CASES))
def test_pade_orders_beyond_the_verified_are_refused(case):
    call, name = PADE_CASES[case]
    with pytest.raises(ValueError) as info:
        call()
    message = str(info.value)
    assert name in message and f"<= {MAX_ORDER}" in message
    assert "cannot be integrated" in message  # the reason, not only the bound


def test_pade_boundary_order_matches_the_delay():
    """At MAX_ORDER the approximant is the closed-form delay exp(-tau s) to rounding over
    the fish's band (and better than one order below)."""
    tau = 0.1
    w = 2 * np.pi * FREQ_HZ
    exact = np.exp(-1j * w * tau)
    err = {
        n: np.max(np.abs(np.asarray(jf.PadeDelay(tau, n).transfer(1j * w)) - exact))
        for n in (MAX_ORDER - 2, MAX_ORDER)
    }
    assert err[MAX_ORDER] < 1e-13
    assert err[MAX_ORDER] < err[MAX_ORDER - 2]


@pytest.mark.slow  # minutes of compilation on a loaded 2-core machine
def test_pade_boundary_order_integrates():
    """`simulate` at MAX_ORDER finishes with default settings and its steady-state gain of
    the ideal loop is the loop's response with the exact delay (closed form)."""
    f = 1.15
    model = jf.TrackingModel(pade_order=MAX_ORDER)
    traj = jf.simulate(model, jf.AdaptiveIdentifier(), jf.Sine(f), t1=12.0)
    gain = float(traj.steady_state()["gain_ideal"])
    s = 2j * np.pi * f
    p = model.pathway
    pathway = (float(p.k1) * s + float(p.k2)) / (s * (s + float(p.k3)))
    w0 = 2 * np.pi * f
    k4, zeta = float(model.k4), float(model.zeta)
    osc = k4 / (s * s + 2 * zeta * w0 * s + w0 * w0)
    loop = (pathway + osc) * cmath.exp(-s * float(model.tau))
    closed_form = abs(loop / (1 + loop))
    reference = abs(complex(jf.frequency_response(model, f)))
    assert abs(reference - closed_form) / closed_form < 1e-6
    assert abs(gain - closed_form) / closed_form < 1e-3


# --- rk4: stable but inaccurate gets a warning from an error estimate ---------------------


def _rk4_sweep(dt):
    g = jf.grid(freq_hz=[0.3, 2.05])
    return jf.sweep(
        g.model,
        g.identifier,
        g.stimulus,
        initial=jf.InitialState(theta0=g.theta0),
        t1=30.0,
        solver=jf.RK4(),
        stepsize_controller=diffrax.ConstantStepSize(),
        dt0=dt,
        run=jf.RunSettings(progress=False),
    )


def test_rk4_inaccurate_step_warns():
    """dt = 0.06 is stable at 2.05 Hz but its gain is far off: step doubling says so."""
    with pytest.warns(RuntimeWarning, match=r"solver=jf.RK4\(\) with dt0=0\.06") as rec:
        res = _rk4_sweep(0.06)
    assert "smaller dt" in str(rec[0].message)
    assert np.all(np.asarray(res.status) == jf.SweepStatus.OK)  # stable: no status says it


def test_rk4_accurate_step_is_silent_and_right():
    with warnings.catch_warnings():
        warnings.filterwarnings("error", message=".*rk4.*", category=RuntimeWarning)
        res = _rk4_sweep(0.005)
    g = jf.grid(freq_hz=[0.3, 2.05])
    tight = jf.sweep(
        g.model,
        g.identifier,
        g.stimulus,
        initial=jf.InitialState(theta0=g.theta0),
        t1=30.0,
        rtol=1e-10,
        atol=1e-10,
        progress=False,
    )
    np.testing.assert_allclose(res.gain_ideal, tight.gain_ideal, rtol=1e-3, atol=0)


# --- lock: a .lock that is a directory -------------------------------------------------------


def test_lock_that_is_a_directory(tmp_path):
    out = tmp_path / "run"
    (out / ".lock").mkdir(parents=True)
    with pytest.raises(ValueError) as info:
        jf.sweep(
            jf.TrackingModel(),
            jf.AdaptiveIdentifier(),
            jf.Sine(np.array([0.5, 0.6])),
            t1=10.0,
            out=out,
            progress=False,
        )
    assert ".lock" in str(info.value) and "out=" in str(info.value)


# --- keys: one PRNG key expected, an array of them given ------------------------------------

_KEYS = jax.random.split(KEY, 3)

KEY_CASES = {
    "mc-typed-array": (lambda: jf.monte_carlo_stability(4, key=_KEYS), ValueError),
    "mc-legacy-array": (
        lambda: jf.monte_carlo_stability(4, key=jax.random.key_data(_KEYS)),
        ValueError,
    ),
    "mc-legacy-wrong-dtype": (
        lambda: jf.monte_carlo_stability(4, key=np.zeros(2, np.int64)),
        TypeError,
    ),
    "wc-typed-array": (lambda: jf.worst_case_search(key=_KEYS), ValueError),
    "bootstrap-typed-array": (
        lambda: jf.bootstrap_time_domain(_TRIALS, _TRIALS, key=_KEYS, n_resamples=2),
        ValueError,
    ),
    "bootstrap-int": (
        lambda: jf.bootstrap_time_domain(_TRIALS, _TRIALS, key=0, n_resamples=2),
        TypeError,
    ),
}


@pytest.mark.parametrize("case", list(KEY_CASES))
def test_one_key_expected(case):
    call, exc = KEY_CASES[case]
    with pytest.raises(exc) as info:
        call()
    assert "key" in str(info.value)


# --- scale: the scale-invariant fits rescale instead of returning NaN ----------------------

_P = np.array([3.0, 1.4, 2.3, 0.09])
_CP = np.asarray(jf.open_loop_response(_P, FREQ_HZ))


@pytest.mark.parametrize("scale", [1e-300, 1e300])
def test_open_loop_fit_is_scale_invariant(scale):
    fit = jf.fit_open_loop(FREQ_HZ, _CP * scale, n_starts=4, steps=60, polish_steps=20)
    assert bool(fit.converged)
    np.testing.assert_allclose(
        np.asarray(fit.params) / np.array([scale, scale, 1.0, 1.0]), _P, rtol=1e-7, atol=0
    )
    assert np.isfinite(np.asarray(fit.stderr)).all()


def test_open_loop_batch_of_scales_equals_each_alone():
    cp = np.stack([_CP * 1e-300, _CP, _CP * 1e300])
    batch = jf.fit_open_loop(FREQ_HZ, cp, n_starts=4, steps=60, polish_steps=20)
    for i in range(3):
        alone = jf.fit_open_loop(FREQ_HZ, cp[i], n_starts=4, steps=60, polish_steps=20)
        np.testing.assert_allclose(batch.params[i], alone.params, rtol=1e-12, atol=0)


@pytest.mark.parametrize("scale", [1e-300, 1e300])
def test_sum_of_sines_fit_is_scale_invariant(scale):
    ts = np.arange(0.0, 20.0, 0.04)
    signal = np.sin(2 * np.pi * 0.5 * ts + 0.3) + 0.01 * np.cos(2 * np.pi * 1.3 * ts)
    stim, rms = jf.fit_sum_of_sines(ts, signal * scale, [0.5])
    stim1, rms1 = jf.fit_sum_of_sines(ts, signal, [0.5])
    np.testing.assert_allclose(np.asarray(stim.amplitudes) / scale, stim1.amplitudes, rtol=1e-12)
    assert math.isfinite(rms) and rms > 0
    np.testing.assert_allclose(rms / scale, rms1, rtol=1e-10)


def test_time_domain_cost_is_scale_invariant():
    t = np.arange(0.0, 20.0, 0.04)
    refuge = np.stack([np.sin(2 * np.pi * 0.1 * t), np.sin(2 * np.pi * 0.15 * t + 1.0)])
    fish = 0.8 * np.roll(refuge, 3, axis=-1)
    params = jnp.array([3.0, 1.4, 2.3, 0.09])
    one = float(jf.time_domain_cost(params, fish, refuge))
    tiny = float(jf.time_domain_cost(params, fish * 1e-300, refuge * 1e-300))
    assert math.isfinite(one) and one > 0
    np.testing.assert_allclose(tiny, one, rtol=1e-10)


def test_loewner_of_a_tiny_response_is_exact():
    s = 2j * np.pi * FREQ_HZ
    h = 1.0 / (s + 1.0) * 1e-300
    model = jf.loewner(FREQ_HZ, h)
    assert model.order == 1 and int(model.status) == jf.LoewnerStatus.OK
    np.testing.assert_allclose(np.asarray(model.response(FREQ_HZ)), h, rtol=1e-10, atol=0)


# --- loewner: samples that are not conjugate consistent -------------------------------------


def test_loewner_of_a_complex_system_is_the_real_interpolant():
    """Samples of a complex system (pole 3j - 0.5 without its conjugate) have no real
    model of their own order; loewner returns the documented result: a real model that
    interpolates the given samples and is conjugate symmetric."""
    s = 2j * np.pi * FREQ_HZ
    h = 1.0 / (s - 3j + 0.5)
    model = jf.loewner(FREQ_HZ, h)
    for m in (model.E, model.A, model.B, model.C):
        assert np.isrealobj(np.asarray(m))
    np.testing.assert_allclose(np.asarray(model.response(FREQ_HZ)), h, rtol=1e-8, atol=0)
    mirror = np.asarray(model.response(-FREQ_HZ))
    np.testing.assert_allclose(mirror, np.conj(np.asarray(model.response(FREQ_HZ))), rtol=1e-10)


# --- forward: jax.jacfwd / jax.jvp through simulate -------------------------------------------


def _final_x(k1, adjoint=None):
    # Fixed steps: the discretisation does not move with k1, so central differences
    # see the same computation that forward mode differentiates.
    traj = jf.simulate(
        jf.TrackingModel(k1=k1),
        jf.AdaptiveIdentifier(),
        jf.Sine(0.55),
        t1=1.0,
        ts=jnp.array([1.0]),
        solver=diffrax.Tsit5(),
        stepsize_controller=diffrax.ConstantStepSize(),
        dt0=0.005,
        run=jf.RunSettings(adjoint=adjoint),
    )
    return traj.x[-1, 0]


def test_jacfwd_needs_forward_mode_and_says_so():
    with pytest.raises(TypeError) as info:
        jax.jacfwd(_final_x)(3.0)
    assert "adjoint=diffrax.ForwardMode()" in str(info.value)


def test_jvp_needs_forward_mode_and_says_so():
    with pytest.raises(TypeError) as info:
        jax.jvp(_final_x, (3.0,), (1.0,))
    assert "adjoint=diffrax.ForwardMode()" in str(info.value)


@pytest.mark.slow  # minutes of compilation on a loaded 2-core machine
def test_jacfwd_with_forward_mode_matches_finite_differences():
    forward = diffrax.ForwardMode()
    d = float(jax.jacfwd(lambda k: _final_x(k, forward))(3.0))
    h = 1e-4
    fd = (float(_final_x(3.0 + h)) - float(_final_x(3.0 - h))) / (2 * h)
    assert abs(d) > 1e-4  # a derivative that could be wrong
    np.testing.assert_allclose(d, fd, rtol=1e-6, atol=0)
    np.testing.assert_allclose(d, float(jax.grad(_final_x)(3.0)), rtol=1e-10, atol=0)


# --- the count of the module docstring --------------------------------------------------------


def test_case_counts():
    counts = {
        "sizes": len(SIZE_CASES) + 2,  # + the sweep's N, + the chunked maps' exactness
        "pade": len(PADE_CASES) + 2,
        "rk4": 2,
        "lock": 1,
        "keys": len(KEY_CASES),
        "scale": 2 + 1 + 2 + 1 + 1,
        "loewner": 1,
        "forward": 3,
    }
    doc = __doc__ or ""
    for name, n in counts.items():
        assert re.search(rf"- `{name}` \(.*\): {n}\n", doc), (name, n)
    assert f"Total: {sum(counts.values())}." in doc
    assert sum(counts.values()) >= 40

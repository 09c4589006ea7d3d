"""`jf.to_control` and `jf.stability_margins` against python-control."""

import sys

import control
import jax
import numpy as np
import pytest
from conftest import assert_allclose
from control_reference import DEFAULT_TUNED_HZ, FIELDS, control_margins
from helpers import modules
from reference import random_stable_params

import jaxfish as jf


def _random_models(n: int, seed: int = 22):
    params = random_stable_params(np.random.default_rng(seed), n)
    models = [modules(p)[0] for p in params]
    tuned = np.array([p["freqs_hz"][0] for p in params])
    return models, tuned


def _stack(models):
    return jax.tree_util.tree_map(lambda *xs: np.stack(xs), *models)


def _max_differences(ours, refs) -> dict:
    """Max relative difference per field (finite entries; non-finite ones must agree)."""
    out = {}
    for name in FIELDS:
        a = np.asarray(getattr(ours, name)).reshape(-1)
        b = np.array([r[name] for r in refs], dtype=float)
        same = np.isfinite(a) == np.isfinite(b)
        assert same.all(), f"{name}: finite at different entries: {a[~same]} vs {b[~same]}"
        both = np.isfinite(a)
        assert np.array_equal(a[~both], b[~both], equal_nan=True), name
        out[name] = float(np.max(np.abs(a[both] - b[both]) / np.abs(b[both]), initial=0.0))
    return out


def test_margins_of_the_default_model_match_control():
    model = jf.TrackingModel()
    ours = jf.stability_margins(model, tuned_hz=np.array(DEFAULT_TUNED_HZ))
    refs = [control_margins(model, f) for f in DEFAULT_TUNED_HZ]
    diffs = _max_differences(ours, refs)
    print("default model, max relative differences:", diffs)
    assert max(diffs.values()) < 1e-9, diffs
    # The default loop is robust: about 6 in gain and 60 degrees in phase or more.
    assert np.all(np.asarray(ours.gain_margin) > 5)
    assert np.all(np.asarray(ours.phase_margin_deg) > 60)


def test_margins_of_100_random_stable_models_match_control():
    models, tuned = _random_models(100)
    ours = jf.stability_margins(_stack(models), tuned_hz=tuned)
    assert ours.gain_margin.shape == (100,)
    refs = [control_margins(m, f) for m, f in zip(models, tuned)]
    diffs = _max_differences(ours, refs)
    print("100 random stable models, max relative differences:", diffs)
    assert max(diffs.values()) < 1e-7, diffs


def test_delay_margin_is_where_an_extra_delay_destabilises_the_loop():
    # Independent of the margin formulas: close the loop with an extra (high-order Pade)
    # delay just below and just above the margin.
    for model, tuned in [(jf.TrackingModel(), 0.55), (jf.TrackingModel(k4=4.0, zeta=0.3), 1.2)]:
        dm = float(jf.stability_margins(model, tuned_hz=tuned).delay_margin_s)
        sys_open = jf.to_control(model, tuned_hz=tuned, part="open")
        for factor, stable in ((0.99, True), (1.01, False)):
            extra = control.tf(*control.pade(dm * factor, 10))
            closed = control.feedback(sys_open * extra, 1)
            assert (np.max(closed.poles().real) < 0) == stable, (tuned, factor)


# control evaluates L at its root w = 0, where the integrator-free L is finite but its
# comparison with 0 warns.
@pytest.mark.filterwarnings("ignore:invalid value encountered:RuntimeWarning")
def test_no_gain_crossover_gives_inf_margins_like_control():
    # Without the integrator (k2 = 0) and with small gains |L| < 1 at every frequency.
    model = jf.TrackingModel(k1=0.5, k2=0.0, k3=2.0, k4=0.1, zeta=0.8)
    ours = jf.stability_margins(model, tuned_hz=0.5)
    ref = control_margins(model, 0.5)
    assert np.isinf(ref["phase_margin_deg"]) and np.isnan(ref["gain_crossover_hz"])
    assert np.isinf(ours.phase_margin_deg) and np.isnan(ours.gain_crossover_hz)
    assert np.isinf(ours.delay_margin_s) and np.isnan(ours.delay_crossover_hz)
    assert_allclose(ours.gain_margin, ref["gain_margin"], rtol=1e-9, atol=0)


def test_margins_broadcast_over_model_and_tuned_hz_and_jit():
    models, tuned = _random_models(3, seed=5)
    batch = _stack(models)
    freqs = np.array([0.2, 0.7, 1.9])
    grid = jf.stability_margins(batch, tuned_hz=freqs[:, None])  # (3 freqs, 3 models)
    assert grid.phase_margin_deg.shape == (3, 3)
    jitted = jax.jit(lambda m, f: jf.stability_margins(m, tuned_hz=f))
    for i, f in enumerate(freqs):
        for j, m in enumerate(models):
            one = jitted(m, f)
            for name in FIELDS:
                assert_allclose(getattr(grid, name)[i, j], getattr(one, name), rtol=1e-12, atol=0)


def test_margins_of_a_multi_oscillator_model_match_control():
    internal = jf.MultiOscillator(2, np.array([2.0, 1.0]), np.array([0.2, 0.3]))
    model = jf.TrackingModel(internal_model=internal)
    tuned = np.array([0.3, 1.1])
    ours = jf.stability_margins(model, tuned_hz=tuned)
    diffs = _max_differences(ours, [control_margins(model, tuned)])
    assert max(diffs.values()) < 1e-9, diffs


def test_closed_loop_poles_are_the_eigenvalues_of_closed_loop_matrix():
    models, tuned = _random_models(20, seed=3)
    worst = 0.0
    for model, f in [(jf.TrackingModel(), 0.55)] + list(zip(models, tuned)):
        poles = np.sort_complex(jf.to_control(model, tuned_hz=f).poles())
        eig = np.sort_complex(np.linalg.eigvals(jf.closed_loop_matrix(model, 2 * np.pi * f)))
        worst = max(worst, float(np.max(np.abs(poles - eig) / np.abs(eig))))
    print("to_control poles against closed_loop_matrix eigenvalues, max rel diff:", worst)
    assert worst < 1e-10


def test_blocks_compose_into_the_open_and_closed_loops():
    model = jf.TrackingModel(k1=2.5, k2=3.0, k3=1.7, k4=3.0, zeta=0.2, tau=0.12, pade_order=3)
    f = 0.8
    parts = {p: jf.to_control(model, tuned_hz=f, part=p) for p in jf_parts()}
    w = 2 * np.pi * np.array([0.05, 0.3, 0.8, 2.0, 9.0])
    s = 1j * w
    loop = model.loop()
    wt = 2 * np.pi * f
    assert_allclose(parts["pathway"](s), np.asarray(loop.pathway.transfer(s)), rtol=1e-10, atol=0)
    internal = np.asarray(loop.internal.transfer(s, wt))
    assert_allclose(parts["internal"](s), internal, rtol=1e-10, atol=0)
    assert_allclose(parts["delay"](s), np.asarray(loop.delay.transfer(s)), rtol=1e-10, atol=0)
    series = control.series(control.parallel(parts["pathway"], parts["internal"]), parts["delay"])
    assert_allclose(parts["open"](s), series(s), rtol=1e-10, atol=0)
    feedback = control.feedback(parts["open"], 1)
    assert_allclose(parts["closed"](s), feedback(s), rtol=1e-10, atol=0)
    assert_allclose(
        parts["closed"](s),
        np.asarray(jf.frequency_response(model, w / (2 * np.pi), tuned_hz=f)),
        rtol=1e-10,
        atol=0,
    )
    assert parts["closed"].input_labels == ["r1"] and parts["closed"].output_labels == ["y"]
    assert parts["closed"].state_labels == ["z11", "z12", "z21", "z22", "v1", "v2", "v3"]
    oscillator = jf.to_control(model, tuned_hz=f, part="oscillator")
    assert_allclose(oscillator.A, parts["internal"].A, rtol=0, atol=0)


def jf_parts():
    return ("closed", "open", "pathway", "internal", "delay")


def test_bad_inputs_are_named():
    model = jf.TrackingModel()
    with pytest.raises(ValueError, match="part"):
        jf.to_control(model, tuned_hz=0.5, part="plant")
    with pytest.raises(ValueError, match="tuned_hz"):
        jf.to_control(model, tuned_hz=-1.0)
    with pytest.raises(ValueError, match="tuned_hz"):
        jf.to_control(model, tuned_hz=[0.5, 0.6])
    with pytest.raises(ValueError, match="batch"):
        jf.to_control(jf.TrackingModel(k1=np.array([2.0, 3.0])), tuned_hz=0.5)
    with pytest.raises(TypeError, match="model"):
        jf.stability_margins("model", tuned_hz=0.5)
    with pytest.raises(ValueError, match="tuned_hz"):
        jf.stability_margins(model, tuned_hz=np.nan)
    with pytest.raises(ValueError, match="tuned_hz"):
        jf.stability_margins(jf.TrackingModel(k1=np.ones(3)), tuned_hz=np.ones(4))


def test_to_control_without_python_control_says_how_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "control", None)  # import control now fails
    with pytest.raises(ImportError, match=r"pip install jaxfish\[control\]"):
        jf.to_control(jf.TrackingModel(), tuned_hz=0.5)

"""Monte Carlo and worst-case search on compositions of the model family (templates)."""

import jax
import numpy as np
import pytest
from conftest import assert_allclose

import jaxfish as jf
from jaxfish._stability.maps import spectral_abscissa_batched
from jaxfish._stability.monte_carlo import (
    monte_carlo_stability,
    sample_modules,
    sample_parameters,
    template_fingerprint,
)
from jaxfish._stability.monte_carlo_result import fit_decay_rate
from jaxfish._stability.worst_case import check_point, default_point, worst_case_search

SMALL = dict(n=3, t1=8.0, chunk_size=4, extensions=0, progress=False)
# lambda_m below max_lambda_m of every Am, Q the default box can draw.
NORMALIZED = dict(normalized=True, lambda_m=0.02)


def _eig_lam(model, freq_hz):
    a = np.asarray(jf.closed_loop_matrix(model, 2 * np.pi * freq_hz))
    return -np.max(np.linalg.eigvals(a).real), a.shape


def _one(res, i):
    return {k: np.asarray(v)[i] for k, v in res.params.items()}


@pytest.fixture(scope="module")
def normalized_pade4(tmp_path_factory):
    out = tmp_path_factory.mktemp("family")
    model = jf.TrackingModel(pade_order=4)
    ident = jf.AdaptiveIdentifier(**NORMALIZED)
    res = monte_carlo_stability(
        key=jax.random.key(3),
        out=str(out),
        box=jf.ParameterBox(model=model, identifier=ident),
        **SMALL,
    )
    return res, model, ident, out


def test_normalized_pade4_template_lambda_is_eigvals(normalized_pade4):
    res, *_ = normalized_pade4
    lam = np.asarray(res.metrics["lam"])
    for i in range(SMALL["n"]):
        s = _one(res, i)
        # The sampled model, built directly (not by sample_modules): the template's
        # pade_order with the sampled gains.
        model = jf.TrackingModel(
            **{k: float(s[k]) for k in ("k1", "k2", "k3", "k4", "zeta", "tau")}, pade_order=4
        )
        ref, shape = _eig_lam(model, float(s["freq_hz"]))
        assert shape == (8, 8)  # 4 + pade_order states
        assert_allclose(lam[i], ref, rtol=0, atol=1e-9)
    # The exact Floquet rate is the paper's law's: not applicable to the normalised one.
    assert np.all(np.isnan(np.asarray(res.metrics["nu_floquet"])))
    assert np.isnan(res.summary()["fraction_meeting_exact_nu"])


def test_template_sample_matches_a_direct_simulation(normalized_pade4):
    res, *_ = normalized_pade4
    m = {k: np.asarray(v) for k, v in res.metrics.items()}
    i = int(np.argmax(m["lam"]))
    s = _one(res, i)
    model = jf.TrackingModel(
        **{k: float(s[k]) for k in ("k1", "k2", "k3", "k4", "zeta", "tau")}, pade_order=4
    )
    ident = jf.AdaptiveIdentifier(s["Am"], s["Q"], float(s["gamma"]), **NORMALIZED)
    stim = jf.Sine(float(s["freq_hz"]), float(s["amplitude"]), float(s["phase"]))
    t1 = SMALL["t1"]
    ts = np.linspace(0, t1, int(20 * t1) + 1)
    traj = jf.simulate(
        model,
        ident,
        stim,
        t1=t1,
        ts=ts,
        initial=jf.InitialState(theta0=float(s["theta0"]), r_hat0=s["r_hat0"]),
        run=jf.RunSettings(max_steps=400_000),
        rtol=1e-10,
        atol=1e-12,
    )
    assert traj.x.shape[-1] == 8 and traj.identifier_state.shape[-1] == 4  # m state
    l_norm = np.linalg.norm(np.asarray(traj.l), axis=1)
    w0 = 2 * np.pi * float(s["freq_hz"])
    d_r = np.asarray(traj.r_hat) - np.asarray(traj.r)
    id_err = np.sqrt(np.sum(d_r**2, 1) + (np.asarray(traj.theta_hat) + w0**2) ** 2)
    rate, *_ = fit_decay_rate(ts, l_norm, floor=1e-10)
    nu, *_ = fit_decay_rate(ts, id_err, floor=1e-10 * (1 + w0**2))
    assert_allclose(m["rate_l"][i], rate, rtol=1e-6, atol=1e-9)
    assert_allclose(m["nu"][i], nu, rtol=1e-6, atol=1e-9)


def test_resume_fingerprint_differs_per_template(normalized_pade4):
    res, model, ident, out = normalized_pade4
    fp = template_fingerprint(model, ident)
    others = [
        (jf.TrackingModel(), ident),  # pade_order 2
        (model, jf.AdaptiveIdentifier()),  # the paper's law
        (model, jf.AdaptiveIdentifier(normalized=True, lambda_m=0.01)),  # another lambda_m
    ]
    for other in others:
        f = template_fingerprint(*other)
        assert len(f) != len(fp) or any(
            not np.array_equal(np.asarray(a), np.asarray(b)) for a, b in zip(f, fp)
        )
    # The same out directory refuses another template's run instead of resuming it.
    with pytest.raises(ValueError, match="different"):
        monte_carlo_stability(
            key=jax.random.key(3),
            out=str(out),
            box=jf.ParameterBox(
                model=model, identifier=jf.AdaptiveIdentifier(normalized=True, lambda_m=0.01)
            ),
            **SMALL,
        )
    # ...and the same template resumes (no chunk recomputed: same numbers).
    again = monte_carlo_stability(
        key=jax.random.key(3),
        out=str(out),
        box=jf.ParameterBox(model=model, identifier=ident),
        **SMALL,
    )
    assert_allclose(again.metrics["rate_l"], res.metrics["rate_l"], rtol=0, atol=0)


def test_sample_modules_keeps_the_template_configuration():
    s = sample_parameters(4, {"gamma": None}, key=jax.random.key(0))
    assert "gamma" not in s
    osc = jf.DampedOscillator(k4=1.5, zeta=0.3)
    model = jf.TrackingModel(pade_order=3, internal_model=osc)
    ident = jf.AdaptiveIdentifier(gamma=700.0, **NORMALIZED)
    s.pop("k4"), s.pop("zeta")
    mods = sample_modules(s, model=model, identifier=ident)
    assert mods[0].pade_order == 3 and mods[1].normalized
    assert_allclose(mods[0].k1, s["k1"], rtol=0, atol=0)
    assert_allclose(mods[0].internal_model.k4, np.full(4, 1.5), rtol=0, atol=0)
    assert_allclose(mods[1].gamma, np.full(4, 700.0), rtol=0, atol=0)  # not sampled
    assert_allclose(mods[1].lambda_m, np.full(4, 0.02), rtol=0, atol=0)
    assert_allclose(mods[1].Am, s["Am"], rtol=0, atol=0)
    # Dropping a coordinate leaves every other's draws unchanged.
    full = sample_parameters(4, key=jax.random.key(0))
    for k, v in s.items():
        assert_allclose(v, full[k], rtol=0, atol=0, err_msg=k)


def test_internal_model_template_runs_with_k4_zeta_dropped():
    model = jf.TrackingModel(internal_model=jf.DampedOscillator(k4=2.0, zeta=0.2))
    try:
        spectral_abscissa_batched(model, 3.0)
    except ValueError as err:
        if "internal_model" not in str(err):
            raise
        pytest.skip("spectral_abscissa_batched does not take explicit internal models yet")
    ranges = {"k4": None, "zeta": None}
    res = monte_carlo_stability(
        key=jax.random.key(1), box=jf.ParameterBox(ranges=ranges, model=model), **SMALL
    )
    for i in range(SMALL["n"]):
        s = _one(res, i)
        one = jf.TrackingModel(
            **{k: float(s[k]) for k in ("k1", "k2", "k3", "tau")},
            internal_model=jf.DampedOscillator(k4=2.0, zeta=0.2),
        )
        ref, _ = _eig_lam(one, float(s["freq_hz"]))
        assert_allclose(res.metrics["lam"][i], ref, rtol=0, atol=1e-9)


def test_worst_case_search_and_check_on_a_template():
    model = jf.TrackingModel(pade_order=4)
    ident = jf.AdaptiveIdentifier(**NORMALIZED)
    found = worst_case_search(
        key=jax.random.key(0),
        box=jf.ParameterBox(model=model, identifier=ident),
        search=jf.SearchSettings(names=("k1", "gamma"), n_starts=1),
        optimizer=jf.OptimizerSettings(steps=1),
        t1=8.0,
    )
    point = {k: float(v) for k, v in found.point.items()}
    direct = jf.TrackingModel(
        **{k: point[k] for k in ("k1", "k2", "k3", "k4", "zeta", "tau")}, pade_order=4
    )
    ref, shape = _eig_lam(direct, point["freq_hz"])
    assert shape == (8, 8)
    assert_allclose(found.check.lam, ref, rtol=0, atol=1e-9)
    # The search's step-0 surrogate (the |l| rate) is the check's measurement of the
    # start (same template, same settings) when the best point is the start.
    if int(found.best_step[0]) == 0:
        assert_allclose(found.check.horizon_rate_l[0], found.best_loss[0], rtol=1e-6, atol=0)
    assert np.isnan(float(found.check.nu_floquet))
    # The default point is read from the templates.
    assert default_point(model, jf.AdaptiveIdentifier(gamma=321.0))["gamma"] == 321.0


def test_template_errors():
    key = jax.random.key(0)
    multi = jf.MultiSineIdentifier(2)
    with pytest.raises(ValueError, match="identifier must estimate one sine"):
        monte_carlo_stability(
            2, key=key, box=jf.ParameterBox(identifier=multi), run=jf.RunSettings(progress=False)
        )
    with pytest.raises(ValueError, match="identifier must estimate one sine"):
        worst_case_search(key=key, box=jf.ParameterBox(identifier=multi))
    internal = jf.TrackingModel(internal_model=jf.DampedOscillator(k4=2.0, zeta=0.2))
    for call in (
        lambda: monte_carlo_stability(
            2, key=key, box=jf.ParameterBox(model=internal), run=jf.RunSettings(progress=False)
        ),
        lambda: worst_case_search(key=key, box=jf.ParameterBox(model=internal)),
        lambda: check_point(default_point(), model=internal),
    ):
        with pytest.raises(ValueError, match=r"no k4 or zeta.*'k4': None, 'zeta': None"):
            call()
    with pytest.raises(ValueError, match="no zeta"):
        monte_carlo_stability(
            2,
            box=jf.ParameterBox(ranges={"k4": None}, model=internal),
            run=jf.RunSettings(progress=False),
            key=key,
        )
    with pytest.raises(ValueError, match="cannot search 'k4'"):
        worst_case_search(
            key=key,
            box=jf.ParameterBox(ranges={"k4": None, "zeta": None}, model=internal),
            search=jf.SearchSettings(names=("k4",)),
        )
    with pytest.raises(ValueError, match="only the template coordinates"):
        monte_carlo_stability(
            2,
            box=jf.ParameterBox(ranges={"freq_hz": None}),
            run=jf.RunSettings(progress=False),
            key=key,
        )
    with pytest.raises(ValueError, match="drop all three or none"):
        monte_carlo_stability(
            2,
            box=jf.ParameterBox(ranges={"am_a": None}),
            run=jf.RunSettings(progress=False),
            key=key,
        )
    with pytest.raises(ValueError, match="batch shape"):
        monte_carlo_stability(
            2,
            key=key,
            box=jf.ParameterBox(model=jf.TrackingModel(k1=[3.0, 3.1])),
            run=jf.RunSettings(progress=False),
        )
    # (the annotation checker raises its TypeError first at test time; both name it)
    with pytest.raises(TypeError, match="model"):
        monte_carlo_stability(
            2, key=key, box=jf.ParameterBox(model="paper"), run=jf.RunSettings(progress=False)
        )
    with pytest.raises(TypeError, match="identifier"):
        worst_case_search(key=key, box=jf.ParameterBox(identifier=object()))
    # A normalised law whose lambda_m is too fast for a sampled Am, Q: the template's own
    # check, run on the samples.
    big = jf.AdaptiveIdentifier(normalized=True, lambda_m=1.0)
    with pytest.raises(ValueError, match="lambda_m must be <="):
        monte_carlo_stability(
            64, key=key, box=jf.ParameterBox(identifier=big), run=jf.RunSettings(progress=False)
        )
    with pytest.raises(ValueError, match="init: every point needs"):
        worst_case_search(key=key, search=jf.SearchSettings(init=[{"k1": 3.0}]))
    with pytest.raises(ValueError, match="normalized=False"):
        from jaxfish._stability.floquet import identifier_floquet_rate

        identifier_floquet_rate(jf.AdaptiveIdentifier(**NORMALIZED), jf.Sine(0.5))

"""`jf.compare_models` and `jaxfish compare`: the split, the scores, the JSON, the errors."""

import json
import os
import subprocess
import sys

import diffrax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.io
from conftest import assert_allclose

import jaxfish as jf
from jaxfish._cli.main import main


def _numpy_half(trials, shuttle, freq_hz):
    """Closed loop of the NaN-skipping trial mean against the refuge by numpy's FFT."""
    bins = np.round(np.asarray(freq_hz) * shuttle.size / 25.0).astype(int)
    return np.fft.rfft(np.nanmean(trials, axis=0))[bins] / np.fft.rfft(shuttle)[bins]


def _raw(data_dir, fish, index):
    """One dataset's kept trials and frequencies straight from the .mat file (scipy)."""
    rec = jf.load_limbs(data_dir / f"{fish}Original.mat")[index]
    shuttle = np.asarray(
        scipy.io.loadmat(data_dir / "shuttle.mat", squeeze_me=True)["shuttle"], float
    )
    return rec, rec.fish_x_clean, shuttle


def test_split_is_even_odd_disjoint_and_reproduces_cp(data_dir):
    data = jf.comparison_data(data_dir, fish=["ruby"], limit=2)
    for i in range(2):
        rec, trials, shuttle = _raw(data_dir, "ruby", i)
        even = _numpy_half(trials[0::2], shuttle, rec.freq_hz)
        odd = _numpy_half(trials[1::2], shuttle, rec.freq_hz)
        assert_allclose(data.train[i], even, rtol=1e-10, atol=0)
        assert_allclose(data.test[i], odd, rtol=1e-10, atol=0)
        assert int(data.n_train[i]) + int(data.n_test[i]) == trials.shape[0]
        assert int(data.n_train[i]) == (trials.shape[0] + 1) // 2
        # The halves hold different trials, so their responses differ...
        assert np.max(np.abs(np.log(even / odd))) > 1e-3
        # ...and together they are the dataset: the count-weighted mean is cp's closed loop.
        if not np.isnan(trials).any():
            n_e, n_o = trials[0::2].shape[0], trials[1::2].shape[0]
            t_all = (n_e * even + n_o * odd) / (n_e + n_o)
            assert_allclose(t_all / (1 - t_all), rec.cp, rtol=1e-9, atol=0)


def test_pathway_cost_test_equals_numpy_computation(data_dir):
    data = jf.comparison_data(data_dir, fish=["ruby"], limit=1)
    result = jf.compare_models(data, ["pathway"])
    scores = result.scores["pathway"]
    k1, k2, k3, tau = np.asarray(scores.params)[0]
    rec, trials, shuttle = _raw(data_dir, "ruby", 0)
    s = 2j * np.pi * np.asarray(rec.freq_hz)
    g = (k1 * s + k2) / (s * (s + k3))
    pade = (tau**2 * s**2 - 6 * tau * s + 12) / (tau**2 * s**2 + 6 * tau * s + 12)
    closed = g * pade / (1 + g * pade)
    test = _numpy_half(trials[1::2], shuttle, rec.freq_hz)
    train = _numpy_half(trials[0::2], shuttle, rec.freq_hz)
    cost = lambda m, d: np.sum(np.abs(np.log(m / d)) ** 2)  # noqa: E731
    assert float(scores.cost_test[0]) == pytest.approx(cost(closed, test), rel=1e-9)
    assert float(scores.cost_train[0]) == pytest.approx(cost(closed, train), rel=1e-9)
    assert int(scores.n_params[0]) == 4
    # The parameters are a fit of the training open loop: a perturbation makes it worse.
    fit = jf.fit_open_loop(rec.freq_hz, train / (1 - train))
    # Same fit of the (numpy-computed) training open loop, to the optimiser's tolerance.
    assert_allclose(scores.params[0], fit.params, rtol=1e-6, atol=0)
    p = np.asarray(fit.params)
    for i in range(4):
        q = p.copy()
        q[i] *= 1.02
        worse = jf.log_complex_cost(jf.open_loop_response(q, rec.freq_hz), train / (1 - train))
        assert float(worse) > float(fit.cost)


def _simulated_cost(params, identifier, data, t1):
    """Training and test costs of one parameter set by a direct `jf.simulate` and DFT."""
    k1, k2, k3, tau, k4, zeta = params
    out = jf.sum_of_sines_response(
        jf.TrackingModel(k1, k2, k3, k4, zeta, tau), identifier, data.stimulus, t1=t1,
        stepsize_controller=diffrax.PIDController(rtol=1e-9, atol=1e-11),
    )  # fmt: skip
    idx = [int(np.argmin(np.abs(jf.LIMBS_STIMULUS_HZ - f))) for f in np.asarray(data.freq_hz)]
    h = np.asarray(out["response"])[idx]
    return tuple(
        float(np.sum(np.abs(np.log(h / np.asarray(d[0]))) ** 2)) for d in (data.train, data.test)
    )


def test_joint_fit_scores_equal_a_direct_simulation_and_nest_the_pathway(data_dir):
    """The loop-on-r1 model (nests the pathway): its scores are those of its parameters
    simulated independently, and its training cost is not above the pathway's."""
    data = jf.comparison_data(data_dir, fish=["hope"], limit=1)
    result = jf.compare_models(
        data, ["pathway", "imp_r1"], t1=30.0, polish_steps=4, unbounded=False
    )
    s = result.scores["imp_r1"]
    train, test = _simulated_cost(np.asarray(s.params)[0], jf.AdaptiveIdentifier(
        track_estimate=False), data, 30.0)  # fmt: skip
    assert float(s.cost_train[0]) == pytest.approx(train, rel=2e-3)
    assert float(s.cost_test[0]) == pytest.approx(test, rel=2e-3)
    assert int(s.n_params[0]) == 6
    pathway = float(result.scores["pathway"].cost_train[0])
    assert float(s.cost_train[0]) <= pathway * (1 + 1e-3)


def _synthetic(n=2, f=12):
    freq = jnp.asarray(jf.LIMBS_FREQ_HZ, dtype=float)[:f]
    model = jf.TrackingModel(2.0, 5.0, 3.0, 0.0, 0.1, 0.1)
    t = jnp.broadcast_to(jf.frequency_response(model, freq), (n, f))
    return jf.ComparisonData(
        fish=("a",) * n,
        lux=jnp.ones(n),
        freq_hz=freq,
        train=t * 1.01,
        test=t * jnp.exp(0.02j),
        noise=jnp.full(n, 0.01),
        n_train=jnp.full(n, 5),
        n_test=jnp.full(n, 5),
        stimulus=jf.limbs_stimulus(0.01),
    )


def test_pathway_recovers_a_synthetic_loop_and_criteria_follow_their_formulas():
    data = _synthetic()
    s = jf.compare_models(data, ["pathway", "loewner"]).scores
    # The test half is the true loop with a 0.02 rad phase offset at every frequency.
    assert_allclose(s["pathway"].cost_test, 12 * 0.02**2, rtol=0.2, atol=0)
    for scores in s.values():
        n, k, c = 24, np.asarray(scores.n_params), np.asarray(scores.cost_train)
        assert_allclose(scores.aic, n * np.log(c / n) + 2 * k, rtol=1e-12, atol=0)
        assert_allclose(scores.bic, n * np.log(c / n) + k * np.log(n), rtol=1e-12, atol=0)
    assert np.all(np.asarray(s["loewner"].n_params) % 2 == 0)


def test_compare_models_validates_its_arguments():
    data = _synthetic()
    with pytest.raises(ValueError, match="models"):
        jf.compare_models(data, ["pathway", "nope"])
    with pytest.raises(TypeError, match="models"):
        jf.compare_models(data, "pathway")
    with pytest.raises(TypeError, match="data"):
        jf.compare_models(object(), ["pathway"])  # pyright: ignore[reportArgumentType]
    with pytest.raises(ValueError, match="scale"):
        jf.compare_models(data, ["imp"], scale=0.0)
    with pytest.raises(ValueError, match="t1"):
        jf.compare_models(data, ["imp"], t1=10.0)
    with pytest.raises(ValueError, match="polish_steps"):
        jf.compare_models(data, ["imp"], polish_steps=0)
    with pytest.raises(TypeError, match="polish_steps"):
        jf.compare_models(data, ["imp"], polish_steps=1.5)  # pyright: ignore[reportArgumentType]
    with pytest.raises(TypeError, match="unbounded"):
        jf.compare_models(data, ["imp"], unbounded=1)  # pyright: ignore[reportArgumentType]
    with pytest.raises(ValueError, match="train must have shape"):
        jf.ComparisonData(**{**_fields(data), "fish": ("a",)})  # one name, two datasets
    with pytest.raises(ValueError, match="data_dir"):
        jf.comparison_data("/nonexistent-dir")
    with pytest.raises(ValueError, match="fish"):
        jf.comparison_data(os.path.dirname(__file__), fish=[])
    with pytest.raises(ValueError, match="fish 'nemo'"):
        jf.comparison_data(os.path.dirname(__file__), fish=["nemo"])


def _fields(data):
    return {k: getattr(data, k) for k in data.__dataclass_fields__}


@pytest.mark.parametrize(
    "argv, words",
    [
        (["--models", "pathway,nope"], ["--models", "nope"]),
        (["--data", "/nonexistent-dir"], ["--data", "no such"]),
        (["--data", __file__], ["--data", "not a directory"]),
        (["--figure", "out.pdf"], ["--figure", ".png"]),
        (["--figure", "/proc/x/y.png"], ["--figure", "/proc"]),
        (["--limit", "0"], ["--limit", ">= 1"]),
        (["--t1", "10"], ["--t1", "20 s"]),
    ],
)
def test_cli_errors_are_one_line_naming_the_option(argv, words, capsys, monkeypatch):
    monkeypatch.delenv("JAXFISH_DATA", raising=False)
    with pytest.raises(SystemExit) if "--limit" in argv else _nothing():
        status = main(["compare", *argv], configure_jax=False)
        assert status == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("jaxfish compare: error:")
    for word in words:
        assert word in err


def test_cli_fish_unknown(capsys, data_dir):
    assert main(["compare", "--data", str(data_dir), "--fish", "nemo"], configure_jax=False) == 2
    assert "--fish nemo" in capsys.readouterr().err


class _nothing:
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False


def test_cli_json_schema_and_figure(tmp_path, data_dir):
    png = tmp_path / "figs" / "compare.png"
    env = dict(os.environ, JAXFISH_CACHE_DIR=str(tmp_path / "cache"), JAXFISH_DATA=str(data_dir))
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "jaxfish",
            "compare",
            "--fish",
            "ruby",
            "--limit",
            "1",
            "--models",
            "pathway,pll,loewner",
            "--polish-steps",
            "2",
            "--t1",
            "30",
            "--figure",
            str(png),
            "--json",
        ],
        capture_output=True,
        text=True,
        env=env,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]

    def no_constants(name):
        raise AssertionError(f"non-strict JSON constant {name}")

    result = json.loads(proc.stdout, parse_constant=no_constants)
    models = result["models"]
    assert list(models) == ["pathway", "pll", "loewner"]
    # The unbounded refit is beside the models, in the same form.
    assert list(result["variants"]) == ["pll_unbounded"]
    models = {**models, **result["variants"]}
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "compare:" in proc.stderr  # progress goes to stderr
    assert not (tmp_path / "cache").exists()  # compare runs without the persistent cache
    for name, entry in models.items():
        if entry["status"] == "skipped":
            assert entry["datasets"] is None
            assert entry["reason"].startswith(f"model {name} could not be simulated")
            assert f"model {name} could not be simulated" in proc.stderr
            continue
        assert entry["status"] == "ok"
        (ds,) = entry["datasets"]
        assert set(ds) >= {"fish", "lux", "cost_train", "cost_test", "n_params"}
        assert ds["fish"] == "ruby" and isinstance(ds["n_params"], int)
        assert ds["cost_test"] > 0 and ds["cost_train"] > 0
        assert entry["cost_test"]["median"] == ds["cost_test"] and ds["in_summary"]
        assert ds["aic"] == pytest.approx(24 * np.log(ds["cost_train"] / 24) + 2 * ds["n_params"])
        assert ds["status"] in {s.name for s in jf.FitStatus}
        assert len(ds["params"]) == {"pathway": 4, "loewner": 1}.get(name, 6)
        if name != "pathway":
            assert entry["against_pathway"]["n_datasets"] == 1
            assert entry["against_pathway"]["median_difference"] == pytest.approx(
                np.log(ds["cost_test"] / models["pathway"]["datasets"][0]["cost_test"])
            )
    assert models["pathway"]["datasets"][0]["n_params"] == 4

"""`jaxfish stability`: every phase guarded (a failure is reported inside the JSON and the
later phases still run), progress on stderr, strict JSON; and the worst-case check flags a
solve that runs out of steps instead of raising."""

import argparse
import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest

import jaxfish as jf
from jaxfish._cli import stability as sc
from jaxfish._cli.json_output import clean
from jaxfish._cli.stability_reports import check_report
from jaxfish._stability.worst_case import check_point, default_point


def _args(tmp_path, **kw):
    base = dict(
        n=2,
        seed=0,
        t1=5.0,
        chunk_size=2,
        map_size=4,
        search_starts=1,
        search_steps=1,
        search_patience=6,
        no_assumptions=True,
        out=tmp_path / "out",
        json=True,
        quiet=False,
    )
    return argparse.Namespace(**{**base, **kw})


def _strict(text):
    """Parse JSON, refusing NaN and Infinity (which strict JSON does not have)."""

    def refuse(constant):
        raise ValueError(f"not strict JSON: {constant}")

    return json.loads(text, parse_constant=refuse)


class _FakeResult:
    """Stands in for a MonteCarloResult in the orchestration tests (no simulation)."""

    metrics = {
        "finite": np.array([True, True]),
        "hurwitz": np.array([True, True]),
        "ratio": np.array([1.2, 0.95]),
        "rate_l": np.array([0.3, 0.4]),
    }

    def row(self, i):
        return dict(default_point())


def _fake_phases(monkeypatch, calls):
    def fake_map(out, size, seed, bar):
        calls.append("map")
        return {"shape": [7, size, size], "figure": str(out / "map.png"), "worst": math.nan}

    def fake_mc(args, out):
        calls.append("mc")
        return _FakeResult(), {"seed": args.seed, "summary": {"n": args.n}, "figures": []}

    def fake_search(**kwargs):
        calls.append(kwargs["search"].objective)
        kwargs["search"].callback(0, 1, 0.5)
        return {"check": {"ratio": 1.0, "rate_l": 0.35, "success": True}, "history": [[0.5]]}

    monkeypatch.setattr(
        "jaxfish._cli.stability_reports.search_report", lambda found, settings: found
    )
    monkeypatch.setattr(sc, "_map_section", fake_map)
    monkeypatch.setattr(sc, "_mc_section", fake_mc)
    monkeypatch.setattr(
        "jaxfish._stability.worst_case.worst_case_search", lambda *, key, **kw: fake_search(**kw)
    )


def test_all_phases_run_and_json_is_strict(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr("jaxfish._cli.progress.DELAY_S", 0.0)  # the fake phases are instant
    calls = []
    _fake_phases(monkeypatch, calls)
    result = sc.stability_command(_args(tmp_path))
    assert calls == ["map", "mc", "rate", "ratio"]
    assert result["errors"] == [] and result["stability_map"]["worst"] is None  # NaN -> null
    assert result["worst_case"]["thinnest_margin"]["seeds"] == [1]  # the lowest ratio
    assert result["worst_case"]["slowest_rate"]["check"]["mc_fraction_with_lower_rate"] == 0.5
    on_disk = _strict((tmp_path / "out" / "stability.json").read_text())
    assert on_disk == _strict(json.dumps(result, allow_nan=False))
    err = capsys.readouterr().err
    # The progress bar on stderr names each phase and the search's steps.
    for phase in ("stability maps", "Monte Carlo", "worst-case search", "step 0/1", "3/3"):
        assert phase in err


@pytest.mark.parametrize("fails", [False, True])
def test_the_assumption_studies_run_beside_the_other_phases(tmp_path, monkeypatch, fails):
    """Started first, in a thread of their own: their result (or their error) lands in
    its section at the end, in the phases' order, the others' results untouched."""
    import threading

    calls = []
    _fake_phases(monkeypatch, calls)
    main = threading.get_ident()

    def studies(bar):
        calls.append(("assumptions", threading.get_ident() != main))
        if fails:
            raise RuntimeError("injected")
        return {"slope": 2.0}

    monkeypatch.setattr(sc, "_assumption_section", studies)
    result = sc.stability_command(_args(tmp_path, no_assumptions=False))
    assert ("assumptions", True) in calls and {"map", "mc", "rate", "ratio"} <= set(calls)
    assert list(result)[:4] == ["stability_map", "monte_carlo", "worst_case", "assumptions"]
    if fails:
        assert result["assumptions"] == {"error": "RuntimeError: injected"}
        assert result["errors"] == ["assumptions"]
    else:
        assert result["assumptions"] == {"slope": 2.0} and result["errors"] == []


@pytest.mark.parametrize("failing", ["map", "mc", "search", "check"])
def test_a_failed_phase_is_reported_and_the_rest_still_runs(tmp_path, monkeypatch, failing):
    calls = []
    _fake_phases(monkeypatch, calls)

    def boom(*args, **kwargs):
        raise RuntimeError("the ODE solve did not finish (injected)")

    if failing == "map":
        monkeypatch.setattr(sc, "_map_section", boom)
    elif failing == "mc":
        monkeypatch.setattr(sc, "_mc_section", boom)
    elif failing == "search":
        monkeypatch.setattr("jaxfish._stability.worst_case.worst_case_search", boom)
    else:  # the search returns, but its check is flagged as failed
        monkeypatch.setattr(
            "jaxfish._stability.worst_case.worst_case_search",
            lambda *, key, **kw: {
                "check": {"ratio": math.nan, "rate_l": math.nan, "success": False},
                "history": [[math.nan]],
            },
        )
    result = sc.stability_command(_args(tmp_path))
    text = json.dumps(result, allow_nan=False)  # strict: raises on NaN/inf
    assert _strict(text) == _strict((tmp_path / "out" / "stability.json").read_text())
    if failing == "map":
        assert result["stability_map"] == {
            "error": "RuntimeError: the ODE solve did not finish (injected)"
        }
        assert "mc" in calls and "rate" in calls and result["errors"] == ["stability_map"]
    elif failing == "mc":
        assert "error" in result["monte_carlo"] and "rate" in calls
        assert "skipped" in result["worst_case"]["thinnest_margin"]
        assert result["errors"] == ["monte_carlo"]
    elif failing == "search":
        assert result["worst_case"]["slowest_rate"]["error"].startswith("RuntimeError")
        assert result["errors"] == ["worst_case.slowest_rate", "worst_case.thinnest_margin"]
        assert result["monte_carlo"]["summary"] == {"n": 2}  # the earlier phase is kept
    else:
        assert result["errors"] == [
            "worst_case.slowest_rate.check",
            "worst_case.thinnest_margin.check",
        ]
        assert result["worst_case"]["slowest_rate"]["history_best_per_step"] == [None]


@pytest.mark.parametrize(
    "change, match",
    [
        (dict(n=0), "--n"),
        (dict(map_size=1), "--map-size"),
        (dict(search_starts=-1), "--search-starts"),
        (dict(search_steps=0), "--search-steps"),
        (dict(search_patience=-1), "--search-patience"),
        (dict(chunk_size=0), "--chunk-size"),
        (dict(t1=-1.0), "--t1"),
        (dict(t1=math.inf), "--t1"),
    ],
)
def test_bad_options_name_the_option(tmp_path, change, match):
    with pytest.raises(ValueError, match=match):
        sc.stability_command(_args(tmp_path, **change))


def test_check_point_flags_a_solve_out_of_steps():
    """The failure of `jaxfish stability --n 64`: the check's solve ran out of steps and
    raised. Now it is flagged, with NaN rates, and the shorter horizons are kept."""
    point = dict(default_point(), freq_hz=0.3)
    check = check_point(point, t1=2.0, max_steps=20, extensions=1)
    assert not bool(check.success) and int(check.status) == jf.SweepStatus.MAX_STEPS
    assert np.isnan(check.rate_l) and np.isnan(check.ratio) and not bool(check.meets)
    assert check.horizon_status.tolist() == [jf.SweepStatus.MAX_STEPS]
    # The command's report words the flag (and stays strict JSON).
    rep = check_report(check)
    assert rep["success"] is False and "max_steps=20" in rep["error"]
    assert rep["history"][0]["success"] is False
    _strict(json.dumps(clean(rep), allow_nan=False))
    # the same point with enough steps is measured (and lambda is the spectral abscissa).
    ok = check_point(point, t1=2.0, max_steps=100_000, extensions=0)
    assert bool(ok.success) and int(ok.status) == jf.SweepStatus.OK
    assert check_report(ok)["error"] is None and np.isfinite(ok.rate_l)
    model = jf.TrackingModel()
    assert float(ok.lam) == pytest.approx(
        -float(jf.spectral_abscissa(model, 2 * np.pi * 0.3)), rel=1e-12
    )
    assert float(ok.lam) == pytest.approx(float(check.lam), rel=1e-12)


@pytest.mark.slow
@pytest.mark.parametrize("n, seed", [(2, 0), (3, 1), (4, 7)])
def test_command_completes_and_prints_strict_json(tmp_path, n, seed):
    """The real command, small sizes, as a user runs it."""
    env = dict(os.environ, JAXFISH_CACHE_DIR=str(tmp_path / "cache"))
    cmd = [sys.executable, "-m", "jaxfish", "stability", "--n", str(n), "--seed", str(seed)]
    cmd += ["--t1", "10", "--chunk-size", "2", "--map-size", "4", "--search-starts", "1"]
    cmd += ["--search-steps", "1", "--no-assumptions", "--json", "--out", str(tmp_path / "o")]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=1800)
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = _strict(proc.stdout)
    assert {"stability_map", "monte_carlo", "worst_case", "errors"} <= set(result)
    assert result["monte_carlo"]["seed"] == seed and result["errors"] == []
    # The progress bar on stderr: its three stages, named as they run, to the end.
    for phase in ("stability maps", "worst-case search", "3/3"):
        assert phase in proc.stderr


def test_default_point_is_the_modules_defaults():
    """The search's fixed coordinates rebuild exactly the default modules (not a copy)."""
    import jax.numpy as jnp

    import jaxfish as jf
    from jaxfish._stability.monte_carlo import complete_sample, sample_modules

    point = default_point()
    model, ident, stim = sample_modules(
        complete_sample({k: jnp.asarray(v) for k, v in point.items()})
    )
    default_model, default_ident = jf.TrackingModel(), jf.AdaptiveIdentifier()
    for name in ("k1", "k2", "k3", "k4", "zeta", "tau"):
        assert float(getattr(model, name)) == float(getattr(default_model, name)), name
    np.testing.assert_allclose(ident.Am, default_ident.Am, rtol=0, atol=0)
    np.testing.assert_allclose(ident.Q, default_ident.Q, rtol=0, atol=1e-15)
    assert float(ident.gamma) == float(default_ident.gamma)
    assert float(stim.amplitude) == float(jf.Sine(0.55).amplitude)
    assert point["theta0"] == -((2 * np.pi * 0.1) ** 2)

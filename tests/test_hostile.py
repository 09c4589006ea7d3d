"""Hostile inputs and faults, across the API and the command line.

Each case asserts the error type (or the exit status) and that the message names the
offending argument, option or file. Command-line cases run `jaxfish._cli.main.main` in-process
(one line on stderr, status 2, no traceback); a few run `python -m jaxfish` as a user would.
"""

import json
import math
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.io

import jaxfish as jf
from jaxfish._cli.json_output import clean, dumps
from jaxfish._cli.main import main
from jaxfish._simulate import DEFAULT_MAX_SAMPLES, MAX_SAMPLES, SolverError, default_ts

NAN, INF = float("nan"), float("inf")

# --- module constructors -------------------------------------------------------------------

_BAD_REAL = [
    (NAN, ValueError),
    (INF, ValueError),
    ("1.0", TypeError),
    (None, TypeError),
    (True, TypeError),
    (1 + 2j, TypeError),
]
MODULE_CASES = (
    [(jf.TrackingModel, {f: v}, exc, f) for f in ("k1", "k4", "tau") for v, exc in _BAD_REAL]
    + [
        (jf.TrackingModel, {f: v}, exc, f)
        for f in ("k2", "k3", "zeta")
        for v, exc in _BAD_REAL[::2]
    ]
    + [
        (jf.TrackingModel, dict(tau=-0.1), ValueError, "tau"),
        (jf.TrackingModel, dict(tau=0.0), ValueError, "tau"),
        (jf.TrackingModel, dict(zeta=-0.5), ValueError, "zeta"),
        (jf.TrackingModel, dict(pade_order=0), ValueError, "pade_order"),
        (jf.TrackingModel, dict(pade_order="2"), TypeError, "pade_order"),
        (jf.TrackingModel, dict(pade_order=2.0), TypeError, "pade_order"),
        (jf.TrackingModel, dict(k1=np.ones(2), k2=np.ones(3)), ValueError, "k2"),
        (jf.AdaptiveIdentifier, dict(gamma=-1.0), ValueError, "gamma"),
        (jf.AdaptiveIdentifier, dict(gamma="fast"), TypeError, "gamma"),
        (jf.AdaptiveIdentifier, dict(gamma="200"), TypeError, "gamma"),
        (jf.AdaptiveIdentifier, dict(gamma=1j), TypeError, "gamma"),
        (jf.AdaptiveIdentifier, dict(omega_min=-1.0), ValueError, "omega_min"),
        (jf.AdaptiveIdentifier, dict(omega_min="x"), TypeError, "omega_min"),
        (jf.AdaptiveIdentifier, dict(Am=np.eye(3)), ValueError, "Am"),
        (jf.AdaptiveIdentifier, dict(Am=np.eye(2)), ValueError, "Am"),
        (jf.AdaptiveIdentifier, dict(Q=[[1.0, NAN], [NAN, 1.0]]), ValueError, "Q"),
        (jf.AdaptiveIdentifier, dict(Q="identity"), TypeError, "Q"),
        (
            jf.AdaptiveIdentifier,
            dict(gamma=np.ones(3), Am=np.broadcast_to([[-4.0, 1.0], [-4.0, -4.0]], (2, 2, 2))),
            ValueError,
            "gamma",
        ),
        (jf.Sine, dict(freq_hz=0.0), ValueError, "freq_hz"),
        (jf.Sine, dict(freq_hz=-0.5), ValueError, "freq_hz"),
        (jf.Sine, dict(freq_hz=INF), ValueError, "freq_hz"),
        (jf.Sine, dict(freq_hz=None), TypeError, "freq_hz"),
        (jf.Sine, dict(freq_hz=True), TypeError, "freq_hz"),
        (jf.Sine, dict(freq_hz=0.5j), TypeError, "freq_hz"),
        (jf.Sine, dict(freq_hz=0.5, amplitude=0.0), ValueError, "amplitude"),
        (jf.Sine, dict(freq_hz=0.5, amplitude=NAN), ValueError, "amplitude"),
        (jf.Sine, dict(freq_hz=0.5, phase=INF), ValueError, "phase"),
        (jf.Sine, dict(freq_hz=0.5, phase="0"), TypeError, "phase"),
        (jf.Sine, dict(freq_hz=np.ones(2), amplitude=np.ones(3)), ValueError, "amplitude"),
        (jf.SumOfSines, dict(freqs_hz=[], amplitudes=[]), ValueError, "freqs_hz"),
        (jf.SumOfSines, dict(freqs_hz=[0.1, 0.2], amplitudes=[1.0]), ValueError, "amplitudes"),
        (jf.SumOfSines, dict(freqs_hz=[0.1, NAN], amplitudes=[1.0, 1.0]), ValueError, "freqs_hz"),
        (jf.SumOfSines, dict(freqs_hz=[0.1], amplitudes=["a"]), TypeError, "amplitudes"),
        (
            jf.SumOfSines,
            dict(freqs_hz=[0.1], amplitudes=[1.0], ideal_freq_hz=-1.0),
            ValueError,
            "ideal_freq_hz",
        ),
        (jf.DampedOscillator, dict(k4=2.0, zeta=-0.1), ValueError, "zeta"),
        (jf.DampedOscillator, dict(k4=NAN, zeta=0.1), ValueError, "k4"),
        (jf.DampedOscillator, dict(k4="2", zeta=0.1), TypeError, "k4"),
        (jf.SecondOrderPathway, dict(k1=None, k2=1.0, k3=1.0), TypeError, "k1"),
        (jf.SecondOrderPathway, dict(k1=1.0, k2=1.0, k3=INF), ValueError, "k3"),
        (jf.PadeDelay, dict(tau=0.0), ValueError, "tau"),
        (jf.PadeDelay, dict(tau=0.1, order=0), ValueError, "order"),
        (jf.PadeDelay, dict(tau=0.1, order=True), TypeError, "order"),
        (jf.PadeDelay, dict(tau=0.1, order="2"), TypeError, "order"),
    ]
)


@pytest.mark.parametrize(
    "cls,kwargs,exc,name", MODULE_CASES, ids=[f"{c.__name__}-{k}" for c, k, _, _ in MODULE_CASES]
)
def test_module_fields(cls, kwargs, exc, name):
    with pytest.raises(exc) as info:
        cls(**kwargs)
    assert name in str(info.value)


# --- simulate ------------------------------------------------------------------------------


def _three():
    return jf.TrackingModel(), jf.AdaptiveIdentifier(), jf.Sine(0.55)


SIMULATE_CASES = [
    (dict(t1="10"), TypeError, "t1"),
    (dict(t1=None), TypeError, "t1"),
    (dict(t1=INF), ValueError, "t1"),
    (dict(t1=-1.0), ValueError, "t1"),
    (dict(t1=[1.0, 2.0]), ValueError, "t1"),
    (dict(t1=1.0, rtol=-1.0), ValueError, "rtol"),
    (dict(t1=1.0, rtol=0.0), ValueError, "rtol"),
    (dict(t1=1.0, rtol=NAN), ValueError, "rtol"),
    (dict(t1=1.0, rtol="1e-8"), TypeError, "rtol"),
    (dict(t1=1.0, atol=-1e-10), ValueError, "atol"),
    (dict(t1=1.0, atol=INF), ValueError, "atol"),
    (dict(t1=1.0, atol=None), TypeError, "atol"),
    (dict(t1=1.0, max_steps=0), ValueError, "max_steps"),
    (dict(t1=1.0, max_steps=-5), ValueError, "max_steps"),
    (dict(t1=1.0, max_steps=10.5), TypeError, "max_steps"),
    (dict(t1=1.0, max_steps=True), TypeError, "max_steps"),
    (dict(t1=1.0, max_steps="1000"), TypeError, "max_steps"),
    (dict(t1=1.0, dt0=-0.01), ValueError, "dt0"),
    (dict(t1=1.0, dt0=5.0), ValueError, "dt0"),
    (dict(t1=1.0, dt0=NAN), ValueError, "dt0"),
    (dict(t1=1.0, ts=[0.0, NAN]), ValueError, "ts"),
    (dict(t1=1.0, ts=["a", "b"]), TypeError, "ts"),
    (dict(t1=1.0, ts=[0.5, 0.2]), ValueError, "ts"),
    (dict(t1=1.0, ts=[-0.5, 0.2]), ValueError, "ts"),
    (dict(t1=1.0, ts=[]), ValueError, "ts"),
    (dict(t1=1.0, ts=np.linspace(0, 1.0, MAX_SAMPLES + 1)), ValueError, "ts"),
    (dict(t1=1.0, theta0=True), TypeError, "theta0"),
    (dict(t1=1.0, theta0="-1"), TypeError, "theta0"),
    (dict(t1=1.0, theta0=-1j), TypeError, "theta0"),
    (dict(t1=1.0, theta0=INF), ValueError, "theta0"),
    (dict(t1=1.0, theta0=np.zeros(3)), ValueError, "theta0"),
    (dict(t1=1.0, r_hat0=(0.0,)), ValueError, "r_hat0"),
    (dict(t1=1.0, r_hat0="ab"), TypeError, "r_hat0"),
    (dict(t1=1.0, r_hat0=(INF, 0.0)), ValueError, "r_hat0"),
    (dict(t1=1.0, x0=np.zeros(5)), ValueError, "x0"),
    (dict(t1=1.0, x_ideal0=np.zeros((6, 1))), ValueError, "x_ideal0"),
    (dict(t1=1.0, solver="tsit5"), TypeError, "solver"),
    (dict(t1=1.0, stepsize_controller=1e-3), TypeError, "stepsize_controller"),
    (dict(t1=1.0, adjoint="backsolve"), TypeError, "adjoint"),
    (dict(t1=1.0, dtype="int32"), TypeError, "dtype"),
]


@pytest.mark.parametrize("kwargs,exc,name", SIMULATE_CASES, ids=[c[2] for c in SIMULATE_CASES])
def test_simulate_options(kwargs, exc, name):
    with pytest.raises(exc) as info:
        jf.simulate(*_three(), **kwargs)
    assert name in str(info.value)


@pytest.mark.parametrize("position", [0, 1, 2])
def test_simulate_module_types(position):
    args = list(_three())
    args[position] = 0.55
    with pytest.raises(TypeError, match=("model", "identifier", "stimulus")[position]):
        jf.simulate(*args, t1=1.0)


def test_default_saving_is_bounded():
    """A long run with the default `ts` saves at most DEFAULT_MAX_SAMPLES evenly spaced
    samples (t1 = 1e7 s asked for 1e9 samples, tens of GB, before)."""
    ts = np.asarray(default_ts(1e7))
    assert ts.shape == (DEFAULT_MAX_SAMPLES,) and ts[0] == 0.0 and ts[-1] == 1e7
    np.testing.assert_allclose(np.diff(ts), 1e7 / (DEFAULT_MAX_SAMPLES - 1), rtol=1e-9)
    short = np.asarray(default_ts(2.0))  # below the cap: 100 samples per second
    np.testing.assert_allclose(short, np.linspace(0.0, 2.0, 201), rtol=0, atol=0)


def test_solver_failure_is_an_error_naming_max_steps():
    with pytest.raises(SolverError, match="max_steps=3"):
        jf.simulate(*_three(), t1=5.0, run=jf.RunSettings(max_steps=3))
    assert issubclass(SolverError, RuntimeError)


def test_too_short_run_gives_nan_with_warning_not_a_number():
    """0.1 Hz over 3 s: no whole period in the window. The old code returned gain 0.818
    here against the analytic 1.000; a run long enough matches the analytic response."""
    model, ident = jf.TrackingModel(), jf.AdaptiveIdentifier()
    short = jf.simulate(model, ident, jf.Sine(0.1), t1=3.0)
    with pytest.warns(RuntimeWarning, match="steady_state"):
        ss = short.steady_state()
    assert all(math.isnan(float(v)) for v in ss.values())
    with pytest.warns(RuntimeWarning, match="convergence_time"):
        assert math.isnan(float(short.convergence_time()))
    long = jf.simulate(model, ident, jf.Sine(0.1), t1=60.0)
    h = complex(jf.frequency_response(model, 0.1))
    assert float(long.steady_state()["gain_ideal"]) == pytest.approx(abs(h), rel=1e-3)
    # Samples coarser than a few per period alias the phasor: NaN, not a number.
    n = long.ts.shape[0]
    coarse = jax.tree_util.tree_map(lambda x: x[::1000] if x.shape[:1] == (n,) else x, long)
    with pytest.warns(RuntimeWarning, match="samples per stimulus period"):
        assert math.isnan(float(coarse.steady_state()["gain"]))
    for bad, exc in ((0.0, ValueError), (1.5, ValueError), ("half", TypeError)):
        with pytest.raises(exc, match="fraction"):
            long.steady_state(fraction=bad)
        with pytest.raises(exc, match="band"):
            long.convergence_time(band=bad)


# --- linear analysis -----------------------------------------------------------------------

LINEAR_CASES = [
    (jf.frequency_response, (jf.TrackingModel(), "0.5"), TypeError, "freq_hz"),
    (jf.frequency_response, (jf.TrackingModel(), None), TypeError, "freq_hz"),
    (jf.frequency_response, (jf.TrackingModel(), [0.1, NAN]), ValueError, "freq_hz"),
    (jf.frequency_response, (jf.TrackingModel(), -1.0), ValueError, "freq_hz"),
    (jf.frequency_response, (jf.TrackingModel(), 0.5j), TypeError, "freq_hz"),
    (jf.frequency_response, ("model", 0.5), TypeError, "model"),
    (jf.closed_loop_matrix, (jf.TrackingModel(), -1.0), ValueError, "omega"),
    (jf.closed_loop_matrix, (jf.TrackingModel(), INF), ValueError, "omega"),
    (jf.closed_loop_matrix, (jf.TrackingModel(), "3"), TypeError, "omega"),
    (jf.spectral_abscissa, (jf.TrackingModel(), NAN), ValueError, "omega"),
    (jf.spectral_abscissa, (jf.TrackingModel(), True), TypeError, "omega"),
    (jf.spectral_abscissa, (None, 3.0), TypeError, "model"),
    (jf.frequency_response, (jf.TrackingModel(k1=np.ones(2)), np.ones(3)), ValueError, "freq_hz"),
    (jf.spectral_abscissa, (jf.TrackingModel(k1=np.ones(2)), np.ones(3)), ValueError, "omega"),
]


@pytest.mark.parametrize(
    "fn,args,exc,name", LINEAR_CASES, ids=[f"{c[0].__name__}-{c[3]}" for c in LINEAR_CASES]
)
def test_linear_arguments(fn, args, exc, name):
    with pytest.raises(exc) as info:
        fn(*args)
    assert name in str(info.value)


# --- grid ----------------------------------------------------------------------------------

GRID_CASES = [
    (dict(freq_hz=["a", "b"]), TypeError, "freq_hz"),
    (dict(freq_hz=[[0.1, 0.2]]), ValueError, "freq_hz"),
    (dict(freq_hz=[]), ValueError, "freq_hz"),
    (dict(k4=[1.0, NAN]), ValueError, "k4"),
    (dict(k4=[1.0, INF]), ValueError, "k4"),
    (dict(zeta=[-1.0, 0.1]), ValueError, "zeta"),
    (dict(speed=[1.0]), ValueError, "speed"),
    (dict(pade_order=[1.0, 2.0]), ValueError, "pade_order"),
    (dict(freq_hz=[0.1], theta0=None), TypeError, "theta0"),
    (dict(freq_hz=[0.1], model="default"), TypeError, "model"),
    (dict(), ValueError, "axis"),
]


@pytest.mark.parametrize("kwargs,exc,name", GRID_CASES, ids=[c[2] for c in GRID_CASES])
def test_grid_axes(kwargs, exc, name):
    with pytest.raises(exc) as info:
        jf.grid(**kwargs)
    assert name in str(info.value)


# --- files ---------------------------------------------------------------------------------


def _limbs_files(tmp_path):
    good = tmp_path / "good.mat"
    scipy.io.savemat(good, {"fish": {"luxTickActual": 1.0, "fishX": np.zeros((2, 50))}})
    corrupt = tmp_path / "corruptOriginal.mat"
    corrupt.write_bytes(good.read_bytes()[:200])
    text = tmp_path / "notes.txt"
    text.write_text("freq,gain\n0.1,1.0\n" * 20)
    (tmp_path / "folder").mkdir()
    return {
        "missing": (tmp_path / "nobodyOriginal.mat", FileNotFoundError),
        "directory": (tmp_path / "folder", ValueError),
        "text": (text, ValueError),
        "corrupt": (corrupt, ValueError),
        "fields": (good, ValueError),
    }


@pytest.mark.parametrize("case", ["missing", "directory", "text", "corrupt", "fields"])
def test_load_limbs_faults(tmp_path, case):
    path, exc = _limbs_files(tmp_path)[case]
    with pytest.raises(exc) as info:
        jf.load_limbs(path)
    assert str(path) in str(info.value)


# --- the command line, in-process ----------------------------------------------------------


@pytest.fixture
def no_data_env(monkeypatch):
    monkeypatch.delenv("JAXFISH_DATA", raising=False)


def _files(tmp_path):
    a_file = tmp_path / "a_file.txt"
    a_file.write_text("not a directory")
    fake = tmp_path / "fake.mat"
    fake.write_text("not a MATLAB file\n" * 10)
    (tmp_path / "empty").mkdir(exist_ok=True)
    csv = tmp_path / "bode.csv"
    csv.write_text("freq_hz,gain,phase_deg\n0.1,0.9,-10\n0.5,0.8,-40\n")
    return dict(FILE=str(a_file), FAKE=str(fake), EMPTY=str(tmp_path / "empty"), CSV=str(csv))


CLI_CASES = [
    ("simulate --t1 -1", "--t1"),
    ("simulate --t1 abc", "--t1"),
    ("simulate --t1 inf", "--t1"),
    ("simulate --freq-hz nan", "--freq-hz"),
    ("simulate --freq-hz 0", "--freq-hz"),
    ("simulate --gamma -200", "--gamma"),
    ("simulate --rtol 0", "--rtol"),
    ("simulate --atol -1", "--atol"),
    ("simulate --max-steps 1.5", "--max-steps"),
    ("simulate --max-steps 0", "--max-steps"),
    ("simulate --theta0 nan", "--theta0"),
    ("simulate --amplitude 0", "amplitude"),
    ("simulate --bogus 1", "--bogus"),
    ("sweep --grid k4=1:2", "--grid"),
    ("sweep --grid k4=a,b", "--grid"),
    ("sweep --grid k4=1:3:0", "--grid"),
    ("sweep --grid k4=1,nan", "--grid"),
    ("sweep --grid =1,2", "--grid"),
    ("sweep --grid speed=1,2", "speed"),
    ("sweep --grid zeta=-1,0.1", "zeta"),
    ("sweep --grid k4=1,2 --grid k4=3", "k4"),
    ("sweep --t1 0", "--t1"),
    ("sweep --rtol -1", "--rtol"),
    ("sweep --chunk-size 0", "--chunk-size"),
    ("sweep --chunk-size -1", "--chunk-size"),
    ("sweep --grid k4=1,2 --out {FILE}/sub", "--out"),
    ("reproduce --out {FILE}", "--out"),
    ("fit", "--data"),
    ("fit --data {FILE}.missing", "--data"),
    ("fit --data {EMPTY}", "hopeOriginal.mat"),
    ("fit --data {FAKE}", "fake.mat"),
    ("fit --data {CSV} --kind open", "--kind"),
    ("fit --data {CSV} --kind imp --zeta abc", "--zeta"),
    ("fit --data {CSV} --kind imp --out {FILE}", "--out"),
    ("fit --data {CSV} --kind cubic", "--kind"),
    ("fit --lux -57", "--lux"),
    ("fit --degree -1", "--degree"),
    ("sumofsines", "--data"),
    ("sumofsines --data {FILE}.missing", "--data"),
    ("sumofsines --data {FILE}", "not a directory"),
    ("sumofsines --data {EMPTY}", "hopeOriginal.mat"),
    ("sumofsines --data {EMPTY} --no-data", "--no-data"),
    ("sumofsines --gammas 20,-5", "--gammas"),
    ("sumofsines --gammas fast", "--gammas"),
    ("sumofsines --t1 -60", "--t1"),
    ("sumofsines --zeta -0.1", "--zeta"),
    ("sumofsines --no-data --out {FILE}", "--out"),
    ("sweep --engine gpu", "--engine"),
    ("stability --n abc", "--n"),
    ("stability --n 0", "--n"),
]


@pytest.mark.parametrize("line,name", CLI_CASES, ids=[c[0] for c in CLI_CASES])
def test_cli_user_errors(line, name, tmp_path, capsys, no_data_env):
    argv = line.format(**_files(tmp_path)).split()
    try:
        status = main(["--no-cache", *argv], configure_jax=False)
    except SystemExit as err:  # argparse's own exit
        status = err.code
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert status == 2, captured.err
    assert len(lines) == 1 and lines[0].startswith(f"jaxfish {argv[0]}: error:"), captured.err
    assert name in lines[0] and "Traceback" not in captured.err
    assert captured.out == ""


def test_cli_data_from_environment(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("JAXFISH_DATA", str(tmp_path / "gone"))
    assert main(["--no-cache", "sumofsines"], configure_jax=False) == 2
    assert "$JAXFISH_DATA" in capsys.readouterr().err


def test_cli_unusable_cache_is_a_warning(tmp_path, capsys, monkeypatch, no_data_env):
    blocker = tmp_path / "file"
    blocker.write_text("")
    monkeypatch.setenv("JAXFISH_CACHE_DIR", str(blocker / "cache"))
    assert main(["fit"], configure_jax=False) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert lines[0].startswith("jaxfish fit: warning: no compilation cache") and "cache" in lines[0]
    assert str(blocker) in lines[0] and lines[1].startswith("jaxfish fit: error: no data")


def test_cli_debug_shows_the_traceback_and_interrupt_is_130(capsys, monkeypatch):
    assert main(["--no-cache", "--debug", "stability", "--n", "0"], configure_jax=False) == 2
    err = capsys.readouterr().err
    assert "Traceback" in err and err.strip().splitlines()[-1].startswith(
        "jaxfish stability: error:"
    )
    from jaxfish._cli import simulate_sweep as _commands

    def interrupted(args):
        raise KeyboardInterrupt

    monkeypatch.setattr(_commands, "simulate_command", interrupted)
    assert main(["--no-cache", "simulate"], configure_jax=False) == 130


def test_cli_a_bug_keeps_its_traceback(monkeypatch):
    """An exception that is not a user error propagates (Python prints it, exit 1)."""
    from jaxfish._cli import simulate_sweep as _commands

    def broken(args):
        raise KeyError("internal")

    monkeypatch.setattr(_commands, "simulate_command", broken)
    with pytest.raises(KeyError):
        main(["--no-cache", "simulate"], configure_jax=False)


# --- JSON ----------------------------------------------------------------------------------


def test_json_writer_is_strict():
    value = {
        "nan": NAN,
        "inf": -INF,
        "array": np.array([1.0, NAN, INF]),
        "jax": jnp.array([2.0, jnp.inf]),
        "scalar": np.float32(0.5),
        "int": np.int64(3),
        "complex": 1 + 2j,
        "nested": ({"x": [NAN]},),
    }
    text = dumps(value)

    def refuse(name):
        raise AssertionError(f"non-standard JSON constant {name}")

    back = json.loads(text, parse_constant=refuse)
    assert back["nan"] is None and back["inf"] is None
    assert back["array"] == [1.0, None, None] and back["jax"] == [2.0, None]
    assert back["scalar"] == 0.5 and back["int"] == 3
    assert back["complex"] == {"real": 1.0, "imag": 2.0} and back["nested"] == [{"x": [None]}]
    assert clean(float("nan")) is None


def test_cli_json_has_no_infinity(capsys):
    """`simulate --t1 1 --json` printed Infinity: a 1 s run cannot tell convergence nor a
    steady state at 0.55 Hz, so both are null, and the analytic gain a number."""
    status = main(["--no-cache", "simulate", "--t1", "1", "--json"], configure_jax=False)
    captured = capsys.readouterr()
    assert status == 0

    def refuse(name):
        raise AssertionError(f"non-standard JSON constant {name}")

    out = json.loads(captured.out, parse_constant=refuse)
    assert out["adaptive"]["gain"] is None and out["convergence_time_s"] is None
    h = complex(jf.frequency_response(jf.TrackingModel(), 0.55))
    assert out["analytic"]["gain"] == pytest.approx(abs(h), rel=1e-12)
    assert any("steady_state" in w for w in out["warnings"])
    assert "jaxfish simulate: warning: steady_state" in captured.err


# --- the command line, as a user runs it ---------------------------------------------------


def _jaxfish(*args, env=None):
    env = dict(os.environ if env is None else env)
    return subprocess.run(
        [sys.executable, "-m", "jaxfish", "--no-cache", *args],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )


@pytest.mark.parametrize(
    "argv,name",
    [
        (["simulate", "--t1", "-1"], "--t1"),
        (["sumofsines", "--data", "/nonexistent/limbs"], "--data"),
        (["sweep", "--grid", "k4=1:2"], "--grid"),
    ],
)
def test_subprocess_user_error(argv, name):
    proc = _jaxfish(*argv)
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert (
        len(lines) == 1 and lines[0].startswith(f"jaxfish {argv[0]}: error:") and name in lines[0]
    )


def test_subprocess_version_and_help_without_matplotlib():
    proc = _jaxfish("--version")
    assert proc.returncode == 0 and proc.stdout.strip() == f"jaxfish {jf.__version__}"
    code = (
        "import sys\nfrom jaxfish._cli.main import main\n"
        "for cmd in ([], ['simulate'], ['sweep'], ['fit'], ['sumofsines'], ['stability'],"
        " ['reproduce']):\n"
        "    try:\n        main([*cmd, '--help'])\n    except SystemExit:\n        pass\n"
        "print('matplotlib' in sys.modules, file=sys.stderr)\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0 and proc.stderr.strip() == "False", proc.stderr
    assert "(default: 0.55)" in proc.stdout and "(default: 30.0)" in proc.stdout

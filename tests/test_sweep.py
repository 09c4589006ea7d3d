"""`jf.sweep` against a Python loop of `jf.simulate`, and its invariances."""

import os
import signal
import subprocess
import sys
import textwrap
import time

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd
import pytest
from conftest import BACKEND_XLA_FLAGS, assert_allclose

import jaxfish as jf

T1 = 30.0


@pytest.fixture(scope="module")
def batch():
    rng = np.random.default_rng(3)
    n = 24
    model = jf.TrackingModel(
        k1=rng.uniform(2.5, 3.8, n),
        k2=rng.uniform(0.4, 2.0, n),
        k3=rng.uniform(1.5, 4.0, n),
        k4=rng.uniform(0.5, 3.0, n),
        zeta=rng.uniform(0.05, 0.5, n),
        tau=rng.uniform(0.08, 0.15, n),
    )
    am = np.broadcast_to([[-4.0, 1.0], [-4.0, -4.0]], (n, 2, 2))
    ident = jf.AdaptiveIdentifier(
        am, np.broadcast_to(np.eye(2), (n, 2, 2)), rng.uniform(100, 300, n)
    )
    stim = jf.Sine(rng.uniform(0.1, 2.05, n), rng.uniform(0.5, 1.5, n), rng.uniform(0, 6, n))
    theta0 = rng.uniform(-20.0, 5.0, n)
    return model, ident, stim, theta0


def _one(tree, i):
    """System i of a batch whose every field has the leading batch axis."""
    return jax.tree_util.tree_map(lambda x: x[i], tree)


@pytest.fixture(scope="module")
def result(batch):
    """The XLA engine's sweep (the engine whose invariances the tests below check)."""
    model, ident, stim, theta0 = batch
    kw = dict(t1=T1, theta0=theta0, rtol=1e-10, atol=1e-10, progress=False)
    return jf.sweep(model, ident, stim, engine="xla", **kw)


@pytest.fixture(scope="module")
def native_result(batch):
    """The default engine's sweep (`"auto"`: the native kernel where a compiler is found)."""
    model, ident, stim, theta0 = batch
    return jf.sweep(
        model,
        ident,
        stim,
        t1=T1,
        initial=jf.InitialState(theta0=theta0),
        rtol=1e-10,
        atol=1e-10,
        progress=False,
    )


@pytest.mark.parametrize("engine", ["xla", "auto"])
def test_matches_loop_of_simulate(batch, engine, request):
    model, ident, stim, theta0 = batch
    result = request.getfixturevalue("result" if engine == "xla" else "native_result")
    for i in range(0, 24, 5):
        traj = jf.simulate(
            _one(model, i),
            _one(ident, i),
            _one(stim, i),
            t1=T1,
            initial=jf.InitialState(theta0=theta0[i]),
            rtol=1e-11,
            atol=1e-13,
        )
        assert_allclose(result.x_final[i], traj.x[-1], rtol=0, atol=1e-7)
        assert_allclose(result.x_ideal_final[i], traj.x_ideal[-1], rtol=0, atol=1e-7)
        assert_allclose(result.theta_hat_final[i], traj.theta_hat[-1], rtol=1e-9, atol=1e-8)
        assert_allclose(result.l_final[i], np.linalg.norm(traj.l[-1]), rtol=1e-4, atol=1e-8)
        # Sampled least squares (simulate) vs exact window quadratures (sweep).
        ss = traj.steady_state()
        assert_allclose(result.gain[i], ss["gain"], rtol=1e-6, atol=0)
        assert_allclose(result.phase_deg[i], ss["phase_deg"], rtol=0, atol=1e-3)
        t = np.asarray(traj.ts)
        t_w = float(jf._steady_state.steady_window(T1, stim.ideal_omega[i]))
        w = t >= t_w
        rms = np.sqrt(np.trapezoid(np.asarray(traj.e)[w] ** 2, t[w]) / (T1 - t[w][0]))
        assert_allclose(result.rms_error[i], rms, rtol=2e-3, atol=0)
        # Convergence time: step ends (sweep) vs 100 Hz samples (simulate).
        assert abs(float(result.convergence_time[i]) - float(traj.convergence_time())) < 0.05


def test_gain_matches_frequency_response_once_converged():
    freqs = np.array([0.25, 0.55, 0.95, 1.45])
    res = jf.sweep(
        jf.TrackingModel(),
        jf.AdaptiveIdentifier(),
        jf.Sine(freqs),
        t1=120.0,
        rtol=1e-10,
        atol=1e-10,
        progress=False,
    )
    h = np.asarray(jf.frequency_response(jf.TrackingModel(), freqs))
    for name in ("", "_ideal"):
        g = np.asarray(getattr(res, "gain" + name))
        p = np.radians(np.asarray(getattr(res, "phase_deg" + name)))
        assert_allclose(g * np.exp(1j * p), h, rtol=1e-5, atol=0)


def test_chunks_devices_and_order_do_not_change_results(batch, result):
    model, ident, stim, theta0 = batch
    kw = dict(t1=T1, theta0=theta0, rtol=1e-10, atol=1e-10, progress=False, engine="xla")
    variants = [
        jf.sweep(model, ident, stim, chunk_size=8, **kw),
        jf.sweep(model, ident, stim, chunk_size=6, sort=False, **kw),
    ]
    # Each lane runs the same vectorised arithmetic whatever its chunk or position, so
    # the results are bitwise identical.
    one_device = jf.sweep(model, ident, stim, devices=jax.devices()[:1], **kw)
    # One device compiles without the SPMD partitioner (other fusions, other rounding in
    # some lanes): the same statuses and, to within the tolerance, the same numbers.
    np.testing.assert_array_equal(one_device.status, result.status)
    for name in ("x_final", "theta_hat_final", "gain", "phase_deg"):
        a, b = np.asarray(getattr(result, name)), np.asarray(getattr(one_device, name))
        assert_allclose(b, a, rtol=1e-7, atol=1e-9, err_msg=name)
    for other in variants:
        for name in (
            "x_final",
            "theta_hat_final",
            "gain",
            "phase_deg",
            "convergence_time",
            "num_steps",
        ):
            a, b = np.asarray(getattr(result, name)), np.asarray(getattr(other, name))
            np.testing.assert_array_equal(b, a, err_msg=name)


def test_grid_and_broadcasting():
    g = jf.grid(freq_hz=[0.25, 1.0], k4=[1.0, 2.0, 3.0])
    assert g.shape == (2, 3) and g.size == 6
    res = jf.sweep(
        g.model,
        g.identifier,
        g.stimulus,
        t1=20.0,
        initial=jf.InitialState(theta0=g.theta0),
        progress=False,
    )
    gain = g.reshape(res.gain)
    assert gain.shape == (2, 3)
    single = jf.sweep(
        jf.TrackingModel(k4=2.0), jf.AdaptiveIdentifier(), jf.Sine(1.0), t1=20.0, progress=False
    )
    assert_allclose(gain[1, 1], single.gain[0], rtol=1e-12, atol=0)
    assert g.coords["k4"][4] == 2.0 and g.coords["freq_hz"][4] == 1.0


def test_nonfinite_trajectories_are_flagged_not_averaged():
    gamma = np.array([200.0, 1e14, 200.0])
    res = jf.sweep(
        jf.TrackingModel(),
        jf.AdaptiveIdentifier(gamma=gamma),
        jf.Sine(0.55),
        t1=10.0,
        progress=False,
        max_steps=20_000,
    )
    assert list(np.asarray(res.finite)) == [True, False, True]
    failed = (jf.SweepStatus.NONFINITE, jf.SweepStatus.MAX_STEPS, jf.SweepStatus.DIVERGED)
    assert int(res.status[1]) in failed and int(res.status[0]) == jf.SweepStatus.OK
    assert np.isnan(float(res.gain[1])) and np.isnan(float(res.l_final[1]))
    s = res.summary()
    assert s["n_finite"] == 2 and sum(s["failures"].values()) == 1
    assert s["mean_gain"] == float(np.mean(np.asarray(res.gain)[[0, 2]]))


def test_fixed_step_rk4_and_float32(batch, result):
    model, ident, stim, theta0 = batch
    rk4 = jf.sweep(
        model,
        ident,
        stim,
        t1=T1,
        initial=jf.InitialState(theta0=theta0),
        method="rk4",
        dt=0.002,
        progress=False,
    )
    assert_allclose(rk4.x_final, result.x_final, rtol=0, atol=1e-5)
    f32 = jf.sweep(
        model,
        ident,
        stim,
        t1=T1,
        initial=jf.InitialState(theta0=theta0),
        rtol=1e-5,
        atol=1e-5,
        dtype=jnp.float32,
        progress=False,
    )
    assert f32.x_final.dtype == jnp.float32
    assert_allclose(f32.x_final, result.x_final, rtol=0, atol=5e-3)


def test_bad_sweep_arguments():
    m, i = jf.TrackingModel(), jf.AdaptiveIdentifier()
    with pytest.raises(ValueError, match="batch sizes differ"):
        jf.sweep(jf.TrackingModel(k4=np.ones(3)), i, jf.Sine(np.ones(4)), t1=10.0)
    with pytest.raises(ValueError, match="t1 = 10.0 s is too short"):
        jf.sweep(m, i, jf.Sine(0.05), t1=10.0)
    with pytest.raises(ValueError, match="dt is required"):
        jf.sweep(m, i, jf.Sine(0.5), t1=10.0, method="rk4")
    with pytest.raises(ValueError, match="method must be"):
        jf.sweep(m, i, jf.Sine(0.5), t1=10.0, method="euler", progress=False)
    with pytest.raises(ValueError, match="unknown grid axis"):
        jf.grid(kp=[1.0])


_SCRIPT = textwrap.dedent("""
    import sys, numpy as np, jax
    jax.config.update("jax_num_cpu_devices", 2)
    jax.config.update("jax_enable_x64", True)
    import jaxfish as jf
    f = np.linspace(0.2, 2.0, 12)
    jf.sweep(jf.TrackingModel(), jf.AdaptiveIdentifier(), jf.Sine(f), t1=20.0,
             out=sys.argv[1], chunk_size=2, progress=False, rtol=1e-9, atol=1e-9)
""")


def test_resume_after_sigkill_with_other_chunks_and_devices_is_bitwise_clean(tmp_path):
    out = tmp_path / "sweep"
    proc = subprocess.Popen(
        [sys.executable, "-c", _SCRIPT, str(out)],
        env=dict(os.environ, XLA_FLAGS=BACKEND_XLA_FLAGS),  # this process's XLA flags
    )
    deadline = time.time() + 240
    while time.time() < deadline and len(list(out.glob("chunk-*.parquet"))) < 2:
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    done = sorted(out.glob("chunk-*.parquet"))
    assert 2 <= len(done) < 6, "the run was not interrupted mid-way"
    stamps = {p.name: p.stat().st_mtime_ns for p in done}
    rows_done = len(pd.read_parquet(out))
    f = np.linspace(0.2, 2.0, 12)
    kw = dict(t1=20.0, progress=False, rtol=1e-9, atol=1e-9)
    args = (jf.TrackingModel(), jf.AdaptiveIdentifier(), jf.Sine(f))
    # Another chunk size: the finished rows are reused. (Not one device instead of two: a
    # single device compiles without the SPMD partitioner and, under XLA's CPU tuning,
    # rounds some lanes differently, as the sweep's docs say.)
    resumed = jf.sweep(*args, out=out, chunk_size=3, **kw)
    for p in done:  # finished chunks were read, not rewritten
        assert p.stat().st_mtime_ns == stamps[p.name]
    new = [p for p in out.glob("chunk-*.parquet") if p.name not in stamps]
    assert sum(len(pd.read_parquet(p)) for p in new) == 12 - rows_done
    fresh = jf.sweep(*args, **kw)
    for name in jf.SweepResult.__dataclass_fields__:
        if name != "inputs":
            np.testing.assert_array_equal(
                np.asarray(getattr(resumed, name)), np.asarray(getattr(fresh, name)), err_msg=name
            )
    table = pd.read_parquet(out).sort_values("index", ignore_index=True)
    pd.testing.assert_frame_equal(table, fresh.to_dataframe())
    with pytest.raises(ValueError, match="different sweep"):
        jf.sweep(jf.TrackingModel(k4=3.0), *args[1:], out=out, **kw)


_DEVICE_COUNTS = textwrap.dedent("""
    import numpy as np, jax
    jax.config.update("jax_num_cpu_devices", 4)
    jax.config.update("jax_enable_x64", True)
    import jaxfish as jf
    args = (jf.TrackingModel(), jf.AdaptiveIdentifier(), jf.Sine(np.linspace(0.1, 2.05, 96)))
    # Tsit5: the property is the SPMD program's, and Tsit5's is the quickest to compile.
    runs = [jf.sweep(*args, t1=20.0, progress=False, method="tsit5", rtol=1e-10, atol=1e-10,
                     devices=jax.devices()[:d], engine="xla") for d in (2, 3, 4)]
    for r in runs[1:]:
        for name in ("x_final", "gain", "convergence_time", "num_steps", "status"):
            np.testing.assert_array_equal(np.asarray(getattr(r, name)),
                                          np.asarray(getattr(runs[0], name)), err_msg=name)
    print("bitwise")
""")


def test_two_three_and_four_devices_are_bitwise_equal():
    """The SPMD program of 2, 3 or 4 devices gives every lane the same arithmetic."""
    done = subprocess.run(
        [sys.executable, "-c", _DEVICE_COUNTS], capture_output=True, text=True, timeout=600
    )
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip().endswith("bitwise")

"""Forward sensitivities through `jf.sweep` (`jax.jvp`, `jax.jacfwd`, `jax.linearize`)
against central differences of the sweep and against `diffrax.ForwardMode` on a direct
diffrax solve of the same system and the same window quadratures, on both engines (the
XLA lanes; the native kernel's own tangents, where a C compiler is found)."""

import shutil
import warnings
from typing import Any

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxfish as jf
from jaxfish._steady_state import steady_window
from jaxfish._system import array_vector_field, initial_state, layout_of, observe

T1 = 30.0
N = 8
FREQ = np.linspace(0.1, 1.5, N)
AMPLITUDE = np.linspace(0.5, 2.0, N)
# k1, k2, k3, tau, k4, zeta: the loop's six parameters.
NAMES = ("k1", "k2", "k3", "tau", "k4", "zeta")
P0 = np.array([3.037, 1.395, 2.297, 0.0918, 2.0, 0.1])
# Tsit5 (not the sweep's default Dopri8): the comparisons' tolerances below are set by
# its steps' rounding.
TOL = dict(method="tsit5", rtol=1e-10, atol=1e-10)
# The central differences' sweeps: accurate enough that their error (the solve's error
# over the step, about 1e-13 / 1e-4) is below the tolerance of the comparison; at
# rtol = 1e-10 the step control's own variation with the parameters shows, near 1e-5.
ACCURATE = dict(method="dopri8", rtol=1e-13, atol=1e-13)
OUTPUTS = ("gain", "phase_deg", "x_final", "theta_hat_final", "rms_error")


def _model(p):
    return jf.TrackingModel(**{k: p[..., i] for i, k in enumerate(NAMES)})


def _sweep(model, stimulus=None, theta0=None, **kw):
    stimulus = jf.Sine(FREQ, AMPLITUDE, 0.3) if stimulus is None else stimulus
    kw = {**TOL, "engine": "xla", **kw}
    return jf.sweep(
        model,
        jf.AdaptiveIdentifier(),
        stimulus,
        t1=T1,
        initial=jf.InitialState(theta0=theta0),
        progress=False,
        **kw,
    )


def _outputs(p, **kw):
    r = _sweep(_model(p), **kw)
    return {k: getattr(r, k) for k in OUTPUTS}


def _accurate(p):
    return _outputs(p, **ACCURATE)


def _central(fun, x, h):
    """Central differences of `fun` (a dict of arrays) at `x`, one column per entry."""
    cols = []
    for i in range(x.size):
        e = np.zeros_like(x)
        e.flat[i] = h.flat[i]
        hi, lo = fun(x + e), fun(x - e)
        cols.append({k: (np.asarray(hi[k]) - np.asarray(lo[k])) / (2 * h.flat[i]) for k in hi})
    return {k: np.stack([c[k] for c in cols], axis=-1) for k in cols[0]}


def _close(actual, desired, rel, what):
    """`|actual - desired| <= rel * max|desired|` per output column (the scale of the
    derivative, so that a near-zero entry is compared at its column's scale)."""
    actual, desired = np.asarray(actual), np.asarray(desired)
    assert np.all(np.isfinite(actual)) and np.all(np.isfinite(desired)), what
    axes = tuple(range(desired.ndim - 1))
    scale = np.max(np.abs(desired), axis=axes, keepdims=True)
    err = np.max(np.abs(actual - desired) / scale)
    assert err <= rel, f"{what}: max relative error {err:.3g} > {rel:.3g}"
    return err


@pytest.fixture(scope="module")
def jacobian():
    return jax.jacfwd(_outputs)(jnp.asarray(P0))


def test_jacfwd_against_central_differences(jacobian):
    primal = _sweep(_model(P0))
    assert np.all(np.asarray(primal.status) == 0)
    fd = _central(_accurate, P0, 1e-4 * P0)
    # The identifier sees the stimulus only: theta_hat does not depend on the loop.
    assert np.all(np.asarray(jacobian["theta_hat_final"]) == 0)
    assert np.max(np.abs(fd["theta_hat_final"])) < 1e-8
    for k in set(OUTPUTS) - {"theta_hat_final"}:
        assert jacobian[k].shape == np.shape(primal.gain if k != "x_final" else primal.x_final) + (
            6,
        )
        _close(jacobian[k], fd[k], 1e-6, k)


def _reference_gain_phase(p, freq, amplitude):
    """Gain and phase of one lane from diffrax (Dopri8, tight tolerances, forward mode):
    the transient to the window start, then the state with the window quadratures of
    `y r1` and `y r2 / w0` to `t1`."""
    model = _model(p)
    ident, stim = jf.AdaptiveIdentifier(), jf.Sine(freq, amplitude, 0.3)
    loop = model.loop(1)
    args = (loop, ident, stim, ident.precompute())
    y0 = jnp.stack(initial_state(model, ident, stim, ident.default_theta0(), (0.0, 0.0)))
    w0 = 2 * jnp.pi * freq
    t_w = steady_window(T1, w0, 0.5)
    size = layout_of(loop, ident, stim).size

    def window_field(t, z, args):
        y = z[:size]
        named = observe(loop, ident, stim, tuple(y[i] for i in range(size)))
        rates = jnp.stack([named["y"] * named["r"][0], named["y"] * named["r"][1] / w0])
        return jnp.concatenate([array_vector_field(t, y, args), rates])

    def solve(field, t0, t1, z0):
        sol = diffrax.diffeqsolve(
            diffrax.ODETerm(field),
            diffrax.Dopri8(),
            t0=t0,
            t1=t1,
            dt0=None,
            y0=z0,
            args=args,
            stepsize_controller=diffrax.PIDController(rtol=1e-12, atol=1e-12),
            adjoint=diffrax.ForwardMode(),
            max_steps=200_000,
        )
        assert sol.ys is not None
        return sol.ys[-1]

    y_w = solve(array_vector_field, 0.0, t_w, y0)
    q = solve(window_field, t_w, T1, jnp.concatenate([y_w, jnp.zeros(2)]))[size:]
    norm = 2.0 / (amplitude**2 * (T1 - t_w))
    return {"gain": jnp.hypot(q[0], q[1]) * norm, "phase_deg": jnp.degrees(jnp.arctan2(q[1], q[0]))}


@pytest.fixture(scope="module")
def forward_mode():
    """`diffrax.ForwardMode` derivatives of the gain and phase of the N lanes."""
    return jax.jit(
        jax.vmap(jax.jacfwd(_reference_gain_phase), in_axes=(None, 0, 0)),
    )(jnp.asarray(P0), jnp.asarray(FREQ), jnp.asarray(AMPLITUDE))


def test_jacfwd_against_diffrax_forward_mode(jacobian, forward_mode):
    for k in ("gain", "phase_deg"):
        _close(jacobian[k], forward_mode[k], 1e-6, k)


@pytest.mark.slow  # three more compiled programs (jvp, linearize, dopri8 differences)
def test_jvp_linearize_and_other_inputs():
    """`jax.jvp` and `jax.linearize` in the loop parameters agree with `jacfwd`'s
    columns; tangents in the stimulus (frequency, amplitude: the window moves with the
    frequency) and the initial condition `theta0` agree with central differences."""
    p = jnp.asarray(P0)
    v = jnp.asarray([0.3, -0.2, 0.1, 0.05, 1.0, -0.4])
    fd_p = _central(lambda s: _accurate(P0 + s[0] * np.asarray(v)), np.zeros(1), np.array([1e-4]))
    out, dot = jax.jvp(_outputs, (p,), (v,))
    lin_out, lin = jax.linearize(_outputs, p)
    dot_lin = lin(v)
    for k in ("gain", "phase_deg", "x_final"):
        _close(dot[k][..., None], fd_p[k], 1e-6, f"jvp {k}")
        _close(dot_lin[k], dot[k], 1e-12, f"linearize {k}")
        np.testing.assert_allclose(
            np.asarray(lin_out[k]), np.asarray(out[k]), rtol=1e-9, atol=1e-12
        )

    def of_inputs(x, **kw):
        freq, amplitude, theta0 = x[:N], x[N : 2 * N], x[2 * N :]
        r = _sweep(_model(P0), jf.Sine(freq, amplitude, 0.3), theta0=theta0, **kw)
        return {k: getattr(r, k) for k in ("gain", "phase_deg", "x_final")}

    x0 = np.concatenate([FREQ, AMPLITUDE, np.full(N, -0.5)])
    u = np.concatenate([np.linspace(-1, 1, N), np.linspace(1, 2, N), np.linspace(2, -1, N)])
    _, dot_x = jax.jvp(of_inputs, (jnp.asarray(x0),), (jnp.asarray(u),))
    fd_x = _central(lambda s: of_inputs(x0 + s[0] * u, **ACCURATE), np.zeros(1), np.array([1e-5]))
    for k in ("gain", "phase_deg", "x_final"):
        _close(dot_x[k][..., None], fd_x[k], 1e-6, f"stimulus/theta0 {k}")


def test_failed_lane_has_nan_tangent():
    """A lane that is not OK (here an ideal loop that is not Hurwitz) has NaN values and
    NaN tangents; the others' tangents are finite."""
    p = np.broadcast_to(P0, (N, 6)).copy()
    p[2, 0] = -5.0  # k1 < 0: no steady state
    res, dot = jax.jvp(lambda q: _sweep(_model(q)), (jnp.asarray(p),), (jnp.ones((N, 6)),))
    status = np.asarray(res.status)
    assert status[2] != 0 and np.all(np.delete(status, 2) == 0)
    for k in ("gain", "phase_deg", "x_final", "rms_error", "theta_hat_final"):
        d = np.asarray(getattr(dot, k))
        assert np.all(np.isnan(d[2])), k
        assert np.all(np.isfinite(np.delete(d, 2, axis=0))), k
    assert np.all(np.asarray(dot.convergence_time)[np.delete(np.arange(N), 2)] == 0)


def test_primal_under_jvp_is_the_sweep():
    """The step control sees the primal only: the sweep's values under `jax.jvp` are the
    primal sweep's, with the same statuses, to within the solver's tolerance (XLA
    compiles the larger program differently, and the controller amplifies the rounding
    of the error estimate into the step sizes, so a lane may take a step more or less:
    as between one device and two); `convergence_time`, a step-end time, to far less
    than a step."""
    plain = _sweep(_model(P0))
    res, _ = jax.jvp(lambda q: _sweep(_model(q)), (jnp.asarray(P0),), (jnp.ones(6),))
    np.testing.assert_array_equal(np.asarray(res.status), np.asarray(plain.status))
    steps, plain_steps = np.asarray(res.num_steps), np.asarray(plain.num_steps)
    assert np.all(np.abs(steps - plain_steps) <= 2 + 0.001 * plain_steps)
    for k in ("gain", "phase_deg", "x_final"):
        np.testing.assert_allclose(
            np.asarray(getattr(res, k)), np.asarray(getattr(plain, k)), rtol=1e-9, atol=1e-12
        )
    np.testing.assert_allclose(
        np.asarray(res.convergence_time), np.asarray(plain.convergence_time), rtol=0, atol=1e-3
    )


def test_traced_inputs_are_checked():
    model = _model(P0)

    def stored(k1):
        return _sweep(eqx_replace(model, k1), out="somewhere").gain

    with pytest.raises(ValueError, match="out="):
        jax.jvp(stored, (jnp.asarray(3.0),), (jnp.asarray(1.0),))


def eqx_replace(model, k1):
    import equinox as eqx

    return eqx.tree_at(lambda m: m.k1, model, k1)


# ---- The native kernel's own tangents (engine="native") ----

native = pytest.mark.skipif(
    shutil.which("gcc") is None and shutil.which("cc") is None, reason="no C compiler"
)
N_NATIVE = 64
# Every ninth lane is one of the XLA tests' lanes (compared with their Jacobian).
COMMON = slice(None, None, 9)
FREQ_NATIVE = np.linspace(0.1, 1.5, N_NATIVE)
FREQ_NATIVE[COMMON] = FREQ
AMPLITUDE_NATIVE = np.linspace(0.5, 2.0, N_NATIVE)
AMPLITUDE_NATIVE[COMMON] = AMPLITUDE
FAILED = 1  # a lane whose ideal loop is not Hurwitz (k1 < 0): NaN values and tangents
NATIVE_OUTPUTS = ("gain", "phase_deg", "x_final", "rms_error")
# Three components, multiples of 0.05 Hz: whole periods in the 20 s window.
FREQS_SOS = np.array([0.15, 0.55, 1.25])
SOS_T1, SOS_FRACTION = 40.0, 0.5
SOS_OUTPUTS = ("component_gain", "component_phase_deg", "x_final")


def _native_model(p, failed=True):
    k1, k2, k3, tau, k4, zeta = (jnp.broadcast_to(p[..., i], (N_NATIVE,)) for i in range(6))
    if failed:
        k1 = jnp.where(jnp.arange(N_NATIVE) == FAILED, -5.0, k1)
    return jf.TrackingModel(k1=k1, k2=k2, k3=k3, tau=tau, k4=k4, zeta=zeta)


def _sos_stimulus():
    rng = np.random.default_rng(3)
    return jf.SumOfSines(
        np.broadcast_to(FREQS_SOS, (N_NATIVE, 3)),
        rng.uniform(0.05, 0.5, (N_NATIVE, 3)),
        rng.uniform(0, 2 * np.pi, (N_NATIVE, 3)),
        ideal_freq_hz=0.55,
    )


def _native_outputs(p, stimulus=None, outputs=NATIVE_OUTPUTS, engine: Any = "native", **kw):
    # The single-sine lanes hold one failed lane.
    model = _native_model(p, failed=stimulus is None)
    stimulus = jf.Sine(FREQ_NATIVE, AMPLITUDE_NATIVE, 0.3) if stimulus is None else stimulus
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # no fallback to XLA
        r = jf.sweep(
            model,
            jf.AdaptiveIdentifier(),
            stimulus,
            engine=engine,
            progress=False,
            **{"t1": T1, **TOL, **kw},
        )
    assert r.engine == engine
    return {k: getattr(r, k) for k in outputs}


def _without_failed(d):
    return {k: np.delete(np.asarray(v), FAILED, axis=0) for k, v in d.items()}


@pytest.fixture(scope="module")
def native_jacobian():
    return jax.jacfwd(_native_outputs)(jnp.asarray(P0))


@native
def test_native_jacfwd_against_xla_central_differences_and_diffrax(
    native_jacobian, jacobian, forward_mode
):
    """`jax.jacfwd` of a 64-lane native sweep in the six loop parameters: its tangents
    (the kernel's variational equations) against central differences of the native
    sweep at tight tolerance, the XLA engine's tangents and `diffrax.ForwardMode` on the
    lanes they share; a failed lane has NaN tangents, the others finite ones."""
    for k in NATIVE_OUTPUTS:
        d = np.asarray(native_jacobian[k])
        assert np.all(np.isnan(d[FAILED])), k
        assert np.all(np.isfinite(np.delete(d, FAILED, axis=0))), k
    fd = _central(lambda p: _native_outputs(p, **ACCURATE), P0, 1e-4 * P0)
    jac, fd = _without_failed(native_jacobian), _without_failed(fd)
    for k in NATIVE_OUTPUTS:
        _close(jac[k], fd[k], 1e-6, f"native {k} against central differences")
    for k in ("gain", "phase_deg", "x_final", "rms_error"):
        # The two engines take the same steps up to rounding (the kernel's fused
        # multiply-adds): far below the solver's tolerance.
        _close(native_jacobian[k][COMMON], jacobian[k], 1e-8, f"native {k} against xla")
    for k in ("gain", "phase_deg"):
        _close(native_jacobian[k][COMMON], forward_mode[k], 1e-6, f"native {k} against diffrax")


@native
def test_native_jacfwd_of_sum_of_sines_components():
    """The per-component responses of a 3-sine stimulus (window quadratures against each
    component's sine and cosine): the native tangents against central differences."""
    stimulus = _sos_stimulus()

    def of(p, **kw):
        return _native_outputs(
            p, stimulus, SOS_OUTPUTS, t1=SOS_T1, window_fraction=SOS_FRACTION, **kw
        )

    jac = jax.jacfwd(of)(jnp.asarray(P0))
    assert jac["component_gain"].shape == (N_NATIVE, 3, 6)
    fd = _central(lambda p: of(p, **ACCURATE), P0, 1e-4 * P0)
    for k in SOS_OUTPUTS:
        _close(jac[k], fd[k], 1e-6, f"native {k}")


@native
@pytest.mark.slow  # the XLA engine's sum-of-sines sensitivity program (a long compilation)
def test_native_sum_of_sines_tangents_are_the_xla_engines():
    stimulus = _sos_stimulus()
    jac = {
        e: jax.jacfwd(
            lambda p, e=e: _native_outputs(
                p, stimulus, SOS_OUTPUTS, e, t1=SOS_T1, window_fraction=SOS_FRACTION
            )
        )(jnp.asarray(P0))
        for e in ("native", "xla")
    }
    for k in SOS_OUTPUTS:
        _close(jac["native"][k], jac["xla"][k], 1e-8, k)


@native
@pytest.mark.slow  # three more programs (jvp, linearize, one device)
def test_native_jvp_linearize_and_devices(native_jacobian):
    """`jax.jvp` and `jax.linearize` of a native sweep agree with `jacfwd`'s columns; the
    primal under `jax.jvp` is the primal sweep's (the rule runs the primal kernel: its
    states, steps and statuses bitwise; the metrics computed from them by XLA in a larger
    program, to rounding); the tangents on one device (all cores) are those on two
    devices, bitwise."""
    p = jnp.asarray(P0)
    v = jnp.asarray([0.3, -0.2, 0.1, 0.05, 1.0, -0.4])
    exact = ("x_final", "num_steps", "status")  # the kernel's own outputs

    def outputs(q):
        return _native_outputs(q, outputs=NATIVE_OUTPUTS + exact[1:])

    out, dot = jax.jvp(outputs, (p,), (v,))
    lin_out, lin = jax.linearize(outputs, p)
    dot_lin = lin(v)
    plain = outputs(P0)
    for k in NATIVE_OUTPUTS:
        want = _without_failed({k: np.asarray(native_jacobian[k]) @ np.asarray(v)})[k]
        got = _without_failed({k: dot[k]})[k]
        _close(got[..., None], want[..., None], 1e-12, f"jvp {k}")
        # The same kernel's tangents; the metrics' tangents from them in another program.
        np.testing.assert_allclose(
            np.asarray(dot_lin[k]), np.asarray(dot[k]), rtol=1e-14, atol=0, err_msg=k
        )
    for k in NATIVE_OUTPUTS + exact[1:]:
        for primal in (out, lin_out):
            a, b = np.asarray(primal[k]), np.asarray(plain[k])
            if k in exact:
                np.testing.assert_array_equal(a, b, err_msg=k)
            else:
                np.testing.assert_allclose(a, b, rtol=1e-14, atol=0, err_msg=k)
    one = jax.jacfwd(lambda q: _native_outputs(q, devices=jax.devices()[:1]))(p)
    for k in NATIVE_OUTPUTS:
        np.testing.assert_array_equal(np.asarray(one[k]), np.asarray(native_jacobian[k]), k)


def test_native_without_a_sensitivity_kernel_warns_and_runs_xla(monkeypatch, jacobian):
    """Where the C generator refuses the tangents of a field (here made to, for the
    tangent functions only), the differentiated sweep says so and runs XLA, with XLA's
    derivatives (the module's XLA Jacobian, bitwise), instead of failing mid-solve."""
    from jaxfish._sweep import sweep as sweep_module
    from jaxfish._sweep.native import codegen

    generate = codegen.generate

    def refuse_tangents(functions, avals):
        if any(f.name == "field_tan" for f in functions):
            raise codegen.Unsupported("tangents refused by the test")
        return generate(functions, avals)

    monkeypatch.setattr(codegen, "generate", refuse_tangents)
    # Nothing built before this test may answer for the probe.
    monkeypatch.setattr(sweep_module, "_NATIVE_BUILT", set())
    with pytest.warns(RuntimeWarning, match="sensitivity kernel cannot be generated: .*refused"):
        native = jax.jacfwd(lambda q: _outputs(q, engine="native"))(jnp.asarray(P0))
    for k in OUTPUTS:
        np.testing.assert_array_equal(np.asarray(native[k]), np.asarray(jacobian[k]), k)


@native
def test_native_tangents_of_the_n_frequency_identifier():
    """`jf.MultiSineIdentifier` sorts its frequency estimates; its sorting network has
    select tangents, which the native sensitivity kernel generates (no fallback warning),
    equal to central differences of the sweep at tight tolerances."""
    stim = jf.SumOfSines(np.array([0.15, 0.55, 1.25]), np.array([0.3, 0.2, 0.1]), np.zeros(3))

    def gain(k4):
        out = jf.sweep(
            jf.TrackingModel(k4=k4),
            jf.MultiSineIdentifier(n=3),
            stim,
            t1=40.0,
            solver=diffrax.Tsit5(),
            stepsize_controller=diffrax.PIDController(rtol=1e-12, atol=1e-14),
            run=jf.RunSettings(engine="native", progress=False, max_steps=10**6),
        )
        return out.component_gain

    k4 = jnp.array([1.0, 2.0])
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        tangent = jax.jvp(gain, (k4,), (jnp.ones(2),))[1]
    # The identifier makes the gains sensitive to the solver's error: at these tolerances
    # a step of 1e-4 is where central differences meet the tangent to 1e-6 (1e-5 and
    # 1e-6 are dominated by that error).
    h = 1e-4
    central = (gain(k4 + h) - gain(k4 - h)) / (2 * h)
    _close(tangent, central, 2e-6, "d component_gain / d k4")


@native
def test_native_tangents_in_the_stimulus_and_theta0():
    """Tangents in the stimulus (frequency, amplitude: the steady-state window, whose
    start the kernel's steps land on, moves with the frequency) and in the initial
    condition `theta0`, on the native kernel, against central differences."""

    def of_inputs(x, **kw):
        freq, amplitude, theta0 = x[:N_NATIVE], x[N_NATIVE : 2 * N_NATIVE], x[2 * N_NATIVE :]
        r = jf.sweep(
            _native_model(jnp.asarray(P0), failed=False),
            jf.AdaptiveIdentifier(),
            jf.Sine(freq, amplitude, 0.3),
            initial=jf.InitialState(theta0=theta0),
            t1=T1,
            engine="native",
            progress=False,
            **{**TOL, **kw},
        )
        assert r.engine == "native"
        return {k: getattr(r, k) for k in ("gain", "phase_deg", "x_final")}

    x0 = np.concatenate([FREQ_NATIVE, AMPLITUDE_NATIVE, np.full(N_NATIVE, -0.5)])
    u = np.concatenate(
        [np.linspace(-1, 1, N_NATIVE), np.linspace(1, 2, N_NATIVE), np.linspace(2, -1, N_NATIVE)]
    )
    # At rtol = 1e-12: the tangents are those of the discrete solution on the primal's
    # steps (not error-controlled), and a frequency moves the window the gain is
    # measured over; at 1e-10 a lane's gain tangent is off by 1.5e-6.
    _, dot = jax.jvp(
        lambda x: of_inputs(x, rtol=1e-12, atol=1e-12), (jnp.asarray(x0),), (jnp.asarray(u),)
    )
    fd = _central(lambda s: of_inputs(x0 + s[0] * u, **ACCURATE), np.zeros(1), np.array([1e-5]))
    for k in ("gain", "phase_deg", "x_final"):
        err = _close(dot[k][..., None], fd[k], 1e-6, f"native stimulus/theta0 {k}")
        print(f"native stimulus/theta0 {k}: max relative error {err:.2e}")


@native
def test_native_pruned_tangents_are_the_xla_engines(monkeypatch):
    """The native kernel integrates only the tangents that can be nonzero: under a
    derivative in the loop's parameters not the exosystem's or the identifier's, under
    one in the identifier's gain `gamma` not the exosystem's (nor the ideal loop's).
    Its tangents, either way, are the XLA engine's (which differentiates every state),
    lane by lane to rounding: the C without fused multiply-adds rounds as XLA does."""
    from jaxfish._sweep.native import engine

    monkeypatch.setattr(engine, "CONTRACT", False)
    # The states each sensitivity kernel of this test carries (kernels are cached, the
    # programs are prepared anew for every trace).
    carried = set()
    prepare = engine.prepare

    def recording(*args, **kwargs):
        program = prepare(*args, **kwargs)
        # (The engine's probe only generates its kernel: it is not built, nor run.)
        if program.directions and program.kernel is not engine._UNBUILT:
            carried.add(program.kernel.carried)
        return program

    monkeypatch.setattr(engine, "prepare", recording)
    outputs = ("gain", "phase_deg", "x_final", "rms_error", "theta_hat_final")

    def of(p, gamma, engine_name):
        with warnings.catch_warnings():
            warnings.simplefilter("error", RuntimeWarning)  # no fallback to XLA
            r = jf.sweep(
                _model(p),
                jf.AdaptiveIdentifier(gamma=gamma),
                jf.Sine(FREQ, AMPLITUDE, 0.3),
                t1=T1,
                engine=engine_name,
                progress=False,
                # A method no other test differentiates here: this test's programs are
                # traced (and its kernels prepared) anew, not found in JAX's caches.
                method="dopri5",
                rtol=TOL["rtol"],
                atol=TOL["atol"],
            )
        assert r.engine == engine_name
        return {k: getattr(r, k) for k in outputs}

    p, gamma = jnp.asarray(P0), jnp.full((N,), 1.0)
    v_p, v_gamma = jnp.asarray([0.3, -0.2, 0.1, 0.05, 1.0, -0.4]), jnp.linspace(0.5, 1.5, N)
    got = {
        e: (
            jax.jvp(lambda q, e=e: of(q, gamma, e), (p,), (v_p,))[1],
            jax.jvp(lambda g, e=e: of(p, g, e), (gamma,), (v_gamma,))[1],
        )
        for e in ("native", "xla")
    }
    # The kernels built for the two derivatives carry fewer than the system's 17 states
    # (the single sine's 2, the identifier's 3, the loop's and the ideal loop's 6 each):
    # the loop's and the ideal loop's 12; the identifier's and the loop's 9.
    assert {12, 9} <= carried, carried
    for which in (0, 1):
        for k in outputs:
            a, b = np.asarray(got["native"][which][k]), np.asarray(got["xla"][which][k])
            if k == "theta_hat_final" and which == 0:
                # The identifier does not see the loop: its tangent is exactly zero.
                np.testing.assert_array_equal(a, 0.0)
                np.testing.assert_array_equal(b, 0.0)
                continue
            # To rounding: XLA's jvp of the field and the C of its linearisation sum
            # the same terms in different orders (about 1e-12 here).
            err = _close(a[..., None], b[..., None], 1e-11, f"native {k} against xla ({which})")
            print(f"native {k} against xla ({which}): {err:.3g}")

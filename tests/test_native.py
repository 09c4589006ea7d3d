"""The native engine: C generated from the model's jaxpr (`jaxfish/_sweep/native/`).

The generated lane functions are checked against JAX's own evaluation of the same
functions on random states, every member of the model family; the kernel against the
XLA engine (`runge_kutta.integrate`, through `jf.sweep(engine="xla")`) lane by lane,
including every failure status; and `jf.sweep(engine="native")` for invariance to the
chunking and for its fallback to XLA.
"""

import os
import shutil

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxfish as jf
from jaxfish._batching import broadcast_module
from jaxfish._sweep import kernel as K
from jaxfish._sweep.native import build, codegen, engine
from jaxfish._system import layout_of, vector_field

pytestmark = pytest.mark.skipif(
    shutil.which("gcc") is None and shutil.which("cc") is None, reason="no C compiler"
)


def _family(n_lanes: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    f = rng.uniform(0.2, 1.5, n_lanes)
    ones = np.ones(n_lanes)
    yield "adaptive", jf.TrackingModel(), jf.AdaptiveIdentifier(), jf.Sine(f)
    yield (
        "normalized, pade 4",
        jf.TrackingModel(pade_order=4),
        jf.AdaptiveIdentifier(normalized=True),
        jf.Sine(f, 2.0 * ones),
    )
    yield (
        "multisine n=2",
        jf.TrackingModel(),
        jf.MultiSineIdentifier(n=2),
        jf.SumOfSines(
            np.stack([f, f + 0.4], 1),
            np.array([1.0, 0.5]) * ones[:, None],
            0.0 * ones[:, None] + np.zeros(2),
        ),
    )
    yield (
        "multisine n=3, pade 4",
        jf.TrackingModel(pade_order=4),
        jf.MultiSineIdentifier(n=3),
        jf.SumOfSines(
            np.stack([f, f + 0.4, f + 0.9], 1),
            np.array([1.0, 0.5, 0.3]) * ones[:, None],
            np.zeros((n_lanes, 3)),
        ),
    )


def _args(model, identifier, stimulus, n_lanes):
    model, identifier, stimulus = (
        broadcast_module(m, (n_lanes,)) for m in (model, identifier, stimulus)
    )
    loop = model.loop(identifier.num_frequencies)
    return (loop, identifier, stimulus, identifier.precompute())


def _residuals(program, args, observe_args, n_lanes):
    leaves, _, _, _ = engine._known_leaves((args, observe_args), n_lanes)
    res = jax.vmap(program.residuals, in_axes=program.axes)(*leaves)
    return np.asarray(res).reshape(n_lanes, -1)


def _random_states(ns, n_lanes, seed):
    rng = np.random.default_rng(seed)
    return rng.normal(size=(n_lanes, ns)) * rng.choice([0.1, 1.0, 10.0], size=(n_lanes, ns))


def _generated_cases(n_lanes: int):
    """The family, and the PLL (sin, cos, abs, max in its field) plain and normalised."""
    yield from _family(n_lanes)
    rng = np.random.default_rng(5)
    for options in ({}, dict(normalized=True, track_estimate=True)):
        stim = jf.Sine(rng.uniform(0.2, 1.5, n_lanes), rng.uniform(0.5, 2.0, n_lanes))
        ident = jf.PLLIdentifier(mu2=rng.uniform(5, 20, n_lanes), **options)
        yield f"pll {options}", jf.TrackingModel(), ident, stim


@pytest.mark.parametrize("member", range(6))
def test_generated_functions_are_the_models_own(member):
    """Field, quadrature rates and observer in C equal JAX's (eager, op by op, the same
    rounding as C without FMA) on random states, to ~1e-15: every member of the family
    and the PLL."""
    n_lanes = 37
    name, model, identifier, stimulus = list(_generated_cases(n_lanes))[member]
    args = _args(model, identifier, stimulus, n_lanes)
    ns = layout_of(*args[:3]).size
    y0 = tuple(jnp.zeros(n_lanes) for _ in range(ns))
    band = jnp.asarray(0.02)
    quad = K.Quadratures(jnp.zeros(n_lanes), K._quadrature_rates, K.num_quadratures(stimulus))
    program = engine.prepare(
        vector_field, y0, args, n_lanes, method="dopri8", observe=K._observe_lane,
        observe_args=(args, band), quadratures=quad, contract=False,
    )  # fmt: skip
    res = _residuals(program, args, (args, band), n_lanes)
    y = _random_states(ns, n_lanes, 1)
    lanes = tuple(jnp.asarray(y[:, i]) for i in range(ns))

    def rel(got, ref):
        return np.max(np.abs(got - ref) / (1e-300 + np.abs(ref)))

    ref = np.stack([np.asarray(v) for v in vector_field(lanes, args)], 1)
    assert rel(program.kernel.eval(0, y, res, ns), ref) < 1e-14, name
    ref = np.stack([np.asarray(v) for v in K._quadrature_rates(lanes, args)], 1)
    assert rel(program.kernel.eval(1, y, res, K.num_quadratures(stimulus)), ref) < 1e-14, name
    # The observer: inside and outside the band, converged or not yet.
    rng = np.random.default_rng(2)
    t = rng.uniform(0, 10, n_lanes)
    t_conv = np.where(rng.uniform(size=n_lanes) < 0.5, np.inf, rng.uniform(0, 5, n_lanes))
    ref = np.asarray(K._observe_lane(jnp.asarray(t), lanes, jnp.asarray(t_conv), (args, band)))
    got = program.kernel.eval(2, np.column_stack([t, y, t_conv]), res, 1)[:, 0]
    np.testing.assert_array_equal(got, ref)


def _of_known(fn, leaves, positions, rebuild):
    """A lane function `fn(lanes, args)` as a function of the lanes and of the known leaves
    at `positions` (the others fixed at `leaves`), its outputs stacked per lane: what
    `jax.jvp` differentiates for the reference tangents."""

    def call(lanes, known):
        full = list(leaves)
        for j, i in enumerate(positions):
            full[i] = known[j]
        return jnp.stack(fn(lanes, rebuild(full)[0]), axis=1)

    return call


def test_generated_tangents_are_jax_jvp_of_the_field():
    """The sensitivity kernel's linearised field and rates in C (two directions at once,
    tangents in the states and in every floating input) equal `jax.jvp` of the model's
    own functions on random states and tangents."""
    n_lanes, p = 37, 2
    _, model, identifier, stimulus = next(_family(n_lanes))
    args = _args(model, identifier, stimulus, n_lanes)
    ns, nq = layout_of(*args[:3]).size, K.num_quadratures(stimulus)
    y0 = tuple(jnp.zeros(n_lanes) for _ in range(ns))
    quad = K.Quadratures(jnp.zeros(n_lanes), K._quadrature_rates, nq)
    program = engine.prepare(
        vector_field, y0, args, n_lanes, method="tsit5", quadratures=quad, contract=False,
        directions=p,
    )  # fmt: skip
    assert program.directions == p and program.floating
    leaves, _, _, rebuild = engine._known_leaves((args, None), n_lanes)
    rng = np.random.default_rng(4)
    floating = program.floating
    dleaves = [[jnp.asarray(rng.normal(size=np.shape(leaves[i]))) for i in floating] for _ in "ab"]
    inputs = list(leaves) + [d for g in range(p) for d in dleaves[g]]
    res = jax.vmap(program.residuals, in_axes=program.axes)(*inputs)
    res = np.asarray(res).reshape(n_lanes, -1)
    y = _random_states(ns, n_lanes, 1)
    dys = [_random_states(ns, n_lanes, 5 + g) for g in range(p)]
    # Per direction the field's tangents, then the rates'.
    tan = program.kernel.eval(3, np.column_stack([y, *dys]), res, (ns + nq) * p)
    tan = tan.reshape(n_lanes, p, ns + nq)
    field_tan, rates_tan = tan[:, :, :ns], tan[:, :, ns:]

    def of(fn):
        return _of_known(fn, leaves, floating, rebuild)

    lanes = tuple(jnp.asarray(y[:, i]) for i in range(ns))
    for g in range(p):
        dlanes = tuple(jnp.asarray(dys[g][:, i]) for i in range(ns))
        primal_known = tuple(leaves[i] for i in floating)
        for fn, got in ((vector_field, field_tan), (K._quadrature_rates, rates_tan)):
            _, ref = jax.jvp(of(fn), (lanes, primal_known), (dlanes, tuple(dleaves[g])))
            ref = np.asarray(ref)
            err = np.max(np.abs(got[:, g] - ref)) / np.max(np.abs(ref))
            assert err < 1e-13, (fn.__name__, g, err)


def test_unsupported_primitive_is_a_fallback():
    def field(y, args):
        return (jnp.round(y[0]).astype(jnp.int32).astype(y[0].dtype),)

    with pytest.raises(engine.Fallback, match="convert_element_type|int"):
        engine.prepare(field, (jnp.zeros(3),), (jnp.ones(3),), 3, method="tsit5")


def test_integer_pow_sort_and_complex_rules():
    """Rules the family does not all use, against JAX on random inputs."""

    def field(y, args):
        (a,) = args
        # axis 0: the components (elementwise over lanes when batched)
        s = jnp.sort(jnp.stack([y[0], y[1] * a, -y[0] * y[1]]), axis=0)
        z = jnp.sqrt((y[0] - a).astype(jnp.complex128))
        return (
            y[0] ** 3 + y[1] ** -2,
            s[0] - s[2] * s[1],
            z.real * z.imag,
            jnp.clip(y[1], -0.5, 0.5),
        )

    n = 64
    a = jnp.asarray(np.random.default_rng(3).normal(size=n))
    program = engine.prepare(field, (jnp.zeros(n),) * 4, (a,), n, method="tsit5", contract=False)
    res = _residuals(program, (a,), None, n)
    y = _random_states(4, n, 4)
    ref = np.stack(
        [np.asarray(v) for v in field(tuple(jnp.asarray(y[:, i]) for i in range(4)), (a,))], 1
    )
    got = program.kernel.eval(0, y, res, 4)
    np.testing.assert_allclose(got, ref, rtol=1e-14, atol=1e-300)


def _compare(res_x, res_n, rtol):
    np.testing.assert_array_equal(np.asarray(res_n.status), np.asarray(res_x.status))
    sx, sn = np.asarray(res_x.num_steps), np.asarray(res_n.num_steps)
    # XLA contracts its fused loop to FMAs where LLVM chooses, so the two engines round
    # differently; a rejection near en = 1 then goes the other way and a lane's step
    # count differs by a few per cent, either way (the hand-written anchor of
    # benchmarks/native_anchor.py differs from XLA alike).
    assert np.all(np.abs(sn - sx) <= 0.1 * sx + 2)
    assert abs(sn.sum() - sx.sum()) <= 0.02 * sx.sum()
    # The metrics to `rtol`; the final states, the two solvers' global errors apart
    # (a few 1e-7 at tolerance 1e-9 for the n = 2 identifier), to 10 `rtol`.
    for key in ("x_final", "gain", "phase_deg", "rms_error", "omega_hat_final", "theta_hat_final"):
        a, b = np.asarray(getattr(res_x, key)), np.asarray(getattr(res_n, key))
        tol = 10 * rtol if key == "x_final" else rtol
        np.testing.assert_array_equal(np.isnan(a), np.isnan(b), err_msg=key)
        np.testing.assert_allclose(b, a, rtol=tol, atol=tol, err_msg=key)


@pytest.fixture(autouse=True)
def _xla_rounding(monkeypatch):
    monkeypatch.setattr(engine, "CONTRACT", False)


def test_mixed_sweep_matches_the_xla_engine():
    """Single sines and n = 2 sums of sines: the same statuses, metrics to 1e-6."""
    n = 16
    kw = dict(t1=20.0, method="tsit5", rtol=1e-9, atol=1e-9, max_steps=20_000, progress=False)
    family = list(_family(n, seed=5))
    for name, model, identifier, stimulus in (family[0], family[2]):
        res_x = jf.sweep(model, identifier, stimulus, engine="xla", **kw)
        res_n = jf.sweep(model, identifier, stimulus, engine="native", **kw)
        _compare(res_x, res_n, 1e-6)
        # the convergence time is a step end: the same, or a neighbouring step's
        cx, cn = np.asarray(res_x.convergence_time), np.asarray(res_n.convergence_time)
        np.testing.assert_array_equal(np.isinf(cx), np.isinf(cn), err_msg=name)
        fin = np.isfinite(cx)
        np.testing.assert_allclose(cn[fin], cx[fin], rtol=0.05, err_msg=name)


def test_every_failure_status_as_the_xla_engine():
    from test_sweep_failures import EXPECTED, KW, _modules

    res_n = jf.sweep(*_modules(), engine="native", chunk_size=4, **KW)
    assert list(np.asarray(res_n.status)) == [int(s) for s in EXPECTED]
    res_x = jf.sweep(*_modules(), engine="xla", chunk_size=4, **KW)
    _compare(res_x, res_n, 1e-6)
    assert int(res_n.num_steps[3]) == KW["max_steps"]


def test_native_results_are_bitwise_invariant_to_chunking(monkeypatch):
    monkeypatch.setattr(engine, "CONTRACT", True)  # the production build
    n = 40
    _, model, identifier, stimulus = next(_family(n, seed=7))
    kw = dict(t1=20.0, method="tsit5", progress=False, engine="native")
    a = jf.sweep(model, identifier, stimulus, chunk_size=8, **kw)
    b = jf.sweep(model, identifier, stimulus, chunk_size=64, sort=False, **kw)
    for key in K.__dict__.get("_GAIN_PHASE", ()) + ("x_final", "num_steps", "rms_error", "status"):
        np.testing.assert_array_equal(np.asarray(getattr(a, key)), np.asarray(getattr(b, key)))


def test_engine_is_validated():
    with pytest.raises(ValueError, match="engine"):
        jf.sweep(jf.TrackingModel(), jf.AdaptiveIdentifier(), jf.Sine(0.5), t1=10.0, engine="c")


def test_fallbacks_warn_and_run_xla_over_every_device(monkeypatch):
    """A fallback is decided before any chunk runs: XLA over every device (as
    `engine="xla"`, bitwise), with a warning naming the reason, and the result says so."""
    args = (jf.TrackingModel(), jf.AdaptiveIdentifier(), jf.Sine(np.array([0.5, 0.8])))
    kw = dict(t1=12.0, progress=False)
    rk4 = dict(method="rk4", dt=0.01)
    with pytest.warns(RuntimeWarning, match="engine='native' runs engine='xla'.*rk4"):
        a = jf.sweep(*args, engine="native", **rk4, **kw)
    b = jf.sweep(*args, engine="xla", **rk4, **kw)
    assert a.engine == b.engine == "xla"
    np.testing.assert_array_equal(np.asarray(a.x_final), np.asarray(b.x_final))
    # No C compiler: "native" and the default "auto" both warn and run XLA.
    monkeypatch.setattr(build, "_cache", {})
    monkeypatch.setenv("CC", "/nonexistent/cc")
    ref = jf.sweep(*args, engine="xla", max_steps=12345, **kw)
    for asked in ("native", "auto"):
        with pytest.warns(
            RuntimeWarning, match=f"engine='{asked}' runs engine='xla'.*no C compiler"
        ):
            got = jf.sweep(*args, engine=asked, max_steps=12345, **kw)
        assert got.engine == "xla"
        np.testing.assert_array_equal(np.asarray(got.x_final), np.asarray(ref.x_final))
    # A model whose code the generator cannot write in C (found while tracing).
    monkeypatch.delenv("CC")

    def refuse(*_, **__):
        raise codegen.Unsupported("no C rule for primitive 'made_up'")

    monkeypatch.setattr(codegen, "generate", refuse)
    with pytest.warns(RuntimeWarning, match="engine='auto' runs engine='xla'.*made_up"):
        got = jf.sweep(*args, max_steps=12345, **kw)
    assert got.engine == "xla"
    np.testing.assert_array_equal(np.asarray(got.x_final), np.asarray(ref.x_final))


def test_a_build_failure_is_remembered(monkeypatch):
    """The compiler is not run again for a kernel that failed to build."""
    calls = []

    def fail(self, *a, **k):
        calls.append(1)
        raise build.BuildError("compiling the native kernel failed: simulated")

    monkeypatch.setattr(build, "_cache", {})
    monkeypatch.setattr(build.Kernel, "__init__", fail)
    for _ in range(2):
        with pytest.raises(build.BuildError, match="simulated"):
            build.kernel("int x;")
    assert len(calls) == 1


def test_native_under_shard_map_over_every_device(monkeypatch):
    """The kernel is an XLA FFI call: under `shard_map` every device of the process runs
    its share at once (each on its part of the cores), bitwise equal to one device
    running every lane on all the cores."""
    monkeypatch.setattr(engine, "CONTRACT", True)
    threads = []
    from jaxfish._sweep import devices as D

    runner_init = D.ShardedRunner.__init__

    def spy(self, settings, devices=None):
        threads.append((settings.threads, len(devices or ())))
        runner_init(self, settings, devices)

    monkeypatch.setattr(D.ShardedRunner, "__init__", spy)
    args = (jf.TrackingModel(), jf.AdaptiveIdentifier(), jf.Sine(np.linspace(0.2, 2.0, 70)))
    kw = dict(t1=12.0, progress=False, engine="native")
    both = jf.sweep(*args, devices=jax.devices()[:2], **kw)
    one = jf.sweep(*args, devices=jax.devices()[:1], **kw)
    assert both.engine == one.engine == "native"
    cores = engine.cores()
    assert (max(1, cores // 2), 2) in threads and (cores, 1) in threads
    for key in ("x_final", "gain", "num_steps", "status"):
        np.testing.assert_array_equal(np.asarray(getattr(one, key)), np.asarray(getattr(both, key)))


def test_native_kernel_inside_jit_with_other_jax_code():
    """`engine.integrate` is an ordinary JAX operation: jitted together with other JAX
    code, it equals the XLA lanes' integration of the same problem."""
    from jaxfish._sweep import runge_kutta as RK

    def field(y, args):
        (w,) = args
        return (y[1], -w * w * y[0])

    n = 16
    w = jnp.linspace(1.0, 3.0, n)
    y0 = (jnp.ones(n), jnp.zeros(n))
    program = engine.prepare(field, y0, (w,), n, method="dopri8")
    t1 = jnp.full(n, 2.0)
    kw = dict(rtol=1e-10, atol=1e-12, max_steps=10_000)

    @jax.jit
    def both(scale):
        res = engine.integrate(program, y0, (w * scale,), t1 * scale, **kw)
        return jnp.sum(res.y[0] ** 2) * scale, res.y[0]

    total, y_native = both(1.0)
    ref = RK.integrate(field, y0, (w,), jnp.zeros(n), t1, method="dopri8", **kw)
    np.testing.assert_allclose(np.asarray(y_native), np.cos(2.0 * np.asarray(w)), atol=1e-8)
    np.testing.assert_allclose(np.asarray(y_native), np.asarray(ref.y[0]), rtol=1e-9, atol=1e-9)
    assert np.isclose(float(total), float(np.sum(np.asarray(y_native) ** 2)))


def test_auto_engine_is_native_where_it_can_be(monkeypatch):
    """`engine="auto"` (the default) runs the native kernel for the adaptive methods in
    float64 (bitwise its results), and XLA without a warning for rk4 and float32."""
    import warnings

    monkeypatch.setattr(engine, "CONTRACT", True)  # the production build
    args = (jf.TrackingModel(), jf.AdaptiveIdentifier(), jf.Sine(np.array([0.5, 0.8])))
    kw = dict(t1=12.0, progress=False)
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # no fallback
        auto, native = jf.sweep(*args, **kw), jf.sweep(*args, engine="native", **kw)
    xla = jf.sweep(*args, engine="xla", **kw)
    assert auto.engine == native.engine == "native" and xla.engine == "xla"
    for key in ("x_final", "gain", "num_steps", "status"):
        np.testing.assert_array_equal(
            np.asarray(getattr(auto, key)), np.asarray(getattr(native, key)), err_msg=key
        )
    # Not trivially so: the two engines round differently.
    assert not np.array_equal(np.asarray(auto.x_final), np.asarray(xla.x_final))
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # no fallback: XLA is asked for
        for extra in (dict(method="rk4", dt=0.01), dict(dtype=jnp.float32, rtol=1e-5, atol=1e-5)):
            a = jf.sweep(*args, **kw, **extra)
            b = jf.sweep(*args, engine="xla", **kw, **extra)
            np.testing.assert_array_equal(np.asarray(a.x_final), np.asarray(b.x_final))


def test_cc_may_hold_arguments(monkeypatch):
    """`$CC` is split as a shell would (e.g. `ccache gcc`); an unsplittable one is no
    compiler, not a crash."""
    cc = os.environ.get("CC") or shutil.which("gcc") or shutil.which("cc")
    monkeypatch.setenv("CC", f"env {cc}")
    assert build.compiler() == ["env", cc]
    monkeypatch.setattr(build, "_cache", {})
    args = (jf.TrackingModel(), jf.AdaptiveIdentifier(), jf.Sine(np.array([0.5])))
    assert jf.sweep(*args, t1=8.0, progress=False, engine="native").engine == "native"
    monkeypatch.setenv("CC", "'unbalanced")
    with pytest.raises(build.BuildError, match="cannot be split"):
        build.compiler()


def test_native_sweep_inside_jit_with_other_jax_code(monkeypatch):
    """`jf.sweep(..., engine="native")` of traced inputs inside `jax.jit`, with other JAX
    code around it: the kernel runs in the compiled program (the result says "native"),
    its values bitwise the eager native sweep's."""
    monkeypatch.setattr(engine, "CONTRACT", True)
    ident, stim = jf.AdaptiveIdentifier(), jf.Sine(np.linspace(0.2, 2.0, 8))
    engines = []

    @jax.jit
    def program(k4):
        r = jf.sweep(jf.TrackingModel(k4=k4), ident, stim, t1=12.0, progress=False, engine="native")
        engines.append(r.engine)
        return jnp.cumsum(r.gain) * jnp.sin(k4), r.gain, r.num_steps

    k4 = jnp.linspace(0.5, 2.0, 8)
    total, gain, steps = program(k4)
    eager = jf.sweep(
        jf.TrackingModel(k4=np.asarray(k4)), ident, stim, t1=12.0, progress=False, engine="native"
    )
    assert engines == ["native"] and eager.engine == "native"
    np.testing.assert_array_equal(np.asarray(gain), np.asarray(eager.gain))
    np.testing.assert_array_equal(np.asarray(steps), np.asarray(eager.num_steps))
    want = np.cumsum(np.asarray(eager.gain)) * np.sin(np.asarray(k4))
    np.testing.assert_allclose(np.asarray(total), want, rtol=1e-14)


def _module_leaves(args, which: int, n_lanes: int) -> tuple[int, ...]:
    """The positions, among the known leaves of `(args, None)`, of the floating leaves
    of the module `args[which]`."""
    _, _, avals, _ = engine._known_leaves((args, None), n_lanes)
    counts = [len(jax.tree_util.tree_leaves(eqx.filter(a, eqx.is_array))) for a in args]
    first = sum(counts[:which])
    span = range(first, first + counts[which])
    return tuple(i for i in span if jnp.issubdtype(avals[i].dtype, jnp.inexact))


def test_sensitivity_kernel_carries_only_the_tangents_that_can_be_nonzero():
    """For tangents in the loop's parameters only, the dependency analysis leaves out
    the exosystem's and the identifier's states (they see the refuge, not the loop),
    so the kernel carries the loop's and the ideal loop's; for tangents in the
    identifier's leaves, the identifier's and the loop's (which tracks its estimate),
    not the exosystem's. The pruned kernel's linearised field and rates equal `jax.jvp`
    of the model's own functions with zero tangents elsewhere, whose tangents outside
    the carried states are exactly zero (the analysis missed no dependency)."""
    n_lanes, p = 37, 2
    _, model, identifier, stimulus = next(_family(n_lanes))
    args = _args(model, identifier, stimulus, n_lanes)
    lay = layout_of(model.loop(1), identifier, stimulus)
    ns, nq = lay.size, K.num_quadratures(stimulus)
    i, j = 2 * lay.k, 2 * lay.k + lay.m  # the blocks: s (exosystem), w, x, x_ideal
    w, x, x_ideal = tuple(range(i, j)), tuple(range(j, j + lay.n)), tuple(range(j + lay.n, ns))
    y0 = tuple(jnp.zeros(n_lanes) for _ in range(ns))
    quad = K.Quadratures(jnp.zeros(n_lanes), K._quadrature_rates, nq)
    leaves, _, _, rebuild = engine._known_leaves((args, None), n_lanes)
    loop_leaves, ident_leaves = _module_leaves(args, 0, n_lanes), _module_leaves(args, 1, n_lanes)
    assert loop_leaves and ident_leaves
    cases = ((loop_leaves, x + x_ideal), (ident_leaves, w + x))
    for tangent_leaves, expected in cases:
        program = engine.prepare(
            vector_field, y0, args, n_lanes, method="tsit5", quadratures=quad, contract=False,
            directions=p, tangent_leaves=tangent_leaves, tangent_states=(), moving=False,
        )  # fmt: skip
        assert program.states == tuple(sorted(expected))
        assert program.kernel.carried == len(expected) < ns
        nd = len(program.states)
        rng = np.random.default_rng(4)
        dleaves = [
            [jnp.asarray(rng.normal(size=np.shape(leaves[i]))) for i in tangent_leaves]
            for _ in range(p)
        ]
        inputs = list(leaves) + [d for g in range(p) for d in dleaves[g]]
        res = jax.vmap(program.residuals, in_axes=program.axes)(*inputs)
        res = np.asarray(res).reshape(n_lanes, -1)
        y = _random_states(ns, n_lanes, 1)
        dys = [_random_states(nd, n_lanes, 5 + g) for g in range(p)]
        tan = program.kernel.eval(3, np.column_stack([y, *dys]), res, (nd + nq) * p)
        tan = tan.reshape(n_lanes, p, nd + nq)
        field_tan, rates_tan = tan[:, :, :nd], tan[:, :, nd:]

        def of(fn, tangent_leaves=tangent_leaves):
            return _of_known(fn, leaves, tangent_leaves, rebuild)

        lanes = tuple(jnp.asarray(y[:, i]) for i in range(ns))
        primal_known = tuple(leaves[i] for i in tangent_leaves)
        for g in range(p):
            dfull = np.zeros((n_lanes, ns))
            dfull[:, list(program.states)] = dys[g]
            dlanes = tuple(jnp.asarray(dfull[:, i]) for i in range(ns))
            for fn, got, rows in (
                (vector_field, field_tan, list(program.states)),
                (K._quadrature_rates, rates_tan, list(range(nq))),
            ):
                _, ref = jax.jvp(of(fn), (lanes, primal_known), (dlanes, tuple(dleaves[g])))
                ref = np.asarray(ref)
                outside = np.delete(ref, rows, axis=1)
                assert np.all(outside == 0.0), (fn.__name__, g)
                ref = ref[:, rows]
                err = np.max(np.abs(got[:, g] - ref)) / np.max(np.abs(ref))
                assert err < 1e-13, (fn.__name__, g, err)

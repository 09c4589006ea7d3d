"""The lane integrator (`jaxfish._sweep.runge_kutta`) tested as an integrator.

References are independent of the module: exact solutions (`cos`, `scipy.linalg.expm`),
a NumPy Runge-Kutta loop, and `diffrax.diffeqsolve` for the step counts.
"""

import json
import os
import re
import subprocess
import sys

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg
from conftest import BACKEND_XLA_FLAGS, assert_allclose
from scipy.integrate import solve_ivp

from jaxfish._sweep.runge_kutta import (
    Quadratures,
    SweepStatus,
    integrate,
    integrate_sampled,
    rk_step,
    start_lanes,
    tableau_of,
)

# The integrator's lane codes are the sweep's.
DONE, MAX_STEPS, NONFINITE = SweepStatus.OK, SweepStatus.MAX_STEPS, SweepStatus.NONFINITE

ADAPTIVE = ("tsit5", "dopri5")


def oscillator(y, w):
    """Harmonic oscillator x'' = -w^2 x, one frequency per lane."""
    x, v = y
    return (v, -w * w * x)


def linear(y, a):
    """dy/dt = A y with one (n, n) matrix per lane: `a` has shape (N, n, n)."""
    n = len(y)
    return tuple(sum(a[:, i, j] * y[j] for j in range(n)) for i in range(n))


def _matrices(n_lanes, n=3, seed=0):
    """Well-conditioned, mildly damped matrices (eigenvalues of modulus about 1 to 3)."""
    rng = np.random.default_rng(seed)
    a = rng.normal(size=(n_lanes, n, n))
    return a - 0.5 * np.eye(n)


def _lanes(y):
    """(N, n) array -> tuple of n (N,) arrays."""
    y = jnp.asarray(y)
    return tuple(y[:, i] for i in range(y.shape[1]))


def _stack(lanes):
    return np.stack([np.asarray(v) for v in lanes], axis=1)


def _expm_solution(a, y0, t):
    return np.stack([scipy.linalg.expm(ai * t) @ yi for ai, yi in zip(a, y0)])


def _full(n, value):
    return jnp.full((n,), value, jnp.float64)


def _fixed_dt(method, dt):
    """`dt` for the fixed-step method only (the adaptive ones choose their own)."""
    return dict(dt=dt) if method == "rk4" else {}


def _observed_order(errors, ratio=2.0):
    errors = np.asarray(errors)
    return np.log(errors[:-1] / errors[1:]) / np.log(ratio)


# --------------------------------------------------------------------------------------
# Order of convergence


def test_rk4_global_order_four():
    """Fixed-step RK4 on dy/dt = A y: halving dt divides the global error by ~2^4."""
    a = _matrices(4)
    y0 = np.ones((4, 3))
    exact = _expm_solution(a, y0, 1.0)
    errors = []
    for steps in (16, 32, 64, 128):
        # dt a power of two: the steps land on t1 = 1 exactly, with no shortened step.
        res = integrate(
            linear,
            _lanes(y0),
            jnp.asarray(a),
            _full(4, 0.0),
            _full(4, 1.0),
            method="rk4",
            dt=1.0 / steps,
        )
        assert np.all(np.asarray(res.status) == DONE)
        assert np.all(np.asarray(res.num_steps) == steps)
        errors.append(np.max(np.abs(_stack(res.y) - exact)))
    orders = _observed_order(errors)
    assert np.all((orders > 3.9) & (orders < 4.15)), orders


def test_rk4_matches_numpy_loop():
    """The fused RK4 step is the textbook RK4 step (a NumPy loop), to rounding."""
    a = _matrices(3, seed=1)
    y0 = np.array([[1.0, 0.0, -1.0], [0.5, 2.0, 0.0], [0.0, 0.0, 1.0]])
    dt, steps = 0.125, 16
    y = y0.copy()
    for _ in range(steps):
        f = lambda v: np.einsum("nij,nj->ni", a, v)  # noqa: E731
        k1 = f(y)
        k2 = f(y + dt / 2 * k1)
        k3 = f(y + dt / 2 * k2)
        k4 = f(y + dt * k3)
        y = y + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    res = integrate(
        linear,
        _lanes(y0),
        jnp.asarray(a),
        _full(3, 0.0),
        _full(3, dt * steps),
        method="rk4",
        dt=dt,
    )
    assert_allclose(_stack(res.y), y, rtol=1e-13, atol=1e-13)


def _fixed_oscillator(method, w, t1, steps):
    """A Python loop of `rk_step` with a constant step: the method without its control."""
    tab = tableau_of(method)
    y = (jnp.ones(w.size), jnp.zeros(w.size))
    h = _full(w.size, t1 / steps)
    for _ in range(steps):
        y, _, _ = rk_step(oscillator, tab, y, oscillator(y, w), h, w)
    return _stack(y)


def _oscillator_exact(w, t):
    w = np.asarray(w)
    return np.stack([np.cos(w * t), -w * np.sin(w * t)], axis=1)


def _energy_error(y, w, t):
    """|y - exact| in the norm sqrt(x^2 + (v / w)^2), in which the exact flow is a
    rotation: the error then falls smoothly with h instead of with the phase."""
    d = y - _oscillator_exact(w, t)
    return np.hypot(d[:, 0], d[:, 1] / np.asarray(w))


@pytest.mark.parametrize("method", ADAPTIVE)
def test_adaptive_methods_global_order_five(method):
    """Tsit5 and Dopri5 with a constant step (no control): global error ~ h^5."""
    w = jnp.array([1.0, 1.5, 2.0])
    errors = [
        np.max(_energy_error(_fixed_oscillator(method, w, 2.0, steps), w, 2.0))
        for steps in (16, 32, 64, 128)
    ]
    orders = _observed_order(errors)
    assert np.all((orders > 4.8) & (orders < 5.6)), orders


@pytest.mark.parametrize("method", ADAPTIVE)
def test_one_step_local_orders(method):
    """One step of size h vs h/2: the embedded error estimate falls ~2^5 (the
    `error_order` of 5 the controller uses) and the solution's local error ~2^6 (a
    fifth-order method). Tsit5's principal error coefficient is deliberately small, so
    its h^7 term still shows at the larger steps: there the ratio exceeds 2^6, and only
    the smallest pair is held to 2^6."""
    tab = tableau_of(method)
    w = jnp.array([1.0, 1.5, 2.0])
    local, estimate = [], []
    for h in (0.2, 0.1, 0.05, 0.025):
        y = (jnp.ones(3), jnp.zeros(3))
        y1, _, err = rk_step(oscillator, tab, y, oscillator(y, w), _full(3, h), w)
        local.append(np.max(np.abs(_stack(y1) - _oscillator_exact(w, h))))
        estimate.append(np.max(np.abs(_stack(err))))
    assert tab.error_order == 5
    local_orders, estimate_orders = _observed_order(local), _observed_order(estimate)
    assert np.all((estimate_orders > 4.9) & (estimate_orders < 5.1)), estimate_orders
    assert np.all((local_orders > 5.8) & (local_orders < 7.2)), local_orders
    assert 5.8 < local_orders[-1] < 6.2, local_orders


def _dop853(a, y0, t1, tol=1e-13):
    """scipy's DOP853 on dy/dt = A y, lane by lane: the eighth-order reference."""
    return np.stack(
        [
            solve_ivp(
                lambda t, y, m=ai: m @ y, (0.0, t1), yi, method="DOP853", rtol=tol, atol=tol
            ).y[:, -1]
            for ai, yi in zip(a, y0)
        ]
    )


def pendulum(y, w):
    """x'' = -w^2 sin x: nonlinear, so the order conditions a linear problem cannot see
    are exercised too."""
    x, v = y
    return (v, -w * w * jnp.sin(x))


def test_dopri8_global_order_eight():
    """Dopri8 (diffrax's tableau) with a constant step on the pendulum: halving the step
    divides the global error against scipy's DOP853 (at 1e-14) by at least ~2^8. The
    rates come out between 8 and 10 at these steps (the tableau's next-order error terms
    are small), far above the 2^5 of the fifth-order methods."""
    w = np.array([1.0, 1.5, 2.0])
    y0 = np.array([[1.0, 0.0], [2.0, 0.5], [0.5, -1.0]])
    t1 = 4.0
    ref = np.stack(
        [
            solve_ivp(
                lambda t, y, wi=wi: [y[1], -wi * wi * np.sin(y[0])],
                (0.0, t1),
                yi,
                method="DOP853",
                rtol=3e-14,
                atol=1e-14,
            ).y[:, -1]
            for wi, yi in zip(w, y0)
        ]
    )
    tab = tableau_of("dopri8")
    assert tab.error_order == 8
    errors = []
    for steps in (8, 16, 32):
        y = _lanes(y0)
        h = _full(3, t1 / steps)
        wj = jnp.asarray(w)
        for _ in range(steps):
            y, _, _ = rk_step(pendulum, tab, y, pendulum(y, wj), h, wj)
        errors.append(np.max(np.abs(_stack(y) - ref)))
    orders = _observed_order(errors)
    assert np.all((orders > 7.8) & (orders < 10.5)), (orders, errors)
    assert errors[-1] > 100 * 1e-14  # above the reference's own error


@pytest.mark.parametrize("tol", (1e-6, 1e-10))
def test_dopri8_adaptive_meets_tolerance_against_dop853(tol):
    """Adaptive Dopri8 lanes on dy/dt = A y land on t1 within a small multiple of the
    tolerance of scipy's DOP853, and need fewer steps than Tsit5 at the same tolerance."""
    a = _matrices(4, seed=9)
    y0 = np.random.default_rng(10).normal(size=(4, 3))
    t1 = 3.0
    kw = dict(rtol=tol, atol=tol)
    res = integrate(
        linear, _lanes(y0), jnp.asarray(a), _full(4, 0.0), _full(4, t1), method="dopri8", **kw
    )
    tsit = integrate(linear, _lanes(y0), jnp.asarray(a), _full(4, 0.0), _full(4, t1), **kw)
    assert np.all(np.asarray(res.status) == DONE)
    assert_allclose(res.t, np.full(4, t1), rtol=0, atol=0)
    ref = _dop853(a, y0, t1)
    scale = np.maximum(1.0, np.abs(ref))
    assert np.max(np.abs(_stack(res.y) - ref) / scale) < 30 * tol
    assert np.all(np.asarray(res.num_steps) < np.asarray(tsit.num_steps))


# --------------------------------------------------------------------------------------
# Quadratures that start during the solve


def _oscillator_quadratures(w, start, method="tsit5", **kw):
    """x^2 and x v from `start` on, for the oscillator from (1, 0); returns the result
    and the (t, y) of every accepted step."""
    n = w.size
    observe, init = _recorder(4000)
    res = integrate(
        oscillator,
        (jnp.ones(n), jnp.zeros(n)),
        w,
        _full(n, 0.0),
        _full(n, 4.0),
        method=method,
        rtol=1e-10,
        atol=1e-10,
        observe=observe,
        observed0=init(n, 2),
        quadratures=Quadratures(start, lambda y, _: (y[0] * y[0], y[0] * y[1]), 2),
        **kw,
    )
    return res, _unpack(res.observed)


@pytest.mark.parametrize("method", (*ADAPTIVE, "dopri8"))
def test_quadratures_from_their_start(method):
    """The integrals of x^2 = cos^2 and x v = -w cos sin over [start, t1] match their
    closed forms; each lane lands a step on its start; and up to the start the lane
    takes bitwise the steps of a solve that stops there (the quadratures stay out of the
    error norm until they start)."""
    w = jnp.array([1.0, 2.0, 3.0])
    start = jnp.array([1.0, 2.5, 0.0])
    res, (count, ts, xs) = _oscillator_quadratures(w, start, method)
    assert np.all(np.asarray(res.status) == DONE)
    wn, s, t1 = np.asarray(w), np.asarray(start), 4.0

    def cos2(t):
        return t / 2 + np.sin(2 * wn * t) / (4 * wn)

    want_x2 = cos2(t1) - cos2(s)
    want_xv = -(np.sin(wn * t1) ** 2 - np.sin(wn * s) ** 2) / 2
    assert_allclose(np.asarray(res.y[2]), want_x2, rtol=0, atol=1e-8)
    assert_allclose(np.asarray(res.y[3]), want_xv, rtol=0, atol=1e-8)
    observe, init = _recorder(4000)
    for lane in range(2):
        assert s[lane] in ts[lane, : count[lane]]
    alone = integrate(
        oscillator,
        (jnp.ones(3), jnp.zeros(3)),
        w,
        _full(3, 0.0),
        jnp.where(start > 0, start, 4.0),
        method=method,
        rtol=1e-10,
        atol=1e-10,
        observe=observe,
        observed0=init(3, 2),
    )
    a_count, a_ts, a_xs = _unpack(alone.observed)
    for lane in range(2):
        k = a_count[lane]
        np.testing.assert_array_equal(ts[lane, :k], a_ts[lane, :k])
        np.testing.assert_array_equal(xs[lane, :k], a_xs[lane, :k])


# --------------------------------------------------------------------------------------
# Accuracy against tolerance


@pytest.mark.parametrize("method", ADAPTIVE)
def test_global_error_falls_with_tolerance(method):
    """Oscillator over ten time units: the error against cos(w t) stays within a small
    multiple of the tolerance and falls about proportionally to it."""
    w = jnp.array([0.5, 1.0, 2.0, 4.0, 8.0])
    n, t1 = w.size, 10.0
    tols = (1e-4, 1e-6, 1e-8, 1e-10)
    errors, steps = [], []
    for tol in tols:
        res = integrate(
            oscillator,
            (jnp.ones(n), jnp.zeros(n)),
            w,
            _full(n, 0.0),
            _full(n, t1),
            method=method,
            rtol=tol,
            atol=tol,
        )
        assert np.all(np.asarray(res.status) == DONE)
        assert_allclose(res.t, np.full(n, t1), rtol=0, atol=0)
        x = np.cos(np.asarray(w) * t1)
        v = -np.asarray(w) * np.sin(np.asarray(w) * t1)
        # Scaled like the controller's norm: absolute for |y| < 1, relative above.
        err = np.maximum(
            np.abs(np.asarray(res.y[0]) - x), np.abs(np.asarray(res.y[1]) - v) / np.asarray(w)
        )
        errors.append(err.max())
        steps.append(np.asarray(res.num_steps))
        assert err.max() < 100 * tol, (tol, err)
    slope = np.polyfit(np.log10(tols), np.log10(errors), 1)[0]
    assert 0.8 < slope < 1.3, (slope, errors)
    # Tighter tolerance costs more steps, about tol^(-1/5) per lane.
    cost = np.log10(steps[-1] / steps[0]) / np.log10(tols[0] / tols[-1])
    assert np.all((cost > 0.12) & (cost < 0.3)), cost


# --------------------------------------------------------------------------------------
# Accept / reject and the independence of lanes


def transient(y, lam):
    """Prothero-Robinson with tau' = 1: u' = -lam (u - cos tau) - sin tau, whose exact
    solution u = cos tau + (u0 - 1) exp(-lam tau) has an initial layer of width 1/lam
    and, for large lam, holds explicit steps at their stability limit."""
    tau, u = y
    return (jnp.ones_like(tau), -lam * (u - jnp.cos(tau)) - jnp.sin(tau))


def _transient_exact(lam, tau, u0=2.0):
    return np.cos(tau) + (u0 - 1.0) * np.exp(-np.asarray(lam) * tau)


def _solve_transient(lam, **kw):
    lam = jnp.asarray(lam, jnp.float64)
    n = lam.size
    kw = dict(rtol=1e-8, atol=1e-8) | kw
    return integrate(
        transient, (jnp.zeros(n), jnp.full(n, 2.0)), lam, _full(n, 0.0), _full(n, 1.0), **kw
    )


@pytest.mark.parametrize("method", ADAPTIVE)
def test_sharp_transient_forces_rejections_and_meets_tolerance(method):
    """The steep lane's steps outgrow the initial layer and the stability limit and are
    rejected; the accepted solution still meets the tolerance on every lane."""
    lam = np.array([1.0, 30.0, 1000.0])
    res = _solve_transient(lam, method=method)
    assert np.all(np.asarray(res.status) == DONE)
    rejected = np.asarray(res.num_rejected)
    assert rejected[2] > 0 and rejected[2] >= rejected[0], rejected
    assert np.all(np.asarray(res.num_steps)[2] > 5 * np.asarray(res.num_steps)[:2])
    err = np.abs(np.asarray(res.y[1]) - _transient_exact(lam, 1.0))
    assert np.all(err < 10 * 1e-8), err


@pytest.mark.parametrize("method", (*ADAPTIVE, "dopri8", "rk4"))
def test_lanes_are_independent_bitwise(method):
    """A lane gives bitwise the same result whatever lanes share its batch and wherever
    it sits in it, including next to stiff lanes that keep the loop running (and reject
    steps, or go non-finite under rk4) long after it has finished."""
    kw = dict(method=method, dt=1e-3) if method == "rk4" else dict(method=method)
    easy = 2.0
    batches = ([easy, 1.0], [1000.0, easy, 50.0, 5000.0], [30.0] * 4 + [easy])
    results = [(_solve_transient(lam, **kw), lam.index(easy)) for lam in batches]
    ref, i_ref = results[0]
    for res, i in results[1:]:
        for field in ("t", "status", "num_steps", "num_rejected"):
            np.testing.assert_array_equal(
                np.asarray(getattr(res, field))[i], np.asarray(getattr(ref, field))[i_ref]
            )
        for got, want in zip(res.y, ref.y):
            np.testing.assert_array_equal(np.asarray(got)[i], np.asarray(want)[i_ref])
    hard = results[1][0]
    if method == "rk4":
        # lam dt = 5 is far outside RK4's stability interval.
        assert np.asarray(hard.status)[3] == NONFINITE
    else:
        assert np.asarray(hard.num_steps)[3] > np.asarray(ref.num_steps)[i_ref]


@pytest.mark.parametrize("method", ADAPTIVE)
def test_single_lane_matches_batch_to_rounding(method):
    """A batch of one lane takes the same steps as that lane in a larger batch and
    agrees to a few ulp, but not bitwise: XLA compiles the (1,)-shaped arrays
    differently (found by this test; see the report of issue 11 item 5)."""
    alone = _solve_transient([2.0], method=method)
    batch = _solve_transient([1000.0, 2.0], method=method)
    for field in ("t", "status", "num_steps", "num_rejected"):
        np.testing.assert_array_equal(
            np.asarray(getattr(batch, field))[1], np.asarray(getattr(alone, field))[0]
        )
    assert_allclose(_stack(batch.y)[1], _stack(alone.y)[0], rtol=4e-16, atol=0)


# --------------------------------------------------------------------------------------
# Failure paths


@pytest.mark.parametrize("method", (*ADAPTIVE, "rk4"))
def test_max_steps(method):
    """A lane that cannot finish in `max_steps` attempts stops with MAX_STEPS after
    exactly `max_steps` attempts; the others finish and are exact to tolerance."""
    w = jnp.array([1.0, 1.0, 1.0])
    t1 = jnp.array([1.0, 500.0, 2.0])
    kw = dict(dt=0.05) if method == "rk4" else dict(rtol=1e-8, atol=1e-8)
    res = integrate(
        oscillator,
        (jnp.ones(3), jnp.zeros(3)),
        w,
        _full(3, 0.0),
        t1,
        method=method,
        max_steps=100,
        **kw,
    )
    status, steps = np.asarray(res.status), np.asarray(res.num_steps)
    assert status.tolist() == [DONE, MAX_STEPS, DONE]
    assert steps[1] == 100 and np.all(steps[[0, 2]] < 100)
    assert not np.asarray(res.success)[1]
    assert 0 < float(res.t[1]) < 500.0
    tol = 1e-4 if method == "rk4" else 1e-6
    assert_allclose(np.asarray(res.y[0])[[0, 2]], np.cos([1.0, 2.0]), rtol=0, atol=tol)


@pytest.mark.parametrize("method", (*ADAPTIVE, "dopri8", "rk4"))
def test_blow_up_is_nonfinite(method):
    """y' = y^2 from y(0) = 1 blows up at t = 1: that lane stops NONFINITE near t = 1;
    the lane with y(0) = 0.1 (blow-up at t = 10) finishes at t = 2."""
    res = integrate(
        lambda y, _: (y[0] * y[0],),
        (jnp.array([1.0, 0.1]),),
        None,
        _full(2, 0.0),
        _full(2, 2.0),
        method=method,
        **_fixed_dt(method, 0.01),
    )
    assert np.asarray(res.status).tolist() == [NONFINITE, DONE]
    assert 0.9 < float(res.t[0]) < 1.1
    assert_allclose(res.y[0][1], 0.1 / (1 - 0.1 * 2.0), rtol=1e-6, atol=0)


@pytest.mark.parametrize("method", (*ADAPTIVE, "rk4"))
def test_nan_field_is_nonfinite(method):
    """A field that returns NaN (sqrt of a negative state) stops the lane NONFINITE
    with its last accepted state finite; a lane that never leaves the domain finishes."""
    res = integrate(
        lambda y, _: (-jnp.ones_like(y[0]), jnp.sqrt(y[0])),
        (jnp.array([0.5, 5.0]), jnp.zeros(2)),
        None,
        _full(2, 0.0),
        _full(2, 1.0),
        method=method,
        **_fixed_dt(method, 0.01),
    )
    assert np.asarray(res.status).tolist() == [NONFINITE, DONE]
    assert np.all(np.isfinite(_stack(res.y)))
    assert float(res.t[0]) <= 0.5


# --------------------------------------------------------------------------------------
# Step counts against diffrax


def _diffrax_counts(w, t1, tol):
    def one(wi):
        sol = diffrax.diffeqsolve(
            diffrax.ODETerm(lambda t, y, a: jnp.stack([y[1], -a * a * y[0]])),
            diffrax.Tsit5(),
            0.0,
            t1,
            None,
            jnp.array([1.0, 0.0]),
            wi,
            stepsize_controller=diffrax.PIDController(rtol=tol, atol=tol),
            max_steps=100_000,
        )
        return sol.stats["num_steps"], sol.stats["num_accepted_steps"], sol.ys[-1]

    return jax.vmap(one)(w)


@pytest.mark.parametrize("tol", (1e-6, 1e-9))
def test_step_counts_match_diffrax_pid(tol):
    """Tsit5 accepted steps within 10%, and all attempts within 20%, of
    `diffrax.diffeqsolve(Tsit5(), PIDController(rtol, atol))` on the same oscillators,
    and the same solution to tolerance. Attempts differ more because the controllers
    reject differently (first point below).

    Shared: the tableau, the RMS error norm of `err / (atol + rtol max(|y0|, |y1|))`,
    the I-control exponent `1 / 5` with safety 0.9 and factor limits 0.2 and 10, and the
    Hairer-Norsett-Wanner starting step (II.4). Where they differ:

    - on acceptance diffrax clips the factor to `[1, 10]`, so it never shrinks after an
      accepted step; the lanes clip to `[0.2, 10]` and shrink by up to 0.9 after a
      borderline accept, so they take slightly smaller steps and are rejected less;
    - diffrax accepts `error < 1`, the lanes `error <= 1`;
    - diffrax lands on `t1` whenever the next step ends within about 100 ulp of it (and
      halves the distance to `t1` on a rejected final step); the lanes compare exactly,
      so they may take one extra tiny step;
    - a NaN candidate: diffrax measures the error against `y0`, the lanes stop the lane.

    `num_steps` counts attempts (accepted and rejected) in both.
    """
    w = jnp.array([0.5, 1.0, 2.0, 4.0, 8.0])
    t1 = 10.0
    res = integrate(
        oscillator,
        (jnp.ones(5), jnp.zeros(5)),
        w,
        _full(5, 0.0),
        _full(5, t1),
        method="tsit5",
        rtol=tol,
        atol=tol,
    )
    steps, accepted, ys = _diffrax_counts(w, t1, tol)
    lane_steps = np.asarray(res.num_steps)
    lane_accepted = lane_steps - np.asarray(res.num_rejected)
    ratio = lane_steps / np.asarray(steps)
    assert np.all(np.abs(ratio - 1) < 0.2), (lane_steps, np.asarray(steps))
    ratio_accepted = lane_accepted / np.asarray(accepted)
    assert np.all(np.abs(ratio_accepted - 1) < 0.1), (lane_accepted, np.asarray(accepted))
    assert_allclose(_stack(res.y), np.asarray(ys), rtol=0, atol=100 * tol)


# --------------------------------------------------------------------------------------
# The observer


def _recorder(capacity):
    """observe() that writes (t, y) into row `count` of a buffer, per lane. The lane axis
    is last: `integrate` selects observer leaves with an (N,) mask, which broadcasts
    against trailing axes only."""

    def observe(t, y, obs):
        count, ts, xs = obs
        rows = jnp.arange(capacity, dtype=jnp.int32)[:, None] == count[None, :]
        ts = jnp.where(rows, t[None, :], ts)
        xs = jnp.where(rows[:, None, :], jnp.stack(y)[None], xs)
        return count + 1, ts, xs

    def init(n, dim):
        return (
            jnp.zeros((n,), jnp.int32),
            jnp.full((capacity, n), jnp.nan),
            jnp.full((capacity, dim, n), jnp.nan),
        )

    return observe, init


def _unpack(observed):
    """count (N,), times (N, capacity), states (N, capacity, dim)."""
    count, ts, xs = (np.asarray(v) for v in observed)
    return count, ts.T, np.moveaxis(xs, -1, 0)


def test_observe_sees_every_rk4_step():
    """Fixed step: the observer's trajectory is that of a NumPy RK4 loop, step by step."""
    w = np.array([1.0, 3.0])
    dt, t1 = 0.125, 2.0
    observe, init = _recorder(32)
    res = integrate(
        oscillator,
        (jnp.ones(2), jnp.zeros(2)),
        jnp.asarray(w),
        _full(2, 0.0),
        _full(2, t1),
        method="rk4",
        dt=dt,
        observe=observe,
        observed0=init(2, 2),
    )
    count, ts, xs = _unpack(res.observed)
    steps = int(t1 / dt)
    assert count.tolist() == [steps, steps]
    y = np.stack([np.ones(2), np.zeros(2)], axis=1)
    f = lambda v: np.stack([v[:, 1], -(w**2) * v[:, 0]], axis=1)  # noqa: E731
    for i in range(steps):
        k1 = f(y)
        k2 = f(y + dt / 2 * k1)
        k3 = f(y + dt / 2 * k2)
        k4 = f(y + dt * k3)
        y = y + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        assert_allclose(ts[:, i], np.full(2, (i + 1) * dt), rtol=0, atol=1e-15)
        assert_allclose(xs[:, i], y, rtol=1e-13, atol=1e-13)
    assert np.all(np.isnan(ts[:, steps:]))


@pytest.mark.parametrize("method", ADAPTIVE)
def test_observe_sees_every_accepted_step(method):
    """Adaptive: the observer is called once per accepted step (not on rejected ones),
    in order, with the state that belongs to that time (checked against the exact
    solution), ending on `t1` with the returned state."""
    lam = np.array([2.0, 1000.0])
    observe, init = _recorder(1000)
    res = _solve_transient(lam, method=method, observe=observe, observed0=init(2, 2))
    count, ts, xs = _unpack(res.observed)
    accepted = np.asarray(res.num_steps) - np.asarray(res.num_rejected)
    assert np.asarray(res.num_rejected)[1] > 0
    np.testing.assert_array_equal(count, accepted)
    for lane in range(2):
        t = ts[lane, : count[lane]]
        assert np.all(np.diff(t) > 0)
        assert t[-1] == 1.0
        assert_allclose(xs[lane, : count[lane], 0], t, rtol=1e-13, atol=1e-13)
        assert_allclose(
            xs[lane, : count[lane], 1], _transient_exact(lam[lane], t), rtol=0, atol=1e-7
        )
        assert_allclose(xs[lane, count[lane] - 1], _stack(res.y)[lane], rtol=0, atol=0)
        assert np.all(np.isnan(ts[lane, count[lane] :]))


# --------------------------------------------------------------------------------------
# Differentiability


def _final_linear(method):
    a = jnp.asarray(_matrices(2, seed=4))
    kw = dict(dt=1.0 / 64) if method == "rk4" else dict(rtol=1e-10, atol=1e-10)

    def final(y0):
        res = integrate(linear, _lanes(y0), a, _full(2, 0.0), _full(2, 1.0), method=method, **kw)
        return jnp.stack(res.y, axis=1)

    return a, final


@pytest.mark.parametrize("method", (*ADAPTIVE, "rk4"))
def test_forward_mode_works(method):
    """`jax.jvp` through the while loop: the tangent of y(1) is expm(A) applied to the
    tangent of y0 (a linear problem, so exactly the propagated direction)."""
    a, final = _final_linear(method)
    y0 = jnp.array([[1.0, 0.0, 0.5], [0.0, 1.0, -1.0]])
    dy0 = jnp.array([[0.3, -1.0, 2.0], [1.0, 0.5, 0.0]])
    _, tangent = jax.jvp(final, (y0,), (dy0,))
    tol = 1e-6 if method == "rk4" else 1e-8
    want = _expm_solution(np.asarray(a), np.asarray(dy0), 1.0)
    assert_allclose(tangent, want, rtol=0, atol=tol)


def test_reverse_mode_is_unsupported():
    """`jax.grad` through `integrate` raises (reverse mode of `lax.while_loop`), so
    `jf.sweep`, built on it, is not reverse-differentiable."""
    _, final = _final_linear("tsit5")
    y0 = jnp.array([[1.0, 0.0, 0.5], [0.0, 1.0, -1.0]])
    with pytest.raises(ValueError, match="Reverse-mode differentiation does not work"):
        jax.grad(lambda y: final(y).sum())(y0)


@pytest.mark.parametrize("engine", ["xla", "native"])
def test_sweep_is_forward_differentiable_only(engine):
    """`jf.sweep` of traced inputs is forward-differentiable (its tangents are checked in
    tests/test_sensitivities.py); reverse mode, which would transpose the while loop (or
    the native kernel), raises the same ValueError on both engines instead of returning
    a number."""
    import jaxfish as jf

    ident = jf.AdaptiveIdentifier(np.array([[-4.0, 1.0], [-4.0, -4.0]]), np.eye(2), 200.0)
    stim = jf.Sine(jnp.array([0.5, 1.0]), 1.0, 0.0)

    def loss(k4):
        model = jf.TrackingModel(k1=3.0, k2=1.0, k3=2.0, k4=k4, zeta=0.2, tau=0.1)
        run = jf.RunSettings(engine=engine, progress=False)
        return jf.sweep(model, ident, stim, t1=30.0, solver=diffrax.Tsit5(), run=run).l_final.sum()

    with pytest.raises(ValueError, match="(?i)reverse-mode"):
        jax.grad(loss)(1.0)
    _, tangent = jax.jvp(loss, (1.0,), (1.0,))
    assert np.isfinite(tangent)


# --------------------------------------------------------------------------------------
# Arguments and edge cases


@pytest.mark.parametrize("method", ADAPTIVE)
def test_per_lane_tolerances(method):
    """Array `rtol`/`atol` act per lane: each lane as if solved alone with its scalar."""
    lam = [1000.0, 1000.0]
    tols = jnp.array([1e-5, 1e-9])
    both = _solve_transient(lam, method=method, rtol=tols, atol=tols)
    for i, tol in enumerate((1e-5, 1e-9)):
        one = _solve_transient(lam, method=method, rtol=tol, atol=tol)
        np.testing.assert_array_equal(np.asarray(both.num_steps)[i], np.asarray(one.num_steps)[i])
        assert_allclose(_stack(both.y)[i], _stack(one.y)[i], rtol=1e-15, atol=0)
    assert np.asarray(both.num_steps)[1] > np.asarray(both.num_steps)[0]


@pytest.mark.parametrize("method", (*ADAPTIVE, "rk4"))
def test_per_lane_spans(method):
    """Each lane runs its own [t0, t1] and lands on t1 exactly; an empty span is done at
    once with its initial state and no step."""
    t0 = jnp.array([0.0, 1.0, 2.0])
    t1 = jnp.array([1.0, 3.0, 2.0])
    w = jnp.ones(3)
    # Start each lane on the exact solution at its t0, so the end state is cos/sin(t1).
    y0 = (jnp.cos(t0), -jnp.sin(t0))
    res = integrate(oscillator, y0, w, t0, t1, method=method, **_fixed_dt(method, 1.0 / 256))
    np.testing.assert_array_equal(np.asarray(res.t), np.asarray(t1))
    assert np.asarray(res.status).tolist() == [DONE] * 3
    assert np.asarray(res.num_steps)[2] == 0
    assert_allclose(_stack(res.y), _oscillator_exact(w, np.asarray(t1)), rtol=0, atol=1e-7)


def test_invalid_arguments():
    y0, t = (jnp.ones(2), jnp.zeros(2)), _full(2, 1.0)
    with pytest.raises(ValueError, match="method"):
        integrate(oscillator, y0, jnp.ones(2), _full(2, 0.0), t, method="euler")
    with pytest.raises(ValueError, match="dt"):
        integrate(oscillator, y0, jnp.ones(2), _full(2, 0.0), t, method="rk4")


def test_rk4_takes_span_over_dt_steps():
    """Ten steps of dt = 0.1 cover [0, 1], so `num_steps` should be 10."""
    res = integrate(
        oscillator,
        (jnp.ones(1), jnp.zeros(1)),
        jnp.ones(1),
        _full(1, 0.0),
        _full(1, 1.0),
        method="rk4",
        dt=0.1,
    )
    assert int(res.num_steps[0]) == 10


def _sampled(f, y0, args, ts, *, max_steps=100_000, rtol=1e-10, atol=1e-12, method="dopri8"):
    n = y0[0].shape[0]
    begin = start_lanes(
        f,
        y0,
        args,
        jnp.full((n,), ts[0]),
        jnp.full((n,), ts[-1] - ts[0]),
        method=method,
        rtol=rtol,
        atol=atol,
    )
    return integrate_sampled(
        f,
        begin,
        args,
        jnp.asarray(ts[1:]),
        method=method,
        rtol=rtol,
        atol=atol,
        max_steps=max_steps,
    )


def test_sampled_states_are_the_solution_at_every_sample():
    """Against `expm`: every sample is the solution there (a step lands on each), and
    splitting the samples over two calls (continuing the solve) is one call: the same
    steps, the same values to rounding."""
    a = _matrices(6)
    y0 = np.random.default_rng(1).normal(size=(6, 3))
    ts = np.linspace(0.0, 5.0, 41)
    samples, end = jax.jit(_sampled, static_argnums=0)(linear, _lanes(y0), jnp.asarray(a), ts)
    got = np.stack([np.asarray(v) for v in samples], axis=-1)  # (K, N, 3)
    for k in (1, 17, 40):  # the samples are at ts[1:]
        assert_allclose(got[k - 1], _expm_solution(a, y0, ts[k]), rtol=1e-8, atol=1e-9)
    assert np.all(np.asarray(end.t) == ts[-1]) and np.all(np.asarray(end.status) == DONE)
    # Two calls, continued from the first's end.
    n = y0.shape[0]
    begin = start_lanes(
        linear, _lanes(y0), jnp.asarray(a), _full(n, 0.0), _full(n, 5.0),
        method="dopri8", rtol=1e-10, atol=1e-12,
    )  # fmt: skip
    common = dict(method="dopri8", rtol=1e-10, atol=1e-12, max_steps=100_000)
    first, mid = integrate_sampled(linear, begin, jnp.asarray(a), jnp.asarray(ts[1:21]), **common)
    second, end2 = integrate_sampled(linear, mid, jnp.asarray(a), jnp.asarray(ts[21:]), **common)
    both = np.concatenate([np.stack(first, -1), np.stack(second, -1)])
    # Not bitwise: the programs differ (XLA fuses a scan of 20 and of 40 differently).
    assert_allclose(both, got, rtol=1e-12, atol=1e-14)
    assert np.array_equal(end2.num_steps, end.num_steps)


def test_sampled_landing_costs_few_steps_and_keeps_the_step_size():
    """Samples far apart cost no more steps than an unsampled solve; samples about one
    natural step apart cost at most one extra step per sample (the step after a landing
    continues from the step the controller had chosen, not the shortened one)."""
    w = jnp.asarray(np.linspace(1.0, 3.0, 4))
    y0 = (jnp.ones(4), jnp.zeros(4))
    free = integrate(
        oscillator, y0, w, _full(4, 0.0), _full(4, 20.0), method="dopri8", rtol=1e-10, atol=1e-12
    )
    _, coarse = _sampled(oscillator, y0, w, np.linspace(0.0, 20.0, 3))
    free_steps = np.asarray(free.num_steps)
    assert np.all(np.asarray(coarse.num_steps) <= free_steps + 3)
    ts = np.linspace(0.0, 20.0, 201)
    samples, fine = _sampled(oscillator, y0, w, ts)
    assert np.all(np.asarray(fine.num_steps) <= free_steps + 200)
    assert_allclose(np.asarray(samples[0]), np.cos(np.asarray(w) * ts[1:, None]), rtol=0, atol=1e-8)


def test_sampled_failed_lane_stops_and_says_why():
    """A lane out of its step budget stops there with `MAX_STEPS` (its later samples repeat
    its last state); the other lanes are unaffected (bitwise)."""
    w = jnp.asarray([1.0, 30.0])
    y0 = (jnp.ones(2), jnp.zeros(2))
    ts = np.linspace(0.0, 10.0, 11)
    samples, end = _sampled(oscillator, y0, w, ts, max_steps=60)
    assert list(np.asarray(end.status)) == [DONE, MAX_STEPS]
    assert int(end.num_steps[1]) == 60 and float(end.t[1]) < 10.0
    x = np.asarray(samples[0])
    last = np.flatnonzero(np.diff(x[:, 1]) == 0)
    assert last.size and np.all(x[last[0] :, 1] == x[-1, 1])
    alone, _ = _sampled(oscillator, (jnp.ones(1), jnp.zeros(1)), w[:1], ts, max_steps=60)
    assert np.array_equal(np.asarray(alone[0])[:, 0], x[:, 0])


def test_sampled_budget_holds_when_every_step_lands_on_a_sample():
    """Samples closer than the step the solve would take: each interval is one step that
    lands on its sample. A budget of fewer steps than samples must stop the lane with
    `MAX_STEPS` after exactly `max_steps` attempts (the budget left for an interval was 0,
    yet one landing step was taken and counted `OK`, so a lane could run past its budget
    by any number of steps unflagged); the steps the solve takes are enough, one fewer
    is not."""
    w = jnp.asarray([0.5, 0.5])
    y0 = (jnp.ones(2), jnp.zeros(2))
    ts = np.linspace(0.0, 10.0, 101)  # 0.1 s apart; the free solve's steps are longer
    free = integrate(
        oscillator, y0, w, _full(2, 0.0), _full(2, 10.0), method="dopri8", rtol=1e-10, atol=1e-12
    )
    assert int(free.num_steps[0]) < 50
    _, short = _sampled(oscillator, y0, w, ts, max_steps=50)
    assert list(np.asarray(short.status)) == [MAX_STEPS, MAX_STEPS]
    assert list(np.asarray(short.num_steps)) == [50, 50]
    assert np.all(np.asarray(short.t) < 10.0)
    _, free_sampled = _sampled(oscillator, y0, w, ts)
    need = int(free_sampled.num_steps[0])
    assert need >= 100  # at least one step per interval
    _, enough = _sampled(oscillator, y0, w, ts, max_steps=need)
    assert list(np.asarray(enough.status)) == [DONE, DONE]
    assert list(np.asarray(enough.num_steps)) == [need, need]
    _, one_short = _sampled(oscillator, y0, w, ts, max_steps=need - 1)
    assert list(np.asarray(one_short.status)) == [MAX_STEPS, MAX_STEPS]
    assert list(np.asarray(one_short.num_steps)) == [need - 1, need - 1]


# The default loop's lane solve, compiled: the arithmetic of the optimized program
# (`multiply` and `add`, fused ones included) against the traced program's.
_LOOP_SOLVE = """
import json, re, sys
import jax, jax.numpy as jnp
jax.config.update("jax_enable_x64", True)
import jaxfish as jf
from jaxfish._config import multi_output_fusion
from jaxfish._sweep.runge_kutta import integrate
from jaxfish._system import initial_state, vector_field

loop, ident, stim = jf.TrackingModel().loop(1), jf.AdaptiveIdentifier(), jf.Sine(0.5)
args = (loop, ident, stim, ident.precompute())
y0 = tuple(jnp.atleast_1d(v) for v in initial_state(loop, ident, stim, -1.0, (0.1, 0.2)))

def solve(y0, t1):
    res = integrate(
        vector_field, y0, args, jnp.zeros_like(t1), t1, method=sys.argv[1], rtol=1e-8, atol=1e-10
    )
    return res.y, res.num_steps

lowered = jax.jit(solve).lower(y0, jnp.ones(1))
compiled = lowered.compile()
y, steps = compiled(y0, jnp.ones(1))
print(json.dumps(dict(
    fusion=multi_output_fusion(),
    traced=len(re.findall(r"stablehlo[.](multiply|add)\\b", lowered.as_text())),
    compiled=len(re.findall(r" (multiply|add)[(]", compiled.as_text())),
    y=[float(v[0]) for v in y],
    steps=int(steps[0]),
)))
"""


def _loop_solve(method: str, env=None) -> dict:
    out = subprocess.run(
        [sys.executable, "-c", _LOOP_SOLVE, method],
        capture_output=True,
        text=True,
        timeout=300,
        env=env,
    )
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout)


@pytest.mark.parametrize("method", ["tsit5", pytest.param("dopri8", marks=pytest.mark.slow)])
def test_lane_step_is_not_duplicated_without_multi_output_fusion(method):
    """Without XLA's multi-output fusion (a process that did not call `jf.configure()`),
    XLA fused each stage of a step into every later stage that reads it: the compiled
    Dopri8 step of the default loop held 4.9x the traced arithmetic (Tsit5 2.9x) and the
    Monte Carlo ran about 100x slower than with the fusion. The lane engine then stores
    its stages (about 1.3x, 1.1x; 0.75x and 0.7x with the fusion). The solution is the
    fused program's to the solve's error level, in the same number of steps."""
    env = dict(os.environ)
    flags = re.sub(r"\S*xla_backend_extra_options\S*", "", env.get("XLA_FLAGS", ""))
    env["XLA_FLAGS"] = flags.strip()
    plain = _loop_solve(method, env)
    assert plain["fusion"] is False
    assert plain["compiled"] <= 1.5 * plain["traced"], plain
    # The same program in a process with conftest's flags (the fusion).
    tuned = _loop_solve(method, {**env, "XLA_FLAGS": BACKEND_XLA_FLAGS})
    assert tuned["fusion"] is True
    assert tuned["steps"] == plain["steps"]
    # The fusion changes the rounding (other products contracted into FMAs), and the step
    # control amplifies it to the solve's own error level: the two differ by 1e-11
    # (Tsit5) and 2e-8 (Dopri8) in the same steps (before the stages were stored: 1e-10,
    # and 3e-7 in 63 steps against 76). A wrong stage would be off by the state's size.
    assert_allclose(plain["y"], tuned["y"], rtol=1e-6, atol=1e-7)

"""The linear tools (frequency response, batched abscissa, stability maps) on every
composition of the loop, against references written here in numpy: the transfer
function from its rational closed form (scipy's Pade of exp(-tau s)), the state-space
`C (sI - A_c)^-1 B`, and `numpy.linalg.eigvals` of `closed_loop_matrix` per grid point."""

import math

import numpy as np
import pytest
from conftest import assert_allclose
from scipy.interpolate import pade

import jaxfish as jf
from jaxfish._stability.maps import spectral_abscissa_batched, stability_map

P = dict(k1=3.037, k2=1.395, k3=2.297, tau=0.0918)


def _pade(tau, s, order=2):
    """`exp(-tau s)` by scipy's Pade of the Taylor series `sum (-x)^k / k!`, x = tau s."""
    taylor = [(-1.0) ** k / math.factorial(k) for k in range(2 * order + 1)]
    num, den = pade(taylor, order)
    return num(tau * s) / den(tau * s)


def _reference_tf(freq_hz, tuned_hz, k4, zeta, k1=P["k1"], k2=P["k2"], k3=P["k3"], tau=P["tau"]):
    """`L / (1 + L)` at `s = j 2 pi freq_hz` with `L = ((k1 s + k2)/(s^2 + k3 s) +
    sum_i k4_i/(s^2 + 2 zeta_i w_i s + w_i^2)) exp(-tau s)`, `w_i = 2 pi tuned_hz[i]`
    (scalars)."""
    s = 2j * np.pi * freq_hz
    osc = sum(
        k / (s * s + 2 * z * (2 * np.pi * f) * s + (2 * np.pi * f) ** 2)
        for k, z, f in zip(np.atleast_1d(k4), np.atleast_1d(zeta), np.atleast_1d(tuned_hz))
    )
    loop = ((k1 * s + k2) / (s * s + k3 * s) + osc) * _pade(tau, s)
    return loop / (1 + loop)


def _state_space_tf(model, freq_hz, tuned_hz):
    """`C (sI - A_c)^-1 B` of one system, `A_c = closed_loop_matrix(model, w)`."""
    w = 2 * np.pi * np.asarray(tuned_hz, dtype=float)
    a_c = np.asarray(jf.closed_loop_matrix(model, w))
    _, b, c, _, _ = model.loop().matrices(w)
    s = 2j * np.pi * freq_hz
    return np.asarray(c) @ np.linalg.solve(s * np.eye(a_c.shape[0]) - a_c, np.asarray(b))


def _multi(n, k4, zeta, **fields):
    return jf.TrackingModel(**fields, internal_model=jf.MultiOscillator(n, k4=k4, zeta=zeta))


def _eig_abscissa(model, omega):
    return np.linalg.eigvals(np.asarray(jf.closed_loop_matrix(model, omega))).real.max()


# ---- frequency_response ----------------------------------------------------------------


def test_one_frequency_default_is_the_tuned_loop_and_detuning_broadcasts():
    model = jf.TrackingModel(k4=2.5, zeta=0.2)
    freqs = np.array([0.1, 0.55, 1.3, 2.05])
    h = np.asarray(jf.frequency_response(model, freqs))
    # tuned_hz = freq_hz is the default's meaning, exactly.
    np.testing.assert_array_equal(
        h, np.asarray(jf.frequency_response(model, freqs, tuned_hz=freqs))
    )
    assert_allclose(h, [_reference_tf(f, f, 2.5, 0.2) for f in freqs], rtol=1e-12, atol=0)
    tuned = np.array([0.3, 0.9, 1.7])[:, None]
    detuned = np.asarray(jf.frequency_response(model, freqs, tuned_hz=tuned))
    assert detuned.shape == (3, 4)
    for i, j in np.ndindex(detuned.shape):
        f, t = freqs[j], tuned[i, 0]
        assert_allclose(detuned[i, j], _reference_tf(f, t, 2.5, 0.2), rtol=1e-12, atol=0)
        assert_allclose(detuned[i, j], _state_space_tf(model, f, t), rtol=1e-10, atol=0)
    assert not np.allclose(detuned[0], h)  # detuning changes the response
    # A model batch broadcasts against both.
    batch = jf.TrackingModel(k1=np.array([1.0, 3.0])[:, None, None], k4=2.5, zeta=0.2)
    hb = np.asarray(jf.frequency_response(batch, freqs, tuned_hz=tuned))
    assert hb.shape == (2, 3, 4)
    assert_allclose(hb[0, 2, 1], _reference_tf(0.55, 1.7, 2.5, 0.2, k1=1.0), rtol=1e-12, atol=0)


def test_explicit_damped_oscillator_is_the_implicit_model():
    freqs, tuned = np.array([0.2, 0.8]), np.array([[0.25], [1.1]])
    implicit = jf.TrackingModel(k4=3.0, zeta=0.15)
    explicit = jf.TrackingModel(internal_model=jf.DampedOscillator(3.0, 0.15))
    for kw in ({}, {"tuned_hz": tuned}):
        np.testing.assert_array_equal(
            np.asarray(jf.frequency_response(explicit, freqs, **kw)),
            np.asarray(jf.frequency_response(implicit, freqs, **kw)),
        )


@pytest.mark.parametrize(
    "n, k4, zeta, tuned",
    [
        (2, [1.0, 3.0], [0.1, 0.3], [0.3, 0.9]),
        (3, [2.0, 0.5, 1.5], [0.05, 0.2, 0.4], [0.2, 0.7, 1.6]),
    ],
)
def test_several_frequencies_match_the_transfer_function_and_state_space(n, k4, zeta, tuned):
    model = _multi(n, k4, zeta, tau=0.12)
    freqs = np.array([0.1, 0.45, 1.0, 2.05])
    h = np.asarray(jf.frequency_response(model, freqs, tuned_hz=tuned))
    assert h.shape == (4,)
    for j, f in enumerate(freqs):
        ref = _reference_tf(f, tuned, k4, zeta, tau=0.12)
        assert_allclose(h[j], ref, rtol=1e-12, atol=0)
        assert_allclose(h[j], _state_space_tf(model, f, tuned), rtol=1e-10, atol=0)
    # A batch of tuned frequency sets (2, 1, n) against freq_hz (4,): shape (2, 4).
    sets = np.stack([tuned, 1.2 * np.asarray(tuned)])[:, None, :]
    hs = np.asarray(jf.frequency_response(model, freqs, tuned_hz=sets))
    assert hs.shape == (2, 4)
    for i, j in np.ndindex(hs.shape):
        ref = _reference_tf(freqs[j], sets[i, 0], k4, zeta, tau=0.12)
        assert_allclose(hs[i, j], ref, rtol=1e-12, atol=0)
    # The internal model's own batch (per-system gains) broadcasts too.
    gains = np.array([k4, 2.0 * np.asarray(k4)])[:, None]  # (2, 1, n)
    hb = np.asarray(jf.frequency_response(_multi(n, gains, zeta, tau=0.12), freqs, tuned_hz=tuned))
    assert hb.shape == (2, 4)
    ref = _reference_tf(freqs[2], tuned, 2.0 * np.asarray(k4), zeta, tau=0.12)
    assert_allclose(hb[1, 2], ref, rtol=1e-12, atol=0)


def test_undamped_oscillator_tracks_its_tuned_frequency_exactly():
    tuned = np.array([0.35, 1.2])
    model = _multi(2, [1.0, 2.0], [0.0, 0.3])
    h = np.asarray(jf.frequency_response(model, np.array([0.35, 0.8]), tuned_hz=tuned))
    assert np.all(np.isfinite(h))
    assert abs(h[0] - 1.0) < 1e-14  # N / (D + N) with D = 0, not inf / inf
    assert_allclose(h[1], _reference_tf(0.8, tuned, [1.0, 2.0], [0.0, 0.3]), rtol=1e-12, atol=0)
    one = jf.TrackingModel(zeta=0.0)
    h1 = np.asarray(jf.frequency_response(one, 0.7, tuned_hz=np.array([0.7, 0.5])))
    assert abs(h1[0] - 1.0) < 1e-14 and abs(h1[1] - 1.0) > 1e-3


@pytest.mark.parametrize(
    "model, kwargs, error, match",
    [
        (_multi(2, 1.0, 0.1), {}, ValueError, "tuned_hz"),
        (_multi(2, 1.0, 0.1), {"tuned_hz": 0.5}, ValueError, "tuned_hz"),
        (_multi(2, 1.0, 0.1), {"tuned_hz": [0.5, 0.6, 0.7]}, ValueError, "tuned_hz"),
        (_multi(2, 1.0, 0.1), {"tuned_hz": [0.5, -0.6]}, ValueError, "tuned_hz"),
        (_multi(2, 1.0, 0.1), {"tuned_hz": [0.5, np.nan]}, ValueError, "tuned_hz"),
        (_multi(2, 1.0, 0.1), {"tuned_hz": [np.inf, 0.5]}, ValueError, "tuned_hz"),
        (_multi(2, 1.0, 0.1), {"tuned_hz": np.ones((3, 2))}, ValueError, "tuned_hz"),
        (_multi(2, 1.0, 0.1), {"tuned_hz": ["a", "b"]}, TypeError, "tuned_hz"),
        (jf.TrackingModel(), {"tuned_hz": "0.5"}, TypeError, "tuned_hz"),
        (jf.TrackingModel(), {"tuned_hz": []}, ValueError, "tuned_hz"),
        (jf.TrackingModel(), {"tuned_hz": 0.0}, ValueError, "tuned_hz"),
        (jf.TrackingModel(), {"tuned_hz": [0.1, 0.2, 0.3]}, ValueError, "tuned_hz"),
        (
            jf.TrackingModel(k1=np.ones((3, 1))),
            {"tuned_hz": np.ones((4, 1))},
            ValueError,
            "tuned_hz",
        ),
    ],
)
def test_frequency_response_checks_tuned_hz(model, kwargs, error, match):
    with pytest.raises(error, match=match):
        jf.frequency_response(model, [0.5, 0.6], **kwargs)


# ---- spectral_abscissa_batched and stability_map -----------------------------------------


def test_map_of_explicit_damped_oscillator_is_the_implicit_map():
    axes = dict(freq_hz=[0.1, 0.55, 2.05], k1=np.linspace(0.5, 8.0, 6), tau=[0.05, 0.2, 0.4])
    implicit = stability_map(jf.TrackingModel(k4=3.0, zeta=0.05), **axes)
    explicit = stability_map(
        jf.TrackingModel(internal_model=jf.DampedOscillator(3.0, 0.05)), **axes
    )
    assert explicit.names == implicit.names == ("freq_hz", "k1", "tau")
    np.testing.assert_array_equal(np.asarray(explicit.abscissa), np.asarray(implicit.abscissa))
    for idx in [(0, 0, 0), (1, 3, 1), (2, 5, 2)]:
        f, k1, tau = (np.asarray(axes[k])[i] for k, i in zip(axes, idx))
        one = jf.TrackingModel(k1=k1, tau=tau, internal_model=jf.DampedOscillator(3.0, 0.05))
        assert_allclose(
            explicit.abscissa[idx], _eig_abscissa(one, 2 * np.pi * f), rtol=0, atol=1e-8
        )


def test_two_oscillator_map_over_both_frequencies_matches_eigvals():
    model = _multi(2, [1.0, 3.0], [0.1, 0.3])
    f1, f2 = np.linspace(0.1, 2.0, 7), np.linspace(0.2, 3.0, 6)
    smap = stability_map(model, freq_hz_1=f1, freq_hz_2=f2)
    assert smap.names == ("freq_hz_1", "freq_hz_2") and smap.abscissa.shape == (7, 6)
    assert_allclose(smap.axes["freq_hz_2"], f2, rtol=0, atol=0)
    ref = np.empty((7, 6))
    for i, j in np.ndindex(ref.shape):
        ref[i, j] = _eig_abscissa(model, 2 * np.pi * np.array([f1[i], f2[j]]))
    assert_allclose(smap.abscissa, ref, rtol=0, atol=1e-8)
    lapack = stability_map(model, freq_hz_1=f1, freq_hz_2=f2, method="eigvals")
    assert_allclose(lapack.abscissa, ref, rtol=0, atol=1e-12)


def test_two_oscillator_map_over_pathway_fields_matches_eigvals():
    internal = jf.MultiOscillator(2, k4=[1.0, 3.0], zeta=[0.1, 0.3])
    model = jf.TrackingModel(internal_model=internal)
    k1, tau = np.linspace(0.5, 10.0, 6), np.linspace(0.05, 0.5, 5)
    smap = stability_map(model, k1=k1, freq_hz_2=[0.9], tau=tau, freq_hz_1=[0.3])
    assert smap.names == ("k1", "freq_hz_2", "tau", "freq_hz_1")
    assert smap.abscissa.shape == (6, 1, 5, 1)
    ref = np.empty((6, 5))
    for i, j in np.ndindex(ref.shape):
        one = jf.TrackingModel(k1=k1[i], tau=tau[j], internal_model=internal)
        ref[i, j] = _eig_abscissa(one, 2 * np.pi * np.array([0.3, 0.9]))
    assert np.any(ref > 0) and np.any(ref < 0)  # the grid crosses the boundary
    assert_allclose(smap.abscissa[:, 0, :, 0], ref, rtol=0, atol=1e-8)


def test_three_oscillator_map_and_batched_internal_fields():
    model = _multi(3, [2.0, 0.5, 1.5], [0.05, 0.2, 0.4])
    f = np.array([0.2, 0.9])
    smap = stability_map(model, freq_hz_1=f, freq_hz_2=[0.6], freq_hz_3=f + 1.0)
    assert smap.abscissa.shape == (2, 1, 2)
    for i, j in np.ndindex(2, 2):
        w = 2 * np.pi * np.array([f[i], 0.6, f[j] + 1.0])
        assert_allclose(smap.abscissa[i, 0, j], _eig_abscissa(model, w), rtol=0, atol=1e-8)
    # The internal model's own batch axis (gains (4, 2)) against omega (3, 1, 2).
    gains = np.stack([np.linspace(0.1, 6.0, 4), np.linspace(2.0, 0.2, 4)], -1)
    batch = _multi(2, gains, [0.1, 0.3])
    omega = 2 * np.pi * np.array([[0.3, 0.9], [0.5, 0.6], [1.0, 2.0]])[:, None, :]
    fast = np.asarray(spectral_abscissa_batched(batch, omega))
    assert fast.shape == (3, 4)
    for i, j in np.ndindex(fast.shape):
        one = _multi(2, gains[j], [0.1, 0.3])
        assert_allclose(fast[i, j], _eig_abscissa(one, omega[i, 0]), rtol=0, atol=1e-8)
    # Too few Aberth iterations: every entry from LAPACK, on the flattened batch.
    few = np.asarray(spectral_abscissa_batched(batch, omega, max_iter=2))
    assert_allclose(few, fast, rtol=0, atol=1e-8)


def test_abscissa_matches_roots_of_a_numpy_characteristic_polynomial():
    # The characteristic polynomial written here in numpy: d1 d2a d2b dP + N nP.
    k4, zeta, w = np.array([1.0, 3.0]), np.array([0.1, 0.3]), 2 * np.pi * np.array([0.4, 1.1])
    taylor = [(-1.0) ** k / math.factorial(k) for k in range(5)]
    num_p, den_p = pade(taylor, 2)
    num_p, den_p = (
        np.poly1d(num_p.c * P["tau"] ** np.arange(2, -1, -1)),
        np.poly1d(den_p.c * P["tau"] ** np.arange(2, -1, -1)),
    )
    d1, n1 = np.poly1d([1.0, P["k3"], 0.0]), np.poly1d([P["k1"], P["k2"]])
    da, db = (np.poly1d([1.0, 2 * z * wi, wi * wi]) for z, wi in zip(zeta, w))
    # poly1d first: a numpy scalar times a poly1d multiplies its coefficient array.
    num = n1 * da * db + d1 * db * k4[0] + d1 * da * k4[1]
    char = d1 * da * db * den_p + num * num_p
    ref = np.roots(char.c).real.max()
    got = float(spectral_abscissa_batched(_multi(2, k4, zeta), w))
    assert_allclose(got, ref, rtol=0, atol=1e-9)


@pytest.mark.parametrize(
    "model, axes, error, match",
    [
        (_multi(2, 1.0, 0.1), dict(freq_hz_1=[0.5], freq_hz_2=[1.0], k4=[1.0]), ValueError, "k4"),
        (
            jf.TrackingModel(internal_model=jf.DampedOscillator(1.0, 0.1)),
            dict(freq_hz=[0.5], zeta=[0.1]),
            ValueError,
            "'zeta'.*internal_model",
        ),
        (_multi(2, 1.0, 0.1), dict(freq_hz_1=[0.5], k1=[1.0]), ValueError, "freq_hz_2"),
        (_multi(2, 1.0, 0.1), dict(k1=[1.0]), ValueError, "freq_hz_1"),
        (_multi(2, 1.0, 0.1), dict(freq_hz=[0.5]), ValueError, "unknown axis 'freq_hz'"),
        (
            _multi(2, 1.0, 0.1),
            dict(freq_hz_1=[0.5], freq_hz_2=[1.0], freq_hz_3=[2.0]),
            ValueError,
            "freq_hz_3",
        ),
        (jf.TrackingModel(), dict(freq_hz_1=[0.5]), ValueError, "freq_hz_1"),
        (_multi(2, 1.0, 0.1), dict(freq_hz_1=[-0.5], freq_hz_2=[1.0]), ValueError, "freq_hz_1"),
        (_multi(2, 1.0, 0.1), dict(freq_hz_1=[0.5], freq_hz_2=[np.nan]), ValueError, "freq_hz_2"),
        (_multi(2, 1.0, 0.1), dict(freq_hz_1=[[0.5]], freq_hz_2=[1.0]), ValueError, "1-D"),
        (jf.TrackingModel(k1=np.ones(2)), dict(freq_hz=[0.5]), ValueError, "model"),
        (
            _multi(2, np.ones((3, 2)), 0.1),
            dict(freq_hz_1=[0.5], freq_hz_2=[1.0]),
            ValueError,
            "model",
        ),
        ("model", dict(freq_hz=[0.5]), TypeError, "model"),
    ],
)
def test_stability_map_checks_axes_of_every_composition(model, axes, error, match):
    with pytest.raises(error, match=match):
        stability_map(model, **axes)


@pytest.mark.parametrize(
    "model, omega, match",
    [
        (_multi(2, 1.0, 0.1), 1.0, "omega"),
        (_multi(2, 1.0, 0.1), np.ones((4, 3)), "omega"),
        (_multi(2, np.ones((3, 2)), 0.1), np.ones((4, 2)), "omega"),
        (jf.TrackingModel(k1=np.ones(3)), np.ones(4), "omega"),
        (_multi(2, 1.0, 0.1), [1.0, -1.0], "omega"),
    ],
)
def test_batched_abscissa_checks_omega_of_every_composition(model, omega, match):
    with pytest.raises(ValueError, match=match):
        spectral_abscissa_batched(model, omega)

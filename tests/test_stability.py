"""Stability maps against numpy's eigvals, and the paper's assumptions failing, measured."""

import time

import jax
import numpy as np
import pytest
from conftest import assert_allclose
from helpers import default_params, log_linear_rate
from reference import reference_closed_loop_matrix

import jaxfish as jf
from jaxfish._cli.stability_figures import stability_map_figure
from jaxfish._stability.assumptions import (
    amplitude_scaling,
    non_hurwitz_study,
    theta_positive_study,
)
from jaxfish._stability.floquet import identifier_floquet_rate
from jaxfish._stability.maps import (
    characteristic_polynomial,
    polynomial_roots,
    spectral_abscissa_batched,
    stability_map,
)
from jaxfish._stability.monte_carlo_result import fit_decay_rate

FREQS = np.array([0.1, 0.25, 0.55, 0.95, 1.45, 1.85, 2.05])


def _reference_map(freqs, k4s, zetas):
    out = np.empty((len(freqs), len(k4s), len(zetas)))
    for idx in np.ndindex(out.shape):
        p = default_params(k4=k4s[idx[1]], zeta=zetas[idx[2]])
        mat = reference_closed_loop_matrix(p, 2 * np.pi * freqs[idx[0]])
        out[idx] = np.linalg.eigvals(mat).real.max()
    return out


def test_characteristic_polynomial_is_det_of_closed_loop_matrix():
    rng = np.random.default_rng(0)
    for order in (2, 3):
        model = jf.TrackingModel(
            *(
                rng.uniform(lo, hi, 20)
                for lo, hi in (
                    (2.5, 3.8),
                    (0.4, 4.6),
                    (1.5, 4.1),
                    (0.0, 40.0),
                    (0.0, 1.0),
                    (0.078, 0.149),
                )
            ),
            pade_order=order,
        )
        w = rng.uniform(0.0, 13.0, 20)
        coeffs = np.asarray(characteristic_polynomial(model, w))
        mats = np.asarray(jf.closed_loop_matrix(model, w))
        ref = np.array([np.poly(m)[::-1] for m in mats])  # np.poly: highest power first
        assert_allclose(coeffs, ref, rtol=1e-9, atol=1e-9 * np.abs(ref).max())


def test_polynomial_roots_recovers_known_roots():
    rng = np.random.default_rng(1)
    pairs = -rng.uniform(0.01, 40, (50, 2)) + 1j * rng.uniform(0.1, 30, (50, 2))
    reals = -rng.uniform(0.01, 40, (50, 2))
    roots = np.concatenate([pairs, pairs.conj(), reals], axis=1)
    coeffs = np.array([np.poly(r)[::-1].real for r in roots])
    found, ok = polynomial_roots(coeffs)
    assert bool(np.all(ok))
    for f, r in zip(np.asarray(found), roots):
        # Distinct random roots: nearest-neighbour distances both ways match them up.
        dist = np.abs(f[:, None] - r[None, :])
        assert_allclose(dist.min(0) / np.abs(r), 0.0, rtol=0, atol=1e-9)
        assert_allclose(dist.min(1) / np.abs(r[dist.argmin(1)]), 0.0, rtol=0, atol=1e-9)


def test_batched_abscissa_matches_numpy_eigvals_on_a_grid():
    k4s, zetas = np.linspace(0.0, 40.0, 40), np.linspace(0.0, 1.0, 40)
    smap = stability_map(freq_hz=FREQS, k4=k4s, zeta=zetas)
    ref = _reference_map(FREQS, k4s, zetas)
    assert 0.02 < np.mean(ref > 0) < 0.5  # the grid crosses the stability boundary
    assert_allclose(smap.abscissa, ref, rtol=0, atol=1e-8)
    # The public LAPACK route agrees too, and so does a single-device run.
    single = stability_map(freq_hz=FREQS, k4=k4s, zeta=zetas, devices=jax.devices()[:1])
    assert_allclose(single.abscissa, smap.abscissa, rtol=0, atol=1e-12)
    lapack = jf.spectral_abscissa(jf.TrackingModel(k4=2.0, zeta=0.1), 2 * np.pi * FREQS)
    fast = spectral_abscissa_batched(jf.TrackingModel(k4=2.0, zeta=0.1), 2 * np.pi * FREQS)
    assert_allclose(fast, lapack, rtol=0, atol=1e-10)


def test_unconverged_polynomials_fall_back_to_lapack():
    model = jf.TrackingModel(k4=np.linspace(0.0, 40.0, 30))
    w = 2 * np.pi * 0.55
    # Three Aberth iterations converge nowhere: every entry comes from LAPACK.
    few = spectral_abscissa_batched(model, w, max_iter=3)
    ref = np.linalg.eigvals(np.asarray(jf.closed_loop_matrix(model, w))).real.max(-1)
    assert_allclose(few, ref, rtol=0, atol=1e-12)


def test_stability_map_any_axes_save_and_figure(tmp_path):
    smap = stability_map(freq_hz=[0.55], k1=np.linspace(0.5, 8, 5), tau=np.linspace(0.05, 0.4, 4))
    assert smap.abscissa.shape == (1, 5, 4) and smap.names == ("freq_hz", "k1", "tau")
    p = default_params(k1=8.0, tau=0.4)
    ref = np.linalg.eigvals(reference_closed_loop_matrix(p, 2 * np.pi * 0.55)).real.max()
    assert_allclose(smap.abscissa[0, -1, -1], ref, rtol=0, atol=1e-8)
    path = smap.save(tmp_path / "map.npz")
    data = np.load(path)
    assert_allclose(data["abscissa"], smap.abscissa, rtol=0, atol=0)
    assert_allclose(data["axis_tau"], np.linspace(0.05, 0.4, 4), rtol=0, atol=0)
    png = stability_map_figure(smap, tmp_path / "map.png")
    assert png.read_bytes()[:4] == b"\x89PNG"


@pytest.mark.parametrize(
    "kwargs,match",
    [
        (dict(k4=[1.0, 2.0]), "freq_hz"),
        (dict(freq_hz=[0.5], gamma=[1.0]), "unknown axis"),
        (dict(freq_hz=[0.5], k4=[[1.0]]), "1-D"),
        (dict(freq_hz=[-0.5], k4=[1.0]), "freq_hz"),
        (dict(freq_hz=[0.5], tau=[0.0]), "tau"),
    ],
)
def test_stability_map_rejects_bad_axes(kwargs, match):
    with pytest.raises(ValueError, match=match):
        stability_map(**kwargs)


def test_spectral_abscissa_batched_rejects_bad_input():
    with pytest.raises(ValueError, match="omega"):
        spectral_abscissa_batched(jf.TrackingModel(), -1.0)
    with pytest.raises(ValueError, match="method"):
        spectral_abscissa_batched(jf.TrackingModel(), 1.0, method="qr")
    with pytest.raises(TypeError, match="model"):
        spectral_abscissa_batched("model", 1.0)


@pytest.mark.slow
def test_full_grid_takes_seconds():
    axes = dict(freq_hz=FREQS, k4=np.linspace(0, 40, 256), zeta=np.linspace(0, 1, 256))
    jax.block_until_ready(stability_map(**axes).abscissa)  # compile
    start = time.perf_counter()
    smap = stability_map(**axes)
    jax.block_until_ready(smap.abscissa)
    warm = time.perf_counter() - start
    mats = np.asarray(
        jf.closed_loop_matrix(
            jf.TrackingModel(k4=axes["k4"][None, :, None], zeta=axes["zeta"][None, None, :]),
            2 * np.pi * FREQS[:, None, None],
        )
    )
    assert_allclose(smap.abscissa, np.linalg.eigvals(mats).real.max(-1), rtol=0, atol=1e-8)
    assert warm < 10.0, warm


def test_the_commands_map_is_lapacks_on_random_grid_points():
    """`jaxfish stability`'s grid (its frequencies, k4 in [0, 40], zeta in [0, 1], 256 x
    256): the roots path against LAPACK (numpy's eigvals of each closed-loop matrix) on a
    uniform random subsample of 4096 points (the whole grid: the slow test above)."""
    from jaxfish._cli.stability import MAP_FREQS_HZ

    f, k4, zeta = np.array(MAP_FREQS_HZ), np.linspace(0, 40, 256), np.linspace(0, 1, 256)
    picks = np.random.default_rng(0).choice(f.size * k4.size * zeta.size, 4096, replace=False)
    i_f, i_k, i_z = np.unravel_index(picks, (f.size, k4.size, zeta.size))
    model = jf.TrackingModel(k4=k4[i_k], zeta=zeta[i_z])
    fast = spectral_abscissa_batched(model, 2 * np.pi * f[i_f])
    mats = np.asarray(jax.jit(jf.closed_loop_matrix)(model, 2 * np.pi * f[i_f]))
    assert_allclose(fast, np.linalg.eigvals(mats).real.max(-1), rtol=0, atol=1e-8)


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda: theta_positive_study(-0.5), "freq_hz"),
        (lambda: theta_positive_study(omega_min_hz=np.nan), "omega_min_hz"),
        (lambda: theta_positive_study(t1="long"), "t1"),
        (lambda: amplitude_scaling([0.01]), "amplitudes"),
        (lambda: amplitude_scaling([0.01, -0.02]), "amplitudes"),
        (lambda: amplitude_scaling([0.01, 0.02], freq_hz=0.0), "freq_hz"),
        (lambda: non_hurwitz_study((0.25, -1.0)), "freqs_hz"),
        (lambda: non_hurwitz_study(t1=0.0), "t1"),
    ],
)
def test_assumption_studies_check_their_inputs(call, match):
    with pytest.raises((ValueError, TypeError), match=match):
        call()


# ---- When the paper's assumptions fail -------------------------------------------------


def test_theta_hat_positive_transient_clamp_versus_projection():
    out = theta_positive_study(0.55, omega_min_hz=0.05, t1=40.0)
    clamp, proj, blocked = out.clamp, out.projection, out.floor_above_w0
    # The defaults overshoot through zero frequency: omega_hat is clamped to 0, where the
    # frozen loop has an eigenvalue at 0 (pathway and oscillator both integrate) ...
    assert clamp.theta_hat_max > 1.0 and clamp.omega_hat_min == 0.0
    assert abs(out.abscissa_at_omega_hat_0) < 1e-12
    # ... but the transient is short and Prop. 2's rate still holds.
    for case in (clamp, proj):
        assert case.rate_l >= 0.9 * min(case.lam, case.nu), case
        assert case.convergence_time < 3.0
    w_min = 2 * np.pi * 0.05
    # The update is switched off at the floor, so theta_hat can cross it only by the
    # solver's error within one step (rtol 1e-10): 1e-7 relative is generous.
    assert proj.theta_hat_max <= -(w_min**2) * (1 - 1e-7)
    assert proj.omega_hat_min >= w_min * (1 - 1e-12)
    # A floor above the stimulus frequency blocks convergence: omega_hat sits at the floor
    # and |l| does not decay.
    assert blocked.convergence_time == np.inf
    assert_allclose(blocked.final_omega_error, 2 * np.pi * 0.55 * 0.5, rtol=1e-6, atol=0)
    assert blocked.rate_l < 0.05 * blocked.lam and blocked.final_abs_l > 0.1


def test_identifier_rate_is_floquet_and_independent_of_theta0_sign():
    ident, stim = jf.AdaptiveIdentifier(gamma=150.0), jf.Sine(0.95, 1.0, 0.3)
    nu_exact = float(identifier_floquet_rate(ident, stim))
    w0 = 2 * np.pi * 0.95
    for theta0 in (20.0, -200.0):
        traj = jf.simulate(
            jf.TrackingModel(),
            ident,
            stim,
            t1=30.0,
            initial=jf.InitialState(theta0=theta0, r_hat0=(2.0, -3.0)),
            rtol=1e-11,
            atol=1e-13,
        )
        err = np.sqrt(
            np.sum(np.asarray(traj.r_hat - traj.r) ** 2, 1)
            + (np.asarray(traj.theta_hat) + w0**2) ** 2
        )
        t = np.asarray(traj.ts)
        keep = (t > 8) & (err > 1e-9 * (1 + w0**2))
        assert keep.sum() > 200
        assert_allclose(-log_linear_rate(t[keep], err[keep]), nu_exact, rtol=0.03, atol=0)


def test_identifier_rate_scales_with_amplitude_squared():
    # Averaging: nu = c gamma A^2 (1 + O(gamma A^2)); over A = 0.01-0.08 the correction
    # changes nu / (gamma A^2) by 0.2%, so the slope is 2 to within 0.01.
    out = amplitude_scaling([0.01, 0.02, 0.04, 0.08])
    assert abs(out.slope - 2.0) < 0.01, out
    # Direct simulations at small amplitudes agree with the Floquet rates.
    ident, w0 = jf.AdaptiveIdentifier(), 2 * np.pi * 0.55
    measured = []
    for amp in (0.1, 0.2):
        traj = jf.simulate(
            jf.TrackingModel(),
            ident,
            jf.Sine(0.55, amp),
            t1=200.0,
            ts=np.linspace(0, 200, 2001),
            rtol=1e-10,
            atol=1e-12,
        )
        err = np.sqrt(
            np.sum(np.asarray(traj.r_hat - traj.r) ** 2, 1)
            + (np.asarray(traj.theta_hat) + w0**2) ** 2
        )
        t = np.asarray(traj.ts)
        measured.append(-log_linear_rate(t[t > 50], err[t > 50]))
    exact = identifier_floquet_rate(ident, jf.Sine(0.55, np.array([0.1, 0.2])))
    assert_allclose(measured, exact, rtol=0.03, atol=0)
    # Two fits a factor 2 apart: slope within 2 +- 0.1 (3% per rate -> 0.09).
    slope = np.log(measured[1] / measured[0]) / np.log(2.0)
    assert abs(slope - 2.0) < 0.1, slope


def test_non_hurwitz_frequencies_make_l_grow():
    out = non_hurwitz_study((0.25, 0.95, 1.45), k4=32.0, zeta=0.1, t1=40.0)
    stable, *unstable = out.cases
    assert stable.lam > 0 and stable.rate_l >= 0.9 * min(stable.lam, stable.nu)
    for case in unstable:
        # lam = -abscissa < 0: |l| and x_ideal grow at the abscissa (Prop. 2 fails).
        assert case.lam < -0.1
        assert_allclose(case.rate_l, case.lam, rtol=0.02, atol=0)
        assert_allclose(case.rate_x_ideal, case.lam, rtol=0.02, atol=0)
        assert case.final_abs_l > 1e3


def test_near_resonance_lambda_nu_is_where_the_rate_claim_is_thinnest():
    # The worst case found by `worst_case_search(objective="ratio")` from the Monte Carlo's
    # lowest-ratio samples (rounded): slowest loop mode and slowest identifier Floquet
    # exponent are both real and close, lambda = 1.310, nu = 1.224.
    from jaxfish._stability.monte_carlo import complete_sample, sample_modules, series_of

    c = dict(
        k1=2.72194,
        k2=4.255353,
        k3=1.8336,
        k4=1.749711,
        zeta=0.788956,
        tau=0.090644,
        gamma=380.760391,
        am_a=2.685771,
        am_b=1.365831,
        am_c=3.201252,
        q_diag=1.105713,
        q_offdiag=-0.399508,
        q_eps=0.1,
        freq_hz=0.768483,
        amplitude=1.228763,
        phase=3.69134,
        theta0=3.251055,
        u1=2.937185,
        u2=2.226979,
    )
    s = complete_sample({k: np.asarray(v) for k, v in c.items()})
    model, ident, stim = sample_modules(s)
    w0 = 2 * np.pi * c["freq_hz"]
    lam = -float(spectral_abscissa_batched(model, w0))
    nu = float(identifier_floquet_rate(ident, stim))
    assert abs(lam - 1.310) < 2e-3 and abs(nu - 1.224) < 2e-3
    ts = np.linspace(0, 30, 601)
    sig = series_of(
        model,
        ident,
        stim,
        s["theta0"],
        s["r_hat0"],
        ts=ts,
        t1=30.0,
        rtol=1e-10,
        atol=1e-12,
        max_steps=200_000,
    )
    l_norm = np.asarray(sig["l_norm"])
    rate, t0, t1, clean = fit_decay_rate(ts, l_norm, floor=1e-10)
    # Clean window (3 s to the 1e-10 floor at 20 s), yet below 0.9 min(lambda, nu): the
    # response to the forcing is ~ (exp(-nu t) - exp(-lam t)) / (lam - nu), t exp(-lam t)
    # for |lam - nu| t << 1, so the local rate only rises to nu as the window moves on.
    assert clean and rate < 0.9 * min(lam, nu)
    env = np.maximum.accumulate(l_norm[::-1])[::-1]
    local = [
        -np.polyfit(ts[(ts >= a) & (ts < a + 6)], np.log(env[(ts >= a) & (ts < a + 6)]), 1)[0]
        for a in (6.0, 12.0)
    ]
    assert local[0] < local[1] < nu and local[1] > 0.95 * nu, local


@pytest.mark.parametrize(
    "kwargs, error, match",
    [
        (dict(chunk_size=4), ValueError, "chunk_size"),
        (dict(chunk_size="64"), TypeError, "chunk_size"),
        (dict(max_iter=0), ValueError, "max_iter"),
        (dict(max_iter=2.5), TypeError, "max_iter"),
        (dict(devices=[]), ValueError, "devices"),
        (dict(devices="cpu"), TypeError, "devices"),
    ],
)
def test_spectral_abscissa_batched_checks_options(kwargs, error, match):
    with pytest.raises(error, match=match):
        spectral_abscissa_batched(jf.TrackingModel(), 1.0, **kwargs)
    if "max_iter" not in kwargs:  # stability_map passes the others on
        with pytest.raises(error, match=match):
            stability_map(freq_hz=[0.5], k4=[1.0, 2.0], **kwargs)


@pytest.mark.parametrize(
    "kwargs, error, match",
    [
        (dict(pieces=0), ValueError, "pieces"),
        (dict(pieces=1.5), TypeError, "pieces"),
        (dict(rtol=-1.0), ValueError, "rtol"),
        (dict(atol="1e-12"), TypeError, "atol"),
    ],
)
def test_floquet_rate_checks_options(kwargs, error, match):
    with pytest.raises(error, match=match):
        jf.identifier_floquet_rate(jf.AdaptiveIdentifier(), jf.Sine(0.5), **kwargs)


@pytest.mark.parametrize(
    "call, error, match",
    [
        (lambda m: jf.frequency_response(m, "1.0"), TypeError, "freq_hz"),
        (lambda m: jf.frequency_response(m, []), ValueError, "freq_hz"),
        (lambda m: jf.closed_loop_matrix(m, "1.0"), TypeError, "omega"),
        (lambda m: jf.spectral_abscissa(m, np.inf), ValueError, "omega"),
        (lambda m: jf.spectral_abscissa_batched(m, [True]), TypeError, "omega"),
    ],
)
def test_linear_analysis_checks_inputs(call, error, match):
    with pytest.raises(error, match=match):
        call(jf.TrackingModel())

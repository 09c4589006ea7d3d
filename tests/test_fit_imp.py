"""`fit_imp`: rank structure of the variants, recovery within the reported uncertainty, the
bootstrap, the open-loop uncertainty, `load_bode_csv` and bad input.

References independent of the fitter: the closed loop is rewritten here in numpy (Pade delay
written out), the Jacobian's null vectors are derived by hand (see the note of `_fit/imp.py`),
and ranks and condition numbers are recomputed with numpy's SVD.
"""

import jax
import numpy as np
import pytest
from conftest import assert_allclose

import jaxfish as jf
from jaxfish._data.bode_csv import BodeData, load_bode_csv
from jaxfish._data.limbs import LIMBS_FREQ_HZ, load_limbs
from jaxfish._fit.diagnostics import RANK_RTOL, open_loop_uncertainty
from jaxfish._fit.imp import bootstrap_imp, fit_imp
from jaxfish._fit.open_loop import fit_open_loop

FREQ = LIMBS_FREQ_HZ
SHARED = np.array([3.037, 1.395, 2.297, 0.0918])
K4, ZETA = 2.0, 0.1
NOISE = 0.005  # sd of log-gain and of phase (rad)
N_NOISY = 10
FAST = dict(n_starts=8, steps=100, polish_steps=40)
QUICK = dict(n_starts=2, steps=0, polish_steps=30)  # bootstrap refits start near the fit


def np_closed_loop(shared, k4, zeta, f):
    k1, k2, k3, tau = shared
    s, w = 2j * np.pi * f, 2 * np.pi * f
    x = tau * s
    pade = (1 - x / 2 + x**2 / 12) / (1 + x / 2 + x**2 / 12)
    loop = ((k1 * s + k2) / (s * (s + k3)) + k4 / (s * s + 2 * zeta * w * s + w * w)) * pade
    return loop / (1 + loop)


def batch_data(extra=None, with_sd=False):
    """Row 0 noise-free, rows 1..N_NOISY with complex log-normal noise (+ `extra` rows)."""
    t = np_closed_loop(SHARED, K4, ZETA, FREQ)
    rng = np.random.default_rng(7)
    eps = NOISE * (rng.normal(size=(N_NOISY, FREQ.size)) + 1j * rng.normal(size=(N_NOISY, 12)))
    rows = np.concatenate([t[None], t * np.exp(eps)] + ([] if extra is None else [extra]))
    if not with_sd:
        return BodeData(FREQ, np.abs(rows), np.degrees(np.angle(rows)))
    # SDs matching the noise: the weighted residuals then have unit variance.
    return BodeData(
        FREQ,
        np.abs(rows),
        np.degrees(np.angle(rows)),
        gain_sd=NOISE * np.abs(rows),
        phase_sd_deg=np.full(rows.shape, np.degrees(NOISE)),
    )


CASES = {  # (variant, zeta): expected rank, number of parameters
    ("free", None): (3 + 12, 4 + 24),
    ("zeta_shared", None): (3 + 12, 5 + 12),
    ("smooth", None): (6, 8),
    ("constant", None): (5, 6),
    ("smooth", 0.1): (6, 6),
    ("constant", 0.1): (5, 5),
}


def expected_status(case):
    rank, n_params = CASES[case]
    return jf.FitStatus.CONVERGED if rank == n_params else jf.FitStatus.UNIDENTIFIABLE


@pytest.fixture(scope="module")
def real():
    from conftest import DATA_DIR

    path = DATA_DIR / "hopeOriginal.mat"
    return load_limbs(path)[-1] if path.exists() else None  # hope, 210 lx


@pytest.fixture(scope="module")
def fits(real):
    """One batched fit per case: noise-free, noisy copies and (if present) real hope 210 lx,
    weighted by SDs equal to the noise level."""
    extra = None if real is None else (real.gain * np.exp(1j * np.deg2rad(real.phase_deg)))[None]
    data = batch_data(extra, with_sd=True)
    return {case: fit_imp(data, variant=case[0], zeta=case[1], **FAST) for case in CASES}


@pytest.mark.parametrize("case", list(CASES))
def test_rank_and_condition_match_numpy(fits, case):
    fit = fits[case]
    rank, n_params = CASES[case]
    assert fit.z.shape[-1] == n_params
    assert int(fit.jacobian_rank[0]) == rank  # noise-free, at the truth: the derived rank
    for i in range(fit.cost.shape[0]):
        jac = np.asarray(fit.jacobian[i])
        s = np.linalg.svd(jac, compute_uv=False)
        # The documented rule: singular values above RANK_RTOL (or numpy's eps rule) * s_max.
        tol = max(RANK_RTOL, max(jac.shape) * np.finfo(jac.dtype).eps) * s[0]
        assert int(fit.jacobian_rank[i]) == np.linalg.matrix_rank(jac, tol=tol)
        assert_allclose(fit.singular_values[i][: s.size], s, rtol=1e-9, atol=1e-14 * s[0])
        if fit.jacobian_rank[i] == n_params:
            assert_allclose(fit.condition_number[i], s[0] / s[-1], rtol=1e-6, atol=0)
        else:
            assert float(fit.condition_number[i]) > 1e12
    assert bool(np.all(fit.identifiable[:1] == (rank == n_params)))


def test_null_vectors_derived_by_hand(fits):
    """zeta_shared, noise-free: scaling all k4 with zeta, and dk2 = k3 dk1 with
    dg_f = -2 w_f dk1, leave the response unchanged (z holds logarithms). The fit lands
    somewhere on that null manifold, so the vectors are built at the fitted point."""
    fit = fits[("zeta_shared", None)]
    jac = np.asarray(fit.jacobian[0])
    k1, k2, k3, _ = np.asarray(fit.shared[0])
    w, g = 2 * np.pi * FREQ, np.asarray(fit.k4[0] / fit.zeta[0])
    scale = np.concatenate([np.zeros(4), np.ones(12), [1.0]])
    pathway = np.concatenate([[1 / k1, k3 / k2, 0, 0], -2 * w / g, [0.0]])
    for v in (scale, pathway):
        assert np.linalg.norm(jac @ v) <= 1e-9 * np.linalg.norm(jac) * np.linalg.norm(v)
    generic = np.random.default_rng(0).normal(size=17)
    assert np.linalg.norm(jac @ generic) > 1e-2 * np.linalg.norm(jac) * np.linalg.norm(generic)


@pytest.mark.parametrize("case", list(CASES))
def test_noise_free_recovery(fits, case):
    fit = fits[case]
    assert float(fit.cost[0]) < 1e-20
    assert int(fit.status[0]) == expected_status(case) and bool(fit.converged[0]) == (
        expected_status(case) == jf.FitStatus.CONVERGED
    )
    se = np.asarray(fit.stderr_shared[0])
    identified = np.isfinite(se)
    assert_allclose(np.asarray(fit.shared[0])[identified], SHARED[identified], rtol=1e-6, atol=0)
    assert_allclose(fit.response()[0], np_closed_loop(SHARED, K4, ZETA, FREQ), rtol=1e-9, atol=0)


@pytest.mark.parametrize("case", list(CASES))
def test_noisy_recovery_within_reported_uncertainty(fits, case):
    """Every finite standard error is calibrated: |estimate - truth| / stderr over the noisy
    copies is never above 4 and has an RMS near 1; unidentified ones are inf."""
    fit = fits[case]
    rows = slice(1, 1 + N_NOISY)
    est = np.concatenate([fit.shared[rows], fit.k4[rows], fit.k4[rows] / fit.zeta[rows]], 1)
    se = np.concatenate([fit.stderr_shared[rows], fit.stderr_k4[rows], fit.stderr_ratio[rows]], 1)
    truth = np.concatenate([SHARED, np.full(12, K4), np.full(12, K4 / ZETA)])
    finite = np.isfinite(se).all(axis=0)
    expected_finite = {"free": [2, 3], "zeta_shared": [2, 3]}.get(case[0], None)
    if expected_finite is not None:  # per-frequency k4: only k3 and tau are identified
        assert np.flatnonzero(finite).tolist() == expected_finite
    elif case[1] is None:  # zeta fitted: shared and the ratio, not k4
        assert finite[:4].all() and not finite[4:16].any() and finite[16:].all()
    else:
        assert finite.all()
    z = (est[:, finite] - truth[finite]) / se[:, finite]
    assert np.max(np.abs(z)) < 4.0
    assert 0.5 < np.sqrt(np.mean(z**2)) < 1.6
    status = np.asarray(fit.status[rows])
    if expected_status(case) == jf.FitStatus.CONVERGED:
        assert np.all(status == jf.FitStatus.CONVERGED)
    else:  # rank-deficient by design; a noisy copy may also push a k4 to its floor
        assert np.all((status == jf.FitStatus.UNIDENTIFIABLE) | (status == jf.FitStatus.AT_BOUND))
    assert_allclose(np.sqrt(fit.sigma2[rows]), 1.0, rtol=0.6, atol=0)  # weighted by 1 / NOISE


def test_real_data_ranks(fits, real):
    """hope 210 lx (sum-of-sines gain/phase): the per-frequency variants stay rank-deficient;
    with zeta fixed, smooth is full rank. The numbers are quoted in the report."""
    if real is None:
        pytest.skip("LIMBS data not found")
    for case, (rank, n_params) in CASES.items():
        fit = fits[case]
        assert int(fit.jacobian_rank[-1]) <= rank, case
        # A rank-deficient variant finds no unique model: never "converged".
        assert bool(fit.converged[-1]) == bool(fit.identifiable[-1]), case
        assert int(fit.status[-1]) in (
            jf.FitStatus.CONVERGED,
            jf.FitStatus.UNIDENTIFIABLE,
            jf.FitStatus.AT_BOUND,
        )
    assert int(fits[("smooth", 0.1)].jacobian_rank[-1]) == 6
    tau = np.asarray(fits[("smooth", 0.1)].shared[-1, 3])
    assert 0.05 < tau < 0.15


def test_bootstrap_matches_gauss_newton(fits):
    data = batch_data(with_sd=True)
    one = BodeData(
        FREQ,
        data.gain[1],
        data.phase_deg[1],
        gain_sd=data.gain_sd[1],
        phase_sd_deg=data.phase_sd_deg[1],
    )
    fit = fits[("constant", 0.1)].dataset(1)
    assert fit.cost.shape == () and fit.freq_hz.shape == (12,)
    boot = bootstrap_imp(fit, one, key=jax.random.key(3), n_resamples=64, **QUICK)
    assert boot.shared.shape == (64, 4) and np.mean(boot.converged) >= 0.95
    spread = np.concatenate([np.std(boot.shared, axis=0), [np.std(boot.k4[:, 0])]])
    gauss_newton = np.concatenate([fit.stderr_shared, [fit.stderr_k4[0]]])
    assert_allclose(spread, gauss_newton, rtol=0.35, atol=0)
    again = bootstrap_imp(fit, one, key=jax.random.key(3), n_resamples=64, **QUICK)
    assert_allclose(again.shared, boot.shared, rtol=0, atol=0)
    with pytest.raises(TypeError, match="key"):
        bootstrap_imp(fit, one, n_resamples=4)  # the key is never defaulted


def test_open_loop_recovery_within_uncertainty():
    k = np.array([3.037, 1.395, 2.297, 0.0918])
    s = 2j * np.pi * FREQ
    cp = (k[0] * s + k[1]) / (s * (s + k[2])) * np.exp(-k[3] * s)
    rng = np.random.default_rng(11)
    cp = cp * np.exp(0.02 * (rng.normal(size=(12, 12)) + 1j * rng.normal(size=(12, 12))))
    fit = fit_open_loop(FREQ, cp)
    stderr, cov = open_loop_uncertainty(fit, FREQ, cp)
    assert stderr.shape == (12, 4) and cov.shape == (12, 4, 4)
    z = (np.asarray(fit.params) - k) / np.asarray(stderr)
    assert np.max(np.abs(z)) < 4.0 and 0.5 < np.sqrt(np.mean(z**2)) < 1.6


def write(tmp_path, text, name="bode.csv"):
    path = tmp_path / name
    path.write_text(text)
    return path


def test_load_bode_csv_roundtrip(tmp_path):
    t = np_closed_loop(SHARED, K4, ZETA, FREQ[:6])
    lines = ["# a comment", "Freq_Hz,gain,phase_deg,gain_sd,phase_sd_deg,note"]
    lines += [f"{f},{abs(h)},{np.degrees(np.angle(h))},0.01,2.0,x" for f, h in zip(FREQ, t)]
    data = load_bode_csv(write(tmp_path, "\n".join(lines) + "\n\n"))
    assert_allclose(data.freq_hz, FREQ[:6], rtol=1e-15, atol=0)
    assert_allclose(data.response, t, rtol=1e-12, atol=0)
    assert_allclose(data.phase_sd_deg, np.full(6, 2.0), rtol=0, atol=0)
    assert data.source == str(tmp_path / "bode.csv")


GOOD = "freq_hz,gain,phase_deg\n0.1,0.9,-10\n0.5,0.8,-40\n"


@pytest.mark.parametrize(
    "text, match",
    [
        ("freq_hz,gain\n0.1,0.9\n", "missing column"),
        ("freq_hz,gain,phase_deg\n", "no data rows"),
        ("freq_hz,gain,phase_deg\n0.1,0.9\n", "has 2 fields"),
        ("freq_hz,gain,phase_deg\n0.1,abc,-10\n", "not a number"),
        ("freq_hz,gain,phase_deg\n0.1,nan,-10\n", "gain must be finite"),
        ("freq_hz,gain,phase_deg\n0.0,0.9,-10\n", "freq_hz must be > 0"),
        ("freq_hz,gain,phase_deg\n-0.2,0.9,-10\n", "freq_hz must be > 0"),
        ("freq_hz,gain,phase_deg\n0.1,0.9,-10\n0.1,0.8,-20\n", "freq_hz must not repeat"),
        ("freq_hz,gain,phase_deg\n0.1,-0.9,-10\n", "gain must be > 0"),
        ("freq_hz,gain,phase_deg,gain_sd\n0.1,0.9,-10,0\n", "gain_sd must be > 0"),
        ("", "empty"),
    ],
)
def test_load_bode_csv_bad_files(tmp_path, text, match):
    with pytest.raises(ValueError, match=match):
        load_bode_csv(write(tmp_path, text))


def test_load_bode_csv_wrong_file(tmp_path, data_dir):
    with pytest.raises(FileNotFoundError, match="not found"):
        load_bode_csv(tmp_path / "missing.csv")
    with pytest.raises(ValueError, match="not a text CSV"):
        load_bode_csv(data_dir / "hopeOriginal.mat")
    with pytest.raises(ValueError, match="not a readable MATLAB"):
        load_limbs(write(tmp_path, GOOD * 10, "fake.mat"))  # a CSV where a .mat belongs


@pytest.mark.parametrize(
    "kwargs, error, match",
    [
        (dict(freq_hz=[0.1, np.nan], gain=[1, 1], phase_deg=[0, 0]), ValueError, "freq_hz"),
        (dict(freq_hz=[0.1, 0.2], gain=[1, 1, 1], phase_deg=[0, 0, 0]), ValueError, "gain"),
        (dict(freq_hz=[0.1, 0.2], gain=[1, 1], phase_deg=[0]), ValueError, "phase_deg"),
        (dict(freq_hz=[0.1, 0.2], gain=[1, 1], phase_deg=[0, np.inf]), ValueError, "phase_deg"),
        (
            dict(freq_hz=[0.1, 0.2], gain=[1, 1], phase_deg=[0, 0], gain_sd=[1]),
            ValueError,
            "gain_sd",
        ),
        (dict(freq_hz="0.1", gain=[1], phase_deg=[0]), TypeError, "freq_hz"),
    ],
)
def test_bode_data_bad_input(kwargs, error, match):
    with pytest.raises(error, match=match):
        BodeData(**kwargs)


def test_fit_imp_bad_options():
    data = BodeData(FREQ[:6], np.ones(6) * 0.9, -np.arange(6.0) * 10)
    for kwargs, error, match in [
        (dict(variant="wiggly"), ValueError, "variant"),
        (dict(degree=-1), ValueError, "degree"),
        (dict(zeta=0.0), ValueError, "zeta"),
        (dict(n_starts=2.5), TypeError, "n_starts"),
        (dict(absolute_sigma=True), ValueError, "absolute_sigma"),
        (dict(pade_order=0), ValueError, "pade_order"),
        (dict(pade_order=2.0), TypeError, "pade_order"),
    ]:
        with pytest.raises(error, match=match):
            fit_imp(data, **kwargs)
    with pytest.raises(TypeError, match="BodeData"):
        fit_imp(FREQ)
    half = BodeData(FREQ[:6], np.ones(6), np.zeros(6), gain_sd=np.ones(6))
    with pytest.raises(ValueError, match="both gain_sd and phase_sd_deg"):
        fit_imp(half)


def np_pade_closed_loop(shared, k4, zeta, f, order):
    """The closed loop with scipy's order-`order` Pade approximant of exp(-x) (from the Taylor
    series, independent of jaxfish's formula)."""
    import math

    import scipy.interpolate

    k1, k2, k3, tau = shared
    s, w = 2j * np.pi * f, 2 * np.pi * f
    p, q = scipy.interpolate.pade(
        [(-1) ** k / math.factorial(k) for k in range(2 * order + 1)], order
    )
    loop = ((k1 * s + k2) / (s * (s + k3)) + k4 / (s * s + 2 * zeta * w * s + w * w)) * (
        p(tau * s) / q(tau * s)
    )
    return loop / (1 + loop)


def test_pade_order_3_recovers_data_of_an_order_3_delay():
    t = np_pade_closed_loop(SHARED, K4, ZETA, FREQ, 3)
    assert np.max(np.abs(t - np_closed_loop(SHARED, K4, ZETA, FREQ))) > 1e-5  # orders differ
    data = BodeData(FREQ, np.abs(t), np.degrees(np.angle(t)))
    fits = {n: fit_imp(data, variant="constant", zeta=ZETA, pade_order=n, **FAST) for n in (2, 3)}
    fit = fits[3]
    assert fit.pade_order == 3 and fit.model.pade_order == 3
    assert float(fit.cost) < 1e-16
    assert_allclose(fit.shared, SHARED, rtol=1e-6, atol=0)
    assert_allclose(fit.k4, np.full(12, K4), rtol=1e-6, atol=0)
    assert_allclose(fit.response(), t, rtol=1e-8, atol=0)
    # The order-2 model cannot fit these data exactly.
    assert float(fits[2].cost) > 1e6 * float(fit.cost)

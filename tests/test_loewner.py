"""Loewner identification (`jf.loewner`) against independent references: the true rational
systems (scipy.signal), a complex Loewner pencil built here from the defining formulas, and
scipy's AAA on delay data."""

import json
import pathlib
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.signal
from conftest import assert_allclose
from scipy.interpolate import AAA
from scipy.optimize import linear_sum_assignment

import jaxfish as jf

F = jf.LIMBS_FREQ_HZ
# Between and beyond the samples (none coincides with a LIMBS frequency).
DENSE_HZ = np.geomspace(0.031, 4.9, 157)


def random_system(n, feedthrough, seed):
    """A random stable real system of McMillan degree n: (num, den, poles, D)."""
    rng = np.random.default_rng(seed)
    poles = []
    while len(poles) < n:
        wn = np.exp(rng.uniform(np.log(0.6), np.log(12.0)))  # rad/s, inside the LIMBS band
        if n - len(poles) >= 2 and rng.random() < 0.6:
            zeta = rng.uniform(0.1, 0.8)
            p = wn * (-zeta + 1j * np.sqrt(1 - zeta**2))
            poles += [p, np.conj(p)]
        else:
            poles.append(-wn + 0j)
    den = np.real(np.poly(poles))
    num = np.atleast_1d(np.real(np.poly(rng.uniform(-8, 8, n - 1)))) * rng.uniform(1, 5)
    d = rng.uniform(0.3, 2.0) * rng.choice([-1, 1]) if feedthrough else 0.0
    return np.polyadd(num, d * den), den, np.array(poles), d


def freqs(num, den, f_hz):
    return scipy.signal.freqs(num, den, worN=2 * np.pi * f_hz)[1]


def match_poles(found, true):
    found, true = np.asarray(found), np.asarray(true)
    cost = np.abs(found[:, None] - true[None, :])
    i, j = linear_sum_assignment(cost)
    return found[i], true[j]


@pytest.mark.parametrize("feedthrough", [False, True], ids=["proper", "feedthrough"])
@pytest.mark.parametrize("n", [1, 2, 3, 4, 5])
def test_exact_for_rational_systems(n, feedthrough):
    num, den, poles, d = random_system(n, feedthrough, seed=10 * n + feedthrough)
    model = jf.loewner(F, freqs(num, den, F))
    assert model.order == n
    assert bool(model.feedthrough) == feedthrough
    assert int(model.status) == jf.LoewnerStatus.OK
    for name in ("E", "A", "B", "C", "D"):
        assert not np.iscomplexobj(np.asarray(getattr(model, name))), name
    assert_allclose(model.response(DENSE_HZ), freqs(num, den, DENSE_HZ), rtol=1e-8, atol=0)
    found, true = match_poles(model.poles, poles)
    assert_allclose(found, true, rtol=1e-7, atol=0)
    assert_allclose(model.D, d, rtol=0, atol=1e-8)
    # The threshold separates the true order by a wide margin on both sides.
    sv = np.asarray(model.singular_values)
    k = n + feedthrough
    assert sv[k - 1] > 1e-6 and sv[k] < 1e-13


def complex_loewner_interpolant(f_hz, h, s):
    """The full complex Loewner pencil from its definition, `W (Ls - s L)^-1 V`, by loops."""
    right = [(2j * np.pi * f, v) for f, v in zip(f_hz[0::2], h[0::2])]
    left = [(2j * np.pi * f, v) for f, v in zip(f_hz[1::2], h[1::2])]
    right = right + [(-lam, np.conj(v)) for lam, v in right]
    left = left + [(-mu, np.conj(v)) for mu, v in left]
    m = len(left)
    loew = np.zeros((m, len(right)), complex)
    shifted = np.zeros_like(loew)
    for i, (mu, v) in enumerate(left):
        for j, (lam, w) in enumerate(right):
            loew[i, j] = (v - w) / (mu - lam)
            shifted[i, j] = (mu * v - lam * w) / (mu - lam)
    v_col = np.array([v for _, v in left])
    w_row = np.array([w for _, w in right])
    return np.array([w_row @ np.linalg.solve(shifted - z * loew, v_col) for z in s])


def test_full_order_matches_complex_pencil_and_interpolates():
    # Generic (non-rational) data: the Loewner matrices have full rank, the model is the
    # unique real interpolant of order 12, so the real projection must equal the complex pencil.
    rng = np.random.default_rng(3)
    h = rng.normal(size=12) + 1j * rng.normal(size=12)
    model = jf.loewner(F, h)
    assert model.order == 12 and not bool(model.feedthrough)
    assert int(model.status) == jf.LoewnerStatus.OK
    assert_allclose(model.response(F), h, rtol=1e-9, atol=0)
    reference = complex_loewner_interpolant(F, h, 2j * np.pi * DENSE_HZ)
    assert_allclose(model.response(DENSE_HZ), reference, rtol=1e-7, atol=0)
    # Real model: H(-j w) = conj H(j w).
    assert_allclose(model.response(-DENSE_HZ), np.conj(reference), rtol=1e-7, atol=0)


def pathway_with_delay(f_hz, k1=3.0, k2=10.0, k3=4.0, tau=0.12):
    s = 2j * np.pi * f_hz
    return (k1 * s + k2) / (s * (s + k3)) * np.exp(-tau * s)


def test_delay_pathway_against_aaa():
    h = pathway_with_delay(F)
    # A threshold just above rounding: the order the data determine, so the samples are met.
    model = jf.loewner(F, h, rtol=1e-12)
    assert int(model.status) == jf.LoewnerStatus.OK
    assert_allclose(model.response(F), h, rtol=1e-9, atol=0)
    s = 2j * np.pi * F
    aaa = AAA(np.concatenate([s, -s]), np.concatenate([h, np.conj(h)]))
    assert_allclose(aaa(s), h, rtol=1e-9, atol=0)
    # Between the samples both rational models agree with the anchor and with the truth.
    band = DENSE_HZ[(DENSE_HZ > F[0]) & (DENSE_HZ < F[-1])]
    ours = np.asarray(model.response(band))
    assert_allclose(ours, aaa(2j * np.pi * band), rtol=1e-7, atol=0)
    assert_allclose(ours, pathway_with_delay(band), rtol=1e-7, atol=0)
    # Both recover the pathway's own poles (integrator and -k3); the rest model the delay.
    for found in (np.asarray(model.poles), aaa.poles()):
        for true in (0.0, -4.0):
            assert np.min(np.abs(found - true)) < 1e-5, (found, true)
    # The default threshold gives a lower order whose mismatch at the samples is small but
    # no longer at rounding level: truncation, not interpolation.
    low = jf.loewner(F, h)
    assert low.order < model.order
    err = np.max(np.abs(np.asarray(low.response(F)) / h - 1))
    assert 1e-12 < err < 1e-6


def test_time_unit_does_not_change_singular_values():
    # H(s) in seconds equals G(s') = H(s' / 1000) in milliseconds at f' = f / 1000.
    h = pathway_with_delay(F)
    a = jf.loewner(F, h, 4)
    b = jf.loewner(F / 1000, h, 4)
    assert_allclose(b.singular_values, a.singular_values, rtol=1e-9, atol=1e-15)
    assert_allclose(b.poles, np.asarray(a.poles) / 1000, rtol=1e-8, atol=1e-14)


def test_batch_equals_single_fits():
    h = np.stack([pathway_with_delay(F, k1=k) for k in (2.0, 3.0, 4.0)])
    batch = jf.loewner(F, h, 3)
    assert batch.E.shape == (3, 3, 3) and batch.poles.shape == (3, 3)
    for i in range(3):
        one = jf.loewner(F, h[i], 3)
        assert_allclose(batch.response(DENSE_HZ)[i], one.response(DENSE_HZ), rtol=1e-12, atol=0)
        assert bool(batch.feedthrough[i]) == bool(one.feedthrough)


def test_order_beyond_data_rank_is_flagged_nan():
    num, den, _, _ = random_system(2, False, seed=1)
    model = jf.loewner(F, freqs(num, den, F), 6)
    assert int(model.status) == jf.LoewnerStatus.RANK_DEFICIENT and not bool(model.ok)
    assert np.all(np.isnan(np.asarray(model.response(F))))
    assert np.all(np.isnan(np.asarray(model.poles)))


H_OK = pathway_with_delay(F)


@pytest.mark.parametrize(
    "args, kwargs, exc, name",
    [
        ((F[:, None], H_OK), {}, ValueError, "freq_hz"),
        ((F[:1], H_OK[:1]), {}, ValueError, "freq_hz"),
        ((np.where(F == F[3], np.nan, F), H_OK), {}, ValueError, "freq_hz"),
        ((-F, H_OK), {}, ValueError, "freq_hz"),
        ((np.where(F == F[3], F[2], F), H_OK), {}, ValueError, "freq_hz"),
        (("abc", H_OK), {}, TypeError, "freq_hz"),
        ((F, np.abs(H_OK)), {}, TypeError, "response"),
        ((F, H_OK[:-1]), {}, ValueError, "response"),
        ((F, np.where(F == F[0], np.inf, H_OK)), {}, ValueError, "response"),
        ((F, np.stack([H_OK, H_OK])), {}, ValueError, "order"),
        ((F, H_OK, 0), {}, ValueError, "order"),
        ((F, H_OK, 13), {}, ValueError, "order"),
        ((F, H_OK, 12), {"feedthrough": True}, ValueError, "order"),
        ((F, H_OK, 2.0), {}, TypeError, "order"),
        ((F, H_OK, True), {}, TypeError, "order"),
        ((F, H_OK), {"feedthrough": 1}, TypeError, "feedthrough"),
        ((F, H_OK), {"rtol": 0.0}, ValueError, "rtol"),
        ((F, H_OK), {"rtol": "1e-8"}, TypeError, "rtol"),
    ],
)
def test_input_checks_name_the_argument(args, kwargs, exc, name):
    with pytest.raises(exc, match=name):
        jf.loewner(*args, **kwargs)


def test_response_checks_its_frequencies():
    model = jf.loewner(F, H_OK, 3)
    with pytest.raises(ValueError, match="freq_hz"):
        model.response(np.array([0.1, np.nan]))
    with pytest.raises(ValueError, match="freq_hz"):
        model.response(np.ones((2, 2)))


def test_response_derivative_matches_finite_differences():
    model = jf.loewner(F, H_OK, 5)
    f0 = jnp.asarray([0.2, 0.7, 1.6])

    def parts(f):
        h = model.response(f)
        return jnp.concatenate([jnp.real(h), jnp.imag(h)])

    jac = jnp.diagonal(jax.jacfwd(parts)(f0).reshape(2, 3, 3), axis1=1, axis2=2)
    step = 1e-6
    fd = (np.asarray(parts(f0 + step)) - np.asarray(parts(f0 - step))) / (2 * step)
    assert_allclose(jac.ravel(), fd, rtol=1e-6, atol=1e-8)


def test_float32_fields_on_request():
    model = jf.loewner(F, H_OK, 3, dtype=jnp.float32)
    assert model.E.dtype == jnp.float32 and model.singular_values.dtype == jnp.float32
    reference = jf.loewner(F, H_OK, 3)
    assert_allclose(model.response(DENSE_HZ), reference.response(DENSE_HZ), rtol=1e-4, atol=0)
    with pytest.raises(TypeError, match="dtype"):
        jf.loewner(F, H_OK, 3, dtype=jnp.int32)


SCRIPT = pathlib.Path(__file__).resolve().parents[1] / "scripts" / "loewner_fish.py"


def _script(*args):
    return subprocess.run(
        [sys.executable, str(SCRIPT), *args], capture_output=True, text=True, timeout=1800
    )


def test_script_user_error_is_one_line(tmp_path):
    env_free = _script("--data", str(tmp_path / "nowhere"))
    assert env_free.returncode == 2
    assert len(env_free.stderr.strip().splitlines()) == 1 and "nowhere" in env_free.stderr


@pytest.mark.slow
def test_script_on_the_fish(data_dir, tmp_path):
    proc = _script("--data", str(data_dir), "--out", str(tmp_path), "--json")
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(proc.stdout)
    assert (tmp_path / "loewner_fish.png").is_file()
    datasets = result["datasets"]
    assert len(datasets) == 52
    batch = jf.stack_limbs(sorted(data_dir.glob("*Original.mat")))
    # The script reads the five files in alphabetical order, as sorted() does here.
    first = 0
    assert (datasets[0]["fish"], datasets[0]["lux"]) == (batch.fish[0], batch.lux[0])
    ours = jf.loewner(batch.freq_hz, batch.cp[first])
    assert_allclose(datasets[0]["singular_values"], ours.singular_values, rtol=1e-9, atol=1e-15)
    fit = jf.fit_open_loop(batch.freq_hz, batch.cp[first])
    train = datasets[0]["train_cost"]
    assert train["pathway_delay"] == pytest.approx(float(fit.cost), rel=1e-6)
    assert train["aaa"] < 1e-10  # AAA interpolates the samples
    counts = result["summary"]["order_cv_counts"]
    assert sum(counts.values()) == 52
    assert isinstance(result["summary"]["answer"], str)


def test_model_checks_its_field_shapes():
    model = jf.loewner(F, H_OK, 3)
    fields = {k: getattr(model, k) for k in model.__dataclass_fields__ if k != "order"}
    with pytest.raises(ValueError, match="E must have shape"):
        jf.LoewnerModel(**{**fields, "E": np.eye(2)}, order=3)
    with pytest.raises(ValueError, match="order"):
        jf.LoewnerModel(**fields, order=0)
    with pytest.raises(ValueError, match="status"):
        jf.LoewnerModel(**{**fields, "status": np.zeros(2, np.int32)}, order=3)


def test_all_zero_response_is_an_error_naming_it():
    f = np.array([0.1, 0.3, 0.5, 1.0, 2.0])
    with pytest.raises(ValueError, match="response must not be all zero"):
        jf.loewner(f, np.zeros(5, complex))

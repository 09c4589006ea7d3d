"""`jf.load_limbs` / `jf.stack_limbs` on the real LIMBS files and on hand-made bad files.

The conventions are checked against quantities recomputed here from the raw trials (FFT of the
cleaned fish trajectories over the refuge trajectory in `shuttle.mat`), not against the loader.
"""

import numpy as np
import pytest
import scipy.io
from conftest import assert_allclose

import jaxfish as jf

COUNTS = {"hope": 14, "doris": 11, "finn": 9, "len": 9, "ruby": 9}
PRIMES = np.array([2, 3, 5, 7, 11, 13, 19, 23, 29, 31, 37, 41])


@pytest.fixture
def records(data_dir):
    return {name: jf.load_limbs(data_dir / f"{name}Original.mat") for name in COUNTS}


def _struct(n_trials=3, n_samples=500, drop=()):
    """A minimal LIMBS-like struct entry (as a dict for savemat)."""
    rng = np.random.default_rng(0)
    trials = np.empty((n_trials,), dtype=object)
    for i in range(n_trials):
        trials[i] = rng.normal(size=n_samples) * 0.01
    entry = {
        "luxTickActual": 7.5,
        "luxTick": 7.0,
        "fishX": trials,
        "shuttleX": trials.copy(),
        "fishXClean": trials[:2].copy(),
        "cpClean": np.exp(1j * np.arange(12.0)),
        "gainMeanClean": np.ones(12),
        "phaseMeanClean": -np.arange(12.0),
    }
    return {k: v for k, v in entry.items() if k not in drop}


def test_all_files_shapes_and_units(records):
    assert {k: len(v) for k, v in records.items()} == COUNTS
    assert sum(len(v) for v in records.values()) == 52
    for name, recs in records.items():
        for r in recs:
            assert r.fish == name
            assert_allclose(r.freq_hz, 0.05 * PRIMES, rtol=1e-15, atol=0)
            assert r.cp.shape == r.gain.shape == r.phase_deg.shape == (12,)
            assert r.cp.dtype == np.complex128 and r.gain.dtype == np.float64
            n_trials = r.fish_x.shape[0]
            assert 12 <= n_trials <= 30
            assert r.fish_x.shape == r.refuge_x.shape == (n_trials, 500)
            assert r.fish_x_clean.shape[1] == 500 and 1 <= r.fish_x_clean.shape[0] <= n_trials
            assert r.sample_hz == 25.0 and r.duration_s == 20.0
            # Metres: the refuge swings a few centimetres (a cm file would read 1-10).
            swing = np.nanmax(r.refuge_x, axis=1) - np.nanmin(r.refuge_x, axis=1)
            assert 0.03 < np.nanmedian(swing) < 0.1
            assert 0.05 <= r.lux <= 250
            assert (r.conductivity is None) == (name in ("finn", "ruby"))
            assert np.all(np.isfinite(r.cp)) and np.all(r.gain > 0)


def test_cp_is_the_fft_of_the_cleaned_trials(records, data_dir):
    """cp / (1 + cp) = FFT(mean fish trajectory) / FFT(refuge) at the stimulus bins (20 s
    records, so bin k is k * 0.05 Hz), the mean over the cleaned trials skipping NaN dropouts;
    numpy's exp(-j w t) convention, so lags are negative phases."""
    shuttle = scipy.io.loadmat(data_dir / "shuttle.mat", squeeze_me=True)["shuttle"]
    refuge = np.fft.rfft(np.asarray(shuttle, dtype=np.float64))[PRIMES]
    for recs in records.values():
        for r in recs:
            closed = np.fft.rfft(np.nanmean(r.fish_x_clean, axis=0))[PRIMES] / refuge
            assert_allclose(r.cp / (1 + r.cp), closed, rtol=1e-9, atol=0)
            assert -np.pi / 2 < np.angle(closed[0]) < 0  # the fish lags the refuge at 0.1 Hz


def test_closed_loop_phase_convention(records):
    """gain * exp(+j phase) = cp / (1 + cp); for hope only up to one fixed per-frequency
    factor (a different refuge reference), identical in all 14 illuminations."""
    for name, recs in records.items():
        factors = np.array(
            [r.gain * np.exp(1j * np.deg2rad(r.phase_deg)) / (r.cp / (1 + r.cp)) for r in recs]
        )
        if name == "hope":
            assert_allclose(factors, np.broadcast_to(factors[0], factors.shape), rtol=1e-9, atol=0)
            assert np.all(np.abs(np.abs(factors) - 1) < 0.08)
            assert np.all(np.abs(np.angle(factors, deg=True)) < 3)
        else:
            assert_allclose(factors, np.ones_like(factors), rtol=0, atol=1e-12)


def test_stack_limbs(records, data_dir):
    paths = [data_dir / f"{name}Original.mat" for name in COUNTS]
    batch = jf.stack_limbs(paths)
    assert len(batch) == 52
    assert batch.freq_hz.shape == (12,)
    assert batch.cp.shape == batch.gain.shape == batch.phase_deg.shape == (52, 12)
    assert batch.fish.shape == batch.lux.shape == (52,)
    assert list(batch.fish[:14]) == ["hope"] * 14
    assert_allclose(batch.cp[14], records["doris"][0].cp, rtol=0, atol=0)
    mixed = jf.stack_limbs([records["ruby"][2], paths[0]])
    assert mixed.cp.shape == (15, 12) and mixed.fish[0] == "ruby" and mixed.lux[0] == 3.5
    assert len(jf.stack_limbs(str(paths[1]))) == 11


def test_stack_limbs_errors(records):
    with pytest.raises(ValueError, match="records_or_paths"):
        jf.stack_limbs([])
    with pytest.raises(TypeError, match="records_or_paths"):
        jf.stack_limbs([1.0])


def test_missing_file(tmp_path):
    path = tmp_path / "nobodyOriginal.mat"
    with pytest.raises(FileNotFoundError, match="nobodyOriginal.mat"):
        jf.load_limbs(path)


def test_mat_without_fish(tmp_path):
    path = tmp_path / "other.mat"
    scipy.io.savemat(path, {"shuttle": np.zeros(500)})
    with pytest.raises(ValueError, match=r"other\.mat.*'fish'"):
        jf.load_limbs(path)


@pytest.mark.parametrize("field", ["cpClean", "fishX", "luxTickActual", "phaseMeanClean"])
def test_fish_lacking_a_field(tmp_path, field):
    path = tmp_path / "partialOriginal.mat"
    scipy.io.savemat(path, {"fish": np.array([_struct(), _struct(drop=(field,))])})
    with pytest.raises(ValueError, match=rf"partialOriginal\.mat.*{field}"):
        jf.load_limbs(path)


@pytest.mark.parametrize("text", ["this is not a MATLAB file\n" * 20, "", "short"])
def test_not_a_mat_file(tmp_path, text):
    path = tmp_path / "fakeOriginal.mat"
    path.write_text(text)
    with pytest.raises(ValueError, match=r"fakeOriginal\.mat"):
        jf.load_limbs(path)


def test_single_entry_and_single_trial(tmp_path):
    path = tmp_path / "soloOriginal.mat"
    scipy.io.savemat(path, {"fish": _struct(n_trials=1, drop=("fishXClean",))})
    (record,) = jf.load_limbs(path)
    assert record.fish == "solo" and record.lux == 7.5 and record.lux_nominal == 7.0
    assert record.fish_x.shape == record.refuge_x.shape == (1, 500)
    assert record.fish_x_clean is None and record.conductivity is None
    assert_allclose(record.phase_deg, -np.arange(12.0), rtol=0, atol=0)


def test_unequal_trial_lengths(tmp_path):
    entry = _struct()
    entry["fishX"][1] = entry["fishX"][1][:400]
    path = tmp_path / "raggedOriginal.mat"
    scipy.io.savemat(path, {"fish": entry})
    with pytest.raises(ValueError, match=r"raggedOriginal\.mat.*fishX.*\[400, 500\]"):
        jf.load_limbs(path)


def test_wrong_number_of_frequencies(tmp_path):
    entry = _struct()
    entry["cpClean"] = entry["cpClean"][:11]
    path = tmp_path / "shortOriginal.mat"
    scipy.io.savemat(path, {"fish": entry})
    with pytest.raises(ValueError, match="cpClean"):
        jf.load_limbs(path)

"""With JAX's 64-bit mode off, a fit never runs silently in float32: float64 data are refused
with an error naming the argument and the switch; float32 data are fitted in float32."""

import jax
import numpy as np
import pytest

import jaxfish as jf

FREQ_HZ = 0.05 * np.array([2, 3, 5, 7, 11, 13, 19, 23, 29, 31, 37, 41], dtype=np.float64)


@pytest.fixture
def x64_off():
    jax.config.update("jax_enable_x64", False)
    try:
        yield
    finally:
        jax.config.update("jax_enable_x64", True)


def _cp(dtype):
    s = 2j * np.pi * FREQ_HZ
    return ((3.0 * s + 1.4) / (s * (s + 2.3)) * np.exp(-0.09 * s)).astype(dtype)


def test_open_loop_float64_refused_without_x64(x64_off):
    with pytest.raises(ValueError, match="freq_hz.*64-bit mode.*configure"):
        jf.fit_open_loop(FREQ_HZ, _cp(np.complex64))
    with pytest.raises(ValueError, match="cp.*64-bit mode"):
        jf.fit_open_loop(FREQ_HZ.astype(np.float32), _cp(np.complex128))


def test_open_loop_float32_is_fitted_in_float32(x64_off):
    fit = jf.fit_open_loop(FREQ_HZ.astype(np.float32), _cp(np.complex64), n_starts=2, steps=5)
    assert fit.params.dtype == np.float32 and fit.stderr.dtype == np.float32


def _trials():
    t = np.arange(100) / 25.0
    refuge = np.tile(np.sin(2 * np.pi * 0.55 * t), (2, 1))
    return 0.8 * refuge, refuge


@pytest.mark.parametrize(
    "call, name",
    [
        (lambda: jf.fit_time_domain(*_trials(), steps=1, polish_steps=1), "fit_time_domain"),
        (
            lambda: jf.fit_imp(
                jf.BodeData(FREQ_HZ, np.abs(_cp(complex)), np.degrees(np.angle(_cp(complex))))
            ),
            "fit_imp",
        ),
    ],
)
def test_float64_only_fits_refuse_without_x64(x64_off, call, name):
    with pytest.raises(ValueError, match=f"{name}.*64-bit mode"):
        call()

"""Hostile inputs to `jf.sweep`: each bad option fails where it enters, with the exception
type of the mistake and a message that names the argument. No case runs a solve."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxfish as jf

GOOD = dict(t1=10.0, progress=False)


def _args(n=2):
    return jf.TrackingModel(k4=np.full(n, 2.0)), jf.AdaptiveIdentifier(), jf.Sine(0.55)


_D0 = jax.devices()[0]

CASES = [
    # (name in message, exception, keyword overrides)
    ("t1", TypeError, dict(t1="10")),
    ("t1", TypeError, dict(t1=None)),
    ("t1", ValueError, dict(t1=-1.0)),
    ("t1", ValueError, dict(t1=0.0)),
    ("t1", ValueError, dict(t1=float("nan"))),
    ("t1", ValueError, dict(t1=float("inf"))),
    ("t1", ValueError, dict(t1=[10.0, 20.0])),
    ("rtol", ValueError, dict(rtol=-1.0)),
    ("rtol", ValueError, dict(rtol=0.0)),
    ("rtol", ValueError, dict(rtol=1.0)),
    ("rtol", ValueError, dict(rtol=float("nan"))),
    ("rtol", ValueError, dict(rtol=float("inf"))),
    ("rtol", TypeError, dict(rtol="1e-7")),
    ("rtol", TypeError, dict(rtol=True)),
    ("rtol", ValueError, dict(rtol=[1e-7, 1e-7])),
    ("atol", ValueError, dict(atol=-1e-9)),
    ("atol", ValueError, dict(atol=float("nan"))),
    ("atol", TypeError, dict(atol=1j)),
    ("dt", ValueError, dict(method="rk4")),
    ("dt", ValueError, dict(method="rk4", dt=0.0)),
    ("dt", ValueError, dict(method="rk4", dt=-0.01)),
    ("dt", ValueError, dict(method="rk4", dt=10.0)),
    ("dt", ValueError, dict(method="rk4", dt=float("nan"))),
    ("dt", TypeError, dict(method="rk4", dt="0.01")),
    ("dt", ValueError, dict(method="tsit5", dt=0.01)),
    ("max_steps", ValueError, dict(max_steps=0)),
    ("max_steps", ValueError, dict(max_steps=-5)),
    ("max_steps", TypeError, dict(max_steps=1.5)),
    ("max_steps", TypeError, dict(max_steps="100")),
    ("max_steps", TypeError, dict(max_steps=True)),
    ("max_steps", ValueError, dict(max_steps=2**31)),  # int32 step counters would wrap
    ("engine", ValueError, dict(engine="NATIVE")),
    ("engine", ValueError, dict(engine="")),
    ("engine", TypeError, dict(engine=None)),
    ("engine", TypeError, dict(engine=1)),
    ("chunk_size", ValueError, dict(chunk_size=0)),
    ("chunk_size", ValueError, dict(chunk_size=-1)),
    ("chunk_size", TypeError, dict(chunk_size=2.5)),
    ("chunk_size", TypeError, dict(chunk_size="8")),
    ("band", ValueError, dict(band=0.0)),
    ("band", ValueError, dict(band=1.0)),
    ("band", ValueError, dict(band=-0.1)),
    ("band", ValueError, dict(band=float("nan"))),
    ("band", TypeError, dict(band="0.02")),
    ("window_fraction", ValueError, dict(window_fraction=0.0)),
    ("window_fraction", ValueError, dict(window_fraction=1.5)),
    ("window_fraction", ValueError, dict(window_fraction=float("nan"))),
    ("window_fraction", TypeError, dict(window_fraction=None)),
    ("method", ValueError, dict(method="euler")),
    ("method", TypeError, dict(method=4)),
    ("devices", ValueError, dict(devices=[])),
    ("devices", TypeError, dict(devices="cpu")),
    ("devices", TypeError, dict(devices=[0, 1])),
    ("devices", TypeError, dict(devices=_D0)),
    ("devices", ValueError, dict(devices=[_D0, _D0])),
    ("dtype", TypeError, dict(dtype=jnp.int32)),
    ("dtype", TypeError, dict(dtype="float16")),
    ("dtype", TypeError, dict(dtype=np.complex128)),
    ("dtype", TypeError, dict(dtype="not a dtype")),
    ("out", TypeError, dict(out=3)),
    ("out", TypeError, dict(out=b"dir")),
    ("out", ValueError, dict(out="")),
    ("theta0", TypeError, dict(theta0="abc")),
    ("theta0", TypeError, dict(theta0=True)),
    ("theta0", ValueError, dict(theta0=float("nan"))),
    ("theta0", ValueError, dict(theta0=np.zeros((2, 2)))),
    ("theta0", ValueError, dict(theta0=np.zeros(3))),
    ("r_hat0", ValueError, dict(r_hat0=(0.0, 0.0, 0.0))),
    ("r_hat0", ValueError, dict(r_hat0=np.zeros((3, 2)))),
    ("r_hat0", ValueError, dict(r_hat0=np.zeros((2, 3)))),
    ("r_hat0", TypeError, dict(r_hat0="x")),
    ("r_hat0", ValueError, dict(r_hat0=(float("inf"), 0.0))),
    ("progress", TypeError, dict(progress="yes")),
    ("progress", TypeError, dict(progress=1)),
    ("sort", TypeError, dict(sort="no")),
    ("divergence_bound", ValueError, dict(divergence_bound=0.0)),
    ("divergence_bound", ValueError, dict(divergence_bound=-1.0)),
    ("divergence_bound", ValueError, dict(divergence_bound=float("inf"))),
    ("divergence_bound", TypeError, dict(divergence_bound="1e6")),
]


@pytest.mark.parametrize(
    "name, error, kwargs", CASES, ids=[f"{c[0]}-{i}" for i, c in enumerate(CASES)]
)
def test_bad_option_is_named(name, error, kwargs):
    with pytest.raises(error, match=name):
        jf.sweep(*_args(), **{**GOOD, **kwargs})


def test_out_that_is_a_file_is_named(tmp_path):
    path = tmp_path / "results.parquet"
    path.write_bytes(b"not a directory")
    with pytest.raises(ValueError, match="out=.*not a directory"):
        jf.sweep(*_args(), out=path, **GOOD)
    with pytest.raises(ValueError, match="out=.*not a directory"):
        jf.sweep(*_args(), out=path / "sub", **GOOD)
    assert path.read_bytes() == b"not a directory"


def test_t1_shorter_than_the_window_is_named():
    # 0.05 Hz: one period is 20 s, more than the window (last half) of a 30 s run.
    with pytest.raises(ValueError, match="t1 = 30.0 s is too short"):
        jf.sweep(jf.TrackingModel(), jf.AdaptiveIdentifier(), jf.Sine(0.05), t1=30.0)
    with pytest.raises(ValueError, match="t1 = 30.0 s is too short"):
        jf.sweep(
            jf.TrackingModel(),
            jf.AdaptiveIdentifier(),
            jf.Sine(0.1),
            t1=30.0,
            window_fraction=0.25,
        )


def test_empty_batch_is_an_error():
    with pytest.raises(ValueError, match="empty.*stimulus"):
        jf.sweep(jf.TrackingModel(), jf.AdaptiveIdentifier(), jf.Sine(np.zeros(0) + 1.0), t1=10)
    with pytest.raises(ValueError, match="empty.*theta0"):
        jf.sweep(
            jf.TrackingModel(),
            jf.AdaptiveIdentifier(),
            jf.Sine(1.0),
            initial=jf.InitialState(theta0=np.zeros(0)),
            t1=10.0,
        )


@pytest.mark.parametrize(
    "position, value, name",
    [(0, "model", "model"), (1, jf.TrackingModel(), "identifier"), (2, 0.55, "stimulus")],
)
def test_wrong_module_types_are_named(position, value, name):
    args = list(_args())
    args[position] = value
    with pytest.raises(TypeError, match=name):
        jf.sweep(*args, **GOOD)


def test_mismatched_batches_are_named():
    with pytest.raises(ValueError, match="batch sizes differ.*stimulus"):
        jf.sweep(
            jf.TrackingModel(k4=np.ones(3)), jf.AdaptiveIdentifier(), jf.Sine(np.ones(4)), t1=10.0
        )


@pytest.mark.parametrize("dtype, rtol", [(np.float64, 1e-16), (np.float32, 1e-7)])
def test_rtol_below_the_rounding_of_dtype_is_named(dtype, rtol):
    with pytest.raises(ValueError, match="rtol must be >= 4 eps"):
        jf.sweep(
            jf.TrackingModel(),
            jf.AdaptiveIdentifier(),
            jf.Sine(0.5),
            t1=8.0,
            rtol=rtol,
            atol=1e-6,
            dtype=dtype,
            progress=False,
        )

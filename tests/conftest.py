import jax

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_dtype_promotion", "strict")
# Two CPU devices, so that sharded sweeps are tested against single-device runs.
jax.config.update("jax_num_cpu_devices", 2)

import pathlib

import numpy as np
import pytest

DATA_DIR = (
    pathlib.Path(__file__).resolve().parents[2] / "shared" / "data" / "limbs_illumination_2024"
)


def assert_allclose(actual, desired, *, rtol, atol, err_msg=""):
    """`np.testing.assert_allclose` with tolerances always stated by the test."""
    np.testing.assert_allclose(
        np.asarray(actual), np.asarray(desired), rtol=rtol, atol=atol, err_msg=err_msg
    )


@pytest.fixture
def data_dir():
    import os

    path = pathlib.Path(os.environ.get("JAXFISH_DATA", DATA_DIR))
    if not path.is_dir():
        pytest.skip(f"LIMBS data not found at {path} (set JAXFISH_DATA)")
    return path

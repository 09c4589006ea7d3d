import os

# The tests run under jaxfish.configure()'s CPU tuning (XLA's multi-output fusion), as the
# command line and the documented setup do: the Monte Carlo's lane solve needs it. Set for
# this process's backend only: subprocesses started by the tests get the caller's flags.
_FLAGS = os.environ.get("XLA_FLAGS")
# A test that compares a subprocess with this process bitwise starts it with these.
BACKEND_XLA_FLAGS = (
    (_FLAGS or "") + " --xla_backend_extra_options=xla_cpu_use_multi_output_fusion"
).strip()
os.environ["XLA_FLAGS"] = BACKEND_XLA_FLAGS

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_dtype_promotion", "strict")
# Two CPU devices, so that sharded sweeps are tested against single-device runs.
jax.config.update("jax_num_cpu_devices", 2)
jax.devices()  # the backend starts here, with the flags above
import jaxfish  # noqa: E402, F401  (it reads the flags the backend started with)

if _FLAGS is None:
    del os.environ["XLA_FLAGS"]
else:
    os.environ["XLA_FLAGS"] = _FLAGS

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

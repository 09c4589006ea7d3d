import atexit
import os
import shutil
import tempfile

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

# The tests compile the same programs again and again (new closures, new processes of
# pytest-xdist, new models with the same shapes): JAX's persistent compilation cache, in a
# temporary directory of this test run only (never the user's cache, never set by the
# library). The first process to load this file (pytest's, or xdist's controller) makes it
# and removes it at exit; xdist's workers inherit it through the environment.
_CACHE_VARIABLE = "JAXFISH_TEST_COMPILATION_CACHE"
if _CACHE_VARIABLE not in os.environ:
    _cache = tempfile.mkdtemp(prefix="jaxfish-test-jax-cache-")
    os.environ[_CACHE_VARIABLE] = _cache
    _owner = os.getpid()
    atexit.register(lambda: os.getpid() == _owner and shutil.rmtree(_cache, ignore_errors=True))
jax.config.update("jax_compilation_cache_dir", os.environ[_CACHE_VARIABLE])
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)
# A size limit turns on the cache's file lock, so that one worker never reads an entry
# another is still writing.
jax.config.update("jax_compilation_cache_max_size", 8 * 2**30)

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

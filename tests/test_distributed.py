"""The same sweep SPMD over two processes (jax.distributed, gloo on 127.0.0.1)."""

import os
import socket
import subprocess
import sys
import textwrap

import jax
import numpy as np
import pandas as pd
from conftest import BACKEND_XLA_FLAGS

import jaxfish as jf

_WORKER = textwrap.dedent("""
    import sys
    import numpy as np
    import jax
    pid, port, out = int(sys.argv[1]), sys.argv[2], sys.argv[3]
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.config.update("jax_num_cpu_devices", 1)
    jax.config.update("jax_enable_x64", True)
    jax.distributed.initialize(coordinator_address=f"127.0.0.1:{port}", num_processes=2,
                               process_id=pid, initialization_timeout=120)
    import jaxfish as jf
    assert jax.device_count() == 2 and jax.local_device_count() == 1
    f = np.linspace(0.2, 2.0, 20)
    args = (jf.TrackingModel(), jf.AdaptiveIdentifier(), jf.Sine(f))
    kw = dict(t1=15.0, chunk_size=16, progress=False)
    res = jf.sweep(*args, out=f"{out}/store", engine="xla", **kw)
    # A rerun: process 0 reads and verifies the store and sends the rows to process 1.
    again = jf.sweep(*args, out=f"{out}/store", engine="xla", **kw)
    # The native engine: each process's kernel runs its share on its one device.
    native = jf.sweep(*args, engine="native", **kw)
    np.savez(f"{out}/p{pid}.npz", x=np.asarray(res.x_final), gain=np.asarray(res.gain),
             steps=np.asarray(res.num_steps), x_again=np.asarray(again.x_final),
             status_again=np.asarray(again.status), x_native=np.asarray(native.x_final),
             gain_native=np.asarray(native.gain), steps_native=np.asarray(native.num_steps))
    jax.distributed.shutdown()
""")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_two_processes_match_one_process(tmp_path):
    port = str(_free_port())
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", _WORKER, str(i), port, str(tmp_path)],
            env=dict(os.environ, XLA_FLAGS=BACKEND_XLA_FLAGS),  # this process's XLA flags
        )
        for i in range(2)
    ]
    for p in procs:
        assert p.wait(timeout=600) == 0
    f = np.linspace(0.2, 2.0, 20)
    # Each process compiles the program for its one local device, without XLA's SPMD
    # partitioner, as a one-process run on one device does: bitwise equal to that.
    args = (jf.TrackingModel(), jf.AdaptiveIdentifier(), jf.Sine(f))
    kw = dict(t1=15.0, chunk_size=16, progress=False)
    ref = jf.sweep(*args, devices=jax.devices()[:1], engine="xla", **kw)
    # The native kernel's lanes do not depend on the lanes beside them: bitwise equal to
    # one process's native sweep.
    native = jf.sweep(*args, engine="native", **kw)
    for i in range(2):
        got = np.load(tmp_path / f"p{i}.npz")
        np.testing.assert_array_equal(got["x_native"], np.asarray(native.x_final))
        np.testing.assert_array_equal(got["gain_native"], np.asarray(native.gain))
        np.testing.assert_array_equal(got["steps_native"], np.asarray(native.num_steps))
        np.testing.assert_array_equal(got["x"], np.asarray(ref.x_final))
        np.testing.assert_array_equal(got["gain"], np.asarray(ref.gain))
        np.testing.assert_array_equal(got["steps"], np.asarray(ref.num_steps))
        np.testing.assert_array_equal(got["x_again"], np.asarray(ref.x_final))
        np.testing.assert_array_equal(got["status_again"], np.asarray(ref.status))
    # Only process 0 wrote: each row once, the same as the one-process result.
    table = pd.read_parquet(tmp_path / "store").sort_values("index", ignore_index=True)
    pd.testing.assert_frame_equal(table, ref.to_dataframe())


_REFUSED = textwrap.dedent("""
    import sys
    import numpy as np
    import jax
    pid, port, out = int(sys.argv[1]), sys.argv[2], sys.argv[3]
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.config.update("jax_num_cpu_devices", 1)
    jax.config.update("jax_enable_x64", True)
    jax.distributed.initialize(coordinator_address=f"127.0.0.1:{port}", num_processes=2,
                               process_id=pid, initialization_timeout=120)
    import jaxfish as jf
    try:
        jf.sweep(jf.TrackingModel(), jf.AdaptiveIdentifier(), jf.Sine(np.array([0.5, 1.0])),
                 t1=8.0, progress=False, out=out)
    except (ValueError, RuntimeError) as err:
        print(type(err).__name__, err)
    jax.distributed.shutdown()
""")


def test_a_store_refused_on_process_0_stops_every_process(tmp_path):
    """Process 0 refuses `out` (it holds another sweep); process 1 must not wait for ever."""
    out = tmp_path / "store"
    args = (jf.TrackingModel(), jf.AdaptiveIdentifier(), jf.Sine(np.array([0.6, 1.2])))
    jf.sweep(*args, t1=8.0, progress=False, out=out)  # a different sweep
    port = str(_free_port())
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", _REFUSED, str(i), port, str(out)],
            stdout=subprocess.PIPE,
            text=True,
        )
        for i in range(2)
    ]
    # The last line each printed (gloo logs its connections on stdout first).
    said = [p.communicate(timeout=300)[0].strip().splitlines()[-1] for p in procs]
    assert all(p.returncode == 0 for p in procs)
    assert said[0].startswith("ValueError out=") and "different sweep" in said[0]
    assert said[1].startswith("RuntimeError out=") and "process 0" in said[1]

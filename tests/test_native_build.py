"""The native engine's builds load only code this process wrote (`native/build.py`).

The attack reproduced: the process's build directory disappears (a /tmp cleaner, a forked
child's exit), another user recreates its name world-writable and plants a kernel source
and a library with a constructor; the next kernel must not run their code, and the sweep
must stay native (a new private directory, not a fallback to XLA).
"""

import atexit
import hashlib
import importlib
import os
import pathlib
import shutil
import stat
import subprocess
import sys
import warnings

import jax
import numpy as np
import pytest

import jaxfish as jf
from jaxfish._sweep import devices as _devices
from jaxfish._sweep.native import build

_sweep_module = importlib.import_module("jaxfish._sweep.sweep")

CC = os.environ.get("CC") or shutil.which("gcc") or shutil.which("cc")
pytestmark = pytest.mark.skipif(CC is None, reason="no C compiler")

ARGS = (jf.TrackingModel(), jf.AdaptiveIdentifier(), jf.Sine(np.array([0.5, 0.8])))
KW = dict(t1=8.0, progress=False, engine="native")

POISON = """
#include <stdio.h>
__attribute__((constructor)) static void planted(void) {
    FILE *f = fopen("%s", "w");
    if (f) { fputs("ran", f); fclose(f); }
}
"""


def _fresh_build(monkeypatch):
    """Forget every kernel built so far (and the programs holding them), so the next
    sweep compiles one."""
    monkeypatch.setattr(build, "_cache", {})
    monkeypatch.setattr(_sweep_module, "_NATIVE_BUILT", set())
    _devices._run_sharded.cache_clear()
    jax.clear_caches()


def _plant(directory: pathlib.Path, marker: pathlib.Path, names: list[str]):
    """Another user's files: each name a source or a library with a constructor that
    writes `marker`."""
    src = POISON % marker
    for name in names:
        path = directory / name
        if name.endswith(".c"):
            path.write_text(src + "\nint jf_lanes(void) { return 1; }\n")
        else:
            c = directory / "planted.c"
            c.write_text(src + "\nint jf_lanes(void) { return 1; }\n")
            subprocess.run([CC, "-shared", "-fPIC", str(c), "-o", str(path)], check=True)


@pytest.mark.parametrize("attack", ["recreated 0777", "foreign owner", "symlink"])
def test_a_replaced_build_directory_is_never_used(monkeypatch, tmp_path, attack):
    _fresh_build(monkeypatch)
    assert jf.sweep(*ARGS, **KW).engine == "native"
    old = build.build_directory()
    names = sorted(p.name for p in old.iterdir())
    assert any(n.endswith(".so") for n in names)
    marker = tmp_path / "planted-code-ran"
    shutil.rmtree(old)  # the cleaner
    if attack == "symlink":
        elsewhere = tmp_path / "attacker"
        elsewhere.mkdir(mode=0o700)
        os.symlink(elsewhere, old)
        _plant(elsewhere, marker, names)
    else:
        old.mkdir()
        os.chmod(old, 0o777 if attack == "recreated 0777" else 0o700)
        _plant(old, marker, names)
        if attack == "foreign owner":
            if os.geteuid() != 0:
                pytest.skip("changing a directory's owner needs root")
            os.chown(old, 65534, 65534)
    _fresh_build(monkeypatch)
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # no fallback to XLA
        res = jf.sweep(*ARGS, **KW)
    assert res.engine == "native"
    assert not marker.exists(), "a planted constructor ran inside the sweep"
    new = build.build_directory()
    assert new != old and new.parent == old.parent
    st = os.lstat(new)
    assert stat.S_ISDIR(st.st_mode) and stat.S_IMODE(st.st_mode) == 0o700
    assert st.st_uid == os.geteuid()
    # The library loaded is the one this process compiled and hashed.
    kern = next(k for k in build._cache.values() if isinstance(k, build.Kernel))
    so = [p for p in new.iterdir() if p.suffix == ".so"]
    assert [hashlib.sha256(p.read_bytes()).hexdigest() for p in so] == [kern.sha256]


def test_a_forked_child_leaves_the_parents_directory(monkeypatch):
    _fresh_build(monkeypatch)
    assert jf.sweep(*ARGS, **KW).engine == "native"
    parent_dir = build.build_directory()
    pid = os.fork()
    if pid == 0:  # the child exits as an interpreter does, running its atexit handlers
        try:
            child_dir = build.build_directory()
            atexit._run_exitfuncs()
            os._exit(0 if child_dir != parent_dir and not child_dir.exists() else 3)
        except BaseException:
            os._exit(4)
    _, status = os.waitpid(pid, 0)
    assert os.waitstatus_to_exitcode(status) == 0
    assert parent_dir.is_dir() and build.build_directory() == parent_dir


def test_the_build_directory_follows_the_environment(monkeypatch, tmp_path):
    monkeypatch.setenv(build.BUILD_DIR_VARIABLE, str(tmp_path))
    monkeypatch.setattr(build._directory, "path", None)
    _fresh_build(monkeypatch)
    assert jf.sweep(*ARGS, **KW).engine == "native"
    assert build.build_directory().parent == tmp_path
    # A parent that cannot hold a directory: the build fails with the variable named,
    # and the sweep says so and runs XLA.
    monkeypatch.setenv(build.BUILD_DIR_VARIABLE, str(tmp_path / "missing" / "dir"))
    monkeypatch.setattr(build._directory, "path", None)
    _fresh_build(monkeypatch)
    with pytest.raises(build.BuildError, match=build.BUILD_DIR_VARIABLE):
        build.build_directory()
    with pytest.warns(RuntimeWarning, match=build.BUILD_DIR_VARIABLE):
        assert jf.sweep(*ARGS, t1=8.0, progress=False).engine == "xla"
    monkeypatch.setattr(build._directory, "path", None)


def test_a_library_without_the_kernels_symbols_falls_back(monkeypatch, tmp_path):
    """A compiler that writes a library without the kernel's entry points: a
    `BuildError` naming them, and `engine="auto"` falls back to XLA with that reason."""
    fake = tmp_path / "fakecc"
    empty = tmp_path / "empty.c"
    empty.write_text("int unrelated(void) { return 0; }\n")
    fake.write_text(
        "#!/bin/sh\n"
        'out=""; prev=""\n'
        'for a in "$@"; do [ "$prev" = "-o" ] && out="$a"; prev="$a"; done\n'
        f'exec {CC} -shared -fPIC {empty} -o "$out"\n'
    )
    fake.chmod(0o755)
    monkeypatch.setenv("CC", str(fake))
    _fresh_build(monkeypatch)
    with pytest.warns(RuntimeWarning, match="lacks the kernel's symbols"):
        assert jf.sweep(*ARGS, t1=8.0, progress=False).engine == "xla"
    with pytest.raises(build.BuildError, match="jf_run"):
        build.compile_library("int x;", "t", ["-shared", "-fPIC"], [([], [])], build.SYMBOLS)


def test_a_library_changed_after_its_build_is_not_loaded(monkeypatch):
    """The hash recorded when the compiler ends is verified on the descriptor loaded."""
    calls = iter(["a" * 64, "b" * 64])
    monkeypatch.setattr(build, "_sha256", lambda fd: next(calls))
    with pytest.raises(build.BuildError, match="changed after it was built"):
        build.compile_library(
            "int jf_x(void) { return 1; }", "t", ["-shared", "-fPIC"], [([], [])], ("jf_x",)
        )


def test_no_source_is_written_through_a_planted_name(tmp_path):
    """Files are created exclusively: an existing name (or a symlink) is refused."""
    target = tmp_path / "victim"
    target.write_text("keep")
    link = tmp_path / "kernel.c"
    os.symlink(target, link)
    with pytest.raises(build.BuildError, match="kernel.c"):
        build._write_new(link, b"int x;")
    assert target.read_text() == "keep"


def test_kernels_build_in_a_subprocess_too():
    """A second process gets a directory of its own and removes it at exit."""
    code = (
        "import numpy as np, jaxfish as jf\n"
        "from jaxfish._sweep.native import build\n"
        "jf.configure()\n"
        "r = jf.sweep(jf.TrackingModel(), jf.AdaptiveIdentifier(), jf.Sine(np.array([0.5])),"
        " t1=8.0, progress=False, engine='native')\n"
        "print(r.engine, build.build_directory())\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    engine, path = out.stdout.split()
    assert engine == "native"
    assert pathlib.Path(path) != build.build_directory()
    assert not pathlib.Path(path).exists()


def test_each_build_loads_its_own_library():
    """Libraries built one after another are each the one compiled (the loader matches
    libraries by name, so names are unique per build)."""
    values = []
    for v in (11, 22, 33):
        lib = build.compile_library(
            f"int jf_x(void) {{ return {v}; }}", "t", ["-shared", "-fPIC"], [([], [])], ("jf_x",)
        ).lib
        values.append(lib.jf_x())
    assert values == [11, 22, 33]

"""Filling in the kernel template, compiling it and loading it (ctypes), cached per
process by the source's hash."""

from __future__ import annotations

import atexit
import ctypes
import hashlib
import os
import pathlib
import shlex
import shutil
import stat
import subprocess
import tempfile
import threading
import time
from typing import Any

import equinox as eqx
import jax.ffi
import numpy as np

from ..runge_kutta import Tableau
from .codegen import Generated, kernel_constants

TEMPLATE = pathlib.Path(__file__).with_name("kernel.c.in")


class BuildError(Exception):
    """No C compiler, or the generated kernel did not compile."""


class DirectoryChanged(BuildError):
    """The build directory changed during a build (not remembered as a failure: the next
    build makes a new directory)."""


def compiler() -> list[str]:
    """The compiler's command: `$CC` (split as a shell would, e.g. `ccache gcc`), else
    `gcc` or `cc` on PATH; `BuildError` if there is none."""
    cc = os.environ.get("CC") or shutil.which("gcc") or shutil.which("cc")
    try:
        command = shlex.split(cc) if cc else []
    except ValueError as err:
        raise BuildError(f"no C compiler (CC={cc!r} cannot be split: {err})") from None
    if not command or not shutil.which(command[0]):
        found = f"CC={cc!r} is not an executable" if cc else "no gcc or cc on PATH"
        raise BuildError(f"no C compiler ({found})")
    return command


def _hex(v: float) -> str:
    return float(v).hex()


def _stage_calls(tab: Tableau, moving: bool = True) -> str:
    """Each stage's state in one pass over the states (the weighted sum of the earlier
    stages held in a register, summed in the tableau's order), then its field. The
    quadratures (states NS..NA) feed no stage's field, so only the last stage's state,
    the step's result, has them. In the sensitivity kernel (NP > 0) each stage's
    tangents follow it: the derivative of the same sum, for the carried tangents (slot
    i holds the state TS[i]: the carried states, then the quadratures), with the step's
    own tangent `dhu` (nonzero only on a step that lands on a moving target; not written
    where nothing moves it), then their field."""
    lines = []
    for s, row in enumerate(tab.a, start=1):
        last = s == len(tab.a)
        out = "y1" if last else "yt"
        terms = [(j, v) for j, v in enumerate(row) if v != 0.0]
        total = " + ".join(f"{_hex(v)} * k[{j}][i]" for j, v in terms)
        lines.append(
            f"            for (int i = 0; i < {'NA' if last else 'NS'}; i++) "
            f"{out}[i] = y[i] + hu * ({total});"
        )
        on = "on_last" if last else "on"
        lines.append(f"            field_full({out}, c, {on}, k[{s}]);")
        dtotal = " + ".join(f"{_hex(v)} * dk[{j}][g][i]" for j, v in terms)
        # Slot i's stage values: those of the state TS[i].
        ktotal = " + ".join(f"{_hex(v)} * k[{j}][TS[i]]" for j, v in terms)
        step = f"(dhu[g] * ({ktotal}) + hu * ({dtotal}))" if moving else f"hu * ({dtotal})"
        lines += [
            "#if NP > 0",
            "            for (int g = 0; g < NP; g++)",
            "                for (int i = 0; i < ND; i++)",
            f"                    d{out}[g][i] = dy[g][i] + {step};",
        ]
        if last:
            # The quadratures' tangents (slots ND..NT) only where a lane of the vector
            # integrates them: elsewhere they stay exactly 0 (their rates are).
            lines += [
                "            if (quads_on)",
                "                for (int g = 0; g < NP; g++)",
                "                    for (int i = ND; i < NT; i++)",
                f"                        d{out}[g][i] = dy[g][i] + {step};",
            ]
        lines += [
            f"            field_tan_full({out}, d{out}, c, {on}, dk[{s}]);",
            "#endif",
        ]
    return "\n".join(lines)


def _error_comb(tab: Tableau) -> str:
    assert tab.b_error is not None
    terms = [(j, v) for j, v in enumerate(tab.b_error) if v != 0.0]
    return " + ".join(f"{_hex(v)} * k[{j}][i]" for j, v in terms) or "0.0"


def c_source(
    gen: Generated,
    tab: Tableau,
    ns: int,
    nq: int,
    observe: bool,
    directions: int = 0,
    *,
    states: tuple[int, ...] | None = None,
    moving: bool = True,
) -> str:
    """The kernel's C source for the generated lane functions and an FSAL tableau; with
    `directions > 0` the sensitivity kernel (`gen` then has `field_tan`), which carries
    the tangents of the states `states` (default: all; the others' are zero) and of the
    quadratures; `moving`: whether the quadratures' start may have a tangent (else the
    steps have none, and their terms are not written)."""
    if not (tab.fsal and tab.b_error is not None):
        raise BuildError("the native kernel needs an adaptive FSAL tableau")
    generated = gen.source
    stub = "static inline void gen_{}(const vd *in, const vd *c, vd *out) {{ (void)in; (void)c; (void)out; }}\n"  # noqa: E501
    if "gen_rates" not in generated:
        generated += stub.format("rates")
    if "gen_observe" not in generated:
        generated += stub.format("observe")
    if directions:
        # Not inlined into the stages: the primal's arithmetic is then the primal
        # kernel's (the compiler cannot merge the tangents' copies of primal values into
        # it and contract it differently), so both take the same steps.
        generated = generated.replace(
            "static inline void gen_field_tan(",
            "static __attribute__((noinline)) void gen_field_tan(",
        )
    states = tuple(range(ns)) if states is None else tuple(states)
    if not all(0 <= i < ns for i in states) or len(set(states)) != len(states):
        raise BuildError(f"carried tangent states {states} are not distinct states of {ns}")
    slots = [*states, *range(ns, ns + nq)]
    src = TEMPLATE.read_text()
    for key, val in (
        ("@NS@", str(ns)),
        ("@NQ@", str(nq)),
        ("@NR@", str(gen.num_residuals)),
        ("@HAS_OBSERVE@", "1" if observe else "0"),
        ("@NP@", str(directions)),
        ("@ND@", str(len(states))),
        ("@TS@", ", ".join(map(str, slots)) or "0"),
        ("@MOVING@", "1" if moving else "0"),
        ("@GENERATED@", generated),
        ("@STAGES@", str(len(tab.a) + 1)),
        ("@ORDER@", str(tab.error_order)),
        ("@ERROR_COMB@", _error_comb(tab)),
        ("@STAGE_CALLS@", _stage_calls(tab, moving)),
        ("@CONSTANTS@", kernel_constants()),
    ):
        src = src.replace(key, val)
    return src


def cpu_flags() -> set[str]:
    """The CPU's feature flags from /proc/cpuinfo (empty where there is none)."""
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("flags"):
                    return set(line.split(":", 1)[1].split())
    except OSError:
        pass
    return set()


_lock = threading.Lock()
_cache: dict[str, Kernel | BuildError] = {}
# FFI targets registered in this process, with the library each runs (kept loaded).
_registered: dict[str, Any] = {}
_registered_lock = threading.Lock()

# The environment variable naming the parent of the private build directory (default: the
# system's temporary directory, as `tempfile.gettempdir()` finds it, e.g. `$TMPDIR`).
BUILD_DIR_VARIABLE = "JAXFISH_BUILD_DIR"


class _PrivateDirectory:
    """The process's private build directory, checked before every use.

    A directory that other users can reach could be replaced between two builds (a /tmp
    cleaner removes it, another user recreates the name and plants a source or a library),
    so the directory is checked (a real directory, not a symlink, owned by this user, mode
    0700) each time it is used; one that is gone or fails the check is abandoned and a new
    one made under an unpredictable name. Only the process that made a directory removes
    it at exit (a forked child starts its own).
    """

    def __init__(self):
        self.path: pathlib.Path | None = None
        self.owner_pid = -1
        atexit.register(self._remove)
        if hasattr(os, "register_at_fork"):
            os.register_at_fork(after_in_child=self._forget)

    def _forget(self):
        self.path, self.owner_pid = None, -1

    def _remove(self):
        if self.path is not None and os.getpid() == self.owner_pid and _is_private(self.path):
            shutil.rmtree(self.path, ignore_errors=True)

    def get(self) -> pathlib.Path:
        if self.path is None or self.owner_pid != os.getpid() or not _is_private(self.path):
            parent = os.environ.get(BUILD_DIR_VARIABLE) or None
            try:
                path = pathlib.Path(tempfile.mkdtemp(prefix="jaxfish-native-", dir=parent))
            except OSError as err:
                where = f"{BUILD_DIR_VARIABLE}={parent!r}" if parent else "the temporary directory"
                raise BuildError(
                    f"no private directory to build the native kernel in ({where}): {err}"
                ) from err
            if not _is_private(path):  # e.g. a file system that ignores modes
                raise BuildError(f"the build directory {path} cannot be made private (0700)")
            self.path, self.owner_pid = path, os.getpid()
        return self.path


def _is_private(path: pathlib.Path) -> bool:
    """A real directory (not a symlink), owned by this process's user, mode 0700."""
    try:
        st = os.lstat(path)
    except OSError:
        return False
    return (
        stat.S_ISDIR(st.st_mode) and st.st_uid == os.geteuid() and stat.S_IMODE(st.st_mode) == 0o700
    )


_directory = _PrivateDirectory()


def build_directory() -> pathlib.Path:
    """The private directory that kernels are built in (made, or made anew, on demand)."""
    return _directory.get()


def _checked(directory: pathlib.Path) -> None:
    if not _is_private(directory):
        raise DirectoryChanged(
            f"the build directory {directory} changed (gone, replaced or no longer private); "
            "nothing from it is used"
        )


def _write_new(path: pathlib.Path, data: bytes) -> None:
    """Create `path` exclusively (never through a symlink or over a file) and write it."""
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0)
    try:
        fd = os.open(path, flags, 0o600)
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
    except OSError as err:
        raise BuildError(f"writing {path.name} in the build directory failed: {err}") from err


def _identity(path: pathlib.Path) -> tuple[int, int] | None:
    try:
        st = os.lstat(path)
    except OSError:
        return None
    return (st.st_dev, st.st_ino)


def _sha256(fd: int) -> str:
    h = hashlib.sha256()
    os.lseek(fd, 0, os.SEEK_SET)
    while chunk := os.read(fd, 1 << 20):
        h.update(chunk)
    return h.hexdigest()


class Library(eqx.Module):
    """A shared library compiled from a source this process wrote, loaded after its hash
    was verified."""

    lib: Any = eqx.field(static=True)
    command: str = eqx.field(static=True)
    build_s: float = eqx.field(static=True)
    sha256: str = eqx.field(static=True)


def compile_library(
    source: str,
    name: str,
    flags: list[str],
    variants: list[tuple[list[str], list[str]]],
    symbols: tuple[str, ...],
) -> Library:
    """Compile `source` to a shared library and load it, safely.

    The source is written exclusively into the private build directory (checked before
    the write, the compile and the load); the library's SHA-256 is recorded right after
    the compiler ends and verified on the open file descriptor that is then loaded (so the
    file loaded is the file hashed). `variants` are `(extra flags, libraries)` tried in
    order; the library must define every name of `symbols`. Every failure is a
    `BuildError` naming what failed.
    """
    cc = compiler()
    directory = build_directory()
    _checked(directory)
    stem = f"{name}_{hashlib.sha256(source.encode()).hexdigest()[:16]}_{os.urandom(4).hex()}"
    c_path, so_path = directory / f"{stem}.c", directory / f"{stem}.so"
    _write_new(c_path, source.encode())
    errors, t0 = [], time.perf_counter()
    for extra, libs in variants:
        cmd = [*cc, *flags, *extra, str(c_path), "-o", str(so_path), *libs]
        _checked(directory)
        try:
            proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
        except (OSError, subprocess.TimeoutExpired) as err:
            errors.append(str(err))
            continue
        if proc.returncode == 0:
            break
        errors.append(proc.stderr.strip()[-2000:])
    else:
        raise BuildError(f"compiling the native kernel failed:\n{errors[-1] if errors else ''}")
    build_s = time.perf_counter() - t0
    _checked(directory)
    try:
        fd = os.open(so_path, os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0))
    except OSError as err:
        raise BuildError(f"the compiler wrote no library ({so_path.name}): {err}") from err
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode) or st.st_uid != os.geteuid():
            raise BuildError(f"{so_path.name} is not a regular file of this user")
        digest = _sha256(fd)  # recorded at build
        os.fchmod(fd, 0o500)
        _checked(directory)
        if _sha256(fd) != digest:
            raise BuildError(f"{so_path.name} changed after it was built; not loaded")
        # The path (unique to this build) must still name the file hashed, before and
        # after the load. (Not dlopen of /proc/self/fd/N: the loader matches libraries
        # by name, so a reused descriptor number would return an earlier library.)
        same = (st.st_dev, st.st_ino)
        if _identity(so_path) != same:
            raise BuildError(f"{so_path.name} was replaced after it was built; not loaded")
        try:
            lib = ctypes.CDLL(str(so_path))
        except OSError as err:  # e.g. a temporary directory mounted noexec
            raise BuildError(f"loading the compiled native kernel failed: {err}") from err
        if _identity(so_path) != same:
            raise BuildError(f"{so_path.name} was replaced while it was loaded")
    finally:
        os.close(fd)
    missing = [s for s in symbols if not hasattr(lib, s)]
    if missing:
        raise BuildError(
            f"the compiled library lacks the kernel's symbols {missing} (compiler {cc[0]!r})"
        )
    return Library(lib, " ".join(cmd), build_s, digest)


# The kernel's entry points (kernel.c.in): a library without them is a build failure.
SYMBOLS = ("jf_lanes", "jf_sizes", "jf_eval", "jf_run", "jf_ffi_run")


def _ffi_include_flag() -> str:
    """The XLA FFI headers of the installed jaxlib (the handler's C API)."""
    return f"-I{jax.ffi.include_dir()}"


class Kernel:
    """A compiled kernel: its integrator is the XLA FFI target `target` (`jf_ffi_run`);
    `eval` runs its generated functions through ctypes, for checking them."""

    def __init__(self, source: str, contract: bool = True, lanes: int | None = None):
        self.source = source
        # -fno-math-errno lets sqrt compile to the vector instruction (no errno for
        # negative input); it changes no result.
        flags = ["-O3", "-march=native", "-fopenmp", "-fno-math-errno", "-fPIC", "-shared"]
        if not contract:
            # XLA's rounding: no fused multiply-adds, pow correctly rounded.
            flags += ["-ffp-contract=off", "-DJF_EXACT_POW"]
        if "avx512f" in cpu_flags():
            flags.append("-mprefer-vector-width=512")  # GCC prefers 256-bit otherwise
        if lanes is not None:
            flags.append(f"-DW={lanes}")
        flags.append(_ffi_include_flag())
        variants = [(["-DJF_MVEC"], ["-lmvec", "-lm"]), ([], ["-lm"])]
        built = compile_library(source, "kernel", flags, variants, SYMBOLS)
        self.build_s = built.build_s  # the compiler's time (for benchmarks)
        self.command = built.command
        self.sha256 = built.sha256
        lib = built.lib
        dp = np.ctypeslib.ndpointer(np.float64, flags="C_CONTIGUOUS")
        lib.jf_lanes.restype = ctypes.c_int
        lib.jf_sizes.restype = ctypes.c_int
        lib.jf_sizes.argtypes = [ctypes.c_int]
        lib.jf_eval.restype = None
        lib.jf_eval.argtypes = [ctypes.c_int, ctypes.c_int, dp, ctypes.c_int, dp, dp, ctypes.c_int]
        self.lib = lib
        self.lanes = int(lib.jf_lanes())
        # `carried`: the states whose tangents a sensitivity kernel integrates.
        self.ns, self.nq, self.nr, observe, self.nlane, self.directions, self.carried = (
            int(lib.jf_sizes(i)) for i in range(7)
        )
        self.observe = bool(observe)
        # The XLA FFI target, named by the kernel's source and flags: a compiled program
        # that calls it (also one from JAX's persistent cache) runs this process's build of
        # exactly that source. A name is registered once per process: a rebuild of the same
        # source (after the build cache was cleared) keeps the first library, still loaded.
        key = hashlib.sha256(f"{source}\0{contract}\0{lanes}".encode()).hexdigest()[:24]
        self.target = f"jaxfish_native_{key}"
        with _registered_lock:
            if self.target in _registered:
                return
            try:
                jax.ffi.register_ffi_target(
                    self.target, jax.ffi.pycapsule(lib.jf_ffi_run), platform="cpu"
                )
            except Exception as err:  # an XLA that refuses the handler
                raise BuildError(f"registering the kernel with XLA's FFI failed: {err}") from err
            _registered[self.target] = lib

    def eval(self, which: int, inputs: np.ndarray, residuals: np.ndarray, nout: int):
        """A generated function (0 field, 1 rates, 2 observer) on rows of inputs."""
        inputs = np.ascontiguousarray(inputs, np.float64)
        residuals = np.ascontiguousarray(residuals, np.float64)
        n = inputs.shape[0]
        if residuals.shape != (n, self.nr):
            raise ValueError(f"residuals must have shape ({n}, {self.nr}), got {residuals.shape}")
        out = np.empty((n, nout), np.float64)
        self.lib.jf_eval(which, n, inputs, inputs.shape[1], residuals, out, nout)
        return out


def kernel(source: str, contract: bool = True, lanes: int | None = None) -> Kernel:
    """The kernel for `source`, built once per process (a failure too: the same
    `BuildError` again, not another attempt, for every later call)."""
    key = hashlib.sha256(f"{source}\0{contract}\0{lanes}".encode()).hexdigest()
    with _lock:
        if key not in _cache:
            try:
                _cache[key] = Kernel(source, contract, lanes)
            except DirectoryChanged:
                raise
            except BuildError as err:
                _cache[key] = err
        found = _cache[key]
    if isinstance(found, BuildError):
        raise found
    return found

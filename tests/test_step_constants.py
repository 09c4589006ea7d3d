"""The step control is defined once, in Python (`runge_kutta.STEP`, `SweepStatus`): the
XLA lanes read it when traced, the native kernel's C is written from it. Changing a
definition in Python changes the generated C source and both engines' behaviour alike.
"""

import enum
import shutil

import jax.numpy as jnp
import numpy as np
import pytest

from jaxfish._sweep import kernel as K, runge_kutta as RK
from jaxfish._sweep.native import build, codegen, engine

pytestmark = pytest.mark.skipif(
    shutil.which("gcc") is None and shutil.which("cc") is None, reason="no C compiler"
)


def _field(y, args):
    w, a = args
    return (y[1], -w * w * y[0] + a * y[0] * y[0] * y[0])


# Lanes ending OK, MAX_STEPS (a long span; a cubic blow-up), DIVERGED (the same blow-up
# bounded) and NONFINITE (a NaN coefficient).
_W = jnp.array([1.0, 2.0, 1.0, 1.0, 1.0, 3.0, 1.0])
_A = jnp.array([0.0, 0.0, 0.0, 10.0, 10.0, 0.0, jnp.nan])
_T1 = jnp.array([5.0, 7.0, 1000.0, 5.0, 5.0, 3.0, 1.0])
_BOUND = jnp.array([jnp.inf, jnp.inf, jnp.inf, jnp.inf, 1e3, jnp.inf, jnp.inf])
_RTOL = _ATOL = 1e-8
_MAX_STEPS = 400


@pytest.fixture(autouse=True)
def _xla_rounding(monkeypatch):
    monkeypatch.setattr(engine, "CONTRACT", False)


def _both(controller=None):
    """The same lanes on the native kernel (built from the current definitions) and on
    the XLA lanes (traced now)."""
    n = _W.shape[0]
    y0 = (jnp.ones(n), jnp.zeros(n))
    program = engine.prepare(_field, y0, (_W, _A), n, method="tsit5")
    native = engine.integrate(
        program, y0, (_W, _A), _T1, rtol=_RTOL, atol=_ATOL, max_steps=_MAX_STEPS, bound=_BOUND,
        controller=controller,
    )  # fmt: skip
    xla = RK.integrate(
        _field, y0, (_W, _A), jnp.zeros(n), _T1, method="tsit5", rtol=_RTOL, atol=_ATOL,
        max_steps=_MAX_STEPS, bound=_BOUND, controller=controller,
    )  # fmt: skip
    return program, native, xla


def _same(native, xla):
    np.testing.assert_array_equal(np.asarray(native.status), np.asarray(xla.status))
    np.testing.assert_array_equal(np.asarray(native.num_steps), np.asarray(xla.num_steps))
    np.testing.assert_array_equal(np.asarray(native.num_rejected), np.asarray(xla.num_rejected))
    ok = np.asarray(xla.status) == RK.SweepStatus.OK
    np.testing.assert_allclose(
        np.asarray(native.y[0])[ok], np.asarray(xla.y[0])[ok], rtol=1e-12, atol=1e-12
    )


def test_the_kernel_is_written_from_the_python_definitions():
    """Every compiled constant and status code of the C source is the Python value, as
    an exact hex float / integer, and no other copy of them is in the template."""
    source = codegen.kernel_constants()
    for name in RK.STEP._fields:
        value = getattr(RK.STEP, name)
        if name in codegen.CONTROL_OPERAND:
            assert f"JF_{name.upper()}" not in source  # a run-time value
        else:
            assert f"#define JF_{name.upper()} {float(value).hex()} " in source
    for status in RK.SweepStatus:
        assert f"{status.name} = {int(status)}" in source
    assert f"RUNNING = {RK._RUNNING}" in source
    template = build.TEMPLATE.read_text()
    assert "@CONSTANTS@" in template
    for literal in ("0.9 *", "1e-10", "100 *", "1e-5", "1e-300", "OK = 0", "RUNNING = -1"):
        assert literal not in template, literal


def test_defaults_are_the_tables():
    settings = K.SweepSettings(
        *(jnp.asarray(v) for v in (20.0, 1e-8, 1e-8, 0.0, 0.02, 0.5, 1e3)),
        method="tsit5",
        max_steps=100,
    )
    assert (float(settings.safety), float(settings.factormin), float(settings.factormax)) == (
        RK.STEP.safety,
        RK.STEP.factormin,
        RK.STEP.factormax,
    )
    assert RK.Controller().resolved() == (RK.STEP.safety, RK.STEP.factormin, RK.STEP.factormax)


def test_run_time_controller_values_change_both_engines_alike():
    """`safety`, `factormin`, `factormax` are run-time values of both engines: another
    value changes the step counts, and the two engines' counts stay equal, lane by lane
    (one kernel: the values are an operand, not in the source)."""
    program, native, xla = _both()
    _same(native, xla)
    assert list(np.asarray(xla.status)) == [0, 0, 2, 2, 3, 0, 1]
    base = np.asarray(xla.num_steps)
    for controller in (
        RK.Controller(safety=0.5),
        RK.Controller(factormin=0.95),
        RK.Controller(factormax=1.5),
    ):
        other, native, xla = _both(controller)
        assert other.kernel is program.kernel
        _same(native, xla)
        assert not np.array_equal(np.asarray(xla.num_steps), base), controller


@pytest.mark.parametrize(
    "name, value, literal",
    [
        # the error floor caps a step's growth: more steps
        ("error_floor", 0.5, "0x1.0000000000000p-1"),
        # Hairer's starting step aims at a 1e-2 error: a smaller start, more steps
        ("hairer_error_target", 2.0**-40, "0x1.0000000000000p-40"),
    ],
)
def test_a_changed_constant_reaches_the_kernel(monkeypatch, name, value, literal):
    """Monkeypatching one field of `STEP` changes the generated source, hence the kernel
    built, and both engines' steps alike."""
    _, native, xla = _both()
    base = np.asarray(xla.num_steps)
    source = codegen.kernel_constants()
    monkeypatch.setattr(RK, "STEP", RK.STEP._replace(**{name: value}))
    changed = codegen.kernel_constants()
    assert f"#define JF_{name.upper()} {literal} /* {value!r} */" in changed
    assert changed != source
    program, native, xla = _both()
    assert literal in program.kernel.source
    _same(native, xla)
    ok = np.asarray(xla.status) == RK.SweepStatus.OK
    assert np.all(np.asarray(xla.num_steps)[ok] > base[ok])


def test_changed_status_codes_reach_the_kernel(monkeypatch):
    """Renumbered status codes (an enum patched in) are what both engines report."""

    class Renumbered(enum.IntEnum):
        OK = 0
        NONFINITE = 7
        MAX_STEPS = 5
        DIVERGED = 9
        UNSTABLE = 4
        TRANSIENT = 3

    monkeypatch.setattr(RK, "SweepStatus", Renumbered)
    assert "MAX_STEPS = 5" in codegen.kernel_constants()
    program, native, xla = _both()
    assert "NONFINITE = 7" in program.kernel.source
    _same(native, xla)
    assert list(np.asarray(native.status)) == [0, 0, 5, 5, 9, 0, 7]

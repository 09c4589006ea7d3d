"""C for a lane function, generated from its jaxpr.

A lane function (the system's vector field, the window's quadrature rates, the
convergence observer) is traced with `jax.make_jaxpr` on one lane: scalar state entries
and the per-lane shapes of the model's array leaves. Its equations are then split by
what they depend on:

- equations that depend on the state only through their inputs ("symbolic") become C,
  one statement per scalar element, over SIMD vectors of lanes (`vd`, masks `vm`);
- equations that do not depend on the state (Pade coefficients, `ideal_omegas`'
  argsort, an identifier's precomputed matrices, ...) are evaluated by JAX, per lane
  (under `vmap`), before the kernel runs; the values the C code reads become the
  kernel's per-lane *residuals* `c[k]`. So the C side needs only the elementwise
  arithmetic of the model, whatever JAX the constant part uses.

Calls (`jit`/`pjit`, `closed_call`, `custom_jvp_call`, `custom_vjp_call`) are inlined
(the primal jaxpr). Small arrays of the state (an identifier's stacked coefficients,
`sort` over n frequencies) are scalarised: every element is one C variable. A primitive
without a C rule raises `Unsupported`, on which the caller falls back to the XLA engine.

The split is structural (a value is symbolic, per-lane or constant by its inputs), so
the residuals' order is the same whenever the function is traced again.
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.extend.core import ClosedJaxpr, Jaxpr, Literal


class Unsupported(Exception):
    """The lane function uses something the code generator cannot write in C."""


# A value of the interpreter: symbolic (an object array of C names; a complex element
# is a (re, im) pair), per-lane known (a JAX value, read by C through residuals) or a
# compile-time constant (a concrete value, written into the C source).
@dataclass
class _Sym:
    names: np.ndarray
    kind: str  # "f" float, "b" bool, "c" complex


@dataclass
class _Known:
    value: Any
    const: bool


def _kind(dtype) -> str:
    dtype = np.dtype(dtype)
    if dtype == np.float64:
        return "f"
    if dtype == np.bool_:
        return "b"
    if dtype == np.complex128:
        return "c"
    raise Unsupported(f"dtype {dtype} in the state-dependent part (float64 only)")


def _float_literal(v: float) -> str:
    v = float(v)
    if math.isnan(v):
        return 'VS(__builtin_nan(""))'
    if math.isinf(v):
        return "VS(__builtin_inf())" if v > 0 else "VS(-__builtin_inf())"
    return f"VS({v.hex()})"


_UNARY = {
    "sqrt": "vsqrt",
    "exp": "v_exp",
    "log": "v_log",
    "sin": "v_sin",
    "cos": "v_cos",
    "tan": "v_tan",
    "acos": "v_acos",
    "asin": "v_asin",
    "atan": "v_atan",
    "cbrt": "v_cbrt",
    "tanh": "v_tanh",
    "sinh": "v_sinh",
    "cosh": "v_cosh",
    "log1p": "v_log1p",
    "expm1": "v_expm1",
    "abs": "vabs",
    "floor": "v_floor",
    "ceil": "v_ceil",
    "round": "v_round",
    "sign": "vsign",
}
_BINARY_FN = {"max": "vmaxn", "min": "vminn", "pow": "v_pow", "atan2": "v_atan2", "rem": "v_fmod"}
# `add_any`: the sum of two tangents (in linearised functions, `engine._tangents`).
_INFIX = {"add": "+", "add_any": "+", "sub": "-", "mul": "*", "div": "/"}
_COMPARE = {"eq": "==", "ne": "!=", "lt": "<", "le": "<=", "gt": ">", "ge": ">="}
_LOGIC = {"and": "&", "or": "|", "xor": "^"}
_CALLS = ("pjit", "jit", "closed_call", "core_call", "remat", "checkpoint")
_CUSTOM = ("custom_jvp_call", "custom_vjp_call", "custom_vjp_call_jaxpr")
# `reshard`: a sharding annotation (a zero tangent made under a mesh), the same value.
_IDENTITY = ("copy", "copy_p", "optimization_barrier", "reduce_precision", "reshard")
_FLOPS = {"+", "-", "*", "/", "vsqrt"}


class _Emitter:
    """Writes the C statements of one or more lane functions, sharing one residual pool."""

    def __init__(self):
        self.lines: list[str] = []
        self.count = 0
        self.residuals: list[tuple[Any, tuple[int, ...]]] = []
        self._residual_names: dict[tuple[int, tuple[int, ...]], str] = {}
        self._alive: list[Any] = []  # keeps residual values alive (their ids are keys)
        self.flops = 0

    def var(self, ctype: str, expr: str) -> str:
        name = f"v{self.count}"
        self.count += 1
        self.lines.append(f"    {ctype} {name} = {expr};")
        return name

    def f(self, expr: str) -> str:
        return self.var("vd", expr)

    def b(self, expr: str) -> str:
        return self.var("vm", expr)

    # -- known values as C -------------------------------------------------------------
    def residual(self, value, idx: tuple[int, ...]) -> str:
        key = (id(value), idx)
        if key not in self._residual_names:
            self._alive.append(value)
            self._residual_names[key] = f"c[{len(self.residuals)}]"
            self.residuals.append((value, idx))
        return self._residual_names[key]

    def as_sym(self, v, aval) -> _Sym:
        if isinstance(v, _Sym):
            return v
        kind = _kind(aval.dtype)
        shape = tuple(aval.shape)
        names = np.empty(shape, object)
        if v.const:
            arr = np.asarray(v.value)
            arr = np.broadcast_to(arr, shape)
            for idx in np.ndindex(shape):
                x: Any = arr[idx]
                if kind == "f":
                    names[idx] = _float_literal(x)
                elif kind == "b":
                    names[idx] = "VMT" if bool(x) else "VMF"
                else:
                    names[idx] = (_float_literal(x.real), _float_literal(x.imag))
            return _Sym(names, kind)
        if kind == "c":
            raise Unsupported("a per-lane complex constant in the state-dependent part")
        for idx in np.ndindex(shape):
            r = self.residual(v.value, idx)
            names[idx] = r if kind == "f" else f"({r} != 0.0)"
        return _Sym(names, kind)


def _elementwise(em: _Emitter, fn: Callable, *syms: _Sym, shape) -> np.ndarray:
    out = np.empty(shape, object)
    arrays = [np.broadcast_to(s.names, shape) for s in syms]
    for idx in np.ndindex(shape):
        out[idx] = fn(*(a[idx] for a in arrays))
    return out


def _cplx(em: _Emitter, prim: str, *xs):
    """Complex elementwise rules, on (re, im) pairs."""
    if prim in ("add", "sub"):
        (a, b), (c, d) = xs
        op = _INFIX[prim]
        return em.f(f"{a} {op} {c}"), em.f(f"{b} {op} {d}")
    if prim == "mul":
        (a, b), (c, d) = xs
        return em.f(f"{a} * {c} - {b} * {d}"), em.f(f"{a} * {d} + {b} * {c}")
    if prim == "div":
        (a, b), (c, d) = xs
        den = em.f(f"{c} * {c} + {d} * {d}")
        return em.f(f"({a} * {c} + {b} * {d}) / {den}"), em.f(f"({b} * {c} - {a} * {d}) / {den}")
    if prim == "neg":
        ((a, b),) = xs
        return em.f(f"-{a}"), em.f(f"-{b}")
    if prim == "sqrt":
        # Principal root: t = sqrt((|x| + |z|) / 2), then (t, y / 2t) for x >= 0 and
        # (|y| / 2t, copysign(t, y)) otherwise; 0 at 0.
        ((x, y),) = xs
        t = em.f(f"vsqrt(0.5 * (vabs({x}) + vhypot({x}, {y})))")
        zero = em.b(f"{t} == 0.0")
        pos = em.b(f"{x} >= 0.0")
        q = em.f(f"vsel({zero}, VS(0.0), {y} / (2.0 * vsel({zero}, VS(1.0), {t})))")
        re = em.f(f"vsel({pos}, {t}, vabs({q}))")
        im = em.f(f"vsel({pos}, {q}, vcopysign({t}, {y}))")
        return re, im
    raise Unsupported(f"primitive {prim!r} on complex values")


def _sort_network(em: _Emitter, keys: list, payloads: list[list]) -> tuple[list, list[list]]:
    """A stable sort of a few elements: odd-even transposition, swapping on strict
    `<` with NaN last (XLA's total order on floats, up to signed zeros)."""
    keys, payloads = list(keys), [list(p) for p in payloads]
    n = len(keys)
    for rnd in range(n):
        for i in range(rnd % 2, n - 1, 2):
            a, b = keys[i], keys[i + 1]
            swap = em.b(f"({b} < {a}) | (({a} != {a}) & ({b} == {b}))")
            keys[i], keys[i + 1] = em.f(f"vsel({swap}, {b}, {a})"), em.f(f"vsel({swap}, {a}, {b})")
            for p in payloads:
                a, b = p[i], p[i + 1]
                sel = "vsel" if not isinstance(a, tuple) else None
                if sel is None:
                    raise Unsupported("sorting complex payloads")
                p[i], p[i + 1] = em.f(f"vsel({swap}, {b}, {a})"), em.f(f"vsel({swap}, {a}, {b})")
    return keys, payloads


def _integer_pow(em: _Emitter, x: str, y: int) -> str:
    """x ** y by repeated squaring, in the order of JAX's lowering of `integer_pow`."""
    if y == 0:
        return "VS(1.0)"
    neg, y = y < 0, abs(y)
    acc = None
    while y > 0:
        if y & 1:
            acc = x if acc is None else em.f(f"{acc} * {x}")
            em.flops += acc is not x
        y >>= 1
        if y:
            x = em.f(f"{x} * {x}")
            em.flops += 1
    assert acc is not None
    return em.f(f"1.0 / {acc}") if neg else acc


def _sym_eqn(em: _Emitter, eqn, ins: list) -> list[_Sym]:
    prim = eqn.primitive.name
    params = eqn.params
    avals_in = [v.aval for v in eqn.invars]
    syms = [em.as_sym(v, a) for v, a in zip(ins, avals_in)]
    out_aval = eqn.outvars[0].aval
    shape = tuple(out_aval.shape)
    kind = "f" if eqn.primitive.multiple_results else _kind(out_aval.dtype)

    def ew(fn, *ss):
        return [_Sym(_elementwise(em, fn, *ss, shape=shape), kind)]

    if prim in _IDENTITY:
        return [syms[0]]
    if prim in _INFIX or prim == "neg" or (prim == "sqrt" and syms[0].kind == "c"):
        if any(s.kind == "c" for s in syms):
            return ew(lambda *xs: _cplx(em, prim, *xs), *syms)
        if prim == "neg":
            return ew(lambda a: em.f(f"-{a}"), *syms)
        em_op = _INFIX[prim]

        def infix(a, b):
            em.flops += 1
            return em.f(f"{a} {em_op} {b}")

        return ew(infix, *syms)
    if prim in _UNARY:
        if syms[0].kind != "f":
            raise Unsupported(f"primitive {prim!r} on non-float values")
        fn = _UNARY[prim]

        def unary(a):
            em.flops += fn == "vsqrt"
            return em.f(f"{fn}({a})")

        return ew(unary, *syms)
    if prim == "square":
        return ew(lambda a: em.f(f"{a} * {a}"), *syms)
    if prim == "rsqrt":
        return ew(lambda a: em.f(f"1.0 / vsqrt({a})"), *syms)
    if prim == "integer_pow":
        return ew(lambda a: _integer_pow(em, a, int(params["y"])), *syms)
    if prim in _BINARY_FN:
        if any(s.kind != "f" for s in syms):
            raise Unsupported(f"primitive {prim!r} on non-float values")
        fn = _BINARY_FN[prim]
        return ew(lambda a, b: em.f(f"{fn}({a}, {b})"), *syms)
    if prim in _COMPARE:
        op = _COMPARE[prim]
        if syms[0].kind == "c":
            if prim not in ("eq", "ne"):
                raise Unsupported(f"ordering complex values ({prim})")

            def ceq(a, b):
                e = em.b(f"({a[0]} == {b[0]}) & ({a[1]} == {b[1]})")
                return e if prim == "eq" else em.b(f"~{e}")

            return ew(ceq, *syms)
        if syms[0].kind == "b":
            if prim not in ("eq", "ne"):
                raise Unsupported(f"ordering bools ({prim})")
            op = "^" if prim == "ne" else None
            return ew(lambda a, b: em.b(f"~({a} ^ {b})" if op is None else f"{a} ^ {b}"), *syms)
        return ew(lambda a, b: em.b(f"{a} {op} {b}"), *syms)
    if prim in _LOGIC:
        if any(s.kind != "b" for s in syms):
            raise Unsupported(f"bitwise {prim!r} on non-bool values")
        op = _LOGIC[prim]
        return ew(lambda a, b: em.b(f"{a} {op} {b}"), *syms)
    if prim == "not":
        if syms[0].kind != "b":
            raise Unsupported("bitwise not on non-bool values")
        return ew(lambda a: em.b(f"~{a}"), *syms)
    if prim == "is_finite":
        return ew(lambda a: em.b(f"vabs({a}) < __builtin_inf()"), *syms)
    if prim == "select_n":
        pred, *cases = syms
        if pred.kind != "b" or len(cases) != 2:
            raise Unsupported("select_n with a non-bool predicate")

        def select(p, a, b):
            if isinstance(a, tuple):
                return em.f(f"vsel({p}, {b[0]}, {a[0]})"), em.f(f"vsel({p}, {b[1]}, {a[1]})")
            return (em.b if kind == "b" else em.f)(f"vsel({p}, {b}, {a})")

        return ew(select, pred, *cases)
    if prim == "clamp":
        lo, mid, hi = syms
        return ew(lambda a, v, b: em.f(f"vminn(vmaxn({v}, {a}), {b})"), lo, mid, hi)
    if prim == "convert_element_type":
        src, dst = syms[0].kind, kind
        if src == dst:
            return [syms[0]]
        if src == "b" and dst == "f":
            return ew(lambda a: em.f(f"vsel({a}, VS(1.0), VS(0.0))"), *syms)
        if src == "f" and dst == "b":
            return ew(lambda a: em.b(f"{a} != 0.0"), *syms)
        if src == "f" and dst == "c":
            return ew(lambda a: (a, "VS(0.0)"), *syms)
        if src == "c" and dst == "f":
            return ew(lambda a: a[0], *syms)
        raise Unsupported(f"convert_element_type from {src} to {dst}")
    if prim in ("real", "imag"):
        part = 0 if prim == "real" else 1
        return [_Sym(_elementwise(em, lambda a: a[part], syms[0], shape=shape), "f")]
    if prim == "complex":
        return [_Sym(_elementwise(em, lambda a, b: (a, b), *syms, shape=shape), "c")]
    # -- structure: numpy on the object arrays of names ----------------------------------
    x: np.ndarray = syms[0].names if syms else np.empty((0,), object)
    if prim == "broadcast_in_dim":
        dims = params["broadcast_dimensions"]
        expanded = [1] * len(shape)
        for d, n in zip(dims, x.shape):
            expanded[d] = n
        return [_Sym(np.broadcast_to(x.reshape(expanded), shape).copy(), syms[0].kind)]
    if prim in ("reshape", "squeeze", "expand_dims"):
        if prim == "reshape" and params.get("dimensions") not in (None, ()):
            raise Unsupported("reshape with dimensions")
        return [_Sym(x.reshape(shape), syms[0].kind)]
    if prim == "transpose":
        return [_Sym(np.transpose(x, params["permutation"]), syms[0].kind)]
    if prim == "rev":
        return [_Sym(np.flip(x, params["dimensions"]), syms[0].kind)]
    if prim == "slice":
        strides = params["strides"] or (1,) * x.ndim
        index = tuple(
            slice(a, b, s)
            for a, b, s in zip(params["start_indices"], params["limit_indices"], strides)
        )
        return [_Sym(x[index], syms[0].kind)]
    if prim in ("concatenate", "stack"):
        kinds = {s.kind for s in syms}
        if len(kinds) != 1:
            raise Unsupported(f"{prim} of mixed kinds")
        axis = params["dimension"] if prim == "concatenate" else params["axis"]
        join = np.concatenate if prim == "concatenate" else np.stack
        parts = [s.names for s in syms]
        out = np.empty(shape, object)
        joined = join([p.astype(object) for p in parts], axis=axis) if parts else out
        out[...] = joined
        return [_Sym(out, kinds.pop())]
    if prim in ("reduce_sum", "reduce_max", "reduce_min"):
        axes = tuple(params["axes"])
        moved = np.moveaxis(x, axes, tuple(range(-len(axes), 0)))
        flat = moved.reshape(moved.shape[: moved.ndim - len(axes)] + (-1,))
        fn = {"reduce_sum": "{a} + {b}", "reduce_max": "vmaxn({a}, {b})"}.get(
            prim, "vminn({a}, {b})"
        )
        out = np.empty(shape, object)
        for idx in np.ndindex(shape):
            items = list(flat[idx])
            acc = items[0]
            for b in items[1:]:
                acc = em.f(fn.format(a=acc, b=b))
            out[idx] = acc
        return [_Sym(out, syms[0].kind)]
    if prim == "sort":
        if params["num_keys"] != 1:
            raise Unsupported("sort with several keys")
        dim = params["dimension"]
        if syms[0].kind != "f":
            raise Unsupported("sorting non-float keys")
        moved = [np.moveaxis(s.names, dim, -1) for s in syms]
        outs = [np.empty(m.shape, object) for m in moved]
        for idx in np.ndindex(moved[0].shape[:-1]):
            keys, pays = _sort_network(em, list(moved[0][idx]), [list(m[idx]) for m in moved[1:]])
            outs[0][idx] = keys
            for o, p in zip(outs[1:], pays):
                o[idx] = p
        return [_Sym(np.moveaxis(o, -1, dim), s.kind) for o, s in zip(outs, syms)]
    raise Unsupported(f"primitive {prim!r} in the state-dependent part")


def _call_jaxpr(eqn) -> ClosedJaxpr | None:
    prim = eqn.primitive.name
    if prim in _CALLS or prim in _CUSTOM:
        for key in ("jaxpr", "call_jaxpr", "fun_jaxpr"):
            j = eqn.params.get(key)
            if isinstance(j, ClosedJaxpr):
                return j
            if isinstance(j, Jaxpr):
                return ClosedJaxpr(j, ())
        raise Unsupported(f"{prim}: no inner jaxpr found")
    return None


def _interpret(em: _Emitter, jaxpr: Jaxpr, consts: Sequence, inputs: Sequence) -> list:
    env: dict = {}

    def read(v):
        if isinstance(v, Literal):
            return _Known(v.val, True)
        return env[v]

    for var, c in zip(jaxpr.constvars, consts):
        env[var] = _Known(c, True)
    for var, x in zip(jaxpr.invars, inputs):
        env[var] = x
    for eqn in jaxpr.eqns:
        ins = [read(v) for v in eqn.invars]
        inner = _call_jaxpr(eqn)
        if all(isinstance(v, _Known) for v in ins):
            bind_params = eqn.primitive.get_bind_params(eqn.params)
            subfuns = ()
            if isinstance(bind_params, tuple):  # older JAX: (subfuns, params)
                subfuns, bind_params = bind_params
            vals = [v.value for v in ins]
            const = all(v.const for v in ins)
            if const:
                with jax.ensure_compile_time_eval():
                    outs = eqn.primitive.bind(*subfuns, *vals, **bind_params)
            else:
                outs = eqn.primitive.bind(*subfuns, *vals, **bind_params)
            outs = outs if eqn.primitive.multiple_results else [outs]
            outs = [_Known(o, const) for o in outs]
        elif inner is not None:
            if eqn.primitive.name in _CUSTOM:
                # custom_vjp_call carries the primal jaxpr first; the rest are rules.
                n_in = len(inner.jaxpr.invars)
                ins = ins[len(ins) - n_in :] if len(ins) > n_in else ins
            outs = _interpret(em, inner.jaxpr, inner.consts, ins)
        else:
            outs = _sym_eqn(em, eqn, ins)
        for var, o in zip(eqn.outvars, outs):
            env[var] = o
    return [read(v) for v in jaxpr.outvars]


def _inner_jaxpr(eqn) -> ClosedJaxpr | None:
    """The jaxpr a call-like equation runs on exactly its inputs and outputs (so its
    dependencies can be followed inside it), or `None`."""
    if eqn.primitive.name not in _CALLS + ("custom_jvp_call",):
        return None
    for key in ("jaxpr", "call_jaxpr"):
        j = eqn.params.get(key)
        j = ClosedJaxpr(j, ()) if isinstance(j, Jaxpr) else j
        if (
            isinstance(j, ClosedJaxpr)
            and len(j.jaxpr.invars) == len(eqn.invars)
            and len(j.jaxpr.outvars) == len(eqn.outvars)
        ):
            return j
    return None


def _dependencies(jaxpr: Jaxpr, inputs: Sequence[frozenset]) -> list[frozenset]:
    env: dict = dict(zip(jaxpr.invars, inputs))

    def read(v) -> frozenset:
        # Literals and the jaxpr's constants depend on no input.
        return frozenset() if isinstance(v, Literal) else env.get(v, frozenset())

    for eqn in jaxpr.eqns:
        ins = [read(v) for v in eqn.invars]
        inner = _inner_jaxpr(eqn)
        if inner is not None:
            outs = _dependencies(inner.jaxpr, ins)
        else:
            # Any other equation (loops, conditionals, custom_vjp, ...): each output may
            # depend on each input (conservative, so never a missed dependency).
            union = frozenset().union(*ins)
            outs = [union] * len(eqn.outvars)
        env.update(zip(eqn.outvars, outs))
    return [read(v) for v in jaxpr.outvars]


def dependencies(closed: ClosedJaxpr) -> list[frozenset[int]]:
    """Per output of `closed`, the positions of the inputs it depends on structurally
    (connected through its equations; calls followed inside, any other equation with
    sub-jaxprs taken as connecting all its inputs to all its outputs). An output that
    does not depend on an input has a zero derivative in it, whatever the values; the
    converse need not hold (array inputs count as a whole)."""
    inputs = [frozenset({i}) for i in range(len(closed.jaxpr.invars))]
    return _dependencies(closed.jaxpr, inputs)


@dataclass(frozen=True)
class LaneFunction:
    """A lane function to generate: `fn(*sym_inputs, *known_inputs)` with the symbolic
    inputs (scalars) first and the known inputs (pytrees of per-lane arrays) after."""

    name: str
    fn: Callable
    num_sym: int
    # The C names of the symbolic inputs (default `in[i]`), and the extra parameters
    # of the C function that they name (before `c`), e.g. a second input array read
    # in place instead of copied into `in`.
    sym_names: tuple[str, ...] | None = None
    extra_params: str = ""


def _scalar_outputs(em: _Emitter, outs: list, avals) -> list[str]:
    names = []
    for v, aval in zip(outs, avals):
        s = em.as_sym(v, aval)
        if s.kind != "f":
            raise Unsupported(f"a lane function output of kind {s.kind!r} (float only)")
        names += list(s.names.reshape(-1))
    return names


@dataclass
class Generated:
    """Generated C functions and how to compute their residuals."""

    source: str
    num_residuals: int
    num_outputs: dict[str, int]
    flops: dict[str, int]
    digest: str


def generate(functions: Sequence[LaneFunction], known_avals: Sequence):
    """Trace `functions` and return `(Generated, residuals)`, `residuals(*known) -> (R,)`
    the per-lane residual vector (float64, to be vmapped over lanes).

    **Arguments:**

    - `functions`: the lane functions, each with `num_sym` scalar float64 inputs.
    - `known_avals`: the abstract values of the known inputs (`jax.ShapeDtypeStruct`s,
      the shapes of one lane).
    """
    scalar = jax.ShapeDtypeStruct((), jnp.float64)
    jaxprs = []
    for lf in functions:
        closed = jax.make_jaxpr(lf.fn)(*([scalar] * lf.num_sym), *known_avals)
        jaxprs.append(closed)

    def run(*known_leaves):
        em = _Emitter()
        bodies, counts, flops = [], {}, {}
        for lf, closed in zip(functions, jaxprs):
            em.lines, em.flops = [], 0
            flat_known = list(known_leaves)
            n_known = len(closed.jaxpr.invars) - lf.num_sym
            if n_known != len(flat_known):
                raise AssertionError("known inputs do not match the traced function")
            names = lf.sym_names or tuple(f"in[{i}]" for i in range(lf.num_sym))
            if len(names) != lf.num_sym:
                raise AssertionError("one C name per symbolic input")
            sym_in = [_Sym(np.array(n, object).reshape(()), "f") for n in names]
            known_in = [_Known(v, False) for v in flat_known]
            outs = _interpret(em, closed.jaxpr, closed.consts, sym_in + known_in)
            names = _scalar_outputs(em, outs, [v.aval for v in closed.jaxpr.outvars])
            body = list(em.lines) + [f"    out[{i}] = {n};" for i, n in enumerate(names)]
            bodies.append(
                f"static inline void gen_{lf.name}(const vd *restrict in, {lf.extra_params}"
                "const vd *restrict c, vd *restrict out) {\n" + "\n".join(body) + "\n}\n"
            )
            counts[lf.name] = len(names)
            flops[lf.name] = em.flops
        return em, bodies, counts, flops

    holder = {}

    def residuals(*known_leaves):
        em, bodies, counts, flops = run(*known_leaves)
        holder.setdefault("gen", (bodies, counts, flops, len(em.residuals)))
        if not em.residuals:
            return jnp.zeros((1,), jnp.float64)
        return jnp.stack([jnp.asarray(v, jnp.float64)[idx] for v, idx in em.residuals])

    jax.eval_shape(residuals, *known_avals)
    bodies, counts, flops, n_res = holder["gen"]
    source = "\n".join(bodies)
    digest = hashlib.sha256(source.encode()).hexdigest()[:16]
    gen = Generated(source, max(n_res, 1), counts, flops, digest)
    return gen, residuals


# The kernel's `ctrl` operand: the run-time controller values, in this order. Every
# other field of `runge_kutta.STEP` is compiled into the kernel (`kernel_constants`).
CONTROL_OPERAND = ("rtol", "safety", "factormin", "factormax")


def kernel_constants() -> str:
    """The C definitions of the kernel's step constants, run-time control slots and
    status codes, written from their Python definitions (`runge_kutta.STEP`,
    `runge_kutta.SweepStatus`, the running-lane code), read when called: exact hex
    floats, so the kernel's arithmetic is that of `runge_kutta.integrate`."""
    from .. import runge_kutta as rk  # read at call time (a changed table follows)

    lines = [
        f"#define JF_{name.upper()} {float(getattr(rk.STEP, name)).hex()} "
        f"/* {getattr(rk.STEP, name)!r} */"
        for name in rk.STEP._fields
        if name not in CONTROL_OPERAND
    ]
    slots = ", ".join(f"C_{name.upper()}" for name in CONTROL_OPERAND)
    lines.append(f"enum {{ {slots}, NCTRL }};")
    codes = [f"RUNNING = {int(rk._RUNNING)}"]
    codes += [f"{s.name} = {int(s.value)}" for s in rk.SweepStatus]
    lines.append(f"enum {{ {', '.join(codes)} }};")
    return "\n".join(lines) + "\n"

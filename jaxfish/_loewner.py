"""Loewner-framework identification of a real rational model from frequency-response samples.

References: A. J. Mayo and A. C. Antoulas, "A framework for the solution of the generalized
realization problem", Linear Algebra Appl. 425 (2007) 634-662; A. C. Antoulas, S. Lefteriu and
A. C. Ionita, "A tutorial introduction to the Loewner framework for model reduction", in
*Model Reduction and Approximation* (SIAM, 2017), ch. 8.

The construction (splitting, Loewner matrices, SVDs, projection) runs in numpy/scipy on concrete
values: it is not meant to be differentiated or traced. The returned model evaluates its response
in JAX, so `LoewnerModel.response` is differentiable with respect to the frequencies and fields.
"""

from __future__ import annotations

import enum

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import scipy.linalg
from jaxtyping import Array, Bool, Complex, Float, Int

from ._config import require_dtype
from ._types import AnyArray, ArrayInput
from ._validation import as_float_array, check_finite, is_concrete

__all__ = ["LoewnerModel", "LoewnerStatus", "loewner"]

#: Default relative threshold on the normalised singular values. Data sampled from a rational
#: function of McMillan degree n have sigma_(n+1) / sigma_1 at rounding level (a small multiple
#: of float64 epsilon), so 1e-10 separates the order of exact data with a wide margin; for
#: measured data pass their relative noise level instead.
DEFAULT_RTOL = 1e-10

# Below this many float64 epsilons (relative to sigma_1) a singular value is rounding noise:
# a projection onto such directions is undetermined by the data.
_ROUNDING = 1e3 * np.finfo(np.float64).eps


class LoewnerStatus(enum.IntEnum):
    """Outcome of [`jaxfish.loewner`][] for one dataset.

    - `OK`: a regular model of the requested order.
    - `SINGULAR_E`: `E` is singular to rounding (the data hold a feedthrough or polynomial part
        that was not separated, see `feedthrough`); the response is valid, `.poles` holds
        infinite entries.
    - `RANK_DEFICIENT`: the order exceeds the numerical rank of the Loewner matrices (the data
        do not determine such a model); response and poles are NaN.
    - `NONFINITE`: the projection gave non-finite numbers; response and poles are NaN.
    """

    OK = 0
    SINGULAR_E = 1
    RANK_DEFICIENT = 2
    NONFINITE = 3


class LoewnerModel(eqx.Module, strict=True):
    """A real descriptor model `H(s) = C (s E - A)^-1 B + D` identified by [`jaxfish.loewner`][].

    Fields carry the batch shape of the data (none for one dataset, `(N,)` for a batch).

    **Fields:**

    - `E`, `A`: (..., order, order) real matrices; `s` in rad/s.
    - `B`, `C`: (..., order) real input and output vectors.
    - `D`: (...,) real feedthrough (0 where `feedthrough` is False).
    - `feedthrough`: (...,) bool, whether `D` was identified.
    - `singular_values`: (..., M) singular values of `[L, Ls]` divided by the largest.
    - `singular_values_stacked`: (..., M') the same for `[L; Ls]`.
    - `singular_values_loewner`: (..., M') the same for `L` alone (its rank is the McMillan degree
        of the strictly proper part; a feedthrough raises the rank of `[L, Ls]` by one).
    - `status`: (...,) [`jaxfish.LoewnerStatus`][] codes.
    - `order`: the McMillan degree (number of poles), static.
    """

    # The shapes of these fields are checked by __check_init__ (its message names the
    # field and the shape the order asks for), so the annotations state dtypes only.
    E: Float[AnyArray, ...]
    A: Float[AnyArray, ...]
    B: Float[AnyArray, ...]
    C: Float[AnyArray, ...]
    D: Float[AnyArray, ...]
    feedthrough: Bool[AnyArray, ...]
    singular_values: Float[Array, "*N M"]
    singular_values_stacked: Float[Array, "*N M2"]
    singular_values_loewner: Float[Array, "*N M2"]
    status: Int[AnyArray, ...]
    order: int = eqx.field(static=True)

    def __check_init__(self):
        if isinstance(self.order, bool) or not isinstance(self.order, int) or self.order < 1:
            raise ValueError(f"order must be an int >= 1, got {self.order!r}")
        batch = tuple(jnp.shape(self.D))
        r = self.order
        for name, core in (("E", (r, r)), ("A", (r, r)), ("B", (r,)), ("C", (r,))):
            if tuple(jnp.shape(getattr(self, name))) != batch + core:
                raise ValueError(
                    f"{name} must have shape {batch + core} (order {r}, batch {batch}), "
                    f"got {tuple(jnp.shape(getattr(self, name)))}"
                )
        for name in ("feedthrough", "status"):
            if tuple(jnp.shape(getattr(self, name))) != batch:
                shape = tuple(jnp.shape(getattr(self, name)))
                raise ValueError(f"{name} must have shape {batch}, got {shape}")

    @property
    def ok(self) -> Bool[Array, "*N"]:
        """True where the model is usable (`status` OK or SINGULAR_E)."""
        return jnp.asarray(self.status) <= LoewnerStatus.SINGULAR_E

    def response(self, freq_hz: ArrayInput) -> Complex[Array, "*N F"]:
        """The model's frequency response `C (j w E - A)^-1 B + D`, `w = 2 pi freq_hz`.

        **Arguments:**

        - `freq_hz`: (F,) real, finite frequencies in Hz.

        **Returns:**

        Complex array of shape (..., F); NaN for datasets whose `status` is not usable.
        """
        freq_hz = as_float_array("freq_hz")(freq_hz)
        if freq_hz.ndim != 1:
            raise ValueError(f"freq_hz must be a 1-D array, got shape {freq_hz.shape}")
        check_finite("freq_hz", freq_hz)
        w = 2 * jnp.pi * freq_hz.astype(self.E.dtype)
        s = jax.lax.complex(jnp.zeros_like(w), w)
        cdt = s.dtype
        e, a = self.E.astype(cdt)[..., None, :, :], self.A.astype(cdt)[..., None, :, :]
        pencil = s[:, None, None] * e - a
        b = jnp.broadcast_to(self.B.astype(cdt)[..., None, :, None], pencil.shape[:-1] + (1,))
        x = jnp.linalg.solve(pencil, b)[..., 0]
        h = jnp.sum(self.C.astype(cdt)[..., None, :] * x, axis=-1) + self.D.astype(cdt)[..., None]
        return jnp.where(self.ok[..., None], h, jnp.nan)

    @property
    def poles(self) -> Complex[Array, "*N order"]:
        """Poles in rad/s: the generalised eigenvalues of `(A, E)`, by modulus then imaginary part.

        Computed with `scipy.linalg.eigvals` (not differentiable); NaN where `status` is not
        usable, infinite entries where `E` is singular.
        """
        e, a = np.asarray(self.E), np.asarray(self.A)
        ok = np.asarray(self.ok)
        batch = e.shape[:-2]
        out = np.full(batch + (self.order,), np.nan + 0j, dtype=np.complex128)
        for idx in np.ndindex(*batch):
            if ok[idx]:
                p = np.asarray(scipy.linalg.eigvals(a[idx], e[idx]))
                # Moduli rounded to 10 digits, so both members of a conjugate pair tie and
                # the negative imaginary part comes first whatever the rounding.
                out[idx] = p[np.lexsort((np.imag(p), _round_sig(np.abs(p), 10)))]
        return jnp.asarray(out)


def loewner(
    freq_hz: ArrayInput,
    response: ArrayInput,
    order: int | None = None,
    *,
    feedthrough: bool | None = None,
    rtol: float = DEFAULT_RTOL,
    dtype=jnp.float64,
) -> LoewnerModel:
    """Identify a real rational model from frequency-response samples (Loewner framework).

    Follows Mayo & Antoulas (2007) and the tutorial of Antoulas, Lefteriu & Ionita (2017):

    1. The samples are split alternately into right (`freq_hz[0::2]`) and left
        (`freq_hz[1::2]`) sets; each set is completed with the complex-conjugate data
        (`H(-j w) = conj H(j w)`), so the interpolant is real.
    2. The Loewner matrix `L_ij = (v_i - w_j) / (mu_i - lambda_j)` and the shifted Loewner
        matrix `Ls_ij = (mu_i v_i - lambda_j w_j) / (mu_i - lambda_j)` are built with the
        frequencies divided by their geometric mean (so the singular values do not depend on
        the unit of time), then made real by the unitary block transformation
        `(1/sqrt 2) [[1, -j], [1, j]]` of each conjugate pair.
    3. The SVDs of `[L, Ls]` (left vectors `Y`) and `[L; Ls]` (right vectors `X`) give the
        order and the projection: `E = -Y^T L X`, `A = -Y^T Ls X`, `B = Y^T V`, `C = W X`.
    4. With a feedthrough, the projection has one more dimension and the direction of its
        infinite eigenvalue (the smallest singular direction of `E`) is eliminated exactly,
        leaving `D = lim H(s)` and a model of McMillan degree `order` with `E` invertible.

    When `order` is None it is chosen from the normalised singular values: `k` = the number of
    them above `rtol` for both `[L, Ls]` and `[L; Ls]`; with a feedthrough (detected when `L`
    alone has rank `k - 1` at the same threshold, or asked for) the order is `k - 1`, else `k`.
    The model interpolates all samples when the order reaches the data's numerical rank; below
    it the projection is a truncation: the samples are approximated, not interpolated, and the
    model is not a least-squares fit (on noisy data a lower order can fit worse than expected).

    **Arguments:**

    - `freq_hz`: (F,) distinct, finite frequencies in Hz, > 0, F >= 2.
    - `response`: (F,) or (N, F) complex, finite samples `H(2 pi j freq_hz)`; a leading axis
        is a batch of datasets (then `order` must be given).
    - `order`: McMillan degree of the model, an int with `1 <= order <= M` where
        `M = 2 * (F // 2)` (`M - 1` with a feedthrough), or None to choose it.
    - `feedthrough`: whether to identify a constant term `D`: True, False, or None to decide
        per dataset (True when `L` has rank `k - 1` and, with `order` given, `order < k`).
    - `rtol`: threshold on the normalised singular values, in (0, 1).
    - `dtype`: float dtype of the returned fields (float64 needs JAX's 64-bit mode); the
        construction itself always runs in float64.

    **Returns:**

    A [`jaxfish.LoewnerModel`][] with the batch shape of `response`.
    """
    dtype = require_dtype("dtype", dtype)
    f, h = _check_data(freq_hz, response)
    order, feedthrough, rtol = _check_options(order, feedthrough, rtol, f.shape[0], h.ndim == 2)
    batched = h.ndim == 2
    rows = [_fit_one(f, hi, order, feedthrough, rtol) for hi in (h if batched else h[None])]
    order_out = rows[0]["order"]
    fields = {k: np.stack([r[k] for r in rows]) for k in rows[0] if k != "order"}
    if not batched:
        fields = {k: v[0] for k, v in fields.items()}
    fields = {
        k: v.astype(dtype) if np.issubdtype(v.dtype, np.floating) else v for k, v in fields.items()
    }
    return LoewnerModel(**{k: jnp.asarray(v) for k, v in fields.items()}, order=order_out)


def _round_sig(x, digits):
    with np.errstate(divide="ignore", invalid="ignore"):
        mag = np.where(np.isfinite(x) & (x > 0), np.floor(np.log10(np.abs(x))), 0.0)
    return np.where(np.isfinite(x), np.round(x / 10**mag, digits - 1) * 10**mag, x)


def max_order(n_freq: int, feedthrough: bool = False) -> int:
    """The largest order the Loewner matrices of `n_freq` samples allow."""
    return 2 * (n_freq // 2) - int(feedthrough)


def _check_data(freq_hz, response):
    for name, x in (("freq_hz", freq_hz), ("response", response)):
        if not is_concrete(x):
            raise TypeError(f"{name}: loewner runs on concrete values (not under jit/vmap/grad)")
    f = np.asarray(as_float_array("freq_hz")(freq_hz), dtype=np.float64)
    if f.ndim != 1 or f.shape[0] < 2:
        raise ValueError(f"freq_hz must be a 1-D array of at least 2 frequencies, got {f.shape}")
    check_finite("freq_hz", f)
    if not np.all(f > 0):
        raise ValueError(f"freq_hz must be > 0, got minimum {f.min()!r}")
    if np.unique(f).shape[0] != f.shape[0]:
        raise ValueError("freq_hz must hold distinct frequencies")
    if isinstance(response, (str, bytes)) or not np.iscomplexobj(response):
        raise TypeError(
            f"response must be a complex array, got {getattr(response, 'dtype', type(response))}"
        )
    h = np.asarray(response, dtype=np.complex128)
    if h.ndim not in (1, 2) or h.shape[-1] != f.shape[0] or h.size == 0:
        raise ValueError(
            f"response must have shape ({f.shape[0]},) or (N, {f.shape[0]}) like freq_hz, "
            f"got {h.shape}"
        )
    check_finite("response", h)
    zero = ~np.any(h != 0, axis=-1)
    if np.any(zero):
        # No model of any order interpolates all-zero data meaningfully (the Loewner
        # matrices vanish): say so instead of returning NaN under a valid-looking status.
        which = "" if h.ndim == 1 else f" (datasets {np.flatnonzero(zero).tolist()[:5]})"
        raise ValueError(f"response must not be all zero{which}")
    return f, h


def _check_options(order, feedthrough, rtol, n_freq, batched):
    if feedthrough is not None and not isinstance(feedthrough, (bool, np.bool_)):
        raise TypeError(f"feedthrough must be True, False or None, got {feedthrough!r}")
    if isinstance(rtol, bool) or not isinstance(rtol, (int, float, np.floating, np.integer)):
        raise TypeError(f"rtol must be a real number, got {rtol!r}")
    if not (0 < rtol < 1):
        raise ValueError(f"rtol must be in (0, 1), got {rtol!r}")
    if order is None:
        if batched:
            raise ValueError("order must be given for a batch of datasets (orders could differ)")
    else:
        if isinstance(order, bool) or not isinstance(order, (int, np.integer)):
            raise TypeError(f"order must be an int or None, got {order!r}")
        top = max_order(n_freq, bool(feedthrough))
        if not 1 <= order <= top:
            raise ValueError(
                f"order must be in [1, {top}] for {n_freq} frequencies"
                + (" with a feedthrough" if feedthrough else "")
                + f", got {order}"
            )
        order = int(order)
    return order, None if feedthrough is None else bool(feedthrough), float(rtol)


def _loewner_matrices(f, h):
    """Real `L`, `Ls`, `V`, `W` and the frequency scale (rad/s) for samples `h` at `f` (Hz)."""
    w = 2 * np.pi * f
    scale = float(np.exp(np.mean(np.log(w))))
    x = w / scale
    right, left = np.arange(0, f.shape[0], 2), np.arange(1, f.shape[0], 2)

    def with_conjugates(idx):
        points = np.ravel(np.column_stack([1j * x[idx], -1j * x[idx]]))
        values = np.ravel(np.column_stack([h[idx], np.conj(h[idx])]))
        return points, values

    lam, w_r = with_conjugates(right)
    mu, v_l = with_conjugates(left)
    diff = mu[:, None] - lam[None, :]
    loew = (v_l[:, None] - w_r[None, :]) / diff
    shifted = (mu[:, None] * v_l[:, None] - lam[None, :] * w_r[None, :]) / diff
    t_l, t_r = _real_transform(mu.shape[0]), _real_transform(lam.shape[0])
    # The transformed matrices are real up to rounding (conjugate symmetry of the data).
    real = [
        np.real(t_l.conj().T @ loew @ t_r),
        np.real(t_l.conj().T @ shifted @ t_r),
        np.real(t_l.conj().T @ v_l),
        np.real(w_r @ t_r),
    ]
    return (*real, scale)


def _real_transform(n):
    pair = np.array([[1.0, -1j], [1.0, 1j]]) / np.sqrt(2.0)
    return np.kron(np.eye(n // 2), pair)


def _normalised_sv(m):
    s = np.linalg.svd(m, compute_uv=False)
    return s / s[0] if s[0] > 0 else s


def _fit_one(f, h, order, feedthrough, rtol):
    loew, shifted, v, w, scale = _loewner_matrices(f, h)
    y, s_row, _ = np.linalg.svd(np.hstack([loew, shifted]))
    _, s_col, xt = np.linalg.svd(np.vstack([loew, shifted]))
    s_row, s_col = s_row / s_row[0], s_col / s_col[0]
    s_l = _normalised_sv(loew)
    rank = int(min(np.sum(s_row > rtol), np.sum(s_col > rtol)))
    if feedthrough is None:
        # A constant term adds one to the rank of [L, Ls] but not to that of L; with a given
        # order it is only identified when the data determine the extra dimension.
        feedthrough = rank >= 2 and int(np.sum(s_l > rtol)) == rank - 1
        feedthrough = feedthrough and (order is None or order < rank)
    if order is None:
        order = max(rank - int(feedthrough), 1)
    size = order + int(feedthrough)
    yk, xk = y[:, :size], xt[:size].T
    e, a = -yk.T @ loew @ xk, -yk.T @ shifted @ xk
    b, c = yk.T @ v, w @ xk
    d = 0.0
    if feedthrough:
        e, a, b, c, d = _remove_infinite_pole(e, a, b, c)
    # Undo the frequency scaling: (s / scale) E - A = s (E / scale) - A.
    e = e / scale
    status = LoewnerStatus.OK
    if min(s_row[size - 1], s_col[size - 1]) <= _ROUNDING:
        status = LoewnerStatus.RANK_DEFICIENT
    elif not all(np.all(np.isfinite(z)) for z in (e, a, b, c, d)):
        status = LoewnerStatus.NONFINITE
    elif np.linalg.cond(e) * _ROUNDING > 1:
        status = LoewnerStatus.SINGULAR_E
    if status >= LoewnerStatus.RANK_DEFICIENT:
        e, a, b, c = (np.full_like(z, np.nan) for z in (e, a, b, c))
        d = np.nan
    return {
        "E": e,
        "A": a,
        "B": b,
        "C": c,
        "D": np.float64(d),
        "feedthrough": np.bool_(feedthrough),
        "singular_values": s_row,
        "singular_values_stacked": s_col,
        "singular_values_loewner": s_l,
        "status": np.int32(status),
        "order": order,
    }


def _remove_infinite_pole(e, a, b, c):
    """Split off the infinite eigenvalue of a pencil with one (near-)singular direction of `E`.

    In the singular vectors of `E`, the last state is algebraic (`E` has a zero there): solving
    its equation, `-a21 x1 - a22 x2 = b2 u`, and substituting gives `D = -c2 b2 / a22` and a
    regular pencil of one dimension less.
    """
    u, sv, vt = np.linalg.svd(e)
    a_t, b_t, c_t = u.T @ a @ vt.T, u.T @ b, c @ vt.T
    a11, a12, a21, a22 = a_t[:-1, :-1], a_t[:-1, -1], a_t[-1, :-1], a_t[-1, -1]
    with np.errstate(divide="ignore", invalid="ignore"):
        a_r = a11 - np.outer(a12, a21) / a22
        b_r = b_t[:-1] - a12 * b_t[-1] / a22
        c_r = c_t[:-1] - c_t[-1] * a21 / a22
        d = -c_t[-1] * b_t[-1] / a22
    return np.diag(sv[:-1]), a_r, b_r, c_r, d

"""The IMP fit of the paper's Fig. 3B: shared k1, k2, k3, tau; k4, zeta per frequency.

The model response is the ideal loop's closed loop with the oscillator tuned to each frequency,
[`jaxfish.frequency_response`][] (Pade delay). Two exact degeneracies follow (checked against
the Jacobian's null space in `tests/test_fit_imp.py`):

- At `s = j w` the tuned oscillator is `k4 / (2 j zeta w^2)`: steady-state gain/phase data see
  only the ratio `g = k4 / zeta`, never k4 and zeta apart.
- That term is purely imaginary, and a change of k1, k2 with `k1 k3 - k2` fixed changes the
  pathway's `(k1 s + k2) / (s (s + k3))` at `s = j w` only in its imaginary part, by
  `-dk1 / w`. With one free ratio per frequency (`g_f -> g_f - 2 w_f dk1`) the data cannot
  tell; they determine k3, tau, `k1 k3 - k2` and `g_f + 2 w_f k1`.

Hence, at an interior optimum, the rank of the (2F, P) Jacobian is `3 + F` for "free" (P = 4 +
2F) and "zeta_shared" (P = 5 + F), `5 + degree` for "smooth" (P = 6 + 2 degree) and 5 for
"constant" (P = 6). Fixing zeta removes the first degeneracy and makes "smooth" and "constant"
identifiable; per-frequency k4 keep the second. Fits report the rank and condition number, and
standard errors that are `inf` for what the data do not determine. A parameter the data drive to
0 sits at the floor of the log-parametrisation (~4e-18): its column vanishes (standard error
NaN), and if that blocks a null direction the others' standard errors are conditional on it.
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from .._data.bode_csv import BodeData, load_bode_csv
from .._frequency import frequency_response
from .._limits import MAX_RESAMPLES
from .._model import TrackingModel
from .._options import (
    IMP_OPTIMIZER,
    OptimizerSettings,
    optimizer_settings,
    refuse_unknown,
)
from .._pade import PadeDelay, check_order
from .._validation import check_int, check_key, check_positive
from .diagnostics import FitStatus, derived_stderr, require_x64
from .engine import check_options, least_squares
from .open_loop import _halton

__all__ = ["BodeData", "ImpFit", "bootstrap_imp", "fit_imp", "load_bode_csv", "IMP_VARIANTS"]

#: The parametrisations of k4 and zeta across frequency.
IMP_VARIANTS = ("free", "zeta_shared", "smooth", "constant")
_Z_CLIP = 40.0


class ImpFit(eqx.Module):
    """Result of [`jaxfish.fit_imp`][]; fields carry the batch shape of the data (N or none).

    **Fields:**

    - `freq_hz`: (F,) the fitted frequencies.
    - `shared`: (N, 4) k1, k2, k3, tau; `k4`, `zeta`: (N, F) at each frequency.
    - `z`: (N, P) internal parameters: log k1..tau, then the log-k4 and log-zeta coefficients.
    - `cost`: (N,) weighted `sum |log(T_model / T_data)|^2` (unweighted without SDs).
    - `grad_norm`, `start_index`: as for [`jaxfish.fit_open_loop`][].
    - `converged`: (N,) `status == FitStatus.CONVERGED`: finite cost, gradient test passed,
        full rank (`identifiable`) and no internal parameter at the edge of its range; the
        per-frequency variants, rank-deficient by design, are therefore never converged.
    - `status`: (N,) the [`jaxfish.FitStatus`][] code.
    - `jacobian`: (N, 2F, P) weighted residual Jacobian in `z` (jax.jacfwd), real parts first.
    - `singular_values` (N, P), `jacobian_rank` (N,), `condition_number` (N,): of
        `jacobian` (`rank` is the deprecated name of `jacobian_rank`, one release).
    - `sigma2`: (N,) residual variance used: `cost / (2F - jacobian_rank)`, or 1 with
        `absolute_sigma`.
    - `cov`: (N, P, P) Gauss-Newton covariance `sigma2 (J^T J)^+` of `z` (pseudo-inverse:
        zero, not infinite, along unidentified directions; see the standard errors).
    - `stderr_shared` (N, 4), `stderr_k4`, `stderr_zeta`, `stderr_ratio` (N, F): delta-method
        standard errors of `shared`, `k4`, `zeta` and `k4 / zeta`; `inf` when not identified.
    - `variant`, `degree`, `zeta_fixed`, `absolute_sigma`, `pade_order`: static configuration.
    """

    freq_hz: Float[Array, " F"]
    shared: Float[Array, "*N 4"]
    k4: Float[Array, "*N F"]
    zeta: Float[Array, "*N F"]
    z: Float[Array, "*N P"]
    cost: Float[Array, "*N"]
    grad_norm: Float[Array, "*N"]
    converged: Bool[Array, "*N"]
    start_index: Int[Array, "*N"]
    status: Int[Array, "*N"]
    jacobian: Float[Array, "*N M P"]
    singular_values: Float[Array, "*N P"]
    jacobian_rank: Int[Array, "*N"]
    condition_number: Float[Array, "*N"]
    sigma2: Float[Array, "*N"]
    cov: Float[Array, "*N P P"]
    stderr_shared: Float[Array, "*N 4"]
    stderr_k4: Float[Array, "*N F"]
    stderr_zeta: Float[Array, "*N F"]
    stderr_ratio: Float[Array, "*N F"]
    variant: str = eqx.field(static=True)
    degree: int = eqx.field(static=True)
    zeta_fixed: float | None = eqx.field(static=True)
    absolute_sigma: bool = eqx.field(static=True)
    pade_order: int = eqx.field(default=2, static=True)

    def dataset(self, i: int) -> ImpFit:
        """The fit of dataset `i` of a batched fit (every field without its batch axis)."""
        if self.cost.ndim != 1:
            raise ValueError("dataset() needs a fit of a batch of datasets")
        return jax.tree_util.tree_map(lambda x: x if x is self.freq_hz else x[i], self)

    @property
    def identifiable(self) -> Bool[Array, "*N"]:
        """Full column rank: every internal parameter is determined by the data."""
        return self.jacobian_rank == self.z.shape[-1]

    @property
    def rank(self) -> Int[Array, "*N"]:
        """Deprecated name of `jacobian_rank` (one release)."""
        from .._options import deprecated

        deprecated("jf.ImpFit", "rank", "jacobian_rank", attribute=True)
        return self.jacobian_rank

    @property
    def model(self) -> TrackingModel:
        """A TrackingModel whose k4, zeta carry the frequency axis (batch axes lead)."""
        k1, k2, k3, tau = (self.shared[..., i, None] for i in range(4))
        return TrackingModel(k1, k2, k3, self.k4, self.zeta, tau, pade_order=self.pade_order)

    def response(self, freq_hz=None):
        """Fitted closed-loop response at `freq_hz` (default: the fitted frequencies). Between
        fitted frequencies the per-frequency variants interpolate log k4 and log zeta linearly
        in log frequency (a plotting aid, held constant outside the data's range)."""
        if freq_hz is None:
            return frequency_response(self.model, self.freq_hz)
        new = jnp.log(jnp.asarray(freq_hz, self.freq_hz.dtype))
        old = jnp.log(self.freq_hz)
        if self.variant in ("smooth", "constant"):
            gk, gz, off = _designs(
                self.variant,
                np.asarray(self.freq_hz),
                self.degree,
                self.zeta_fixed,
                at=np.asarray(new),
            )
            qk = gk.shape[1]
            log_k4 = self.z[..., 4 : 4 + qk] @ gk.T
            log_zeta = self.z[..., 4 + qk :] @ gz.T + off
        else:
            interp = jax.vmap(functools.partial(jnp.interp, new, old))
            shape = self.k4.shape[:-1] + new.shape
            log_k4, log_zeta = (
                interp(jnp.log(v).reshape(-1, v.shape[-1])).reshape(shape)
                for v in (self.k4, self.zeta)
            )
        k1, k2, k3, tau = (self.shared[..., i, None] for i in range(4))
        model = TrackingModel(
            k1, k2, k3, jnp.exp(log_k4), jnp.exp(log_zeta), tau, pade_order=self.pade_order
        )
        return frequency_response(model, jnp.exp(new))


def _designs(variant, freq_hz, degree, zeta_fixed, at=None):
    """`(G_k4, G_zeta, offset)`: log k4 = G_k4 c_k4, log zeta = G_zeta c_zeta + offset, at the
    log-frequencies `at` (default the fitted ones); polynomials use u = log(f / f_ref), f_ref
    the geometric mean of `freq_hz`."""
    logf = np.log(freq_hz)
    u = (logf if at is None else at) - logf.mean()
    n = u.shape[0]
    if variant == "free":
        gk = gz = np.eye(n)
    elif variant == "zeta_shared":
        gk, gz = np.eye(n), np.ones((n, 1))
    elif variant == "smooth":
        gk = gz = np.vander(u, degree + 1, increasing=True)
    else:
        gk = gz = np.ones((n, 1))
    if zeta_fixed is not None:
        return gk, np.zeros((n, 0)), np.full(n, np.log(zeta_fixed))
    return gk, gz, np.zeros(n)


def fit_imp(
    data: BodeData,
    *,
    variant: str = "smooth",
    degree: int = 1,
    zeta: float | None = 0.1,
    n_starts: int = 16,
    absolute_sigma: bool = False,
    init=None,
    pade_order: int = 2,
    optimizer: OptimizerSettings | None = None,
    **deprecated_keywords,
) -> ImpFit:
    """Fit the adaptive-IMP model's tuned closed loop to gain/phase data, all datasets at once.

    Minimises `sum_f |w * log(T_model(f) / T_data(f))|^2` (principal log: log-gain ratio and
    phase error in radians, wrapped), with weights `w` from the data's SDs (else 1). k1, k2,
    k3, tau are shared across frequencies; k4 and zeta follow `variant`. All parameters are
    kept positive by fitting logarithms. Starts spread tau and k3 over a Halton set (as
    [`jaxfish.fit_open_loop`][]) and solve a linear least-squares problem for k1, k2 and a
    frequency-independent k4 / zeta; each runs Adam then Levenberg-Marquardt; the best wins.

    **Arguments:**

    - `data`: a [`jaxfish.BodeData`][] ((F,) or (N, F) responses).
    - `variant`: `"free"` (k4, zeta per frequency), `"zeta_shared"` (k4 per frequency, one
        zeta), `"smooth"` (log k4 and log zeta polynomials of degree `degree` in log
        frequency, centred on the geometric-mean frequency) or `"constant"` (one k4, one zeta).
    - `degree`: polynomial degree of `"smooth"` (>= 0).
    - `zeta`: zeta, fixed at all frequencies (default 0.1, `TrackingModel`'s), so that only k4
        is fitted; `None` fits zeta too. The data see only k4 / zeta (module note), so fitting
        both leaves one unidentified direction per zeta parameter; the defaults
        (`"smooth"`, zeta fixed) give a full-rank fit.
    - `n_starts`: as for `fit_open_loop`.
    - `optimizer`: a [`jaxfish.OptimizerSettings`][], as for `fit_open_loop`, except
        `polish_steps=60` by default (`steps=200`, `learning_rate=0.05`, `gtol=1e-6`). The
        keywords `steps=`, `polish_steps=`, `learning_rate=`, `gtol=` are deprecated (one
        release).
    - `absolute_sigma`: take the SDs as the true noise levels (`sigma2 = 1`); default scales
        the covariance by the residual variance. Needs SDs.
    - `init`: optional warm start, internal parameters (P,) such as another fit's `z` with the
        same variant; it replaces the first of the `n_starts` starts (all datasets).
    - `pade_order`: order of the delay's Pade approximation in the model (`TrackingModel`'s
        `pade_order`, default 2, the paper's).

    **Returns:**

    An [`jaxfish.ImpFit`][] with the data's batch shape.
    """
    steps, polish_steps, learning_rate, gtol = optimizer_settings(
        "jf.fit_imp", optimizer, deprecated_keywords, **IMP_OPTIMIZER
    )
    refuse_unknown("jf.fit_imp", deprecated_keywords, ())
    if not isinstance(data, BodeData):
        raise TypeError(
            f"data must be a jf.BodeData (see jf.load_bode_csv), got {type(data).__name__}"
        )
    _check_options(variant, degree, zeta, n_starts, steps, polish_steps, learning_rate, gtol)
    check_order("pade_order", pade_order)
    require_x64("fit_imp (it computes in float64)")
    weights = _weights(data, absolute_sigma)
    freq = np.asarray(data.freq_hz, dtype=np.float64)
    gk, gz, off = _designs(variant, freq, degree, zeta)
    batched = data.gain.ndim == 2
    response = data.response if batched else data.response[None]
    z0 = _with_init(_starts(freq, np.asarray(response), gk, gz, off, n_starts, pade_order), init)
    obs = jnp.concatenate([jnp.log(jnp.abs(response)), jnp.angle(response)], axis=-1)
    designs = (jnp.asarray(gk), jnp.asarray(gz), jnp.asarray(off))
    out = _fit(
        jnp.asarray(freq),
        obs,
        jnp.broadcast_to(weights, obs.shape),
        jnp.asarray(z0),
        jnp.asarray(learning_rate),
        jnp.asarray(gtol, dtype=jnp.float64),
        designs,
        steps=steps,
        polish_steps=polish_steps,
        absolute_sigma=absolute_sigma,
        pade_order=pade_order,
    )
    if not batched:
        out = {k: v[0] for k, v in out.items()}
    return ImpFit(
        freq_hz=jnp.asarray(freq),
        **out,
        variant=variant,
        degree=degree,
        zeta_fixed=None if zeta is None else float(zeta),
        absolute_sigma=absolute_sigma,
        pade_order=pade_order,
    )


def _with_init(z0, init):
    """The starts (N, S, P) with the first replaced by the warm start `init` (P,)."""
    if init is None:
        return z0
    init = np.asarray(init, dtype=np.float64)
    if init.shape != z0.shape[-1:]:
        raise ValueError(
            f"init must have shape ({z0.shape[-1]},) for this variant, got {init.shape}"
        )
    if not np.all(np.isfinite(init)):
        raise ValueError("init must be finite")
    z0[:, 0] = init
    return z0


def _check_options(variant, degree, zeta, n_starts, steps, polish_steps, learning_rate, gtol):
    if variant not in IMP_VARIANTS:
        raise ValueError(f"variant must be one of {IMP_VARIANTS}, got {variant!r}")
    check_int("degree", degree, 0)
    check_options(
        n_starts=n_starts,
        steps=steps,
        polish_steps=polish_steps,
        learning_rate=learning_rate,
        gtol=gtol,
    )
    if zeta is not None:
        if np.ndim(zeta) != 0:
            raise ValueError(f"zeta must be a number or None, got {zeta!r}")
        check_positive("zeta", zeta)


def _weights(data: BodeData, absolute_sigma: bool):
    if (data.gain_sd is None) != (data.phase_sd_deg is None):
        raise ValueError("data: give both gain_sd and phase_sd_deg, or neither")
    if data.gain_sd is None or data.phase_sd_deg is None:  # both None (checked above)
        if absolute_sigma:
            raise ValueError("absolute_sigma=True needs data with gain_sd and phase_sd_deg")
        return jnp.ones(2 * data.freq_hz.shape[0], data.gain.dtype)
    # The SD of log(gain) is gain_sd / gain to first order; phases are compared in radians.
    return jnp.concatenate([data.gain / data.gain_sd, 1 / jnp.deg2rad(data.phase_sd_deg)], -1)


def _starts(freq, response, gk, gz, off, n_starts, pade_order):
    """(N, S, P) starts. (tau, k3) spread over a Halton set as in `fit_open_loop`; for each,
    k1, k2 and one ratio g = k4 / zeta solve the linear least-squares problem
    `T / (1 - T) / pade(tau s) = (k1 s + k2) / (s (s + k3)) + g / (2 j w^2)` (relative error);
    zeta starts at 0.1 (or the fixed value) and k4 = g zeta."""
    w = 2 * np.pi * freq
    unit = _halton(n_starts)
    tau = unit[:, 0] * 2 * np.pi / w.max()
    k3 = np.exp(np.log(0.1 * w.min()) + unit[:, 1] * np.log(100 * w.max() / w.min()))
    s = 1j * w
    pade = np.asarray(PadeDelay(jnp.asarray(tau[:, None]), pade_order).transfer(s))  # (S, F)
    denom = np.where(np.abs(1 - response) < 1e-9, 1e-9, 1 - response)
    h = (response / denom)[:, None, :] / pade  # (N, S, F)
    basis = np.stack(
        np.broadcast_arrays(
            1 / (s + k3[:, None]), 1 / (s * (s + k3[:, None])), -0.5j / w**2 + 0 * k3[:, None]
        ),
        axis=-1,
    )  # (S, F, 3)
    a = basis[None] / np.abs(h)[..., None]
    b = h / np.abs(h)
    a_real = np.concatenate([a.real, a.imag], axis=-2)
    b_real = np.concatenate([b.real, b.imag], axis=-1)
    coef = np.linalg.solve(
        np.einsum("nsfi,nsfj->nsij", a_real, a_real) + 1e-12 * np.eye(3),
        np.einsum("nsfi,nsf->nsi", a_real, b_real)[..., None],
    )[..., 0]
    k1, k2, g = (np.clip(coef[..., i], 1e-3, None) for i in range(3))
    zeta0 = np.exp(off.mean()) if gz.shape[1] == 0 else 0.1
    shared = np.log(np.stack(np.broadcast_arrays(k1, k2, k3, np.maximum(tau, 1e-3)), -1))
    n = freq.shape[0]
    ck = np.einsum("qf,nsf->nsq", np.linalg.pinv(gk), np.log(g * zeta0)[..., None] * np.ones(n))
    cz = np.linalg.pinv(gz) @ (np.full(n, np.log(0.1)) - off)
    cz = np.broadcast_to(cz, ck.shape[:2] + cz.shape)
    return np.concatenate([shared, ck, cz], axis=-1)


def _unpack(z, designs):
    gk, gz, off = designs
    zc = jnp.clip(z, -_Z_CLIP, _Z_CLIP)
    qk = gk.shape[1]
    log_k4 = jnp.clip(gk @ zc[4 : 4 + qk], -_Z_CLIP, _Z_CLIP)
    log_zeta = jnp.clip(gz @ zc[4 + qk :] + off, -_Z_CLIP, _Z_CLIP)
    return jnp.exp(zc[:4]), jnp.exp(log_k4), jnp.exp(log_zeta)


def _residuals(z, data, args, *, pade_order):
    obs, weight = data
    freq, designs = args
    (k1, k2, k3, tau), k4, zeta = _unpack(z, designs)
    model = TrackingModel(k1, k2, k3, k4, zeta, tau, pade_order=pade_order)
    t = frequency_response(model, freq)
    n = freq.shape[0]
    d_phase = jnp.angle(t) - obs[n:]
    d_phase = d_phase - 2 * jnp.pi * jnp.round(d_phase / (2 * jnp.pi))
    return jnp.concatenate([jnp.log(jnp.abs(t)) - obs[:n], d_phase]) * weight


@functools.cache
def _residuals_of(pade_order: int):
    # One function object per order, so that the engine's compilation cache recognises it.
    return functools.partial(_residuals, pade_order=pade_order)


@eqx.filter_jit
def _fit(
    freq, obs, weight, z0, lr, gtol, designs, *, steps, polish_steps, absolute_sigma, pade_order
):
    fit = least_squares(
        _residuals_of(pade_order),
        z0,
        data=(obs, weight),
        args=(freq, designs),
        steps=steps,
        # fit_imp's polish has always proposed one step more than `polish_steps` (its
        # earlier fused loop evaluated one more candidate); kept so that its fits stay as
        # they were.
        polish_steps=polish_steps + 1,
        learning_rate=lr,
        gtol=gtol,
        absolute_sigma=absolute_sigma,
    )
    derived = jax.vmap(functools.partial(_derived, designs=designs))(
        fit.z, fit.covariance, fit.null_space
    )
    return derived | dict(
        z=fit.z,
        cost=fit.cost,
        grad_norm=fit.grad_norm,
        start_index=fit.start_index,
        status=fit.status,
        converged=fit.status == FitStatus.CONVERGED,
        jacobian=fit.jacobian,
        singular_values=fit.singular_values,
        jacobian_rank=fit.rank,
        condition_number=fit.condition_number,
        sigma2=fit.sigma2,
        cov=fit.covariance,
    )


def _derived(z, cov, null, *, designs):
    """Parameters and their delta-method standard errors at the chosen `z`."""

    def derived(v):
        shared, k4, zeta = _unpack(v, designs)
        return jnp.concatenate([shared, k4, zeta, k4 / zeta])

    se = derived_stderr(jax.jacfwd(derived)(z), cov, null)
    shared, k4, zeta = _unpack(z, designs)
    n = k4.shape[0]
    if designs[1].shape[1] == 0:  # zeta fixed: known exactly
        se = se.at[4 + n : 4 + 2 * n].set(0.0)
    return dict(
        shared=shared,
        k4=k4,
        zeta=zeta,
        stderr_shared=se[:4],
        stderr_k4=se[4 : 4 + n],
        stderr_zeta=se[4 + n : 4 + 2 * n],
        stderr_ratio=se[4 + 2 * n :],
    )


def bootstrap_imp(fit: ImpFit, data: BodeData, *, key, n_resamples: int = 100, **options):
    """Parametric bootstrap of an (unbatched) IMP fit: refit `n_resamples` synthetic data sets.

    Each resample is the fitted response times `exp(e_mag + 1j e_phase)`, with independent
    normal `e_mag`, `e_phase` of standard deviation `sqrt(fit.sigma2) / w` (w the fit's weights),
    and is refitted with `fit`'s variant, degree, zeta and absolute_sigma (plus `options` for
    `fit_imp`, e.g. `n_starts`) in one batched call.

    **Arguments:**

    - `fit`: the result of `fit_imp(data, ...)` on one dataset.
    - `data`: that dataset.
    - `key`: a `jax.random` key (required; split here into one key per noise component).
    - `n_resamples`: number of synthetic data sets.

    **Returns:**

    The batched [`jaxfish.ImpFit`][] of the resamples: e.g. `boot.shared.std(axis=0)`. Each
    refit's first start is `fit.z` (the others as in `fit_imp`).
    """
    if not isinstance(fit, ImpFit) or fit.cost.ndim != 0:
        raise TypeError("fit must be the jf.ImpFit of one dataset (no batch axis)")
    if not isinstance(data, BodeData) or data.gain.shape != fit.freq_hz.shape:
        raise ValueError("data must be the (unbatched) jf.BodeData that fit was fitted to")
    if isinstance(n_resamples, bool) or not isinstance(n_resamples, int) or n_resamples < 2:
        raise ValueError(f"n_resamples must be an int >= 2, got {n_resamples!r}")
    check_int("n_resamples", n_resamples, 2, MAX_RESAMPLES)
    if not np.isfinite(float(fit.sigma2)):
        raise ValueError(
            "fit has no residual degrees of freedom (sigma2 is NaN): give SDs and "
            "absolute_sigma=True, or use a variant with fewer parameters"
        )
    key_mag, key_phase = jax.random.split(check_key("key", key))
    sd = jnp.sqrt(fit.sigma2) / _weights(data, fit.absolute_sigma)
    n = fit.freq_hz.shape[0]
    shape = (n_resamples, n)
    e_mag = sd[:n] * jax.random.normal(key_mag, shape, dtype=sd.dtype)
    e_phase = sd[n:] * jax.random.normal(key_phase, shape, dtype=sd.dtype)
    t = fit.response()
    sds = (
        {}
        if data.gain_sd is None or data.phase_sd_deg is None
        else dict(
            gain_sd=jnp.broadcast_to(data.gain_sd, shape),
            phase_sd_deg=jnp.broadcast_to(data.phase_sd_deg, shape),
        )
    )
    synthetic = BodeData(
        fit.freq_hz,
        jnp.abs(t) * jnp.exp(e_mag),
        jnp.degrees(jnp.angle(t) + e_phase),
        **sds,
        source="bootstrap",
    )
    return fit_imp(
        synthetic,
        variant=fit.variant,
        degree=fit.degree,
        zeta=fit.zeta_fixed,
        absolute_sigma=fit.absolute_sigma,
        init=fit.z,
        pade_order=fit.pade_order,
        **options,
    )

"""The adaptive identifier of the refuge state and frequency."""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from ._interfaces import AbstractIdentifier, State, core_ndim
from ._types import AnyArray
from ._validation import (
    as_float_array,
    check_broadcast,
    check_core_shape,
    check_finite,
    check_positive,
    is_concrete,
)


def solve_lyapunov(a: Float[AnyArray, "n n"], q: Float[AnyArray, "n n"]) -> Float[Array, "n n"]:
    """Solve `a^T P + P a = -q` for `P` (differentiable; small `n`).

    Uses the Kronecker form `(I kron a^T + a^T kron I) vec(P) = -vec(q)`, which for
    the 2x2 identifier is a 4x4 dense solve.
    """
    n = a.shape[-1]
    eye = jnp.eye(n, dtype=a.dtype)
    big = jnp.kron(eye, a.T) + jnp.kron(a.T, eye)
    p = jnp.linalg.solve(big, -q.reshape(n * n)).reshape(n, n)
    return 0.5 * (p + p.T)


def safe_sqrt(x: ArrayLike) -> Array:
    """`sqrt(x)` for `x >= 0` with a finite (zero) gradient at `x = 0`."""
    x = jnp.asarray(x)
    positive = x > 0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, x, 1.0)), 0.0)


# theta_hat(0) = -(2 pi 0.1 Hz)^2: the paper's start, well below any stimulus frequency.
DEFAULT_THETA0 = -((2.0 * np.pi * 0.1) ** 2)
# The adaptive gain's default of each law: the paper's, and the normalised one (which is
# dimensionless in the refuge unit), both chosen for lock-on by about 2.5 s at 0.55 Hz.
DEFAULT_GAMMA = 200.0
DEFAULT_GAMMA_NORMALIZED = 1000.0
DEFAULT_LAMBDA_M = 1.0
DEFAULT_FLOOR = 1e-12


def _optional(name):
    convert = as_float_array(name)
    return lambda x: None if x is None else convert(x)


class AdaptiveIdentifier(AbstractIdentifier):
    """Adaptive estimator of the refuge state `r` and frequency parameter `theta = -w0^2`.

    `dr_hat/dt = M^T r_hat + theta_hat M r + (Am - M^T)(r_hat - r)`,
    `dtheta_hat/dt = -gamma (r_hat - r)^T P M r`, with `M = [[0, 0], [1, 0]]` and `P`
    the solution of `Am^T P + P Am = -Q`.

    The frequency estimate is `omega_hat = sqrt(max(-theta_hat, 0))`. During transients
    `theta_hat` often becomes positive (the estimate overshoots through zero frequency);
    `omega_hat` is then 0, which turns the internal-model oscillator into a double
    integrator `k4/s^2` until `theta_hat` returns below zero. With `omega_min` set, a
    projection instead keeps `theta_hat <= -omega_min^2`: the update is switched off
    whenever it would push `theta_hat` above the floor, and `omega_hat >= omega_min`.

    **The normalised law** (`normalized=True`) divides the update by a filtered signal
    power `m`:

    `dtheta_hat/dt = -gamma (r_hat - r)^T P M r / m`,
    `dm/dt = -lambda_m (m - |r|^2 - floor)`, `m(0) = |r(0)|^2 + floor`,

    with `|r|^2 = r1^2 + r2^2`. This is the normalised adaptive law of Ioannou & Sun,
    "Robust Adaptive Control" (Prentice Hall, 1996), Section 4.3 (normalisation by a
    signal `m` with `dm/dt = -delta_0 m + |r|^2`-type dynamics bounding the regressor):
    the update is homogeneous of degree zero in the refuge's unit. Scaling `r`,
    `r_hat(0)` by `c` scales `m` by `c^2` and leaves `theta_hat(t)`, so `omega_hat(t)`,
    unchanged at every `t >= 0`, up to the `floor` (a guard against division by zero,
    negligible when `floor << |r|^2`).

    *What becomes of the paper's propositions.* With `e = r_hat - r`,
    `theta_tilde = theta_hat - theta`,

    - Proposition 1 holds with the normalised Lyapunov function
      `V_n = e^T P e / (2 m) + theta_tilde^2 / (2 gamma)`:
      `dV_n/dt = -e^T (Q - lambda_m P + lambda_m (|r|^2 + floor) P / m) e / (2 m)
      <= -e^T (Q - lambda_m P) e / (2 m)`, so `V_n` is non-increasing whenever
      `lambda_m P <= Q` (`lambda_m <= max_lambda_m`, checked at construction); with
      `omega_min`, the usual projection argument keeps this when the true `theta` obeys
      the floor. Under the same persistent excitation as the paper (a sine),
      `(e / sqrt(m), theta_tilde)` converges exponentially; as the normalised equations
      only involve `r / sqrt(m)`, the rate no longer depends on the amplitude (with the
      paper's law it grows with `gamma * amplitude^2`).
    - Proposition 2 is unchanged in form: the loop with the estimates converges to the
      ideal loop at a rate `>= min(lambda, nu)`, `lambda` the ideal loop's stability
      margin and `nu` the identifier's rate, now amplitude-independent.

    **Arguments:**

    - `Am`: 2x2 Hurwitz matrix of the state-estimation error dynamics. Default
      `[[-4, 1], [-4, -4]]` (eigenvalues `-4 +- 2j`).
    - `Q`: 2x2 symmetric positive-definite weight. Default the identity.
    - `gamma`: adaptive gain (> 0), or `None` for the default of the law:
      `DEFAULT_GAMMA = 200` for the paper's (with which omega_hat stays within 2% of
      0.55 Hz from about 1.4 s on at unit amplitude, theta0 = -(2 pi 0.1)^2, against
      "about 2.5 s" in the paper's Fig. 3A), `DEFAULT_GAMMA_NORMALIZED = 1000` for the
      normalised one (dimensionless in the refuge unit; the same lock-on at any
      amplitude).
    - `omega_min`: optional projection floor in rad/s (> 0), or `None` (no projection).
    - `normalized`: use the normalised law (static; default `False`, the paper's).
    - `lambda_m`: rate (1/s, > 0) of the power filter, normalised law only (default
      `DEFAULT_LAMBDA_M = 1`; must be `None` with the paper's law).
    - `floor`: small positive floor of `m` (squared refuge unit), normalised law only
      (default `DEFAULT_FLOOR = 1e-12`; `None` with the paper's law).
    - `track_estimate`: the loop tracks the estimate `r_hat1` (static; default `True`,
      the paper's design) or, with `False`, the refuge `r1` itself, as
      `jf.PLLIdentifier` and `jf.MultiSineIdentifier` do: the identifier then only
      tunes the internal model, and with `k4 = 0` the loop is the pathway alone (the
      variant that nests the pathway model).

    **State** (`initial_state`): `(r_hat1, r_hat2, theta_hat)`, and `m` after them with
    the normalised law. The solvers' absolute tolerance of each follows its own scale
    (`tolerance_scales`): `r_hat` the refuge amplitude `A`, `theta_hat` `w0^2`, `m` `A^2`.
    `theta0` is the initial `theta_hat` (a scalar, projected onto the floor), `r_hat0`
    the initial `(r_hat1, r_hat2)`.
    """

    Am: Float[Array, "*#batch 2 2"] = eqx.field(
        converter=as_float_array("Am"), metadata=core_ndim(2)
    )
    Q: Float[Array, "*#batch 2 2"] = eqx.field(converter=as_float_array("Q"), metadata=core_ndim(2))
    gamma: Float[Array, "*#batch"] = eqx.field(converter=as_float_array("gamma"))
    omega_min: Float[Array, "*#batch"] | None = eqx.field(converter=_optional("omega_min"))
    normalized: bool = eqx.field(static=True)
    lambda_m: Float[Array, "*#batch"] | None = eqx.field(converter=_optional("lambda_m"))
    floor: Float[Array, "*#batch"] | None = eqx.field(converter=_optional("floor"))
    track_estimate: bool = eqx.field(static=True, default=True)

    uses_r_hat0 = True

    def __init__(
        self,
        Am=((-4.0, 1.0), (-4.0, -4.0)),
        Q=((1.0, 0.0), (0.0, 1.0)),
        gamma=None,
        omega_min=None,
        normalized: bool = False,
        lambda_m=None,
        floor=None,
        track_estimate: bool = True,
    ):
        for name, flag in (("normalized", normalized), ("track_estimate", track_estimate)):
            if not isinstance(flag, (bool, np.bool_)):
                raise TypeError(f"{name} must be a bool, got {flag!r}")
        normalized = bool(normalized)
        if not normalized:
            for name, value in (("lambda_m", lambda_m), ("floor", floor)):
                if value is not None:
                    raise ValueError(f"{name} is only used by the normalised law (normalized=True)")
        self.Am = as_float_array("Am")(Am)
        self.Q = as_float_array("Q")(Q)
        if gamma is None:
            gamma = DEFAULT_GAMMA_NORMALIZED if normalized else DEFAULT_GAMMA
        self.gamma = as_float_array("gamma")(gamma)
        self.omega_min = _optional("omega_min")(omega_min)
        self.normalized = normalized
        if normalized:
            lambda_m = DEFAULT_LAMBDA_M if lambda_m is None else lambda_m
            floor = DEFAULT_FLOOR if floor is None else floor
        self.lambda_m = _optional("lambda_m")(lambda_m)
        self.floor = _optional("floor")(floor)
        self.track_estimate = bool(track_estimate)

    def __check_init__(self):
        check_core_shape("Am", self.Am, (2, 2))
        check_core_shape("Q", self.Q, (2, 2))
        check_finite("Am", self.Am)
        check_finite("Q", self.Q)
        check_positive("gamma", self.gamma)
        if self.omega_min is not None:
            check_positive("omega_min", self.omega_min)
        batch = dict(Am=self.Am[..., 0, 0], Q=self.Q[..., 0, 0], gamma=self.gamma)
        for name in ("omega_min", "lambda_m", "floor"):
            if getattr(self, name) is not None:
                batch[name] = getattr(self, name)
        check_broadcast("AdaptiveIdentifier", **batch)
        if is_concrete(self.Am):
            re = np.linalg.eigvals(np.asarray(self.Am)).real
            if not np.all(re < 0):
                raise ValueError(
                    f"Am must be Hurwitz (all eigenvalues with negative real part); "
                    f"largest real part is {re.max():.6g}"
                )
        if is_concrete(self.Q):
            q = np.asarray(self.Q)
            if not np.allclose(q, np.swapaxes(q, -1, -2), rtol=1e-12, atol=1e-12):
                raise ValueError("Q must be symmetric")
            if not np.all(np.linalg.eigvalsh(q) > 0):
                raise ValueError("Q must be positive definite")
        if self.normalized:
            check_positive("lambda_m", self.lambda_m)
            check_positive("floor", self.floor)
            if is_concrete(self.lambda_m) and is_concrete(self.Am) and is_concrete(self.Q):
                limit = np.asarray(self.max_lambda_m)
                if np.any(np.asarray(self.lambda_m) > limit * (1 + 1e-12)):
                    raise ValueError(
                        f"lambda_m must be <= {float(np.min(limit)):.6g} (the largest rate "
                        "with lambda_m P <= Q, for which the normalised Lyapunov function "
                        "cannot grow)"
                    )

    @property
    def P(self) -> Float[Array, "*#batch 2 2"]:
        """The Lyapunov matrix `P` solving `Am^T P + P Am = -Q` (batched if the fields are)."""
        solve = jnp.vectorize(solve_lyapunov, signature="(n,n),(n,n)->(n,n)")
        return solve(self.Am, self.Q)

    @property
    def max_lambda_m(self) -> Float[Array, "*#batch"]:
        """The largest `lambda_m` with `lambda_m P <= Q`: the smallest eigenvalue of
        `P^{-1} Q` (real and positive, as both are symmetric positive definite)."""
        ev = jnp.linalg.eigvals(jnp.linalg.solve(self.P, self.Q)).real
        return jnp.min(ev, axis=-1)

    def project(self, theta: Float[ArrayLike, ...]) -> Float[Array, ...]:
        """Map an initial `theta_hat` into the admissible set (`<= -omega_min^2`)."""
        if self.omega_min is None:
            return jnp.asarray(theta)
        return jnp.minimum(theta, -(self.omega_min**2))

    def omega(self, theta_hat: Float[ArrayLike, ...]) -> Float[Array, ...]:
        """`omega_hat` in rad/s from `theta_hat`."""
        floor = 0.0 if self.omega_min is None else self.omega_min**2
        return safe_sqrt(jnp.maximum(jnp.negative(theta_hat), floor))

    def initial_power(self, r) -> Array:
        """`m(0) = r1(0)^2 + r2(0)^2 + floor` for `r = (r1, r2)` at `t = 0` (normalised law)."""
        if self.floor is None:
            raise ValueError("initial_power is defined for the normalised law (normalized=True)")
        return r[0] * r[0] + r[1] * r[1] + self.floor

    def derivative(self, r_hat, theta_hat, r, P, m=None):
        """`(dr_hat/dt, dtheta_hat/dt)`, elementwise in tuples `r_hat = (r_hat1, r_hat2)`
        and `r = (r1, r2)`; `P` is passed in so it is computed once per solve. With the
        normalised law, `m` is the power state and the result is
        `(dr_hat/dt, dtheta_hat/dt, dm/dt)`."""
        out = self._law(r_hat, theta_hat, r, P, m)
        return (out[0], out[1]), *out[2:]

    def _law(self, r_hat, theta_hat, r, P, m=None) -> State:
        """`(dr_hat1, dr_hat2, dtheta_hat[, dm])` (see `derivative`)."""
        d1 = r_hat[0] - r[0]
        d2 = r_hat[1] - r[1]
        a = self.Am
        # (Am - M^T) only differs from Am in its (0, 1) entry.
        dr1 = r_hat[1] + a[..., 0, 0] * d1 + (a[..., 0, 1] - 1.0) * d2
        dr2 = theta_hat * r[0] + a[..., 1, 0] * d1 + a[..., 1, 1] * d2
        dtheta = -self.gamma * r[0] * (P[..., 0, 1] * d1 + P[..., 1, 1] * d2)
        if self.omega_min is not None:
            at_floor = (theta_hat >= -(self.omega_min**2)) & (dtheta > 0)
            dtheta = jnp.where(at_floor, 0.0, dtheta)
        if not self.normalized:
            return dr1, dr2, dtheta
        if m is None:
            raise ValueError("m (the power state) is required with normalized=True")
        assert self.lambda_m is not None and self.floor is not None  # set by __init__
        # Dividing by m > 0 keeps the sign, so the projection above needs no change.
        dm = -self.lambda_m * (m - r[0] * r[0] - r[1] * r[1] - self.floor)
        return dr1, dr2, jnp.divide(dtheta, m), dm

    # The identifier interface (`jaxfish._interfaces.AbstractIdentifier`).
    @property
    def num_frequencies(self) -> int:
        return 1

    @property
    def num_states(self) -> int:
        """`r_hat` (2), `theta_hat`, and `m` with the normalised law."""
        return 4 if self.normalized else 3

    @property
    def theta0_shape(self) -> tuple[int, ...]:
        return ()

    def default_theta0(self) -> float:
        return DEFAULT_THETA0

    def initial_state(self, r0, theta0, r_hat0) -> State:
        dtype = jnp.result_type(r0[0])
        theta0 = self.project(jnp.asarray(theta0, dtype))
        state = (jnp.asarray(r_hat0[0], dtype), jnp.asarray(r_hat0[1], dtype), theta0)
        if self.normalized:
            state = state + (self.initial_power(r0),)
        return state

    def precompute(self) -> Array:
        return self.P

    def state_derivative(self, state: State, r, cache) -> State:
        m = state[3] if self.normalized else None
        return self._law(state[:2], state[2], r, cache, m)

    def omegas(self, state: State) -> State:
        return (self.omega(state[2]),)

    def reference(self, state: State, r) -> Array:
        """The estimate `r_hat1` (the paper's design), or `r1` with `track_estimate=False`."""
        return state[0] if self.track_estimate else r[0]

    def observables(self, state: State) -> dict:
        return dict(r_hat=(state[0], state[1]), theta_hat=state[2])

    def tolerance_scales(self, amplitude, omegas) -> State:
        """`r_hat` with the amplitude `A`, `theta_hat` with `w0^2` (it converges to
        `-w0^2`), and `m` with `A^2` (a filtered signal power)."""
        amplitude = jnp.asarray(amplitude)
        w0 = jnp.asarray(omegas[0], amplitude.dtype)
        scales = (amplitude, amplitude, w0 * w0 + jnp.zeros_like(amplitude))
        if self.normalized:
            scales = scales + (amplitude * amplitude,)
        return scales

    # The identifier-only simulator's names (`jf.simulate_identifier`).
    def state_omega(self, y) -> Array:
        return self.omega(y[2])

"""Bad input raises ValueError/TypeError naming the argument, before any JAX work."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxfish as jf

NAN = float("nan")


@pytest.mark.parametrize(
    "kwargs,match",
    [
        (dict(tau=0.0), "tau must be > 0"),
        (dict(tau=-0.1), "tau must be > 0"),
        (dict(zeta=-0.01), "zeta must be >= 0"),
        (dict(k1=NAN), "k1 must be finite"),
        (dict(k4=float("inf")), "k4 must be finite"),
        (dict(tau=NAN), "tau must be finite"),
    ],
)
def test_tracking_model_values(kwargs, match):
    with pytest.raises(ValueError, match=match):
        jf.TrackingModel(**kwargs)


def test_tracking_model_types():
    with pytest.raises(TypeError, match="k2"):
        jf.TrackingModel(k2="fast")
    with pytest.raises(TypeError, match="k3"):
        jf.TrackingModel(k3=1 + 2j)
    with pytest.raises(TypeError, match="zeta"):
        jf.TrackingModel(zeta=True)
    with pytest.raises(ValueError, match="order"):
        jf.TrackingModel(pade_order=0)


@pytest.mark.parametrize(
    "kwargs,match",
    [
        (dict(Am=[[1.0, 0.0], [0.0, -1.0]]), "Am must be Hurwitz"),
        (dict(Am=[[0.0, 1.0], [-1.0, 0.0]]), "Am must be Hurwitz"),
        (dict(Am=[[-1.0, 0.0, 0.0]]), "Am must have shape"),
        (dict(Q=[[1.0, 0.5], [0.0, 1.0]]), "Q must be symmetric"),
        (dict(Q=[[1.0, 0.0], [0.0, -1.0]]), "Q must be positive definite"),
        (dict(Q=[[1.0, 2.0], [2.0, 1.0]]), "Q must be positive definite"),
        (dict(Q=np.eye(3)), "Q must have shape"),
        (dict(gamma=0.0), "gamma must be > 0"),
        (dict(gamma=NAN), "gamma must be finite"),
        (dict(omega_min=-1.0), "omega_min must be > 0"),
        (dict(Am=[[NAN, 1.0], [-4.0, -4.0]]), "Am must be finite"),
    ],
)
def test_identifier(kwargs, match):
    with pytest.raises(ValueError, match=match):
        jf.AdaptiveIdentifier(**kwargs)


def test_stimuli():
    with pytest.raises(ValueError, match="freq_hz must be > 0"):
        jf.Sine(0.0)
    with pytest.raises(ValueError, match="freq_hz must be > 0"):
        jf.Sine(-0.5)
    with pytest.raises(ValueError, match="amplitude must be nonzero"):
        jf.Sine(0.55, amplitude=0.0)
    with pytest.raises(ValueError, match="phase must be finite"):
        jf.Sine(0.55, phase=NAN)
    with pytest.raises(TypeError, match="freq_hz"):
        jf.Sine("0.55")
    with pytest.raises(ValueError, match="amplitudes must be nonzero"):
        jf.SumOfSines([0.1, 0.2], [0.0, 0.0])
    with pytest.raises(ValueError, match="same shape"):
        jf.SumOfSines([0.1, 0.2], [1.0, 1.0, 1.0])
    with pytest.raises(ValueError, match="freqs_hz must be > 0"):
        jf.SumOfSines([0.1, -0.2], [1.0, 1.0])
    with pytest.raises(ValueError, match="use jf.Sine"):
        jf.SumOfSines(0.1, 1.0)


def _args():
    return jf.TrackingModel(), jf.AdaptiveIdentifier(), jf.Sine(0.55)


@pytest.mark.parametrize(
    "kwargs,exc,match",
    [
        (dict(t1=0.0), ValueError, "t1 must be > 0"),
        (dict(t1=NAN), ValueError, "t1 must be finite"),
        (dict(t1=1.0, ts=[0.0, 0.5, 0.4]), ValueError, "ts must be strictly increasing"),
        (dict(t1=1.0, ts=[0.0, 2.0]), ValueError, "within"),
        (dict(t1=1.0, ts=np.zeros((2, 2))), ValueError, "ts must be a non-empty 1-D"),
        (dict(t1=1.0, theta0=NAN), ValueError, "theta0 must be finite"),
        (dict(t1=1.0, theta0=[1.0, 2.0]), ValueError, r"theta0 must have shape \(\)"),
        (dict(t1=1.0, r_hat0=(0.0, 0.0, 0.0)), ValueError, r"r_hat0 must have shape \(2,\)"),
        (dict(t1=1.0, x0=np.ones(5)), ValueError, r"x0 must have shape \(6,\)"),
        (dict(t1=1.0, r_hat0=(NAN, 0.0)), ValueError, "r_hat0 must be finite"),
    ],
)
def test_simulate_arguments(kwargs, exc, match):
    with pytest.raises(exc, match=match):
        jf.simulate(*_args(), **kwargs)


def _wrong_type(name, message):
    """The library's own message, or under the jaxtyping + beartype hook (which checks the
    annotation before the function runs) the hook's; both name the argument."""
    return pytest.raises(TypeError, match=rf"{message}|typechecking parameter '{name}'")


def test_simulate_module_types_and_batches():
    model, ident, stim = _args()
    with _wrong_type("identifier", "identifier must be a jf.AdaptiveIdentifier"):
        jf.simulate(model, model, stim, t1=1.0)
    with _wrong_type("stimulus", "stimulus must be"):
        jf.simulate(model, ident, 0.55, t1=1.0)
    with pytest.raises(ValueError, match="model has batch shape"):
        jf.simulate(jf.TrackingModel(k1=jnp.array([1.0, 2.0])), ident, stim, t1=1.0)


def test_linear_functions():
    model = jf.TrackingModel()
    with pytest.raises(ValueError, match="freq_hz must be > 0"):
        jf.frequency_response(model, [0.1, 0.0])
    with pytest.raises(ValueError, match="omega must be >= 0"):
        jf.spectral_abscissa(model, -1.0)
    with _wrong_type("model", "model must be a jf.TrackingModel"):
        jf.closed_loop_matrix(jf.AdaptiveIdentifier(), 1.0)


def test_checks_do_not_break_transformations():
    """Modules built from tracers skip value checks, so jit/vmap/grad work."""

    def sa(tau):
        return jf.spectral_abscissa(jf.TrackingModel(tau=tau), 3.0)

    taus = jnp.array([0.08, 0.1, 0.12])
    assert_shape = jax.vmap(sa)(taus).shape
    assert assert_shape == (3,)
    assert np.isfinite(float(jax.jit(sa)(0.1)))
    assert np.isfinite(
        float(
            jax.grad(lambda t: jnp.abs(jf.frequency_response(jf.TrackingModel(tau=t), 0.55)))(0.1)
        )
    )


def test_pade_order_has_an_upper_bound_everywhere_it_enters():
    """A huge order is refused at once (it would otherwise spend ever longer on factorials)
    wherever a Pade order is taken; the largest allowed order still builds."""
    from jaxfish._pade import MAX_ORDER

    fish = np.sin(np.linspace(0.0, 6.0, 2 * 50)).reshape(2, 50)
    data = jf.BodeData([0.1, 0.2], [1.0, 1.0], [0.0, 0.0])
    calls = {
        "TrackingModel": lambda k: jf.TrackingModel(pade_order=k),
        "PadeDelay": lambda k: jf.PadeDelay(0.1, k),
        "fit_imp": lambda k: jf.fit_imp(data, pade_order=k),
        "fit_time_domain": lambda k: jf.fit_time_domain(fish, fish, pade_order=k),
        "time_domain_cost": lambda k: jf.time_domain_cost(
            (3.0, 1.4, 2.3, 0.09), fish, fish, pade_order=k
        ),
    }
    for where, call in calls.items():
        with pytest.raises(ValueError, match=f"order must be <= {MAX_ORDER}"):
            call(10**9)
        with pytest.raises(ValueError, match=f"order must be <= {MAX_ORDER}"):
            call(MAX_ORDER + 1)
    assert jf.TrackingModel(pade_order=MAX_ORDER).num_states == 4 + MAX_ORDER

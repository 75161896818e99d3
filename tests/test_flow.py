import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.signal

from jaxmirror import savitzky_golay


def test_reproduces_polynomials_exactly_on_nonuniform_samples():
    rng = np.random.default_rng(0)
    taus = np.sort(rng.uniform(-1.0, 2.0, 40))
    coefficients = np.array([[0.3, -1.2, 0.5, 0.7], [2.0, 0.1, -0.4, 0.25]])  # two cubics, one per column
    values = np.stack([np.polyval(c, taus) for c in coefficients], axis=1)
    derivative = np.stack([np.polyval(np.polyder(c), taus) for c in coefficients], axis=1)
    smooth, flow = savitzky_golay(jnp.asarray(taus), jnp.asarray(values), window=9, order=3)
    np.testing.assert_allclose(smooth, values, atol=1e-11)
    np.testing.assert_allclose(flow, derivative, atol=1e-9)


@pytest.mark.parametrize(("window", "order"), [(7, 2), (15, 3), (21, 4)])
def test_uniform_samples_match_scipy_savgol(window, order):
    rng = np.random.default_rng(1)
    taus = 0.5 + 0.01 * np.arange(120)
    values = np.stack([np.sin(7 * taus), np.cos(3 * taus)], axis=1) + 0.01 * rng.standard_normal((120, 2))
    smooth, flow = savitzky_golay(jnp.asarray(taus), jnp.asarray(values), window=window, order=order)
    ref = scipy.signal.savgol_filter(values, window, order, axis=0, mode="interp")
    ref_d = scipy.signal.savgol_filter(values, window, order, deriv=1, delta=0.01, axis=0, mode="interp")
    np.testing.assert_allclose(smooth, ref, atol=1e-10)
    np.testing.assert_allclose(flow, ref_d, atol=1e-7)


def test_smoothing_reduces_derivative_noise_against_finite_differences():
    rng = np.random.default_rng(2)
    taus = np.linspace(0.0, 1.0, 400)
    clean = np.sin(4 * taus)
    noisy = clean + 1e-3 * rng.standard_normal(taus.shape)
    _, flow = savitzky_golay(jnp.asarray(taus), jnp.asarray(noisy), window=41, order=3)
    sg_error = np.sqrt(np.mean((np.asarray(flow) - 4 * np.cos(4 * taus)) ** 2))
    fd_error = np.sqrt(np.mean((np.gradient(noisy, taus) - 4 * np.cos(4 * taus)) ** 2))
    assert sg_error < fd_error / 10


def test_jit_vmap_and_gradient_are_consistent():
    taus = jnp.linspace(0.0, 1.0, 30)
    batch = jnp.stack([jnp.sin(taus * k) for k in (1.0, 2.0, 3.0)])[:, :, None]
    run = lambda v: savitzky_golay(taus, v, window=7, order=2)[1]
    np.testing.assert_allclose(jax.jit(jax.vmap(run))(batch), np.stack([run(v) for v in batch]), rtol=1e-12)
    # The filter is linear in the values: its gradient is the (constant) filter row, equal to a finite difference.
    g = jax.grad(lambda v: run(v)[4, 0])(batch[0])
    e = jnp.zeros_like(batch[0]).at[6, 0].set(1.0)
    np.testing.assert_allclose(g[6, 0], run(batch[0] + e)[4, 0] - run(batch[0])[4, 0], rtol=1e-9)


def test_bad_window_raises():
    taus = jnp.linspace(0.0, 1.0, 10)
    with pytest.raises(ValueError, match="window"):
        savitzky_golay(taus, taus, window=4, order=2)
    with pytest.raises(ValueError, match="window"):
        savitzky_golay(taus, taus, window=11, order=2)
    # a TypeError naming `values` where jaxtyping checks the annotation (as in the tests), else our ValueError
    with pytest.raises((ValueError, TypeError), match="values"):
        savitzky_golay(taus, taus[:5], window=5, order=2)

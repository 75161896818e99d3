"""The written-out Levenberg–Marquardt shared by the conic and rig fits, on problems with known minima."""

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest
import scipy.optimize

from jaxmirror._solvers import levenberg_marquardt


def _rosenbrock(u, a):
    # ½‖r‖² is Rosenbrock's function (a = 10): its minimum (1, 1) lies at the end of a curved valley
    return jnp.stack([a * (u[1] - u[0] ** 2), 1.0 - u[0]])


def _exponentials(u, t, y):
    # two decaying exponentials, the classic sloppy model (Transtrum and Sethna's example)
    return u[2] * jnp.exp(-u[0] * t) + u[3] * jnp.exp(-u[1] * t) - y


@pytest.mark.parametrize("geodesic", [False, True])
def test_rosenbrock_minimum(geodesic):
    u, result, steps = levenberg_marquardt(
        _rosenbrock, jnp.array([-1.2, 1.0]), (10.0,), rtol=1e-12, atol=1e-12, max_steps=500, geodesic=geodesic
    )
    assert result == optx.RESULTS.successful, result
    np.testing.assert_allclose(u, [1.0, 1.0], atol=1e-10)


def test_geodesic_acceleration_follows_curved_valleys():
    """Same minima as scipy's least_squares (an independent trust-region solver), in fewer steps with the
    acceleration than without, on Rosenbrock's valley and on a sum of two exponentials."""
    t = jnp.linspace(0.0, 4.0, 40)
    truth = jnp.array([0.7, 2.5, 1.0, 0.5])
    y = _exponentials(truth, t, 0.0) + 1e-3 * jnp.sin(7.0 * t)  # a non-zero residual
    problems = [
        (_rosenbrock, jnp.array([-1.2, 1.0]), (10.0,)),
        (_exponentials, jnp.array([2.0, 3.0, 0.5, 1.0]), (t, y)),
    ]
    for residuals, u0, args in problems:
        reference = scipy.optimize.least_squares(
            lambda v, residuals=residuals, args=args: np.asarray(residuals(jnp.asarray(v), *args)),
            np.asarray(u0),
            xtol=1e-15,
            ftol=1e-15,
            gtol=1e-15,
        ).x
        steps = {}
        for geodesic in (False, True):
            u, result, steps[geodesic] = levenberg_marquardt(
                residuals, u0, args, rtol=1e-12, atol=1e-12, max_steps=2000, geodesic=geodesic
            )
            assert result == optx.RESULTS.successful, (residuals.__name__, geodesic)
            np.testing.assert_allclose(u, reference, rtol=1e-7, err_msg=residuals.__name__)
        assert steps[True] < steps[False], (residuals.__name__, steps)


def test_geodesic_solution_is_differentiable():
    """The implicit derivative of the minimiser with respect to the data against central differences."""
    t = jnp.linspace(0.0, 4.0, 40)
    truth = jnp.array([0.7, 2.5, 1.0, 0.5])
    u0 = jnp.array([0.8, 2.2, 0.9, 0.6])

    @jax.jit
    def solve(scale):
        y = scale * _exponentials(truth, t, 0.0)
        return levenberg_marquardt(
            _exponentials, u0, (t, y), rtol=1e-13, atol=1e-13, max_steps=500, geodesic=True
        )[0]

    derivative = jax.jacfwd(solve)(1.0)
    h = 1e-5
    np.testing.assert_allclose(derivative, (solve(1.0 + h) - solve(1.0 - h)) / (2 * h), rtol=1e-6, atol=1e-8)

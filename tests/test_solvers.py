"""The written-out Levenberg–Marquardt shared by the conic and rig fits, on problems with known minima."""

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest
import scipy.optimize

from jaxmirror._solvers import (
    BlockArrow,
    _dogleg_step,
    _gauss_newton_step,
    block_arrow_jacobian,
    levenberg_marquardt,
)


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


def _circle(u, points):
    # points on a circle: each point's two residuals depend on its own angle u[j] and the shared centre and
    # radius u[-3:] (a block-arrow Jacobian)
    n = points.shape[0]
    theta, centre, radius = u[:n], u[n : n + 2], u[n + 2]
    on_circle = centre[None, :] + radius * jnp.stack([jnp.cos(theta), jnp.sin(theta)], axis=-1)
    return (on_circle - points).reshape(-1)


def _circle_problem(n=30, seed=0, noise=0.05):
    rng = np.random.default_rng(seed)
    theta = rng.uniform(0.0, 2.0, n)  # an arc: the centre and radius are correlated
    points = np.stack([1.0 + 2.0 * np.cos(theta), -0.5 + 2.0 * np.sin(theta)], -1)
    points = points + noise * rng.normal(size=(n, 2))
    u0 = jnp.concatenate([jnp.asarray(theta + 0.2 * rng.normal(size=n)), jnp.array([0.6, -0.2, 1.5])])
    return u0, jnp.asarray(points)


def _dense(own, shared):
    """The dense J of a `BlockArrow`."""
    n, q, s = shared.shape
    jacobian = np.zeros((n, q, n + s))
    jacobian[np.arange(n), :, np.arange(n)] = own
    jacobian[..., n:] = shared
    return jacobian.reshape(n * q, n + s)


def _block_arrow(rng, n, q, s):
    return rng.normal(size=(n, q)), rng.normal(size=(n, q, s)), rng.normal(size=(n, q))


def test_block_arrow_jacobian_is_the_dense_one():
    u0, points = _circle_problem()
    r, jacobian = block_arrow_jacobian(_circle, points.shape[0])(u0, points)
    assert isinstance(jacobian, BlockArrow)
    np.testing.assert_allclose(r.reshape(-1), _circle(u0, points), rtol=0, atol=0)
    np.testing.assert_allclose(
        _dense(jacobian.own, jacobian.shared), jax.jacfwd(_circle)(u0, points), rtol=1e-15, atol=1e-15
    )


def test_block_arrow_step_is_the_minimum_norm_least_squares_step():
    """The structured Gauss–Newton and dogleg steps against numpy's `lstsq` (an SVD of the dense J) and the
    dense dogleg: full rank; a zero own column; a shared direction not determined by any block (E w = 0);
    and one taken up by the own columns (a column of E equal to them), both rank-deficient."""
    rng = np.random.default_rng(0)
    full = _block_arrow(rng, 40, 4, 3)
    zero_own = (full[0].copy(), *full[1:])
    zero_own[0][7] = 0.0
    own, shared, r = _block_arrow(rng, 40, 4, 3)
    shared[..., 2] = shared[..., 0] - 2 * shared[..., 1]
    combination = (own, shared, r)
    own, shared, r = _block_arrow(rng, 40, 4, 3)
    shared[..., 1] = own
    along_own = (own, shared, r)
    for name, (own, shared, r) in {
        "full rank": full,
        "zero own column": zero_own,
        "E w = 0": combination,
        "E w in the own columns": along_own,
    }.items():
        dense = _dense(own, shared)
        rank = np.linalg.matrix_rank(dense)
        assert rank == dense.shape[1] - (name != "full rank"), name
        jacobian = BlockArrow(jnp.asarray(own), jnp.asarray(shared))
        r = jnp.asarray(r)
        grad = jnp.asarray(dense.T @ np.asarray(r).reshape(-1))
        step = _gauss_newton_step(jacobian, r, grad)
        reference = -np.linalg.lstsq(dense, np.asarray(r).reshape(-1), rcond=None)[0]
        np.testing.assert_allclose(step, reference, rtol=1e-10, atol=1e-12, err_msg=name)
        for size in (0.05, 0.5, 1.0):
            structured = _dogleg_step(jacobian, r, size)
            for got, want in zip(
                structured, _dogleg_step(jnp.asarray(dense), r.reshape(-1), size), strict=True
            ):
                np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-12, err_msg=f"{name}, size {size}")


@pytest.mark.parametrize("noise", [0.0, 0.05], ids=["noise-free", "noisy"])
def test_block_arrow_dogleg_is_the_dense_dogleg(noise):
    """The dogleg on a circle fit with the structured Jacobian against the dense dogleg and scipy's
    least_squares. Noise-free (zero residual at the minimum) the two doglegs take the same steps to the same
    point; noisy, the trust region ends where rounding in the cost ½‖r‖² (about eps of it) hides the
    remaining decrease, about √eps from the minimum: each solver stops at its own such point."""
    u0, points = _circle_problem(noise=noise)
    solve = lambda **kwargs: levenberg_marquardt(
        _circle, u0, (points,), rtol=1e-12, atol=1e-12, max_steps=200, dogleg=True, **kwargs
    )
    u_dense, result_dense, steps_dense = solve()
    u, result, steps = solve(value_and_jacobian=block_arrow_jacobian(_circle, points.shape[0]))
    assert result == result_dense == optx.RESULTS.successful
    reference = scipy.optimize.least_squares(
        lambda v: np.asarray(_circle(jnp.asarray(v), points)),
        np.asarray(u0),
        xtol=1e-15,
        ftol=1e-15,
        gtol=1e-15,
    ).x
    if noise == 0:
        assert steps == steps_dense
        np.testing.assert_allclose(u, u_dense, rtol=1e-13, atol=1e-14)
    np.testing.assert_allclose(u, u_dense, rtol=1e-8, atol=1e-8)
    np.testing.assert_allclose(u, reference, rtol=1e-8, atol=1e-8)

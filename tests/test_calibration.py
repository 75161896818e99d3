"""Calibration by gradient: noise-free recovery, the loss gradient and the solution's implicit gradient against
finite differences, the Cramér–Rao bound against a finite-difference Jacobian, sheet heights, bad input."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxmirror as jm

N_POINTS = 10  # as in test_conic_fit.py, so that both share forward_project's compilation


@pytest.fixture(scope="module")
def rig():
    camera, mirror = jm.rigs.rig("ellipsoid", off_axis=True)
    scene = jax.vmap(jm.rigs.segment())(jnp.linspace(0.0, 1.0, N_POINTS))
    pixels = jax.vmap(camera.metric_to_pixel)(jm.forward_project(camera, mirror, scene).image_points)
    init = jm.Conic(mirror.A * 1.05, mirror.B * 1.01, mirror.C * 0.99)
    return camera, mirror, scene, pixels, init


def _pixels(camera, conic, scene):
    return jax.vmap(camera.metric_to_pixel)(jm.forward_project(camera, conic, scene).image_points)


def test_noise_free_calibration_recovers_the_mirror(rig):
    camera, mirror, scene, pixels, init = rig
    calibration = jm.calibrate_conic(camera, pixels, scene, init=init)
    assert calibration.result == jm.FitResult.successful
    assert bool(jnp.all(calibration.relative_sd < 1e-6))
    truth = np.array([float(mirror.A), float(mirror.B), float(mirror.C)])
    np.testing.assert_allclose(calibration.parameters, truth, rtol=1e-8)
    assert float(calibration.rms_residual) < 1e-6


def test_loss_gradient_matches_finite_differences(rig):
    camera, mirror, scene, pixels, _ = rig
    noisy = pixels + 0.5 * jax.random.normal(jax.random.key(0), pixels.shape)

    def loss(abc):
        predicted = _pixels(camera, jm.Conic(abc[0], abc[1], abc[2]), scene)
        return jnp.sum((predicted - noisy) ** 2)

    abc = jnp.array([mirror.A * 1.02, mirror.B, mirror.C])
    gradient = jax.grad(loss)(abc)
    for k, h in enumerate((1e-6, 1e-7, 1e-9)):
        e = jnp.zeros(3).at[k].set(h)
        finite = (loss(abc + e) - loss(abc - e)) / (2 * h)
        np.testing.assert_allclose(gradient[k], finite, rtol=1e-5)


def test_implicit_gradient_of_the_estimate(rig):
    camera, mirror, scene, pixels, init = rig
    noisy = pixels + 0.5 * jax.random.normal(jax.random.key(1), pixels.shape)
    direction = jax.random.normal(jax.random.key(2), pixels.shape)
    estimate = lambda p: jm.calibrate_conic(camera, p, scene, init=init).parameters
    _, tangent = jax.jvp(estimate, (noisy,), (direction,))
    h = 1e-2
    finite = (estimate(noisy + h * direction) - estimate(noisy - h * direction)) / (2 * h)
    np.testing.assert_allclose(tangent, finite, rtol=1e-5)


def test_cramer_rao_bound_matches_a_finite_difference_jacobian(rig):
    camera, mirror, scene, _, _ = rig
    sigma = 0.5
    bound = jm.cramer_rao_bound(camera, mirror, scene, sigma)
    abc = np.array([float(mirror.A), float(mirror.B), float(mirror.C)])
    columns = []
    for k, h in enumerate((1e-6, 1e-7, 1e-9)):
        e = np.zeros(3)
        e[k] = h
        plus = _pixels(camera, jm.Conic(*(abc + e)), scene)
        minus = _pixels(camera, jm.Conic(*(abc - e)), scene)
        columns.append(np.asarray((plus - minus) / (2 * h)).reshape(-1))
    jacobian = np.stack(columns, axis=1)
    reference = sigma**2 * np.linalg.inv(jacobian.T @ jacobian)
    np.testing.assert_allclose(bound, reference, rtol=1e-4)


def test_one_curve_on_the_axis_is_poorly_determined(rig):
    """With the camera on the axis one curve hardly fixes the conic: the bound's standard deviation of A,
    from a finite-difference Jacobian written here, is several times A. The calibration of noisy pixels must
    not call that a success; off the axis the same data size calibrates with a small spread."""
    _, _, scene, _, _ = rig
    camera, mirror = jm.rigs.rig("ellipsoid", off_axis=False)
    clean = _pixels(camera, mirror, scene)
    abc = np.array([float(mirror.A), float(mirror.B), float(mirror.C)])
    columns = []
    for k, h in enumerate((1e-6, 1e-7, 1e-9)):
        e = np.zeros(3)
        e[k] = h
        plus, minus = (
            _pixels(camera, jm.Conic(*(abc + e)), scene),
            _pixels(camera, jm.Conic(*(abc - e)), scene),
        )
        columns.append(np.asarray((plus - minus) / (2 * h)).reshape(-1))
    jacobian = np.stack(columns, axis=1)
    sd = 0.5 * np.sqrt(np.diag(np.linalg.inv(jacobian.T @ jacobian))) / np.abs(abc)
    assert sd[0] > 1.0
    noisy = clean + 0.5 * jax.random.normal(jax.random.key(3), clean.shape)
    init = jm.Conic(mirror.A * 1.05, mirror.B * 1.01, mirror.C * 0.99)
    calibration = jm.calibrate_conic(camera, noisy, scene, init=init, throw=False)
    assert calibration.result in (jm.FitResult.poorly_determined, jm.FitResult.nonlinear_max_steps_reached)
    # the flag comes from the estimate's own covariance, which agrees with the bound in order of magnitude
    assert calibration.relative_sd[0] > 0.5


def test_sheet_height_and_surface_error():
    mirror = jm.rigs.mirror("hyperboloid")
    radii = jnp.linspace(0.0, 0.02, 9)
    heights = jm.sheet_height(mirror, radii)
    points = jnp.stack([radii, jnp.zeros_like(radii), heights], axis=1)
    np.testing.assert_allclose(jax.vmap(mirror.implicit)(points), 0.0, atol=1e-15)
    assert bool(jnp.all(jax.vmap(mirror.on_sheet)(points)))
    # the same hyperboloid raised by 3 µm: F(x1, x2, x3 − δ)
    delta = 3e-6
    A, B, C = mirror.A, mirror.B, mirror.C
    raised = jm.Conic(A, B - 2 * A * delta, C - A * delta**2 + B * delta)
    np.testing.assert_allclose(jm.surface_error(raised, mirror, radii), delta, rtol=1e-6)


def test_bad_input(rig):
    camera, mirror, scene, pixels, init = rig
    with pytest.raises(ValueError, match="fit_camera"):
        jm.calibrate_conic(camera, pixels, scene, init=init, fit_camera=("skew",))
    with pytest.raises(ValueError, match="residuals for 7 parameters"):
        jm.calibrate_conic(camera, pixels[:3], scene[:3], init=init, fit_camera=("centre", "focal_length"))


@pytest.fixture(scope="module")
def outlier_data():
    """One curve of 200 points at 0.5 px seen off the axis, and the same with +50 px on every 20th point."""
    camera, mirror = jm.rigs.rig("ellipsoid", off_axis=True)
    scene = jax.vmap(jm.rigs.segment())(jnp.linspace(0.0, 1.0, 200))
    noisy = _pixels(camera, mirror, scene) + 0.5 * jax.random.normal(jax.random.key(7), (200, 2))
    bad = np.zeros(200, bool)
    bad[::20] = True
    corrupted = noisy.at[bad, 0].add(50.0)
    init = jm.Conic(mirror.A * 1.05, mirror.B * 1.01, mirror.C * 0.99)
    return camera, scene, noisy, corrupted, bad, init


def test_gross_outliers_are_flagged_by_chi2_and_removed_by_a_robust_loss(outlier_data):
    """Least squares on 5 % gross outliers fails the χ² test against the stated noise (and is far off);
    the Cauchy loss recovers the clean fit, within a fraction of its standard deviation, and passes it."""
    camera, scene, noisy, corrupted, bad, init = outlier_data
    options = dict(init=init, noise=0.5, throw=False)
    clean = jm.calibrate_conic(camera, noisy, scene, **options)
    assert clean.result == jm.FitResult.successful and float(clean.chi2_p_value) > 1e-3
    sd = np.asarray(clean.relative_sd) * np.abs(np.asarray(clean.parameters))
    # the χ² of 400 − 3 degrees of freedom has a standard deviation of 28: the clean rms is 0.5 px ± 4 %
    assert 0.45 < float(clean.rms_residual) < 0.55
    plain = jm.calibrate_conic(camera, corrupted, scene, **options)
    assert plain.result == jm.FitResult.inconsistent_residuals
    assert float(plain.chi2_p_value) < 1e-100
    # With `throw` (the default) that fit raises, naming why; another `noise` reuses the compilation.
    with pytest.raises(eqx.EquinoxRuntimeError, match="too large for the stated pixel noise"):
        jm.calibrate_conic(camera, corrupted, scene, init=init, noise=0.6)
    assert np.max(np.abs(np.asarray(plain.parameters - clean.parameters)) / sd) > 3
    for loss in ("cauchy", "huber"):
        robust = jm.calibrate_conic(camera, corrupted, scene, loss=loss, loss_scale=1.5, **options)
        assert robust.result == jm.FitResult.successful, loss
        np.testing.assert_array_equal(robust.inliers, ~bad)
        error = np.abs(np.asarray(robust.parameters - clean.parameters)) / sd
        print(loss, error, float(robust.rms_residual), float(robust.chi2_p_value))
        assert error.max() < (0.2 if loss == "cauchy" else 1.0), loss
        assert 0.45 < float(robust.rms_residual) < 0.55


def test_statistics_leave_out_unseen_points(rig):
    """A scene point inside the mirror is never seen: the result says so, and the residual statistics of
    noise-free data stay at rounding level instead of taking the solver's leftover for that point."""
    camera, mirror, scene, pixels, init = rig
    hidden = scene.at[3].set(jnp.array([0.0, 0.0, float(mirror.centre)]))
    calibration = jm.calibrate_conic(camera, pixels, hidden, init=init, throw=False)
    assert calibration.result == jm.FitResult.not_visible
    assert not bool(calibration.visible[3]) and bool(jnp.all(jnp.delete(calibration.visible, 3)))
    assert float(calibration.rms_residual) < 1e-6
    np.testing.assert_array_equal(calibration.residuals[3], 0.0)
    assert bool(jnp.all(jnp.isfinite(calibration.covariance)))
    assert bool(jnp.all(calibration.relative_sd < 1e-6))

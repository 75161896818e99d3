"""Rig calibration: the conic fit's default starts on every rig family, the rig's geometry as differentiable
parameters, and `calibrate_rig` on a planar pattern of unknown pose seen in several views.

Data come from `forward_project` (an independent Newton solve of the reflection law); the truth is the rig
that generated them."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.linalg import block_diag

import jaxmirror as jm
from jaxmirror import rigs
from jaxmirror._rig_calibration import _blocked_singular_values


def _ring(radius, height, n=10, centre=(0.0, 0.0)):
    """n scene points on a wavy ring about the axis (not coplanar, not on one meridian)."""
    a = jnp.linspace(0, 2 * jnp.pi, n, endpoint=False) + 0.3
    return jnp.stack(
        [
            centre[0] + radius * jnp.cos(a),
            centre[1] + 0.8 * radius * jnp.sin(a),
            height + 0.01 * jnp.sin(3 * a),
        ],
        axis=1,
    )


def _start_family(name):
    """Rigs beyond `test_conic_fit`'s: the mirror farther from the camera than the scene points it shows."""
    off = name.endswith("off")
    if name.startswith("concave-ellipsoid"):
        # looking up into the upper cap of an ellipsoid from near its lower focus; the scene around the camera
        mirror = jm.Conic.ellipsoid(0.10, 0.06, 0.08, opening=-1)
        shift = (0.004, 0.003, 0.0) if off else (0.0, 0.0, -0.003)
        camera = rigs.camera(centre=mirror.foci[0] + jnp.array(shift))
        return camera, mirror, _ring(0.03, float(camera.centre[2]) + 0.05)
    if name.startswith("far-sphere"):
        # a small convex sphere 30 cm away, the scene 10 cm above the camera
        camera = rigs.camera(centre=(0.01, 0.005, 0.0) if off else (0.0, 0.0, 0.0))
        return camera, jm.Conic.sphere(0.35, 0.05), _ring(0.08, 0.10)
    # the camera inside an ellipsoid at its upper focus, looking down at its concave lower half
    camera, mirror, other_focus = rigs.central_rig("ellipsoid")
    return camera, mirror, _ring(0.02, float(other_focus[2]) + 0.02)


@pytest.mark.parametrize("name", ["concave-ellipsoid-off", "far-sphere-on", "inside"])
def test_default_starts_reach_mirrors_beyond_the_scene(name):
    """From its default starts `conic_from_points` recovers the mirror exactly where it lies 1.7–2.4× farther
    from the camera than the scene points (before the starts reached past the scene it ended at max_steps)."""
    camera, mirror, scene = _start_family(name)
    projection = jm.forward_project(camera, mirror, scene)
    assert bool(jnp.all(projection.ok))
    far = jnp.median(jnp.linalg.norm(projection.mirror_points - camera.centre[None, :], axis=1))
    assert far > 1.5 * jnp.median(jnp.linalg.norm(scene - camera.centre[None, :], axis=1))
    pixels = jax.vmap(camera.metric_to_pixel)(projection.image_points)
    fit = jm.conic_from_points(camera, pixels, scene, opening=mirror.opening)
    assert fit.result == jm.FitResult.successful
    # none of these mirrors is a paraboloid: A, B, C are all non-zero
    np.testing.assert_allclose(
        [fit.conic.A, fit.conic.B, fit.conic.C], [mirror.A, mirror.B, mirror.C], rtol=1e-8, atol=0
    )
    np.testing.assert_allclose(fit.mirror_points, projection.mirror_points, atol=1e-10)


# --- the rig's geometry as parameters -------------------------------------------------------------------


def test_rotation_matrix_against_scipy():
    """Rodrigues' formula against scipy's rotation vectors, including the Taylor branch near zero."""
    from scipy.spatial.transform import Rotation

    for omega in ([0.3, -0.2, 0.5], [1e-5, 2e-5, -1e-5], [0.0, 0.0, 0.0], [0.0, 2.5, 0.1]):
        np.testing.assert_allclose(
            jm.rotation_matrix(jnp.array(omega)), Rotation.from_rotvec(omega).as_matrix(), atol=1e-14
        )
    # finite derivatives at zero: d/dω (R e1) = [e1]×ᵀ ... i.e. the cross-product matrix
    jacobian = jax.jacfwd(lambda w: jm.rotation_matrix(w)[:, 0])(jnp.zeros(3))
    np.testing.assert_allclose(jacobian, [[0, 0, 0], [0, 0, 1], [0, -1, 0]], atol=1e-15)


def test_distortion_round_trip():
    """`undistort` inverts `distort` (fixed-point iteration), and zero coefficients leave pinhole pixels."""
    rig = rigs.tilted_rig("ellipsoid", distortion=(-0.08, 0.02))
    m = jnp.array([[1e-3, -2e-3], [3e-3, 2.5e-3], [0.0, 0.0], [-4e-3, 1e-3]])
    np.testing.assert_allclose(rig.undistort(rig.distort(m), iterations=40), m, atol=1e-15)
    plain = rigs.tilted_rig("ellipsoid")
    np.testing.assert_allclose(plain.distort(m), jax.vmap(plain.camera.metric_to_pixel)(m), atol=1e-9)


def test_rig_gradients_against_finite_differences():
    """∂pixels/∂(tilt, offset, height, focal length, principal point, distortion) through `Rig.project`
    (forward_project's implicit derivatives, the rotation, the lens) against central differences."""
    rig = rigs.tilted_rig("hyperboloid", tilt=(0.02, -0.01), offset=(0.003, 0.001), distortion=(-0.05, 0.01))
    scene = rigs.checkerboard(3, 2, 0.03) @ jm.rotation_matrix(jnp.array([1.2, 0.3, 0.0])).T
    scene = scene + jnp.array([[0.12, 0.02, 0.02]])

    def pixels(theta):
        r = eqx.tree_at(
            lambda r: (r.tilt, r.centre, r.focal_length, r.principal_point, r.distortion),
            rig,
            (theta[0:2], theta[2:5], theta[5], theta[6:8], theta[8:10]),
        )
        projection = r.project(scene)
        return projection.pixels.reshape(-1), projection.ok

    theta = jnp.concatenate(
        [rig.tilt, rig.centre, rig.focal_length[None], rig.principal_point, rig.distortion]
    )
    assert bool(jnp.all(pixels(theta)[1]))
    jacobian = jax.jacfwd(lambda t: pixels(t)[0])(theta)
    reverse = jax.jacrev(lambda t: pixels(t)[0])(theta)
    np.testing.assert_allclose(reverse, jacobian, rtol=1e-9, atol=1e-9)
    steps = jnp.array([1e-6, 1e-6, 1e-7, 1e-7, 1e-7, 1e-8, 1e-3, 1e-3, 1e-5, 1e-5])
    for i in range(theta.shape[0]):
        e = jnp.zeros_like(theta).at[i].set(steps[i])
        fd = (pixels(theta + e)[0] - pixels(theta - e)[0]) / (2 * steps[i])
        scale = float(jnp.max(jnp.abs(fd)))
        assert scale > 0
        np.testing.assert_allclose(jacobian[:, i], fd, atol=1e-5 * scale, err_msg=f"parameter {i}")


# --- calibrate_rig ----------------------------------------------------------------------------------------

_VIEWS = 6
_WITH_DISTORTION = ("conic", "tilt", "offset", "focal_length", "distortion")


def _observe(rig, poses, pattern):
    scene = jax.vmap(lambda r, t: pattern @ r.T + t[None, :])(poses.rotation, poses.translation)
    projection = rig.project(scene.reshape(-1, 3))
    return projection.pixels.reshape(_VIEWS, -1, 2), projection.ok.reshape(_VIEWS, -1)


def _truth(rig, names):
    values = {
        "A": rig.mirror.A,
        "B": rig.mirror.B,
        "C": rig.mirror.C,
        "t1": rig.tilt[0],
        "t2": rig.tilt[1],
        "c1": rig.centre[0],
        "c2": rig.centre[1],
        "c3": rig.centre[2],
        "f": rig.focal_length,
        "u0": rig.principal_point[0],
        "v0": rig.principal_point[1],
        "k1": rig.distortion[0],
        "k2": rig.distortion[1],
    }
    return jnp.stack([values[n] for n in names])


_FAMILIES = {
    # name: (mirror, tilt, offset)
    "ellipsoid-tilted-off-axis": ("ellipsoid", (0.02, -0.03), (0.003, -0.002)),
    "hyperboloid-tilted-off-axis": ("hyperboloid", (-0.04, 0.01), (0.005, 0.004)),
    "paraboloid-on-axis": ("paraboloid", (0.0, 0.0), (0.0, 0.0)),
    "ellipsoid-far-tilted": ("ellipsoid", (0.05, 0.0), (0.0, 0.003)),
}


@pytest.mark.parametrize("name", list(_FAMILIES))
def test_calibrate_rig_noise_free_recovers_every_parameter(name):
    """Noise-free pixels of a 9 × 6 checkerboard in 6 views of unknown pose: from the nominal (untilted,
    on-axis) rig and no poses, the conic, tilt, offset, focal length and every pose are recovered to 1e-8."""
    mirror, tilt, offset = _FAMILIES[name]
    truth = rigs.tilted_rig(mirror, tilt=tilt, offset=offset)
    pattern = rigs.checkerboard()
    poses = rigs.random_views(jax.random.key(1), _VIEWS)
    if name == "ellipsoid-far-tilted":
        # the pattern beyond the mirror's height, farther away: the mirror seen nearer than the scene
        poses = rigs.random_views(jax.random.key(2), _VIEWS, distance=(0.2, 0.3), height=(0.0, 0.15))
    pixels, visible = _observe(truth, poses, pattern)
    assert int(jnp.sum(visible)) > 0.8 * visible.size
    nominal = rigs.tilted_rig(mirror)
    fit = jm.calibrate_rig(nominal, pattern, pixels, visible, throw=False)
    assert fit.result == jm.FitResult.successful, fit.result
    truth_values = _truth(truth, fit.names)
    # relative to the value, or to 1 mm / 1 mrad for the zero ones
    np.testing.assert_allclose(fit.parameters, truth_values, rtol=1e-8, atol=1e-11, err_msg=str(fit.names))
    np.testing.assert_allclose(fit.poses.translation, poses.translation, rtol=0, atol=1e-10)
    np.testing.assert_allclose(fit.poses.rotation, poses.rotation, rtol=0, atol=1e-9)
    assert float(fit.rms_residual) < 1e-8
    assert bool(jnp.all(fit.used == visible))


def test_calibrate_rig_sphere_tilt_and_offset_is_rank_deficient():
    """A sphere is symmetric about every axis through its centre: tilt and offset are then one freedom, and
    calibrate_rig says so instead of returning an arbitrary split of them."""
    truth = rigs.tilted_rig("sphere", tilt=(0.02, 0.0), offset=(0.002, 0.0))
    pattern = rigs.checkerboard()
    poses = rigs.random_views(jax.random.key(1), _VIEWS)
    pixels, visible = _observe(truth, poses, pattern)
    fit = jm.calibrate_rig(rigs.tilted_rig("sphere"), pattern, pixels, visible, throw=False)
    assert fit.result == jm.FitResult.rank_deficient
    assert float(fit.condition_number) > 1e12


def test_calibrate_rig_with_distortion():
    """A lens with two-coefficient radial distortion: the conic, tilt, offset, focal length and (k1, k2)
    recovered to 1e-8 from the nominal, distortion-free rig."""
    truth = rigs.tilted_rig(
        "hyperboloid", tilt=(0.01, 0.03), offset=(0.004, -0.003), distortion=(-0.06, 0.015)
    )
    truth = eqx.tree_at(lambda r: r.focal_length, truth, jnp.array(8.1e-3))
    pattern = rigs.checkerboard()
    poses = rigs.random_views(jax.random.key(3), _VIEWS)
    pixels, visible = _observe(truth, poses, pattern)
    fit = jm.calibrate_rig(
        rigs.tilted_rig("hyperboloid"),
        pattern,
        pixels,
        visible,
        fit=_WITH_DISTORTION,
        max_relative_sd=jnp.full(10, 0.5),  # an array, as below: one compilation for both tests
        throw=False,
    )
    assert fit.result == jm.FitResult.successful, fit.result
    np.testing.assert_allclose(fit.parameters, _truth(truth, fit.names), rtol=1e-8, atol=1e-11)


def test_calibrate_rig_poorly_determined_covers_every_parameter():
    """`relative_sd` is every parameter's standard deviation over its scale (the estimate's magnitude, or
    the parameter's unit where that is larger: 1 rad, f, 1), and a parameter other than A, B, C whose
    relative standard deviation exceeds its threshold makes the fit `poorly_determined`, not `successful`
    (before, only A, B, C were checked)."""
    truth = rigs.tilted_rig(
        "hyperboloid", tilt=(0.01, 0.03), offset=(0.004, -0.003), distortion=(-0.06, 0.015)
    )
    pattern = rigs.checkerboard()
    poses = rigs.random_views(jax.random.key(3), _VIEWS)
    pixels, visible = _observe(truth, poses, pattern)
    noisy = pixels + 0.5 * jax.random.normal(jax.random.key(4), pixels.shape)
    fit_at = lambda thresholds: jm.calibrate_rig(
        rigs.tilted_rig("hyperboloid"),
        pattern,
        noisy,
        visible,
        fit=_WITH_DISTORTION,
        max_relative_sd=thresholds,
        throw=False,
    )
    fit = fit_at(jnp.full(10, 0.5))
    assert fit.result == jm.FitResult.successful, fit.result
    theta = np.asarray(fit.parameters)
    f0 = float(rigs.tilted_rig("hyperboloid").focal_length)
    units = {"t1": 1.0, "t2": 1.0, "f": f0, "k1": 1.0, "k2": 1.0}
    for i, name in enumerate(fit.names):
        if name in units:
            scale = max(abs(theta[i]), units[name])
            np.testing.assert_allclose(fit.relative_sd[i], fit.sd[i] / scale, rtol=1e-12, err_msg=name)
    relative = np.asarray(fit.relative_sd)
    for name in ("t2", "f", "k2"):
        # that one parameter's threshold just below its relative sd, every other far above its own
        i = fit.names.index(name)
        thresholds = jnp.full(10, 1e3).at[i].set(0.9 * relative[i])
        worse = fit_at(thresholds)
        assert worse.result == jm.FitResult.poorly_determined, (name, worse.result)
        np.testing.assert_allclose(worse.parameters, fit.parameters, rtol=1e-12)
        assert fit_at(thresholds.at[i].set(1.1 * relative[i])).result == jm.FitResult.successful


def _pose_jacobian_by_differences(truth, poses, pattern, names, step=1e-7):
    """The pixels' Jacobian in the rig parameters `names` and every view's pose (rotation vector about the
    truth, translation), by central differences of `Rig.project`: the brute-force Fisher information."""
    theta = _truth(truth, names)
    k = poses.translation.shape[0]

    @jax.jit
    def pixels(theta, pose_delta):
        values = dict(zip(names, theta, strict=True))
        rig = eqx.tree_at(
            lambda r: (r.mirror, r.tilt, r.centre, r.focal_length),
            truth,
            (
                jm.Conic(values["A"], values["B"], values["C"], opening=truth.mirror.opening),
                jnp.stack([values["t1"], values["t2"]]),
                jnp.stack([values["c1"], values["c2"], truth.centre[2]]),
                values["f"],
            ),
        )
        rotations = jax.vmap(lambda d, r: jm.rotation_matrix(d[:3]) @ r)(pose_delta, poses.rotation)
        moved = jm.Pose(rotations, poses.translation + pose_delta[:, 3:])
        return _observe(rig, moved, pattern)[0].reshape(-1)

    zero = jnp.zeros((k, 6))
    scales = jnp.maximum(jnp.abs(theta), 1e-3)
    columns = []
    for i in range(theta.shape[0]):
        e = jnp.zeros_like(theta).at[i].set(step * scales[i])
        columns.append((pixels(theta + e, zero) - pixels(theta - e, zero)) / (2 * e[i]))
    for j in range(6 * k):
        e = zero.reshape(-1).at[j].set(step).reshape(k, 6)
        columns.append((pixels(theta, e) - pixels(theta, -e)) / (2 * step))
    return jnp.stack(columns, axis=1)


def test_rig_cramer_rao_bound_against_finite_difference_fisher_information():
    """The bound (blocked: the rig's Schur complement over the poses) against the inverse of a brute-force
    Fisher information JᵀJ / σ², its Jacobian by central differences of the projection in every rig and pose
    parameter, inverted densely."""
    truth = rigs.tilted_rig("hyperboloid", tilt=(-0.04, 0.01), offset=(0.005, 0.004))
    pattern = rigs.checkerboard()
    poses = rigs.random_views(jax.random.key(1), _VIEWS)
    _, visible = _observe(truth, poses, pattern)
    assert int(jnp.sum(visible)) > 0.8 * visible.size
    sigma = 0.5
    bound, pose_variance = jm.rig_cramer_rao_bound(truth, pattern, poses, sigma, visible)
    names = ("A", "B", "C", "t1", "t2", "c1", "c2", "f")
    # the rows of the points seen (the others take no part in the bound)
    rows = np.repeat(np.asarray(visible).reshape(-1), 2)
    jacobian = np.asarray(_pose_jacobian_by_differences(truth, poses, pattern, names))[rows]
    inverse = np.linalg.inv(np.asarray(jacobian.T @ jacobian)) * sigma**2
    p = len(names)
    np.testing.assert_allclose(bound, inverse[:p, :p], rtol=1e-4, atol=0)
    np.testing.assert_allclose(pose_variance, np.diagonal(inverse)[p:].reshape(_VIEWS, 6), rtol=1e-4)


_TRIALS = 20


def test_calibrate_rig_spread_against_the_bound():
    """At 0.5 px, over 20 noise draws: the spread of every parameter within the sampling error of the
    Cramér–Rao bound's standard deviation, and each fit's own covariance close to the bound. A sample
    standard deviation of N draws has a relative standard error of 1/√(2(N − 1)); with 8 parameters tested at
    once the tolerance is Bonferroni's 2.73 of them (5 % family-wise), 0.44 for N = 20. (The experiment,
    `python -m experiments.rig_calibration --crb`, measures 30 trials on five rigs.)"""
    truth = rigs.tilted_rig("hyperboloid", tilt=(-0.04, 0.01), offset=(0.005, 0.004))
    pattern = rigs.checkerboard()
    poses = rigs.random_views(jax.random.key(1), _VIEWS)
    pixels, visible = _observe(truth, poses, pattern)
    nominal = rigs.tilted_rig("hyperboloid")
    estimates, sds = [], []
    for key in jax.random.split(jax.random.key(7), _TRIALS):
        noisy = pixels + 0.5 * jax.random.normal(key, pixels.shape)
        fit = jm.calibrate_rig(nominal, pattern, noisy, visible, throw=False)
        assert fit.result == jm.FitResult.successful, fit.result
        assert 0.4 < float(fit.rms_residual) < 0.6
        estimates.append(fit.parameters)
        sds.append(fit.sd)
    bound, _ = jm.rig_cramer_rao_bound(truth, pattern, poses, 0.5, visible)
    crb = np.sqrt(np.diagonal(bound))
    spread = np.std(np.asarray(estimates), axis=0, ddof=1)
    tolerance = 2.73 / np.sqrt(2 * (_TRIALS - 1))
    np.testing.assert_allclose(spread / crb, 1.0, atol=tolerance, err_msg=str(fit.names))
    # the covariance at each estimate, from its own residuals, estimates the same standard deviations
    np.testing.assert_allclose(np.mean(np.asarray(sds), axis=0), crb, rtol=0.1)


@pytest.mark.parametrize("views, rows, p", [(10, 108, 8), (3, 4, 8), (2, 20, 3)])
def test_blocked_singular_values_match_the_dense_svd(views, rows, p):
    """The condition number's blocked QR gives the dense J's singular values (numpy's SVD of the assembled J),
    also where J has fewer rows than columns (the surplus values zero)."""
    rng = np.random.default_rng(views + rows)
    rig_jacobian = rng.normal(size=(views, rows, p))
    pose_jacobian = rng.normal(size=(views, rows, 6)) * np.exp(3 * rng.normal(size=6))
    dense = np.concatenate([rig_jacobian.reshape(-1, p), block_diag(*pose_jacobian)], axis=1)
    expected = np.linalg.svd(dense, compute_uv=False)
    values = np.asarray(_blocked_singular_values(jnp.asarray(rig_jacobian), jnp.asarray(pose_jacobian)))
    assert values.shape == (p + 6 * views,)
    np.testing.assert_allclose(values[: expected.size], expected, rtol=1e-12, atol=1e-13 * expected[0])
    np.testing.assert_allclose(values[expected.size :], 0.0, atol=1e-13 * expected[0])


@pytest.fixture(scope="module")
def tilted_hyperboloid_views():
    """A hyperboloid tilted by (-0.04, 0.01) rad and offset by (5, 4) mm, seen in `_VIEWS` random views of the
    checkerboard at 0.5 px noise: the nominal (untilted) rig, the pattern, the noisy pixels, the visibility."""
    truth = rigs.tilted_rig("hyperboloid", tilt=(-0.04, 0.01), offset=(0.005, 0.004))
    pattern = rigs.checkerboard()
    pixels, visible = _observe(truth, rigs.random_views(jax.random.key(1), _VIEWS), pattern)
    noisy = pixels + 0.5 * jax.random.normal(jax.random.key(3), pixels.shape)
    return rigs.tilted_rig("hyperboloid"), pattern, noisy, visible


def test_estimate_derivatives_with_respect_to_the_pixels_match_finite_differences(tilted_hyperboloid_views):
    """The fitted parameters carry implicit derivatives with respect to the observed pixels (the implicit
    function theorem on `Jᵀr = 0`): their Jacobian by reverse mode (as `jax.grad` of a loss on the estimate
    forms it, from the forward rule), applied to a random direction of every observed pixel, against a central
    difference of two more fits along it."""
    nominal, pattern, noisy, visible = tilted_hyperboloid_views
    direction = jnp.where(visible[..., None], jax.random.normal(jax.random.key(5), noisy.shape), 0.0)
    fit = lambda px: jm.calibrate_rig(nominal, pattern, px, visible, throw=False).parameters

    def jacobian(px):
        parameters, pullback = jax.vjp(fit, px)
        return jax.vmap(pullback)(jnp.eye(parameters.shape[0]))[0]

    along = jnp.einsum("pknc,knc->p", jax.jit(jacobian)(noisy), direction)
    h = 1e-3  # pixels; the fits converge to 1e-10 of their unknowns' scale
    central = (fit(noisy + h * direction) - fit(noisy - h * direction)) / (2 * h)
    assert np.max(np.abs(np.asarray(central))) > 1e-4
    np.testing.assert_allclose(along, central, rtol=1e-6, atol=1e-6 * np.max(np.abs(np.asarray(central))))


def test_calibrate_rig_robust_loss_removes_gross_outliers(tilted_hyperboloid_views):
    """Every 20th observed corner moved by 40 px: least squares is pulled several standard deviations off the
    fit of the clean points alone; the Cauchy loss returns to it (within a fraction of a standard deviation)
    and the Huber loss nearly so, each flagging exactly the moved points as outliers, with the clean rms and
    standard deviations over its inliers."""
    nominal, pattern, noisy, visible = tilted_hyperboloid_views
    bad = np.zeros(visible.shape, bool)
    bad.reshape(-1)[::20] = True
    bad &= np.asarray(visible)
    corrupted = noisy.at[..., 0].add(jnp.where(bad, 40.0, 0.0))
    clean = jm.calibrate_rig(nominal, pattern, noisy, visible & ~bad)
    sd = np.asarray(clean.sd)
    plain = jm.calibrate_rig(nominal, pattern, corrupted, visible, throw=False)
    assert np.max(np.abs(np.asarray(plain.parameters - clean.parameters)) / sd) > 3
    # That fit's result is not successful, and with `throw` (the default) it raises, naming why.
    assert plain.result == jm.FitResult.poorly_determined
    with pytest.raises(eqx.EquinoxRuntimeError, match="exceeds `max_relative_sd`"):
        jm.calibrate_rig(nominal, pattern, corrupted, visible)
    for loss, tolerance in (("cauchy", 0.3), ("huber", 1.0)):
        robust = jm.calibrate_rig(nominal, pattern, corrupted, visible, loss=loss, loss_scale=1.5)
        np.testing.assert_array_equal(robust.inliers, np.asarray(robust.used) & ~bad)
        error = np.abs(np.asarray(robust.parameters - clean.parameters)) / sd
        assert error.max() < tolerance, (loss, error)
        assert 0.4 < float(robust.rms_residual) < 0.6, loss
        np.testing.assert_allclose(robust.sd, sd, rtol=0.1)
    with pytest.raises(ValueError, match="loss"):
        jm.calibrate_rig(nominal, pattern, noisy, visible, loss="l1")

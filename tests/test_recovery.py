import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxmirror as jm
from jaxmirror import rigs
from jaxmirror._recovery import _singular_values, _specular_rows, _specular_singular_values

# A misshaped argument raises our ValueError, or, where jaxtyping checks the annotations (as conftest.py
# arranges), its TypeError; both name the parameter.
_SHAPE_ERRORS = (ValueError, TypeError)

# Ground truth built backwards, independently of the recovery and of forward projection: pick an image curve,
# intersect its camera rays with the mirror, reflect them with the mirror's own normal (d − 2⟨d, n⟩n), and put
# the scene points some way along the reflected rays. The exact image flow is the derivative of the chosen
# image curve.
F = rigs.FOCAL_LENGTH


def image_curve(t):
    return F * jnp.stack([0.15 * jnp.cos(t) + 0.05, 0.2 * jnp.sin(t) - 0.03])


@eqx.filter_jit
def reflected_scene(camera, mirror, taus):
    def one(t):
        direction = camera.ray(image_curve(t))
        hit_t, hit = mirror.intersect(camera.centre, direction)
        x = camera.centre + hit_t * direction
        n = mirror.normal(x)
        reflected = direction - 2 * jnp.dot(direction, n) * n
        return x, x + (0.2 + 0.05 * jnp.sin(2 * t)) * reflected, hit

    x, scene, hit = jax.vmap(one)(taus)
    m = jax.vmap(image_curve)(taus)
    flow = jax.vmap(jax.jacfwd(image_curve))(taus)
    return x, scene, m, flow, hit


def recover(camera, taus, m, scene, x0, flow, method):
    return jm.recover_curve(camera, taus, m, scene, x0, method=method, image_flow=flow, pixels=False)


def max_relative_error(estimate, truth):
    return float(np.max(np.linalg.norm(estimate - truth, axis=1) / np.linalg.norm(truth, axis=1)))


# One sample count for every test, so each method compiles once.
TAUS = jnp.linspace(0.0, 2.0, 81)


@pytest.mark.parametrize("off_axis", [False, True], ids=["on-axis", "off-axis"])
@pytest.mark.parametrize("name", rigs.MIRRORS)
def test_specular_system_recovers_every_mirror_exactly(name, off_axis):
    camera, mirror = rigs.rig(name, off_axis=off_axis)
    x, scene, m, flow, hit = reflected_scene(camera, mirror, TAUS)
    assert bool(jnp.all(hit))
    for method in ("specular", "depth"):
        out = recover(camera, TAUS, m, scene, x[0], flow, method)
        assert max_relative_error(out.mirror_points, x) < 1e-8, method
        assert np.all(out.rank == 3)
        np.testing.assert_allclose(
            out.depths, np.linalg.norm(np.asarray(x) - np.asarray(camera.centre), axis=1), rtol=1e-8
        )


@pytest.mark.parametrize("steps", [2, 3])
def test_several_steps_per_interval_recover_exactly(steps):
    # Each interval's interior stages are interpolated, its ends read off the samples: a stage out of place
    # would show as an error of order of the interval, not of the interpolation's 1e-10.
    camera, mirror = rigs.rig("ellipsoid", off_axis=True)
    x, scene, m, flow, hit = reflected_scene(camera, mirror, TAUS)
    for method in ("specular", "depth"):
        out = jm.recover_curve(
            camera, TAUS, m, scene, x[0], method=method, image_flow=flow, pixels=False, steps=steps
        )
        assert max_relative_error(out.mirror_points, x) < 1e-8, method


def test_singular_values_match_lapack():
    # The diagnostics' one-sided Jacobi against numpy's SVD: random, rank-deficient (exactly, to rounding)
    # and badly scaled 6×3 matrices, and the corrected system along a recovered curve.
    rng = np.random.default_rng(3)
    random = rng.normal(size=(200, 6, 3))
    deficient = random.copy()
    deficient[:, :, 2] = deficient[:, :, 0] - 2.0 * deficient[:, :, 1]
    scaled = random * np.array([1e-6, 1.0, 1e5])[None, None, :]
    camera, mirror = rigs.rig("ellipsoid", off_axis=True)
    x, scene, m, flow, _ = reflected_scene(camera, mirror, TAUS)
    out = recover(camera, TAUS, m, scene, x[0], flow, "specular")
    centre, focal = camera.rotation.T @ camera.centre, camera.focal_length
    aligned = lambda v: v @ camera.rotation
    system = jax.vmap(lambda x, m, md, p: jm.specular_system(x, m, md, p, centre, focal)[0])
    along_curve = np.asarray(system(aligned(out.mirror_points), m, flow, aligned(scene)))
    for matrices in (random, deficient, scaled, along_curve):
        expected = np.linalg.svd(matrices, compute_uv=False)
        found = np.asarray(_singular_values(jnp.asarray(matrices)))
        np.testing.assert_allclose(found, expected, rtol=0, atol=5e-15 * float(np.max(expected)))
    np.testing.assert_allclose(out.singular_values, np.linalg.svd(along_curve, compute_uv=False), rtol=1e-13)


def test_closed_form_singular_values_match_lapack_up_to_grazing():
    # The corrected system's singular values in closed form (the diagnostics of "specular" and "depth")
    # against numpy's SVD, at random image points and flows, mirror points on their rays, and scene points
    # whose reflected ray is swung towards the grazing one (the scene point straight on along the camera ray,
    # N ⊥ Vr): the smallest singular value goes to zero with the angle, and must stay exact to a few ulps of
    # the largest, as LAPACK's.
    rng = np.random.default_rng(5)
    count = 400
    centre = np.array([0.01, -0.02, 0.0])
    m = F * rng.uniform(-0.6, 0.6, size=(count, 2))
    m_dot = F * rng.normal(size=(count, 2))
    m_dot[:4] = 0.0  # a stationary image point: no V̇r
    rays = np.concatenate([m, np.full((count, 1), F)], axis=1)
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    x = centre + rng.uniform(0.05, 0.5, size=(count, 1)) * rays
    angle = 10.0 ** rng.uniform(-12, 0, size=count)
    side = np.cross(rays, rng.normal(size=(count, 3)))
    side /= np.linalg.norm(side, axis=1, keepdims=True)
    scene = x + rng.uniform(0.1, 1.0, size=(count, 1)) * (
        np.cos(angle)[:, None] * rays + np.sin(angle)[:, None] * side
    )
    split = lambda a: tuple(jnp.asarray(a[:, k]) for k in range(a.shape[1]))
    rows, ray, cosine = _specular_rows(split(m), split(m_dot), split(scene), split(x), tuple(centre), F)
    found = np.stack(_specular_singular_values(rows, ray), axis=1)
    # Against the SVD of the same four rows, at every angle; the normal itself is computed with cancellation
    # near grazing (its direction to ~ε/angle), differently from `specular_system`'s ...
    four = np.stack([np.stack(row, axis=1) for row in rows], axis=1)
    expected = np.linalg.svd(four, compute_uv=False)
    np.testing.assert_allclose(found, expected, rtol=0, atol=5e-15 * float(np.max(expected)))
    assert np.min(found[:, 2]) < 1e-9 and np.all(np.diff(found, axis=1) <= 0)
    # ... against which, away from grazing, all three agree to working precision relative to each.
    system = jax.vmap(lambda *a: jm.specular_system(*a, jnp.asarray(centre), F)[0])
    wide = angle > 0.1
    six = np.asarray(system(x[wide], m[wide], m_dot[wide], scene[wide]))
    np.testing.assert_allclose(found[wide], np.linalg.svd(six, compute_uv=False), rtol=1e-12)


def test_paper_system_has_rank_two_and_drifts_along_the_rays():
    camera, mirror = rigs.rig("ellipsoid", off_axis=True)
    x, scene, m, flow, _ = reflected_scene(camera, mirror, TAUS)
    out = recover(camera, TAUS, m, scene, x[0], flow, "paper")
    sv = np.asarray(out.singular_values)
    # The third singular value of the paper's A is zero to rounding at every sample.
    assert np.all(sv[:, 2] < 1e-14 * sv[:, 0])
    assert np.all(out.rank == 2)
    # The depth along the ray is wrong ...
    assert max_relative_error(out.mirror_points, x) > 1e-3
    # ... but the recovered points stay on the right camera rays: they reproject onto the image curve.
    reprojected = jax.vmap(camera.project)(out.mirror_points)
    np.testing.assert_allclose(reprojected, m, rtol=0, atol=1e-8 * F)


def test_rotated_camera_gives_the_same_accuracy():
    angle = 0.1
    rotation = np.array([[1, 0, 0], [0, np.cos(angle), -np.sin(angle)], [0, np.sin(angle), np.cos(angle)]])
    camera = jm.Camera(focal_length=F, centre=rigs.OFF_AXIS_CENTRE, rotation=rotation)
    mirror = rigs.mirror("hyperboloid")
    x, scene, m, flow, hit = reflected_scene(camera, mirror, TAUS)
    assert bool(jnp.all(hit))
    out = recover(camera, TAUS, m, scene, x[0], flow, "specular")
    assert max_relative_error(out.mirror_points, x) < 1e-8


def test_square_through_project_curve_and_recover_path():
    camera, mirror = rigs.rig("ellipsoid", off_axis=True)
    vertices = rigs.square().vertices
    taus = jnp.linspace(0.0, 1.0, TAUS.shape[0])
    sides = jax.vmap(lambda a, b: jm.project_curve(camera, mirror, jm.LineSegment(a, b), taus))(
        vertices, jnp.roll(vertices, -1, axis=0)
    )
    assert bool(jnp.all(sides.ok))
    pixels = jax.vmap(jax.vmap(camera.metric_to_pixel))(sides.image_points)
    pieces = [
        (taus, pixels[k], sides.scene_points[k], sides.image_flow[k] / camera.pixel_pitch) for k in range(4)
    ]
    truth = list(sides.mirror_points)
    recovered = jm.recover_path(camera, pieces, truth[0][0], method="specular")
    for out, x in zip(recovered, truth, strict=True):
        assert max_relative_error(out.mirror_points, x) < 1e-8
    # Option (c): the start from the conic fitted to three points of the first side is the true start.
    fit = jm.conic_start(camera, pieces[0][1], pieces[0][2])
    assert bool(fit.hit) and fit.fit.result == jm.FitResult.successful
    np.testing.assert_allclose(fit.start, truth[0][0], rtol=1e-8)
    # The paper's system on the same square: the figure the experiment reports is well above rounding.
    paper = jm.recover_path(camera, pieces, truth[0][0], method="paper")
    assert max(max_relative_error(out.mirror_points, x) for out, x in zip(paper, truth, strict=True)) > 1e-3


def test_estimated_flow_from_pixels():
    camera, mirror = rigs.rig("sphere", off_axis=True)
    x, scene, m, _, _ = reflected_scene(camera, mirror, TAUS)
    pixels = jax.vmap(camera.metric_to_pixel)(m)
    out = jm.recover_curve(camera, TAUS, pixels, scene, x[0], flow_window=9, flow_order=4)
    assert max_relative_error(out.mirror_points, x) < 1e-6


def test_vmap_over_100_curves_equals_one_by_one():
    camera, mirror = rigs.rig("paraboloid", off_axis=True)
    taus = TAUS
    x, scene, m, flow, _ = reflected_scene(camera, mirror, taus)
    # 100 curves: the scene points moved along their reflected rays by different amounts (same image curve).
    scales = jnp.linspace(0.5, 2.0, 100)
    scenes = x[None] + scales[:, None, None] * (scene - x)[None]
    starts = x[None, 0] * (1.0 + 0.01 * jnp.sin(jnp.arange(100.0)))[:, None]
    batched = jax.vmap(lambda s, x0: recover(camera, taus, m, s, x0, flow, "specular").mirror_points)(
        scenes, starts
    )
    single = np.stack(
        [
            recover(camera, taus, m, s, x0, flow, "specular").mirror_points
            for s, x0 in zip(scenes, starts, strict=True)
        ]
    )
    np.testing.assert_allclose(batched, single, rtol=1e-12, atol=1e-15)


def test_gradient_with_respect_to_start_matches_finite_differences():
    method = "specular"
    camera, mirror = rigs.rig("ellipsoid", off_axis=True)
    taus = TAUS
    x, scene, m, flow, _ = reflected_scene(camera, mirror, taus)
    loss = eqx.filter_jit(
        lambda x0, f: (
            jnp.sum(
                recover(camera, taus, m, scene, x0, flow, method).mirror_points[-1]
                * jnp.array([1.0, -2.0, 0.5])
            )
            * f
        )
    )
    g = jax.grad(loss)(x[0], 1.0)
    assert np.all(np.isfinite(g))
    eps = 1e-7
    for i in range(3):
        e = jnp.zeros(3).at[i].set(eps)
        fd = (loss(x[0] + e, 1.0) - loss(x[0] - e, 1.0)) / (2 * eps)
        np.testing.assert_allclose(g[i], fd, rtol=1e-5, atol=1e-9)


def test_closed_contour_converges_from_ten_percent_off():
    camera, mirror = rigs.rig("hyperboloid", off_axis=True)
    taus = jnp.linspace(0.0, 2 * jnp.pi, TAUS.shape[0])
    x, scene, m, flow, _ = reflected_scene(camera, mirror, taus)
    true_depth = float(jnp.linalg.norm(x[0] - camera.centre))
    pieces = [(taus, m, scene, flow)]
    found = jm.closed_contour_start(camera, pieces, 1.1 * true_depth, method="depth", pixels=False)
    assert found.result == jm.ContourResult.successful, found.result
    assert abs(float(found.depth) / true_depth - 1) < 1e-4
    np.testing.assert_allclose(found.start, x[0], rtol=1e-4)
    assert 0 < float(found.sensitivity) < 1
    # The paper's system closes at every depth: it cannot say where the contour starts, and says so.
    paper = jm.closed_contour_start(
        camera, pieces, 1.1 * true_depth, method="paper", pixels=False, max_steps=10, throw=False
    )
    assert paper.result != jm.ContourResult.successful
    assert float(paper.sensitivity) < 1e-6


def test_bad_input_names_the_parameter():
    camera, _ = rigs.rig("sphere")
    taus = jnp.linspace(0.0, 1.0, 10)
    good = (camera, taus, jnp.zeros((10, 2)), jnp.ones((10, 3)), jnp.ones(3))
    with pytest.raises(ValueError, match="method"):
        jm.recover_curve(*good, method="rk45")
    with pytest.raises(_SHAPE_ERRORS, match="image_points"):
        jm.recover_curve(camera, taus, jnp.zeros((9, 2)), *good[3:])
    with pytest.raises(_SHAPE_ERRORS, match="x0"):
        jm.recover_curve(*good[:4], jnp.ones(2))
    with pytest.raises(_SHAPE_ERRORS, match="taus"):
        jm.recover_curve(camera, taus[:3], jnp.zeros((3, 2)), jnp.ones((3, 3)), jnp.ones(3))


def test_non_finite_input_is_flagged_and_out_of_results_and_gradients():
    """A NaN pixel (flow estimated), a NaN scene point or a NaN start: the samples that depend on it are not
    valid, the result says why, every field is finite, the valid samples are those of the clean recovery
    bit for bit, and the gradient of a loss masked by `valid` is the clean one's with the same mask."""
    camera, mirror = rigs.rig("sphere", off_axis=True)
    x, scene, m, _, _ = reflected_scene(camera, mirror, TAUS)
    pixels = np.asarray(jax.vmap(camera.metric_to_pixel)(m))
    weights = np.random.default_rng(2).normal(size=(TAUS.shape[0], 3))
    window, bad = 9, 40

    def run(pixels, scene, x0):
        return jm.recover_curve(camera, TAUS, pixels, scene, x0, flow_window=window)

    def loss(x0, pixels, scene, mask):
        out = run(pixels, scene, x0)
        return jnp.sum(jnp.where(mask[:, None], out.mirror_points, 0.0) * weights)

    clean = run(pixels, scene, x[0])
    assert clean.result == jm.RecoveryResult.successful and bool(jnp.all(clean.valid))
    nan_pixel = pixels.copy()
    nan_pixel[bad, 0] = np.nan
    nan_scene = np.asarray(scene).copy()
    nan_scene[bad, 2] = np.inf
    # The last valid sample: the cubic stencil reads two samples ahead, the flow window 4 more for pixels.
    for data, first_invalid in (((nan_pixel, scene), bad - 2 - window // 2), ((pixels, nan_scene), bad - 2)):
        out = run(*data, x[0])
        assert out.result == jm.RecoveryResult.non_finite_input
        np.testing.assert_array_equal(out.valid, np.arange(TAUS.shape[0]) < first_invalid)
        for field in (out.mirror_points, out.depths, out.singular_values, out.reflection_cosine):
            assert bool(jnp.all(jnp.isfinite(field)))
        np.testing.assert_array_equal(out.mirror_points[:first_invalid], clean.mirror_points[:first_invalid])
        g = jax.grad(loss)(x[0], *data, out.valid)
        reference = jax.grad(loss)(x[0], pixels, scene, out.valid)
        assert bool(jnp.all(jnp.isfinite(g)))
        np.testing.assert_allclose(g, reference, rtol=1e-12)
    start = run(pixels, scene, jnp.full(3, jnp.nan))
    assert start.result == jm.RecoveryResult.non_finite_input and not bool(jnp.any(start.valid))
    assert bool(jnp.all(jnp.isfinite(start.mirror_points)))
    # recover_path: a piece that ends invalid makes every later piece invalid.
    pieces = [(TAUS, nan_pixel, scene, None), (TAUS, pixels, scene, None)]
    first, second = jm.recover_path(camera, pieces, x[0], flow_window=window)
    assert not bool(first.valid[-1]) and not bool(jnp.any(second.valid))
    # A NaN τ fails the strictly-increasing check.
    taus = np.asarray(TAUS).copy()
    taus[10] = np.nan
    with pytest.raises(Exception, match="finite and strictly increasing"):
        jm.recover_curve(camera, taus, pixels, scene, x[0], flow_window=window)

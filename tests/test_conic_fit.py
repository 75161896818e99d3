"""The conic from scene points: noise-free recovery, convergence from perturbed starts, the paper's singular
9×9 system, implicit gradients, degenerate input. Data come from `forward_project` (an independent Newton
solve of the reflection law) on the rigs of `jaxmirror.rigs`; the truth is the rig's conic."""

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx
import pytest

import jaxmirror as jm

# A misshaped argument raises our ValueError, or, where jaxtyping checks the annotations (as conftest.py
# arranges), its TypeError; both name the parameter.
_SHAPE_ERRORS = (ValueError, TypeError)

N_POINTS = 10


@functools.cache
def _data(name: str, off_axis: bool, n: int = N_POINTS):
    camera, mirror = jm.rigs.rig(name, off_axis=off_axis)
    scene = jax.vmap(jm.rigs.segment())(jnp.linspace(0.0, 1.0, n))
    projection = jm.forward_project(camera, mirror, scene)
    assert bool(jnp.all(projection.ok))
    pixels = jax.vmap(camera.metric_to_pixel)(projection.image_points)
    return camera, mirror, pixels, scene, projection


def _abc(conic):
    return jnp.stack([conic.A, conic.B, conic.C])


def _relative_errors(conic, mirror):
    errors = []
    for name in ("A", "B", "C"):
        true, est = float(getattr(mirror, name)), np.asarray(getattr(conic, name))
        # A paraboloid's A is zero: compare it absolutely (A is dimensionless).
        errors.append(np.abs(est - true) / (abs(true) if true != 0 else 1.0))
    return np.max(np.stack(errors), axis=0)


@pytest.mark.parametrize("off_axis", [False, True], ids=["on-axis", "off-axis"])
@pytest.mark.parametrize("name", ["ellipsoid", "hyperboloid", "paraboloid", "sphere"])
def test_noise_free_recovery(name, off_axis):
    camera, mirror, pixels, scene, projection = _data(name, off_axis)
    fit = jm.conic_from_points(camera, pixels, scene, opening=mirror.opening)
    assert fit.result == jm.FitResult.successful
    assert _relative_errors(fit.conic, mirror) < 1e-8
    np.testing.assert_allclose(fit.mirror_points, projection.mirror_points, atol=1e-10)
    # the fitted conic's own ray intersection gives the RK4 recovery the same start
    start, hit = jm.conic_initial_point(camera, fit.conic, pixels[0])
    assert bool(hit)
    np.testing.assert_allclose(start, projection.mirror_points[0], atol=1e-10)


def _perturbed_inits(mirror, count, seed):
    factors = 1 + np.random.default_rng(seed).uniform(-0.2, 0.2, (count, 3))
    make = lambda a, b, c: jm.Conic(a, b, c, opening=mirror.opening)
    return eqx.filter_vmap(make)(mirror.A * factors[:, 0], mirror.B * factors[:, 1], mirror.C * factors[:, 2])


@functools.cache
def _perturbed_fits(name, off_axis):
    camera, mirror, pixels, scene, _ = _data(name, off_axis)
    inits = _perturbed_inits(mirror, 100, seed=1)
    fits = eqx.filter_vmap(
        lambda init: jm.conic_from_points(camera, pixels, scene, init=init, starts=0, throw=False)
    )(inits)
    return inits, fits


@pytest.mark.parametrize(
    "name, off_axis, minimum",
    [("ellipsoid", True, 95), ("hyperboloid", True, 95), ("ellipsoid", False, 60)],
    ids=["ellipsoid-off-axis", "hyperboloid-off-axis", "ellipsoid-on-axis"],
)
def test_perturbed_starts(name, off_axis, minimum):
    """A, B and C each perturbed by up to ±20 %, one local fit from each (`starts=0`).

    Off the axis at least 95 of 100 converge to the truth. On the axis the problem is badly conditioned (every
    reflection lies in the meridional plane of its ray, so each point fixes one angle instead of two) and
    fewer do (about 75 in 100 measured); but a start that does not converge says so.
    """
    _, mirror, _, _, _ = _data(name, off_axis)
    _, fits = _perturbed_fits(name, off_axis)
    correct = _relative_errors(fits.conic, mirror) < 1e-8
    successful = np.asarray(fits.result == jm.FitResult.successful)
    assert correct.sum() >= minimum
    assert not np.any(successful & ~correct), "a fit reported success with a wrong conic"


def test_literal_system_is_singular():
    camera, mirror, pixels, scene, _ = _data("ellipsoid", True)
    index = np.array([0, 4, 9])
    init = jm.Conic(mirror.A * 1.02, mirror.B * 1.01, mirror.C * 1.03)
    fit = jm.conic_from_three_points(camera, pixels[index], scene[index], init=init, starts=0)
    s = np.asarray(fit.singular_values)
    assert s.shape == (9,)
    assert s[-1] < 1e-12 * s[0] and s[-2] > 1e-6 * s[0]  # rank exactly 8
    assert fit.result == jm.FitResult.rank_deficient
    # the nine equations themselves are solved: x_j on the mirror's normals, checked against the reflection
    # law written out here
    x, alphas = np.asarray(fit.mirror_points), np.asarray(fit.alphas)
    normals = np.stack([2 * x[:, 0], 2 * x[:, 1], 2 * float(fit.conic.A) * x[:, 2] + float(fit.conic.B)], 1)
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    rays = (x - np.asarray(camera.centre)) / np.linalg.norm(x - np.asarray(camera.centre), axis=1)[:, None]
    reflected = rays - 2 * np.sum(normals * rays, 1)[:, None] * normals
    np.testing.assert_allclose(alphas[:, None] * (x - np.asarray(scene[index])), reflected, atol=1e-9)


def test_implicit_gradient_matches_finite_differences():
    camera, mirror, pixels, scene, _ = _data("ellipsoid", True)
    noisy = pixels + 0.5 * jax.random.normal(jax.random.key(0), pixels.shape)
    direction = jax.random.normal(jax.random.key(1), pixels.shape)

    def fitted(p):
        fit = jm.conic_from_points(camera, p, scene, init=mirror, starts=0)
        return jnp.stack([fit.conic.A, fit.conic.B, fit.conic.C])

    _, tangent = jax.jvp(fitted, (noisy,), (direction,))
    # the fit's own tolerance (1e-10) limits how small a step is meaningful
    h = 1e-2
    finite = (fitted(noisy + h * direction) - fitted(noisy - h * direction)) / (2 * h)
    np.testing.assert_allclose(tangent, finite, rtol=1e-5, atol=1e-12)


def test_vmap_matches_single_fits():
    camera, mirror, pixels, scene, _ = _data("hyperboloid", True)
    noisy = pixels + 0.3 * jax.random.normal(jax.random.key(2), pixels.shape)
    # as many starts as in test_perturbed_starts, so that the vmapped fit's compilation is shared
    inits = _perturbed_inits(mirror, 100, seed=3)
    fits = eqx.filter_vmap(
        lambda init: jm.conic_from_points(camera, noisy, scene, init=init, starts=0, throw=False)
    )(inits)
    for k in range(2):
        init = jax.tree.map(lambda a, k=k: a[k], inits)
        single = jm.conic_from_points(camera, noisy, scene, init=init, starts=0)
        assert single.result == jm.FitResult.successful
        np.testing.assert_allclose(_abc(fits.conic)[:, k], _abc(single.conic), rtol=1e-7)


def test_coincident_points_are_rank_deficient():
    """Ten copies of one point: one reflection cannot fix three conic parameters."""
    camera, mirror, pixels, scene, _ = _data("ellipsoid", True)
    same = lambda a: jnp.broadcast_to(a[3], a.shape)
    fit = jm.conic_from_points(camera, same(pixels), same(scene), init=mirror, starts=0, throw=False)
    assert fit.result == jm.FitResult.rank_deficient


def test_too_few_points_raise():
    camera, mirror, pixels, scene, _ = _data("ellipsoid", True)
    with pytest.raises(ValueError, match="at least 2 points"):
        jm.conic_from_points(camera, pixels[:1], scene[:1])
    with pytest.raises(ValueError, match="exactly 3 points"):
        jm.conic_from_three_points(camera, pixels[:4], scene[:4])
    with pytest.raises(_SHAPE_ERRORS, match="scene_points"):
        jm.conic_from_points(camera, pixels, scene[:5])


def test_scene_points_behind_the_mirror_are_not_a_success():
    """Each scene point mirrored through its tangent plane: a reflection nobody could see."""
    camera, mirror, pixels, scene, projection = _data("ellipsoid", True)
    x = projection.mirror_points
    normals = jax.vmap(mirror.normal)(x)
    behind = scene - 2 * jnp.sum((scene - x) * normals, axis=1, keepdims=True) * normals
    fit = jm.conic_from_points(camera, pixels, behind, init=mirror, starts=0, throw=False)
    assert fit.result != jm.FitResult.successful


def test_non_finite_points_are_reported_and_left_out():
    """A NaN pixel or an infinite scene point: the result says so (and throw= raises it), the conic stays
    finite, and it is the fit of the other points, which, the data being noise-free, is the true mirror."""
    camera, mirror, pixels, scene, _ = _data("ellipsoid", True)
    for data in ((pixels.at[4, 1].set(jnp.nan), scene), (pixels, scene.at[7, 0].set(jnp.inf))):
        fit = jm.conic_from_points(camera, *data, init=mirror, starts=0, throw=False)
        assert fit.result == jm.FitResult.non_finite_input
        assert bool(jnp.all(jnp.isfinite(_abc(fit.conic)))) and bool(jnp.all(jnp.isfinite(fit.mirror_points)))
        np.testing.assert_allclose(_abc(fit.conic), _abc(mirror), rtol=1e-7)
    with pytest.raises(Exception, match="NaN or infinite"):
        jm.conic_from_points(camera, pixels.at[4, 1].set(jnp.nan), scene, init=mirror, starts=0)


def test_init_must_be_a_conic():
    camera, mirror, pixels, scene, _ = _data("ellipsoid", True)
    with pytest.raises(_SHAPE_ERRORS, match="init"):
        jm.conic_from_points(camera, pixels, scene, init=(mirror.A, mirror.B, mirror.C))


@pytest.mark.parametrize("name", ["ellipsoid", "hyperboloid"])
def test_block_arrow_dogleg_matches_optimistix(name):
    """The default dogleg, which steps through the Jacobian's block-arrow structure, against optimistix's own
    dogleg with a dense SVD solve (through `optx.least_squares`, as an RMS norm makes it), from the same start
    on noisy data off the axis: the same estimate (both stop within about √eps of the minimum, where rounding
    in the cost hides what is left)."""
    camera, mirror, pixels, scene, _ = _data(name, True)
    noisy = pixels + 0.5 * jax.random.normal(jax.random.key(4), pixels.shape)
    dense = optx.Dogleg(rtol=1e-10, atol=1e-10, norm=optx.rms_norm, linear_solver=lx.SVD())
    fits = [
        jm.conic_from_points(camera, noisy, scene, init=mirror, starts=0, **kwargs)
        for kwargs in ({}, {"solver": dense})
    ]
    np.testing.assert_allclose(_abc(fits[0].conic), _abc(fits[1].conic), rtol=1e-7)
    np.testing.assert_allclose(fits[0].heights, fits[1].heights, rtol=0, atol=1e-9)

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import root

import jaxmirror as jm

# A misshaped argument raises our ValueError, or, where jaxtyping checks the annotations (as conftest.py
# arranges), its TypeError; both name the parameter.
_SHAPE_ERRORS = (ValueError, TypeError)

N = 64  # every batch in this file has this many points, so the solver compiles once per mirror type
RIGS = [(name, off) for name in jm.rigs.MIRRORS for off in (False, True)]


def _scene(seed=0, n=N):
    """Scene points around the rig, where its convex mirrors show them (beside and below)."""
    return np.random.default_rng(seed).uniform((0.07, -0.12, -0.10), (0.20, 0.12, 0.03), size=(n, 3))


def _sheet(mirror):
    """The mirror as an explicit height x3 = z(x1, x2) with its gradient, written out in numpy."""
    if isinstance(mirror, jm.Conic):
        A, B, C = float(mirror.A), float(mirror.B), float(mirror.C)
        if A == 0:
            return lambda u: (C - u @ u) / B, lambda u: -2 * u / B
        z0, K = -B / (2 * A), C + B * B / (4 * A)
        s = -mirror.opening * np.sign(A)  # the sheet's side of the centre: opening · ∂F/∂x3 < 0
        return (
            lambda u: z0 + s * np.sqrt((K - u @ u) / A),
            lambda u: -s * u / (A * np.sqrt((K - u @ u) / A)),
        )
    c = np.asarray(mirror.profile.coefficients)
    g = np.polynomial.Polynomial(c)
    dg = g.deriv()
    return lambda u: g(u @ u), lambda u: 2 * u * dg(u @ u)


def _fermat_reflection(mirror, c, P):
    """The reflection point by Fermat's principle: a stationary point of |X − c| + |X − P| over the sheet
    X(u) = (u, z(u)), found by a brute-force grid minimum and scipy's root of the gradient."""
    z, dz = _sheet(mirror)

    def X(u):
        return np.array([u[0], u[1], z(u)])

    def length(u):
        x = X(u)
        return np.linalg.norm(x - c) + np.linalg.norm(x - P)

    def grad(u):
        x = X(u)
        w = (x - c) / np.linalg.norm(x - c) + (x - P) / np.linalg.norm(x - P)
        return w[:2] + w[2] * dz(u)

    grid = np.linspace(-0.024, 0.024, 61)
    disc = [np.array((a, b)) for a in grid for b in grid if a * a + b * b < 0.024**2]
    u0 = min(disc, key=length)
    sol = root(grad, u0, method="hybr", tol=1e-14)
    assert np.linalg.norm(grad(sol.x)) < 1e-13, sol
    return X(sol.x)


@pytest.mark.parametrize("name, off_axis", RIGS)
def test_found_points_satisfy_the_reflection_law_and_match_scipy(name, off_axis):
    camera, mirror = jm.rigs.rig(name, off_axis=off_axis)
    scene = _scene()
    pr = jm.forward_project(camera, mirror, scene)
    ok = np.asarray(pr.ok)
    assert ok.all(), np.asarray(pr.status)
    assert float(pr.reflection_residual.max()) < 1e-12
    assert float(pr.surface_residual.max()) < 1e-12
    c = np.asarray(camera.centre)
    x = np.asarray(pr.mirror_points)
    # Independently, in numpy: the camera ray mirrored at x (normal from the explicit sheet) points at P.
    z, dz = _sheet(mirror)
    for xi, P in zip(x, scene, strict=True):
        assert abs(xi[2] - z(xi[:2])) < 1e-12
        n = np.append(-dz(xi[:2]), 1.0)
        n /= np.linalg.norm(n)
        d = (xi - c) / np.linalg.norm(xi - c)
        out = d - 2 * np.dot(d, n) * n
        assert np.linalg.norm(out - (P - xi) / np.linalg.norm(P - xi)) < 1e-12
    for i in range(0, N, 8):
        np.testing.assert_allclose(x[i], _fermat_reflection(mirror, c, scene[i]), rtol=0, atol=1e-10)
    # The image point is the camera projection of the mirror point.
    m = x[:, :2] - c[:2]
    np.testing.assert_allclose(pr.image_points, 8e-3 * m / (x[:, 2:] - c[2]), atol=1e-15)


@pytest.mark.parametrize("name", ["hyperboloid", "ellipsoid"])
def test_camera_at_a_focus_gives_a_central_projection(name):
    camera, mirror, other_focus = jm.rigs.central_rig(name)
    rng = np.random.default_rng(4)
    if name == "hyperboloid":
        scene = rng.uniform((-0.3, -0.3, -0.2), (0.3, 0.3, 0.05), (N, 3))
    else:
        # The camera inside the ellipsoid looks down at its lower half: scene points inside, near the centre.
        scene = rng.uniform((-0.015, -0.015, 0.085), (0.015, 0.015, 0.115), (N, 3))
    pr = jm.forward_project(camera, mirror, scene)
    ok = np.asarray(pr.ok)
    assert ok.sum() >= N * 3 // 4
    x = np.asarray(pr.mirror_points)[ok]
    d = scene[ok] - x
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    w = np.asarray(other_focus) - x
    distance = np.linalg.norm(w - np.sum(w * d, axis=1, keepdims=True) * d, axis=1)
    assert distance.max() < 1e-10


def _objective(camera, A, B, C, centre, scene, weights):
    """A weighted sum of the image points found, as a function of the conic and the camera centre."""
    cam = eqx.tree_at(lambda k: k.centre, camera, centre)
    pr = jm.forward_project(cam, jm.Conic(A, B, C), scene)
    return jnp.sum(jnp.where(pr.ok[:, None], pr.image_points, 0.0) * weights)


_gradient = jax.grad(_objective, argnums=(1, 2, 3, 4))


def test_gradients_match_finite_differences():
    camera, mirror = jm.rigs.rig("hyperboloid", off_axis=True)
    scene = jnp.asarray(_scene(1))
    weights = jnp.asarray(np.random.default_rng(5).normal(size=(N, 2)))
    args = [mirror.A, mirror.B, mirror.C, camera.centre]
    grads = _gradient(camera, *args, scene, weights)

    def f(*a):
        return _objective(camera, *a, scene, weights)

    for i in range(3):
        h = 1e-6 * abs(float(args[i]))
        up, down = list(args), list(args)
        up[i], down[i] = args[i] + h, args[i] - h
        np.testing.assert_allclose(grads[i], (f(*up) - f(*down)) / (2 * h), rtol=1e-6)
    for k in range(3):
        e = jnp.zeros(3).at[k].set(1e-6)
        fd = (f(*args[:3], args[3] + e) - f(*args[:3], args[3] - e)) / 2e-6
        np.testing.assert_allclose(grads[3][k], fd, rtol=1e-6)


def test_invisible_points_are_flagged_never_nan():
    camera, mirror = jm.rigs.rig("sphere")
    scene = _scene(3)
    hidden = {
        0: (0.0, 0.0, 0.09),  # the sphere's centre, inside the mirror
        1: (0.01, 0.0, 0.085),  # inside the mirror, off centre
        2: (0.0, 0.0, 0.20),  # above the sphere: from every point of its lower half, the sphere is in the way
        3: (0.005, 0.003, 0.3),
    }
    for i, p in hidden.items():
        scene[i] = p
    pr = jm.forward_project(camera, mirror, scene)
    unseen = np.asarray((pr.status == jm.NOT_VISIBLE) | (pr.status == jm.NOT_CONVERGED))
    assert all(unseen[i] for i in hidden)
    assert np.asarray(pr.ok)[len(hidden) :].all()
    for field in (pr.mirror_points, pr.image_points, pr.reflection_residual, pr.surface_residual):
        assert bool(jnp.all(jnp.isfinite(field)))
    grads = _gradient(
        camera, mirror.A, mirror.B, mirror.C, camera.centre, jnp.asarray(scene), jnp.ones((N, 2))
    )
    assert all(bool(jnp.all(jnp.isfinite(g))) for g in grads)


def test_points_outside_the_image_are_flagged():
    # The rig's camera with its principal point moved to pixel (60, 60): the image no longer covers the
    # mirror's reflections on the −x1 and −x2 sides.
    full, mirror = jm.rigs.rig("ellipsoid")
    shifted = eqx.tree_at(lambda k: k.principal_point, full, jnp.array([60.0, 60.0]))
    rng = np.random.default_rng(6)
    angle = rng.uniform(0, 2 * np.pi, N)
    radius = rng.uniform(0.07, 0.2, N)
    scene = np.stack([radius * np.cos(angle), radius * np.sin(angle), rng.uniform(-0.1, 0.03, N)], axis=1)
    wide = jm.forward_project(full, mirror, scene)
    narrow = jm.forward_project(shifted, mirror, scene)
    assert np.asarray(wide.ok).all()
    uv = np.asarray(wide.image_points) / 10e-6 + 60.0
    inside = np.all((uv >= 0) & (uv <= 1024), axis=1)
    assert 0 < inside.sum() < N
    np.testing.assert_array_equal(np.asarray(narrow.status == jm.FOUND), inside)
    np.testing.assert_array_equal(np.asarray(narrow.status == jm.OUTSIDE_IMAGE), ~inside)
    np.testing.assert_allclose(narrow.mirror_points, wide.mirror_points, atol=1e-13)


def test_no_mirror_facing_the_camera_and_bad_shapes_raise():
    _, mirror = jm.rigs.rig("sphere")
    looking_down = jm.Camera(focal_length=8e-3, rotation=np.diag([1.0, -1.0, -1.0]), image_size=(100, 100))
    with pytest.raises(ValueError, match="mirror sheet does not face the camera"):
        jm.forward_project(looking_down, mirror, _scene())
    camera, _ = jm.rigs.rig("sphere")
    with pytest.raises(_SHAPE_ERRORS, match="scene_points"):
        jm.forward_project(camera, mirror, np.zeros(3))
    with pytest.raises(_SHAPE_ERRORS, match="scene_points"):
        jm.forward_project(camera, mirror, np.zeros((4, 2)))


def test_jit_vmap_and_a_plain_loop_agree():
    camera, mirror = jm.rigs.rig("paraboloid", off_axis=True)
    scene = _scene(7)
    # Without the Levenberg–Marquardt fallback (which Newton never needs here), to compile less.
    batched = jm.forward_project(camera, mirror, scene, fallback=0.0)  # jitted and vmapped inside

    def single(p):
        return jm.forward_project(camera, mirror, p[None], fallback=0.0).mirror_points[0]

    few = jnp.asarray(scene[:6])
    loop = np.stack([np.asarray(single(p)) for p in few])
    mapped = jax.vmap(single)(few)
    np.testing.assert_allclose(loop, batched.mirror_points[:6], rtol=0, atol=1e-15)
    np.testing.assert_allclose(mapped, batched.mirror_points[:6], rtol=0, atol=1e-15)


def test_non_finite_scene_points_are_flagged_and_out_of_the_gradient():
    """NaN and infinite scene points get `not_finite`, leave the other points' projections alone, and add
    nothing (in particular no NaN) to the gradient of a loss that masks them out with `ok`: the reference is
    the same loss with those points replaced by finite ones and given zero weight."""
    camera, mirror = jm.rigs.rig("hyperboloid", off_axis=True)
    scene = _scene(1)
    weights = np.random.default_rng(5).normal(size=(N, 2))
    bad = [3, 10, 40]
    corrupted = scene.copy()
    corrupted[3, 1], corrupted[10, 2], corrupted[40] = np.nan, np.inf, -np.inf
    clean = scene.copy()
    clean[bad] = scene[0]
    clean_weights = weights.copy()
    clean_weights[bad] = 0.0
    pr = jm.forward_project(camera, mirror, corrupted)
    reference = jm.forward_project(camera, mirror, clean)
    assert np.asarray(pr.status == jm.NOT_FINITE)[bad].all()
    assert not np.asarray(pr.ok)[bad].any()
    good = np.setdiff1d(np.arange(N), bad)
    assert np.asarray(reference.ok)[good].all()
    np.testing.assert_array_equal(np.asarray(pr.ok)[good], True)
    np.testing.assert_allclose(np.asarray(pr.image_points)[good], np.asarray(reference.image_points)[good])
    for field in (pr.mirror_points, pr.image_points, pr.reflection_residual, pr.surface_residual):
        assert bool(jnp.all(jnp.isfinite(field)))
    args = [mirror.A, mirror.B, mirror.C, camera.centre]
    grads = _gradient(camera, *args, jnp.asarray(corrupted), jnp.asarray(weights))
    expected = _gradient(camera, *args, jnp.asarray(clean), jnp.asarray(clean_weights))
    for g, e in zip(grads, expected, strict=True):
        assert bool(jnp.all(jnp.isfinite(g)))
        np.testing.assert_allclose(g, e, rtol=1e-12, atol=1e-300)
    # the scene points' own gradient is zero at the non-finite ones, finite everywhere
    scene_grad = jax.grad(
        lambda s: jnp.sum(
            jnp.where((pr := jm.forward_project(camera, mirror, s)).ok[:, None], pr.image_points, 0.0)
            * weights
        )
    )(jnp.asarray(corrupted))
    assert bool(jnp.all(jnp.isfinite(scene_grad)))
    np.testing.assert_array_equal(np.asarray(scene_grad)[bad], 0.0)

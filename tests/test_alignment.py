import jax
import jax.numpy as jnp
import numpy as np

import jaxmotion


def matrix(theta, x0, z0):
    """The floor motion as an explicit homogeneous 4x4 matrix: rotation about +Y, then (x0, 0, z0)."""
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, 0, s, x0], [0, 1, 0, 0], [-s, 0, c, z0], [0, 0, 0, 1]])


def homogeneous(points):
    return np.concatenate([points, np.ones(points.shape[:-1] + (1,))], axis=-1)


def test_compose_inverse_apply_match_4x4_matrices_in_numpy_and_jax():
    rng = np.random.default_rng(0)
    points = rng.normal(size=(7, 3))
    for _ in range(20):
        a_params, b_params = rng.uniform(-4, 4, size=(2, 3))
        for xp in (np, jnp):
            a = jaxmotion.Alignment(*(xp.asarray(v) for v in a_params))
            b = jaxmotion.Alignment(*(xp.asarray(v) for v in b_params))
            ma, mb = matrix(*a_params), matrix(*b_params)
            np.testing.assert_allclose(a.apply(points), (homogeneous(points) @ ma.T)[:, :3], atol=1e-12)
            ab = a.compose(b)
            np.testing.assert_allclose(matrix(ab.theta, ab.x0, ab.z0), ma @ mb, atol=1e-12)
            inv = a.inverse()
            np.testing.assert_allclose(matrix(inv.theta, inv.x0, inv.z0), np.linalg.inv(ma), atol=1e-12)
            np.testing.assert_allclose(a.rotate(points), points @ ma[:3, :3].T, atol=1e-12)
            # numpy in, numpy out (host-side graph work); JAX in, JAX out.
            assert isinstance(ab.theta, jax.Array) == (xp is jnp)


def test_an_array_of_alignments_moves_each_point_by_its_own():
    rng = np.random.default_rng(1)
    params = rng.uniform(-3, 3, size=(5, 3))
    points = rng.normal(size=(5, 3))
    batch = jaxmotion.Alignment(*params.T)
    expected = np.stack([(matrix(*p) @ np.append(q, 1))[:3] for p, q in zip(params, points, strict=True)])
    np.testing.assert_allclose(batch.apply(points), expected, atol=1e-12)
    one = batch[2]
    np.testing.assert_allclose(one.apply(points[2]), expected[2], atol=1e-12)
    identity = jaxmotion.Alignment.identity((5,))
    np.testing.assert_allclose(identity.compose(batch).apply(points), expected, atol=1e-12)

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import jaxmirror as jm


def _camera(rotation=None):
    return jm.Camera(
        focal_length=8e-3,
        principal_point=(500.0, 520.0),
        pixel_pitch=10e-6,
        centre=(0.01, -0.02, 0.03),
        rotation=np.eye(3) if rotation is None else rotation,
        image_size=(1000, 1040),
    )


def test_pixels_and_metric_are_inverse_and_match_the_definition():
    cam = _camera()
    uv = np.array([[0.0, 0.0], [500.0, 520.0], [1000.0, 1040.0], [123.4, 987.6]])
    for p in uv:
        m = cam.pixel_to_metric(p)
        np.testing.assert_allclose(m, (p - np.array([500.0, 520.0])) * 10e-6, rtol=0, atol=1e-18)
        np.testing.assert_allclose(cam.metric_to_pixel(m), p, rtol=0, atol=1e-9)


def test_ray_and_project_agree_with_pinhole_geometry():
    rng = np.random.default_rng(1)
    R = Rotation.from_euler("xyz", [0.3, -0.2, 0.5]).as_matrix()
    cam = _camera(R)
    c = np.array([0.01, -0.02, 0.03])
    for _ in range(5):
        m = rng.uniform(-4e-3, 4e-3, 2)
        # The image point lies at c + R (m1, m2, f); the ray is the unit vector towards it.
        image_point = c + R @ np.array([m[0], m[1], 8e-3])
        expected = (image_point - c) / np.linalg.norm(image_point - c)
        np.testing.assert_allclose(cam.ray(m), expected, atol=1e-15)
        # Every point along the ray, in front of the camera, projects back to m.
        x = c + rng.uniform(0.01, 2.0) * expected
        np.testing.assert_allclose(cam.project(x), m, atol=1e-15)
        assert cam.depth(x) > 0
        assert cam.depth(c - (x - c)) < 0


def test_in_image_uses_the_pixel_bounds():
    cam = _camera()
    inside = [cam.pixel_to_metric(np.array(p)) for p in ([0.0, 0.0], [999.0, 1039.0], [500.0, 3.0])]
    outside = [cam.pixel_to_metric(np.array(p)) for p in ([-1.0, 5.0], [1001.0, 5.0], [5.0, 1041.0])]
    assert all(bool(cam.in_image(m)) for m in inside)
    assert not any(bool(cam.in_image(m)) for m in outside)
    assert bool(jm.Camera(focal_length=8e-3).in_image(jnp.array([1.0, -1.0])))


def test_camera_methods_vmap_and_jit_like_a_loop():
    cam = _camera(Rotation.from_euler("z", 0.4).as_matrix())
    x = np.random.default_rng(2).uniform(0.1, 0.5, (6, 3))
    loop = np.stack([cam.project(p) for p in x])
    np.testing.assert_allclose(jax.vmap(cam.project)(x), loop, atol=1e-16)
    np.testing.assert_allclose(jax.jit(jax.vmap(cam.project))(x), loop, atol=1e-16)


def test_project_is_differentiable_in_the_centre():
    x = jnp.array([0.05, 0.02, 0.3])

    def m_of(c):
        return jm.Camera(focal_length=8e-3, centre=c).project(x)

    c = jnp.array([0.01, 0.0, 0.0])
    J = jax.jacfwd(m_of)(c)
    h = 1e-7
    fd = np.stack([(m_of(c + h * e) - m_of(c - h * e)) / (2 * h) for e in np.eye(3)], axis=1)
    np.testing.assert_allclose(J, fd, rtol=1e-6, atol=1e-12)


@pytest.mark.parametrize(
    "kwargs, name",
    [
        (dict(focal_length=-1.0), "focal_length"),
        (dict(focal_length=8e-3, pixel_pitch=0.0), "pixel_pitch"),
        (dict(focal_length=8e-3, centre=(0.0, 0.0)), "centre"),
        (dict(focal_length=8e-3, rotation=2 * np.eye(3)), "rotation"),
        (dict(focal_length=8e-3, image_size=(0, 5)), "image_size"),
        (dict(focal_length=8e-3, principal_point=(1.0, 2.0, 3.0)), "principal_point"),
        # non-finite parameters, refused at construction (they would fail later, far from the cause)
        (dict(focal_length=np.inf), "`focal_length` must be finite"),
        (dict(focal_length=8e-3, pixel_pitch=np.inf), "`pixel_pitch` must be finite"),
        (dict(focal_length=8e-3, centre=(0.0, np.nan, 0.0)), "`centre` must be finite"),
        (dict(focal_length=8e-3, principal_point=(np.nan, 2.0)), "`principal_point` must be finite"),
        (dict(focal_length=8e-3, rotation=np.full((3, 3), np.nan)), "`rotation` must be finite"),
    ],
)
def test_bad_parameters_raise_naming_them(kwargs, name):
    with pytest.raises(ValueError, match=name):
        jm.Camera(**kwargs)


def test_traced_parameters_are_not_checked_by_value():
    """Under a transformation the values are unknown: a NaN focal length passes construction there."""
    out = jax.jit(lambda f: jm.Camera(focal_length=f).focal_length)(jnp.nan)
    assert bool(jnp.isnan(out))

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxmirror as jm

# A misshaped argument raises our ValueError, or, where jaxtyping checks the annotations (as conftest.py
# arranges), its TypeError; both name the parameter.
_SHAPE_ERRORS = (ValueError, TypeError)

N = 64  # the number of points in every projection here (the solver compiles once per mirror type)


def test_line_segment_and_polygon_parameterisation():
    seg = jm.LineSegment((0.0, 1.0, 2.0), (3.0, -1.0, 2.0))
    np.testing.assert_allclose(seg(0.0), [0, 1, 2])
    np.testing.assert_allclose(seg(1.0), [3, -1, 2])
    np.testing.assert_allclose(seg(0.25), [0.75, 0.5, 2.0])

    rect = jm.Polygon.rectangle((1.0, 2.0, 3.0), 0.4, 0.2, axes=((0.0, 1.0, 0.0), (0.0, 0.0, 1.0)))
    corners = np.asarray(rect.vertices)
    np.testing.assert_allclose(corners, [[1, 1.8, 2.9], [1, 2.2, 2.9], [1, 2.2, 3.1], [1, 1.8, 3.1]])
    # Arc-length parameter: the corners come at cumulative perimeter fractions 0, 1/3, 1/2, 5/6.
    for tau, corner in zip([0.0, 1 / 3, 0.5, 5 / 6], corners, strict=True):
        np.testing.assert_allclose(rect(tau), corner, atol=1e-15)
    # Equal steps in τ are equal steps along the perimeter (a numpy walk along the edges).
    taus = np.linspace(0, 1, 121)[:-1]
    pts = np.asarray(jax.vmap(rect)(jnp.asarray(taus)))
    # (the corners fall on the τ grid, so no step cuts a corner.)
    steps = np.linalg.norm(np.diff(np.vstack([pts, pts[:1]]), axis=0), axis=1)
    np.testing.assert_allclose(steps, 1.2 / 120, atol=1e-14)
    np.testing.assert_allclose(rect(1.25), rect(0.25), atol=1e-15)

    square = jm.Polygon.square((0.0, 0.0, 0.0), 2.0)
    np.testing.assert_allclose(np.abs(np.asarray(square.vertices)[:, :2]), 1.0)


def test_circle_and_function_curve():
    circle = jm.Circle((0.1, 0.2, 0.3), 0.05, normal=(1.0, 1.0, 0.0))
    pts = np.asarray(jax.vmap(circle)(jnp.linspace(0, 1, 50)))
    np.testing.assert_allclose(np.linalg.norm(pts - [0.1, 0.2, 0.3], axis=1), 0.05)
    np.testing.assert_allclose((pts - [0.1, 0.2, 0.3]) @ np.array([1, 1, 0]) / np.sqrt(2), 0.0, atol=1e-16)
    np.testing.assert_allclose(pts[0], pts[-1], atol=1e-15)
    helix = jm.FunctionCurve(lambda t: jnp.stack([jnp.cos(t), jnp.sin(t), t]))
    np.testing.assert_allclose(helix(jnp.pi / 2), [0, 1, np.pi / 2], atol=1e-15)
    with pytest.raises(ValueError, match="fn"):
        jm.FunctionCurve(lambda t: jnp.stack([t, t]))
    with pytest.raises(ValueError, match="vertices"):
        jm.Polygon(np.zeros((2, 3)))


@pytest.mark.parametrize("name", jm.rigs.MIRRORS)
def test_rig_curves_are_visible_well_inside_the_image(name):
    # Both rig curves, on- and off-axis: every point found, at least 200 pixels inside the border; and the
    # exact image flow agrees with central finite differences of the projection (away from the corners).
    taus = np.concatenate([np.linspace(0.01, 0.24, N // 4), np.linspace(0.26, 0.49, N // 4)])
    taus_seg = np.linspace(0.02, 0.98, N // 2)
    for off_axis in (False, True):
        camera, mirror = jm.rigs.rig(name, off_axis=off_axis)
        # One batch: the square's τ values in the first half (offset by 0), the segment's in the second.
        square, segment = jm.rigs.square(), jm.rigs.segment()
        curve = jm.FunctionCurve(
            lambda t, sq=square, sg=segment: jnp.where(t < 1.0, sq(t), sg(jnp.clip(t - 2.0, 0.0, 1.0)))
        )
        all_taus = np.concatenate([taus, taus_seg + 2.0])
        cp = jm.project_curve(camera, mirror, curve, all_taus)
        assert np.asarray(cp.ok).all(), np.asarray(cp.status == jm.FOUND)
        uv = np.asarray(cp.image_points) / jm.rigs.PIXEL_PITCH + np.asarray(jm.rigs.PRINCIPAL_POINT)
        assert uv.min() > 200 and uv.max() < 1024 - 200
        np.testing.assert_allclose(cp.scene_points[: N // 2], jax.vmap(square)(jnp.asarray(taus)))
        h = 1e-4
        up = jm.project_curve(camera, mirror, curve, all_taus + h).image_points
        down = jm.project_curve(camera, mirror, curve, all_taus - h).image_points
        fd = (np.asarray(up) - np.asarray(down)) / (2 * h)
        # Central differences err by h²/6 m''' : compare at the level of their truncation error.
        scale = float(np.abs(cp.image_flow).max())
        np.testing.assert_allclose(cp.image_flow, fd, rtol=0, atol=1e-6 * scale)


def test_image_flow_truncation_error_shrinks_like_h_squared():
    camera, mirror = jm.rigs.rig("hyperboloid", off_axis=True)
    circle = jm.Circle((0.11, 0.0, -0.03), 0.04, normal=(1.0, 0.0, 0.0))
    taus = np.linspace(0.0, 1.0, N, endpoint=False)
    flow = np.asarray(jm.project_curve(camera, mirror, circle, taus).image_flow)
    errors = []
    for h in (1e-2, 1e-3):
        up = np.asarray(jm.project_curve(camera, mirror, circle, taus + h).image_points)
        down = np.asarray(jm.project_curve(camera, mirror, circle, taus - h).image_points)
        errors.append(np.abs((up - down) / (2 * h) - flow).max())
    assert 60 < errors[0] / errors[1] < 140  # 100 for an O(h²) truncation error


def test_invisible_curve_points_have_zero_flow_and_no_nan():
    camera, mirror = jm.rigs.rig("sphere")
    # A segment that passes through the mirror: its points inside the sphere cannot be seen.
    seg = jm.LineSegment((0.12, 0.0, 0.09), (-0.12, 0.0, 0.09))
    cp = jm.project_curve(camera, mirror, seg, np.linspace(0, 1, N))
    inside = np.abs(np.asarray(cp.scene_points)[:, 0]) < 0.03
    ok = np.asarray(cp.ok)
    assert not ok[inside].any()
    assert ok.any()
    assert np.all(np.asarray(cp.image_flow)[~ok] == 0)
    assert bool(jnp.all(jnp.isfinite(cp.image_flow)) & jnp.all(jnp.isfinite(cp.image_points)))
    with pytest.raises(_SHAPE_ERRORS, match="taus"):
        jm.project_curve(camera, mirror, seg, np.zeros((3, 2)))

"""Rig calibration: the conic fit's default starts on every rig family, the rig's geometry as differentiable
parameters, and `calibrate_rig` on a planar pattern of unknown pose seen in several views.

Data come from `forward_project` (an independent Newton solve of the reflection law); the truth is the rig
that generated them."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxmirror as jm
from jaxmirror import rigs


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

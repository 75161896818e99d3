"""The realistic catadioptric rigs used by every jaxmirror test, benchmark and experiment, in one place.

The paper lost its numbers (focal length, mirror parameters, camera position, scene sizes), so these are
chosen to be realistic for a small catadioptric sensor and stated here once. All lengths in metres.

Camera: an 8 mm lens on a 1024 × 1024 sensor with 10 µm pixels (10.24 mm square, a ±32.6° field of view),
principal point at the image centre, axes aligned with the world, looking up along +x3. It sits at the origin
(on the mirror axis) or, off-axis, 8 mm and 5 mm to the side, which breaks the rotational symmetry.

Mirrors: each a few centimetres across, its point nearest the camera (vertex) 6 cm above it, convex towards
the camera (the part of the surface that opens upwards, `opening = +1`):

- `sphere`: radius 3 cm, centre at x3 = 9 cm.
- `ellipsoid`: prolate, radial semi-axis 3 cm, axial 4 cm, centre at 10 cm; foci at 7.35 and 12.65 cm.
- `hyperboloid`: two sheets, axial semi-axis 2 cm, radial 2 cm, centre at 4 cm; the mirror is the upper sheet
  (vertex 6 cm), foci at 1.17 cm (outer) and 6.83 cm (inner): the camera is 1.17 cm from the outer focus.
- `paraboloid`: vertex 6 cm, focal length 1.5 cm (focus at 7.5 cm).
- `polynomial`: not a conic, `x3 = 0.06 + 15 ρ² + 5000 ρ⁴` out to a rim of radius 3.5 cm.

None of these has the camera at a focus (the non-central case the paper studies). `central_rig` puts it at one
for the Baker–Nayar checks: at the outer focus of the hyperboloid (reflected rays pass through the inner
focus), or at the upper focus of the ellipsoid, turned to look down (−x3) at its lower half from inside, a
concave mirror (reflected rays pass through the lower focus).

Scene: the reflections must fall well inside the image for every rig. A convex mirror above the camera shows
the world around and below it, so the scene curves stand beside the rig: a 12 cm square in the vertical plane
x1 = 12 cm, centred 2 cm below the camera, and a 16 cm line segment 4 cm below the camera, running past the
rig 7–11 cm from the axis. Their images span about 100 × 180 pixels beside the image centre;
`tests/test_curves.py` checks, for every rig, that every point of both is found and lies at least 200 pixels
inside the image border.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from ._camera import Camera
from ._curves import LineSegment, Polygon
from ._mirrors import Conic, MirrorOfRevolution, RevolutionSurface
from ._rig import Pose, Rig, rotation_matrix

FOCAL_LENGTH = 8e-3
"""An 8 mm lens."""
PIXEL_PITCH = 10e-6
"""10 µm pixels."""
IMAGE_SIZE = (1024, 1024)
"""Image width and height in pixels."""
PRINCIPAL_POINT = (512.0, 512.0)
"""The image centre, in pixels."""
ON_AXIS_CENTRE = (0.0, 0.0, 0.0)
"""Camera centre on the mirror axis."""
OFF_AXIS_CENTRE = (0.008, 0.005, 0.0)
"""Camera centre 8 mm and 5 mm off the mirror axis."""

MIRRORS = ("sphere", "ellipsoid", "hyperboloid", "paraboloid", "polynomial")
"""The names `rig` accepts."""


def camera(*, off_axis: bool = False, centre=None) -> Camera:
    """The rig's camera.

    **Arguments:**

    - `off_axis`: place the centre at `OFF_AXIS_CENTRE` instead of `ON_AXIS_CENTRE`.
    - `centre`: an explicit centre, overriding `off_axis`.

    **Returns:** the `Camera`.
    """
    if centre is None:
        centre = OFF_AXIS_CENTRE if off_axis else ON_AXIS_CENTRE
    return Camera(
        focal_length=FOCAL_LENGTH,
        principal_point=PRINCIPAL_POINT,
        pixel_pitch=PIXEL_PITCH,
        centre=centre,
        image_size=IMAGE_SIZE,
    )


def mirror(name: str) -> MirrorOfRevolution:
    """One of the rig's mirrors (see the module docstring for the numbers).

    **Arguments:**

    - `name`: one of `MIRRORS`.

    **Returns:** the mirror.
    """
    if name == "sphere":
        return Conic.sphere(0.09, 0.03)
    if name == "ellipsoid":
        return Conic.ellipsoid(0.10, 0.03, 0.04)
    if name == "hyperboloid":
        return Conic.hyperboloid(0.04, 0.02, 0.02)
    if name == "paraboloid":
        return Conic.paraboloid(0.06, 0.015)
    if name == "polynomial":
        return RevolutionSurface.polynomial((0.06, 15.0, 5000.0), 0.035)
    raise ValueError(f"mirror must be one of {MIRRORS}, got {name!r}")


def rig(mirror: str = "ellipsoid", *, off_axis: bool = False) -> tuple[Camera, MirrorOfRevolution]:
    """A non-central rig: the camera and one of the mirrors.

    **Arguments:**

    - `mirror`: one of `MIRRORS`.
    - `off_axis`: whether the camera centre is off the mirror axis.

    **Returns:** `(camera, mirror)`.
    """
    return camera(off_axis=off_axis), globals()["mirror"](mirror)


def central_rig(mirror: str = "hyperboloid") -> tuple[Camera, Conic, jnp.ndarray]:
    """A central (Baker–Nayar) rig: the camera at a focus of a hyperboloid or ellipsoid.

    **Arguments:**

    - `mirror`: `"hyperboloid"` (camera at the outer focus of the rig's hyperboloid, looking up) or
      `"ellipsoid"` (camera at the upper focus of the rig's ellipsoid, looking down at its lower half).

    **Returns:** `(camera, mirror, other_focus)`: every reflected ray passes through `other_focus` (3,).
    """
    if mirror == "hyperboloid":
        m = Conic.hyperboloid(0.04, 0.02, 0.02)
        camera_focus, other_focus = m.foci
        return camera(centre=camera_focus), m, other_focus
    if mirror == "ellipsoid":
        m = Conic.ellipsoid(0.10, 0.03, 0.04)
        other_focus, camera_focus = m.foci
        # A half-turn about x1 (a proper rotation): the camera looks along −x3.
        cam = Camera(
            focal_length=FOCAL_LENGTH,
            principal_point=PRINCIPAL_POINT,
            pixel_pitch=PIXEL_PITCH,
            centre=camera_focus,
            rotation=jnp.diag(jnp.array([1.0, -1.0, -1.0])),
            image_size=IMAGE_SIZE,
        )
        return cam, m, other_focus
    raise ValueError(f"mirror must be 'hyperboloid' or 'ellipsoid', got {mirror!r}")


def square(*, centre=(0.12, 0.0, -0.02), side: float = 0.12) -> Polygon:
    """The scene square: in the vertical plane x1 = centre[0], edges along x2 and x3.

    **Arguments:**

    - `centre`: its centre (default 12 cm beside the rig, 2 cm below the camera).
    - `side`: its side length (default 12 cm).

    **Returns:** the `Polygon`.
    """
    return Polygon.square(centre, side, axes=((0.0, 1.0, 0.0), (0.0, 0.0, 1.0)))


def segment(*, start=(0.07, -0.08, -0.04), end=(0.11, 0.08, -0.04)) -> LineSegment:
    """The scene line segment: horizontal, 4 cm below the camera, running past the rig.

    **Arguments:**

    - `start`, `end`: its end points (defaults 16.5 cm apart, 7–11 cm from the axis).

    **Returns:** the `LineSegment`.
    """
    return LineSegment(start, end)


def tilted_rig(
    mirror: str = "ellipsoid", *, tilt=(0.0, 0.0), offset=(0.0, 0.0), distortion=(0.0, 0.0)
) -> Rig:
    """A rig of `rig`'s camera and conic mirror, its camera tilted and offset from the mirror axis.

    **Arguments:**

    - `mirror`: one of `MIRRORS` but `"polynomial"` (a `Rig` holds a `Conic`).
    - `tilt`: `(t1, t2)`, radians (see `Rig`).
    - `offset`: the camera centre's `(c1, c2)`, metres.
    - `distortion`: `(k1, k2)`.

    **Returns:** the `Rig`.
    """
    if mirror == "polynomial":
        raise ValueError("tilted_rig: a Rig holds a Conic; 'polynomial' is not one")
    rig = Rig.from_camera(camera(centre=(offset[0], offset[1], 0.0)), globals()["mirror"](mirror))
    return eqx.tree_at(
        lambda r: (r.tilt, r.distortion), rig, (jnp.asarray(tilt, float), jnp.asarray(distortion, float))
    )


def checkerboard(columns: int = 9, rows: int = 6, square: float = 0.02) -> jnp.ndarray:
    """The inner corners of a checkerboard in its own frame: a `columns × rows` grid in the plane x3 = 0,
    centred on the origin.

    **Arguments:**

    - `columns`, `rows`: corners along x1 and x2 (static).
    - `square`: the side of a square, metres.

    **Returns:** shape `(columns · rows, 3)`, row by row.
    """
    if columns < 2 or rows < 2:
        raise ValueError(f"checkerboard: needs at least 2 × 2 corners, got {columns} × {rows}")
    x, y = jnp.meshgrid(
        (jnp.arange(columns) - (columns - 1) / 2) * square, (jnp.arange(rows) - (rows - 1) / 2) * square
    )
    return jnp.stack([x.ravel(), y.ravel(), jnp.zeros(columns * rows)], axis=1)


def _look_at(normal: Float[Array, "3"], spin: Float[Array, ""]) -> Float[Array, "3 3"]:
    """A rotation whose third column is the unit `normal`, turned by `spin` about it."""
    z = normal / jnp.linalg.norm(normal)
    helper = jnp.where(jnp.abs(z[2]) < 0.9, jnp.array([0.0, 0.0, 1.0]), jnp.array([1.0, 0.0, 0.0]))
    x = jnp.cross(helper, z)
    x = x / jnp.linalg.norm(x)
    base = jnp.stack([x, jnp.cross(z, x), z], axis=1)
    return base @ rotation_matrix(jnp.stack([0.0, 0.0, spin]))


def random_views(
    key: Array,
    count: int,
    *,
    distance: tuple[float, float] = (0.08, 0.16),
    height: tuple[float, float] = (-0.08, 0.12),
    target: float = 0.07,
    wobble: float = 0.4,
) -> Pose:
    """Random poses of a planar pattern around a rig whose mirror sits above the camera on the x3 axis.

    Each pattern stands at a random azimuth, `distance` from the axis and `height` (uniform ranges, metres),
    facing the mirror's point `(0, 0, target)` up to a random tilt of at most `wobble` radians, turned by a
    random angle about its normal.

    **Arguments:**

    - `key`: a JAX random key.
    - `count`: the number of views (static).
    - `distance`, `height`, `target`, `wobble`: see above.

    **Returns:** the batched `Pose` (rotation `(count, 3, 3)`, translation `(count, 3)`).
    """
    keys = jax.random.split(key, 6)
    azimuth = jax.random.uniform(keys[0], (count,), maxval=2 * jnp.pi)
    radius = jax.random.uniform(keys[1], (count,), minval=distance[0], maxval=distance[1])
    z = jax.random.uniform(keys[2], (count,), minval=height[0], maxval=height[1])
    centres = jnp.stack([radius * jnp.cos(azimuth), radius * jnp.sin(azimuth), z], axis=1)
    facing = jnp.array([0.0, 0.0, target])[None, :] - centres
    facing = facing / jnp.linalg.norm(facing, axis=1, keepdims=True)
    tilt = wobble * jax.random.uniform(keys[3], (count, 1)) * jax.random.normal(keys[4], (count, 3))
    normals = jax.vmap(lambda n, t: rotation_matrix(t) @ n)(facing, jnp.clip(tilt, -wobble, wobble))
    spin = jax.random.uniform(keys[5], (count,), maxval=2 * jnp.pi)
    return Pose(jax.vmap(_look_at)(normals, spin), centres)

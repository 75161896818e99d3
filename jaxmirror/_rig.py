"""A catadioptric rig's full geometry as differentiable parameters: the mirror, its pose, the intrinsics.

Frame: the mirror's own, in which the mirror is a surface of revolution about x3 (a `Conic`). The mirror's
pose relative to the camera is stored as its inverse, the camera's pose in the mirror's frame:

- the camera centre `centre = (c1, c2, c3)`: `(c1, c2)` is the lateral offset of the camera from the mirror
  axis, `c3` its height along it;
- the camera rotation `R = exp([t1, t2, 0]×) @ base_rotation`: `base_rotation` is the nominal rotation (the
  identity for a camera looking up the axis), `tilt = (t1, t2)` a rotation vector about the mirror frame's
  x1 and x2 axes, which tilts the mirror axis relative to the camera's by `‖tilt‖` radians.

A rotation of the whole rig about the mirror axis changes no image (the mirror is symmetric about it): that
gauge freedom is fixed by giving the rotation no component about x3 (every rotation is uniquely such a swing
followed by a twist about x3, the twist here zero). The pose then has the five degrees of freedom that matter
for a mirror of revolution. With the conic's (A, B, C) free too, the height `c3` is a second gauge freedom: an
axial shift of the camera is an axial shift of the mirror, which B and C absorb (`calibrate_rig` refuses to
fit both).

Intrinsics: focal length f (metres), principal point (pixels), pixel pitch (metres, fixed: only f / pitch is
observable), and a two-coefficient radial distortion of the lens on the normalised image coordinates
`q = m / f`: `q_d = q (1 + k1 ‖q‖² + k2 ‖q‖⁴)`, pixels `f q_d / pitch + principal_point`. The reflection point
is found on the undistorted ray, so `forward_project`'s image-border test ignores the distortion.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Bool, Float

from ._camera import Camera
from ._mirrors import Conic
from ._misc import check_shape, float_array
from ._reflection import forward_project


def rotation_matrix(omega: Float[ArrayLike, "3"]) -> Float[Array, "3 3"]:
    """The rotation `exp([ω]×)` of a rotation vector (Rodrigues), with finite derivatives at `ω = 0`.

    **Arguments:**

    - `omega`: the rotation vector, shape `(3,)`: axis times angle in radians.

    **Returns:** the rotation matrix, shape `(3, 3)`.
    """
    omega = float_array(omega)
    check_shape("omega", omega, (3,))
    theta2 = omega @ omega
    small = theta2 < 1e-8
    safe2 = jnp.where(small, 1.0, theta2)
    theta = jnp.sqrt(safe2)
    # Taylor series below 1e-4 rad: both coefficients are smooth there, and the where keeps 0/0 out.
    a = jnp.where(small, 1 - theta2 / 6, jnp.sin(theta) / theta)
    b = jnp.where(small, 0.5 - theta2 / 24, (1 - jnp.cos(theta)) / safe2)
    k = jnp.array([[0.0, -omega[2], omega[1]], [omega[2], 0.0, -omega[0]], [-omega[1], omega[0], 0.0]])
    return jnp.eye(3) + a * k + b * (k @ k)


class Pose(eqx.Module):
    """A rigid pose: points `X` in a body's own frame (a pattern's) are `rotation @ X + translation`.

    **Arguments:**

    - `rotation`: shape `(3, 3)`, a proper rotation.
    - `translation`: shape `(3,)`, metres.
    """

    rotation: Float[Array, "*batch 3 3"] = eqx.field(converter=float_array)
    translation: Float[Array, "*batch 3"] = eqx.field(converter=float_array)

    def __check_init__(self):
        if self.rotation.shape[-2:] != (3, 3) or self.translation.shape[-1:] != (3,):
            raise ValueError(
                f"Pose: rotation must be (..., 3, 3) and translation (..., 3), got {self.rotation.shape} "
                f"and {self.translation.shape}"
            )

    def apply(self, points: Float[Array, "n 3"]) -> Float[Array, "n 3"]:
        """The points in the outer frame.

        **Arguments:**

        - `points`: shape `(n, 3)`, in the body's frame.

        **Returns:** `points @ rotation.T + translation`, shape `(n, 3)`.
        """
        return points @ self.rotation.T + self.translation[None, :]


class RigProjection(eqx.Module):
    """Scene points seen through a `Rig`.

    **Fields:**

    - `pixels`: `(n, 2)`, the distorted image points in pixels.
    - `ok`: `(n,)`, whether each point is seen (`forward_project`'s `ok`).
    - `mirror_points`: `(n, 3)`, the reflection points, in the mirror's frame.
    """

    pixels: Float[Array, "n 2"]
    ok: Bool[Array, " n"]
    mirror_points: Float[Array, "n 3"]


class Rig(eqx.Module):
    """A catadioptric rig: a conic mirror, the camera's pose in the mirror's frame and its intrinsics.

    See the module docstring for the frame, the gauge and the distortion model. Every field but `image_size`
    is an array that `jax.grad` reaches through `project`.

    **Arguments:**

    - `mirror`: the `Conic`, in its own frame.
    - `focal_length`: metres.
    - `principal_point`: `(u0, v0)`, pixels.
    - `pixel_pitch`: metres per pixel.
    - `centre`: the camera centre in the mirror's frame, `(c1, c2, c3)`.
    - `tilt`: `(t1, t2)`, radians (default zero).
    - `distortion`: `(k1, k2)` (default zero).
    - `base_rotation`: the nominal camera rotation, `(3, 3)` (default the identity: looking up the axis).
    - `image_size`: `(width, height)` pixels, or `None` (static).
    """

    mirror: Conic
    focal_length: Float[Array, ""] = eqx.field(converter=float_array)
    principal_point: Float[Array, "2"] = eqx.field(converter=float_array)
    pixel_pitch: Float[Array, ""] = eqx.field(converter=float_array)
    centre: Float[Array, "3"] = eqx.field(converter=float_array)
    tilt: Float[Array, "2"] = eqx.field(converter=float_array, default=(0.0, 0.0))
    distortion: Float[Array, "2"] = eqx.field(converter=float_array, default=(0.0, 0.0))
    base_rotation: Float[Array, "3 3"] = eqx.field(
        converter=float_array, default=((1, 0, 0), (0, 1, 0), (0, 0, 1))
    )
    image_size: tuple[int, int] | None = eqx.field(static=True, default=None)

    def __check_init__(self):
        check_shape("tilt", self.tilt, (2,))
        check_shape("distortion", self.distortion, (2,))
        # the rest is checked by `Camera` when `camera` builds it

    @classmethod
    def from_camera(cls, camera: Camera, mirror: Conic, *, distortion: ArrayLike = (0.0, 0.0)) -> "Rig":
        """The rig of a `Camera` and a mirror (in the mirror's frame), untilted: `base_rotation` is the
        camera's rotation.

        **Arguments:**

        - `camera`, `mirror`: as for `forward_project`.
        - `distortion`: `(k1, k2)`.

        **Returns:** the `Rig`.
        """
        return cls(
            mirror,
            camera.focal_length,
            camera.principal_point,
            camera.pixel_pitch,
            camera.centre,
            distortion=distortion,
            base_rotation=camera.rotation,
            image_size=camera.image_size,
        )

    @property
    def rotation(self) -> Float[Array, "3 3"]:
        """The camera-to-mirror rotation `exp([t1, t2, 0]×) @ base_rotation`."""
        return rotation_matrix(jnp.concatenate([self.tilt, jnp.zeros(1)])) @ self.base_rotation

    @property
    def camera(self) -> Camera:
        """The undistorted pinhole `Camera` of the rig, in the mirror's frame."""
        return Camera(
            focal_length=self.focal_length,
            principal_point=self.principal_point,
            pixel_pitch=self.pixel_pitch,
            centre=self.centre,
            rotation=self.rotation,
            image_size=self.image_size,
        )

    def distort(self, m: Float[Array, "n 2"]) -> Float[Array, "n 2"]:
        """Pixels of undistorted metric image points, through the lens's radial distortion.

        **Arguments:**

        - `m`: undistorted metric image coordinates, shape `(n, 2)`.

        **Returns:** pixels, shape `(n, 2)`.
        """
        q = m / self.focal_length
        r2 = jnp.sum(q * q, axis=-1, keepdims=True)
        k1, k2 = self.distortion[0], self.distortion[1]
        return (
            self.focal_length * q * (1 + k1 * r2 + k2 * r2 * r2) / self.pixel_pitch
            + self.principal_point[None, :]
        )

    def undistort(self, pixels: Float[Array, "n 2"], *, iterations: int = 20) -> Float[Array, "n 2"]:
        """Undistorted metric image points of pixels (the inverse of `distort`, by fixed-point iteration).

        **Arguments:**

        - `pixels`: shape `(n, 2)`.
        - `iterations`: fixed-point steps (static); each gains about a factor `3 k1 ‖q‖²` in accuracy.

        **Returns:** metric image coordinates, shape `(n, 2)`.
        """
        q_d = (pixels - self.principal_point[None, :]) * self.pixel_pitch / self.focal_length
        k1, k2 = self.distortion[0], self.distortion[1]

        def step(_, q):
            r2 = jnp.sum(q * q, axis=-1, keepdims=True)
            return q_d / (1 + k1 * r2 + k2 * r2 * r2)

        return self.focal_length * jax.lax.fori_loop(0, iterations, step, q_d)

    def project(self, scene_points: Float[Array, "n 3"], *, grid: int = 16) -> RigProjection:
        """The pixels of scene points (in the mirror's frame), exactly: `forward_project`, then the lens.

        Differentiable with respect to every parameter of the rig and the scene points.

        **Arguments:**

        - `scene_points`: shape `(n, 3)`.
        - `grid`: `forward_project`'s initial-guess grid (static).

        **Returns:** a `RigProjection`.
        """
        projection = forward_project(self.camera, self.mirror, scene_points, grid=grid)
        return RigProjection(self.distort(projection.image_points), projection.ok, projection.mirror_points)

"""The pinhole camera: intrinsics, centre and rotation; pixels ↔ metric image coordinates; rays."""

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float

from ._misc import check_finite, check_positive, check_shape, float_array, is_concrete, unit

# The largest entry of RᵀR − I accepted for a rotation matrix.
_ROTATION_TOLERANCE = 1e-6


class Camera(eqx.Module):
    """A pinhole camera.

    Camera frame: the image plane lies at distance `focal_length` in front of the centre, along the camera's
    third axis. The metric image point `m = (m1, m2)` (metres on the image plane) is the world point
    `centre + rotation @ (m1, m2, focal_length)`. With the default identity rotation the camera axes are the
    world axes and the camera looks along +x3, as in Gonçalves & Araújo.

    Pixels: `m = (uv - principal_point) * pixel_pitch`. When `image_size = (width, height)` is given, the
    image covers `0 ≤ u ≤ width`, `0 ≤ v ≤ height` pixels (pixel edges) and `in_image` tests against it.

    **Arguments:**

    - `focal_length`: in metres, positive.
    - `principal_point`: `(u0, v0)` in pixels (default `(0, 0)`).
    - `pixel_pitch`: metres per pixel, positive (default 10 µm).
    - `centre`: the optical centre in world coordinates, shape `(3,)` (default the origin).
    - `rotation`: camera-to-world rotation, shape `(3, 3)`; its columns are the camera axes in world
      coordinates (default the identity).
    - `image_size`: `(width, height)` in pixels, or `None` for an unbounded image plane. Static.

    Concrete parameters that are not finite (NaN, ±∞) raise `ValueError` naming the field.
    """

    focal_length: Float[Array, ""] = eqx.field(converter=float_array)
    principal_point: Float[Array, "2"] = eqx.field(converter=float_array, default=(0.0, 0.0))
    pixel_pitch: Float[Array, ""] = eqx.field(converter=float_array, default=10e-6)
    centre: Float[Array, "3"] = eqx.field(converter=float_array, default=(0.0, 0.0, 0.0))
    rotation: Float[Array, "3 3"] = eqx.field(
        converter=float_array, default=((1, 0, 0), (0, 1, 0), (0, 0, 1))
    )
    image_size: tuple[int, int] | None = eqx.field(static=True, default=None)

    def __check_init__(self):
        check_shape("focal_length", self.focal_length, ())
        check_shape("principal_point", self.principal_point, (2,))
        check_shape("pixel_pitch", self.pixel_pitch, ())
        check_shape("centre", self.centre, (3,))
        check_shape("rotation", self.rotation, (3, 3))
        if self.image_size is not None:
            if len(self.image_size) != 2 or min(self.image_size) <= 0:
                raise ValueError(f"image_size must be (width, height) > 0 pixels, got {self.image_size}")
        check_finite(
            "Camera",
            focal_length=self.focal_length,
            principal_point=self.principal_point,
            pixel_pitch=self.pixel_pitch,
            centre=self.centre,
            rotation=self.rotation,
        )
        check_positive(focal_length=self.focal_length, pixel_pitch=self.pixel_pitch)
        if is_concrete(self.rotation):
            # numpy on the concrete value (as in `_misc.all_finite`)
            rotation = np.asarray(self.rotation)
            err = np.max(np.abs(rotation.T @ rotation - np.eye(3)))
            if not err < _ROTATION_TOLERANCE or not np.linalg.det(rotation) > 0:
                raise ValueError(f"rotation must be a proper rotation matrix, got {self.rotation}")

    def pixel_to_metric(self, uv: Float[ArrayLike, "2"]) -> Float[Array, "2"]:
        """Metric image coordinates of a pixel position.

        **Arguments:**

        - `uv`: pixel coordinates, shape `(2,)`.

        **Returns:** `m = (uv - principal_point) * pixel_pitch`, metres.
        """
        uv = float_array(uv)
        check_shape("uv", uv, (2,))
        return (uv - self.principal_point) * self.pixel_pitch

    def metric_to_pixel(self, m: Float[ArrayLike, "2"]) -> Float[Array, "2"]:
        """Pixel position of metric image coordinates (the inverse of `pixel_to_metric`).

        **Arguments:**

        - `m`: metric image coordinates, shape `(2,)`.

        **Returns:** pixel coordinates `uv`.
        """
        m = float_array(m)
        check_shape("m", m, (2,))
        return m / self.pixel_pitch + self.principal_point

    def ray(self, m: Float[ArrayLike, "2"]) -> Float[Array, "3"]:
        """The unit direction, in world coordinates, of the camera ray through an image point (the paper's Vr).

        **Arguments:**

        - `m`: metric image coordinates, shape `(2,)`.

        **Returns:** `rotation @ (m1, m2, f) / ‖(m1, m2, f)‖`.
        """
        m = float_array(m)
        check_shape("m", m, (2,))
        return unit(self.rotation @ jnp.concatenate([m, self.focal_length[None]]))

    def depth(self, x: Float[ArrayLike, "3"]) -> Float[Array, ""]:
        """Depth of a world point along the optical axis (positive in front of the camera).

        **Arguments:**

        - `x`: world point, shape `(3,)`.

        **Returns:** the third camera coordinate of `x`.
        """
        return (self.rotation.T @ (float_array(x) - self.centre))[2]

    def project(self, x: Float[ArrayLike, "3"]) -> Float[Array, "2"]:
        """Metric image point of a world point.

        Points at zero depth get a finite placeholder instead of a division by zero; test `depth(x) > 0` to
        know whether the point is in front of the camera.

        **Arguments:**

        - `x`: world point, shape `(3,)`.

        **Returns:** `m = f (d1, d2) / d3` with `d = rotation.T @ (x - centre)`.
        """
        x = float_array(x)
        check_shape("x", x, (3,))
        d = self.rotation.T @ (x - self.centre)
        d3 = jnp.where(d[2] == 0, 1.0, d[2])
        return self.focal_length * d[:2] / d3

    def in_image(self, m: Float[ArrayLike, "2"]) -> Bool[Array, ""]:
        """Whether a metric image point falls inside the image (always true without `image_size`).

        **Arguments:**

        - `m`: metric image coordinates, shape `(2,)`.

        **Returns:** a boolean scalar.
        """
        if self.image_size is None:
            return jnp.array(True)
        uv = self.metric_to_pixel(m)
        size = jnp.asarray(self.image_size, dtype=uv.dtype)
        return jnp.all((uv >= 0) & (uv <= size))

    def image_corners(self) -> Float[Array, "2 2"]:
        """Metric coordinates of the image's lower-left and upper-right corners.

        Without `image_size`, a square of half-width `focal_length` around the principal point (a 90° field of
        view), which `forward_project` uses to seed its search.

        **Returns:** `[[m1_min, m2_min], [m1_max, m2_max]]`.
        """
        if self.image_size is None:
            return jnp.stack([-self.focal_length, self.focal_length])[:, None] * jnp.ones(2)[None, :]
        lo = self.pixel_to_metric(jnp.zeros(2))
        hi = self.pixel_to_metric(jnp.asarray(self.image_size, dtype=self.principal_point.dtype))
        return jnp.stack([lo, hi])

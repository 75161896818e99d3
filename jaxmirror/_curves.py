"""Scene curves parameterised by τ, and their exact projection through the mirror with the image flow dm/dτ."""

import abc
from collections.abc import Callable, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Bool, Float

from ._camera import Camera
from ._mirrors import MirrorOfRevolution
from ._misc import check_shape, float_array, unit
from ._reflection import ProjectionStatus, forward_project


class SceneCurve(eqx.Module):
    """A curve in the scene, `τ ↦ P(τ)` (abstract). Call it on a scalar τ to get a point `(3,)`."""

    @abc.abstractmethod
    def __call__(self, tau: Float[ArrayLike, ""]) -> Float[Array, "3"]:
        """The scene point at `tau`.

        **Arguments:**

        - `tau`: the curve parameter (a scalar).

        **Returns:** the point, shape `(3,)`.
        """


class LineSegment(SceneCurve):
    """The segment `P(τ) = start + τ (end − start)`, `τ ∈ [0, 1]`.

    **Arguments:**

    - `start`, `end`: the end points, shape `(3,)`.
    """

    start: Float[Array, "3"] = eqx.field(converter=float_array)
    end: Float[Array, "3"] = eqx.field(converter=float_array)

    def __check_init__(self):
        check_shape("start", self.start, (3,))
        check_shape("end", self.end, (3,))

    def __call__(self, tau):
        return self.start + tau * (self.end - self.start)


class Polygon(SceneCurve):
    """A closed polygon through `vertices`, parameterised by arc length: `τ ∈ [0, 1)` runs once around it.

    `P(0)` is the first vertex; τ is the fraction of the perimeter travelled; τ is taken modulo 1.

    **Arguments:**

    - `vertices`: the corners in order, shape `(k, 3)`, `k ≥ 3`.
    """

    vertices: Float[Array, "k 3"] = eqx.field(converter=float_array)

    def __check_init__(self):
        if self.vertices.ndim != 2 or self.vertices.shape[1] != 3 or self.vertices.shape[0] < 3:
            raise ValueError(f"vertices must have shape (k, 3) with k ≥ 3, got {self.vertices.shape}")

    @classmethod
    def rectangle(
        cls,
        centre: Float[ArrayLike, "3"] | Sequence[float],
        width: ArrayLike,
        height: ArrayLike,
        *,
        axes=None,
    ) -> "Polygon":
        """An axis-aligned rectangle in the plane spanned by `axes`.

        **Arguments:**

        - `centre`: its centre, shape `(3,)`.
        - `width`, `height`: side lengths along the first and second axis.
        - `axes`: two orthogonal unit vectors `(u, v)` spanning its plane (default x1 and x2: horizontal).

        **Returns:** the `Polygon`, corners counter-clockwise about `u × v` starting at `centre − u w/2 − v h/2`.
        """
        centre = float_array(centre)
        check_shape("centre", centre, (3,))
        u, v = float_array(((1.0, 0.0, 0.0), (0.0, 1.0, 0.0)) if axes is None else axes)
        hw, hh = float_array(width) / 2, float_array(height) / 2
        signs = ((-1, -1), (1, -1), (1, 1), (-1, 1))
        return cls(jnp.stack([centre + su * hw * u + sv * hh * v for su, sv in signs]))

    @classmethod
    def square(
        cls, centre: Float[ArrayLike, "3"] | Sequence[float], side: ArrayLike, *, axes=None
    ) -> "Polygon":
        """A square; see `rectangle`.

        **Arguments:**

        - `centre`: its centre, shape `(3,)`.
        - `side`: its side length.
        - `axes`: two orthogonal unit vectors spanning its plane (default horizontal).

        **Returns:** the `Polygon`.
        """
        return cls.rectangle(centre, side, side, axes=axes)

    def __call__(self, tau):
        ends = jnp.roll(self.vertices, -1, axis=0)
        lengths = jnp.linalg.norm(ends - self.vertices, axis=1)
        cumulative = jnp.concatenate([jnp.zeros(1), jnp.cumsum(lengths)])
        s = jnp.mod(tau, 1.0) * cumulative[-1]
        k = jnp.clip(jnp.searchsorted(cumulative, s, side="right") - 1, 0, self.vertices.shape[0] - 1)
        fraction = (s - cumulative[k]) / lengths[k]
        return self.vertices[k] + fraction * (ends[k] - self.vertices[k])


class Circle(SceneCurve):
    """The circle `P(τ) = centre + radius (cos 2πτ u + sin 2πτ v)`, `τ ∈ [0, 1)`.

    **Arguments:**

    - `centre`: shape `(3,)`.
    - `radius`: positive.
    - `normal`: the plane's normal, shape `(3,)` (default +x3: a horizontal circle). `u`, `v` complete it to a
      right-handed frame.
    """

    centre: Float[Array, "3"] = eqx.field(converter=float_array)
    radius: Float[Array, ""] = eqx.field(converter=float_array)
    normal: Float[Array, "3"] = eqx.field(converter=float_array, default=(0.0, 0.0, 1.0))

    def __check_init__(self):
        check_shape("centre", self.centre, (3,))
        check_shape("radius", self.radius, ())
        check_shape("normal", self.normal, (3,))

    def __call__(self, tau):
        n = unit(self.normal)
        # Any vector not parallel to n seeds the frame; pick the world axis least aligned with it.
        seed = jnp.eye(3)[jnp.argmin(jnp.abs(n))]
        u = unit(seed - jnp.dot(seed, n) * n)
        v = jnp.cross(n, u)
        angle = 2 * jnp.pi * tau
        return self.centre + self.radius * (jnp.cos(angle) * u + jnp.sin(angle) * v)


class FunctionCurve(SceneCurve):
    """Any curve given as a differentiable function `fn(τ) -> (3,)`.

    **Arguments:**

    - `fn`: the function (an `eqx.Module` if its parameters should be differentiable).
    """

    fn: Callable[[Float[Array, ""]], Float[Array, "3"]]

    def __check_init__(self):
        if not callable(self.fn):
            raise ValueError(f"fn must be callable, got {type(self.fn)}")
        out = jax.eval_shape(self.fn, jax.ShapeDtypeStruct((), jnp.result_type(float)))
        if getattr(out, "shape", None) != (3,):
            raise ValueError(f"fn must map a scalar τ to a point of shape (3,), it returned {out}")

    def __call__(self, tau):
        return self.fn(tau)


class CurveProjection(eqx.Module):
    """A scene curve projected through the mirror at parameters `taus`.

    **Fields:**

    - `taus`: `(n,)`, the curve parameters.
    - `scene_points`: `(n, 3)`, `P(τ)`.
    - `mirror_points`: `(n, 3)`, the reflection points.
    - `image_points`: `(n, 2)`, metric image points `m(τ)`.
    - `image_flow`: `(n, 2)`, the exact image flow `dm/dτ` (one-sided, from above, at a polygon's corners).
    - `ok`: `(n,)`, whether each point was found and is in the image.
    - `status`: the `forward_project` `ProjectionStatus` of each point (`(n,)`).
    """

    taus: Float[Array, " n"]
    scene_points: Float[Array, "n 3"]
    mirror_points: Float[Array, "n 3"]
    image_points: Float[Array, "n 2"]
    image_flow: Float[Array, "n 2"]
    ok: Bool[Array, " n"]
    status: ProjectionStatus


def project_curve(
    camera: Camera,
    mirror: MirrorOfRevolution,
    curve: SceneCurve,
    taus: Float[ArrayLike, " n"],
    **solver_options,
) -> CurveProjection:
    """Project a scene curve through the mirror, with its exact image flow.

    The image flow `dm/dτ` is the forward-mode derivative (`jax.jvp`) of `τ ↦ m(τ)` through the curve, the
    solve of the law of reflection (implicit differentiation) and the camera, not a finite difference.

    **Arguments:**

    - `camera`: the `Camera`.
    - `mirror`: the mirror.
    - `curve`: any `SceneCurve`.
    - `taus`: the curve parameters, shape `(n,)`.
    - `**solver_options`: keyword options of `forward_project` (`grid`, `solver`, `max_steps`, ...).

    **Returns:** a `CurveProjection`; `image_flow` is zero where `ok` is false.
    """
    taus = float_array(taus)
    if taus.ndim != 1:
        raise ValueError(f"taus must have shape (n,), got {taus.shape}")

    def image(t):
        scene = jax.vmap(curve)(t)
        projection = forward_project(camera, mirror, scene, **solver_options)
        return projection.image_points, (scene, projection)

    m, flow, (scene, projection) = jax.jvp(image, (taus,), (jnp.ones_like(taus),), has_aux=True)
    flow = jnp.where(projection.ok[:, None], flow, 0.0)
    return CurveProjection(taus, scene, projection.mirror_points, m, flow, projection.ok, projection.status)

"""The package's shared helpers: array conversion and checks, guarded norms and roots, the centred conic frame,
the robust losses of the calibrations.

Everything here sits below every other module of jaxmirror (it imports none of them).
"""

from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float


def float_array(x: Any) -> Array:
    """`x` as an array of the default floating dtype (float64 under x64).

    `x` is anything `jnp.asarray` takes (nested tuples too: the fields that convert with this accept them)."""
    return jnp.asarray(x, dtype=jnp.result_type(float))


def is_concrete(*xs) -> bool:
    """Whether none of `xs` is a tracer (so their values may be inspected at trace time)."""
    return not any(isinstance(x, jax.core.Tracer) for x in xs)


def all_finite(*xs) -> bool:
    """Whether every concrete array among `xs` is finite (tracers pass: they are checked by value later)."""
    # numpy on the concrete values: inside a trace (a constant closed over by a jitted function) a jnp
    # operation gives a tracer even of a constant, which bool() cannot read
    return all(bool(np.all(np.isfinite(np.asarray(x)))) for x in xs if is_concrete(x))


def check_finite(owner: str, **fields) -> None:
    """Raise `ValueError` naming the field unless each concrete one of `fields` is finite (tracers pass)."""
    for name, x in fields.items():
        if not all_finite(x):
            raise ValueError(f"{owner}: `{name}` must be finite, got {x}")


def check_positive(**fields) -> None:
    """Raise `ValueError` naming the field unless each concrete one of `fields` is positive (tracers pass)."""
    for name, x in fields.items():
        # numpy, as in `all_finite`: a jnp comparison inside a trace is a tracer even of a constant
        if is_concrete(x) and not np.asarray(x) > 0:
            raise ValueError(f"{name} must be positive, got {x}")


def check_shape(name: str, x: Array, shape: tuple[int, ...]) -> None:
    """Raise `ValueError` naming `name` unless `x.shape == shape`."""
    if x.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {x.shape}")


def tiny(x: ArrayLike) -> float:
    """The smallest positive normal number of `x`'s floating dtype: the guard against division by zero."""
    return float(jnp.finfo(jnp.result_type(x)).tiny)


def safe_sqrt(x: Float[ArrayLike, "*shape"]) -> Float[Array, "*shape"]:
    """`√x` for `x > 0`, and 0 (with zero gradient, not NaN or ∞) for `x ≤ 0`."""
    positive = x > 0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, x, 1.0)), 0.0)


def safe_norm(v: Float[ArrayLike, "*batch k"], axis: int = -1) -> Float[Array, "*batch"]:
    """Euclidean norm whose gradient is zero (not NaN) at the zero vector.

    **Arguments:**

    - `v`: the vectors.
    - `axis`: the axis to reduce.

    **Returns:** the norms.
    """
    return safe_sqrt(jnp.sum(v * v, axis=axis))


def unit(v: Float[ArrayLike, "*batch k"]) -> Float[Array, "*batch k"]:
    """`v / ‖v‖` along the last axis, and the zero vector (with zero gradient) for `v = 0`.

    **Arguments:**

    - `v`: vectors, the last axis their components.

    **Returns:** the unit vectors along `v`.
    """
    n = safe_norm(v)
    return v / jnp.where(n > 0, n, 1.0)[..., None]


class CentredFrame(eqx.Module):
    """The centred, dimensionless frame of a patch of mirror points, in which conic fits are solved.

    A mirror patch a few centimetres across seen from several centimetres away has heights x3 that vary
    little, so the columns x3², x3 and 1 of A, B and C are nearly parallel. Writing
    `F = ρ² + A d² + B' d − C'` with `d = x3 − pivot` about the patch's mean height, and dividing lengths by
    its RMS radius (`scale`), removes that: the unknowns are `(A, B'/ℓ, C'/ℓ²)`.

    **Fields:**

    - `pivot`: the mean height of the patch.
    - `scale`: its RMS distance from the axis, ℓ (or 10⁻³ of its distance from the camera for a patch on the
      axis).
    """

    pivot: Float[Array, ""]
    scale: Float[Array, ""]

    @classmethod
    def of(cls, x: Float[ArrayLike, "n 3"], centre: Float[ArrayLike, "3"]) -> "CentredFrame":
        """The frame of the mirror points `x` seen from the camera centre `centre` (carries no derivatives)."""
        rms_radius = jnp.sqrt(jnp.mean(x[:, 0] ** 2 + x[:, 1] ** 2))
        # A patch on the axis has no radius; the distance from the camera then sets the scale.
        floor = 1e-3 * jnp.mean(safe_norm(x - centre[None, :]))
        return jax.lax.stop_gradient(cls(jnp.mean(x[:, 2]), jnp.maximum(rms_radius, floor)))

    def local(self, A, B, C) -> Float[Array, "3"]:
        """`(A, B'/ℓ, C'/ℓ²)` of the conic `(A, B, C)`: the frame's unknowns."""
        z, s = self.pivot, self.scale
        return jnp.stack([A, (B + 2 * A * z) / s, (C - A * z**2 - B * z) / s**2])

    def physical(self, u: Float[ArrayLike, "3"]) -> Float[Array, "3"]:
        """`(A, B, C)` from the frame's unknowns `(A, B'/ℓ, C'/ℓ²)` (the inverse of `local`)."""
        z, s = self.pivot, self.scale
        A, local_B, local_C = u[0], u[1] * s, u[2] * s**2
        return jnp.stack([A, local_B - 2 * A * z, local_C + local_B * z - A * z**2])


def check_points(image_points, scene_points, minimum: int, name: str) -> tuple[Array, Array]:
    """Image points `(n, 2)` and scene points `(n, 3)` as float arrays, `n >= minimum`; `ValueError` otherwise."""
    image_points = float_array(image_points)
    scene_points = float_array(scene_points)
    if image_points.ndim != 2 or image_points.shape[1] != 2:
        raise ValueError(f"{name}: `image_points` must have shape (n, 2), got {image_points.shape}")
    if scene_points.shape != (image_points.shape[0], 3):
        raise ValueError(
            f"{name}: `scene_points` must have shape ({image_points.shape[0]}, 3) to match `image_points`, "
            f"got {scene_points.shape}"
        )
    if image_points.shape[0] < minimum:
        raise ValueError(
            f"{name}: needs at least {minimum} points, got {image_points.shape[0]} (fewer equations than "
            "unknowns)"
        )
    return image_points, scene_points


def finite_points(image_points: Array, scene_points: Array) -> tuple[Array, Array, Array]:
    """Non-finite pairs of image and scene points swapped for a finite pair, and which pairs were finite.

    The stand-in is the first finite pair (the origin if there is none) and carries no derivative: the first
    `where` of the double-where pattern, so that a NaN reaches neither a solve nor a gradient.

    **Returns:** `(image_points, scene_points, finite)`, `finite` of shape `(n,)`.
    """
    finite = jnp.all(jnp.isfinite(image_points), axis=1) & jnp.all(jnp.isfinite(scene_points), axis=1)
    first = jnp.argmax(finite)

    def swap(x):
        stand_in = jax.lax.stop_gradient(jnp.where(finite[first], x[first], jnp.zeros_like(x[first])))
        return jnp.where(finite[:, None], x, stand_in[None, :])

    return swap(image_points), swap(scene_points), finite


LOSSES = ("squared", "huber", "cauchy")
# With a robust loss, a seen point whose residual exceeds this many `loss_scale`s is an outlier.
OUTLIER_SCALES = 3.0
# Below this s = ‖r‖²/δ², the Cauchy factor √(log(1 + s)/s) is its series 1 − s/4 (no 0/0, exact to 1e-16).
CAUCHY_SERIES = 1e-8


def robust_residuals(loss: str, scale, r: Float[Array, "n c"]) -> Float[Array, "n c"]:
    """Per-point residuals rescaled so that their sum of squares is the robust cost: `r √(ρ(s)/s)`,
    `s = ‖r‖²/δ²`, with ρ(s) = s (squared), 2√s − 1 beyond s = 1 (Huber), log(1 + s) (Cauchy)."""
    if loss == "squared":
        return r
    s = jnp.sum(r * r, axis=1) / scale**2
    small = s <= CAUCHY_SERIES if loss == "cauchy" else s <= 1.0
    t = jnp.where(small, 1.0, s)  # the second `where`'s safe argument
    if loss == "huber":
        factor = jnp.sqrt((2 * jnp.sqrt(t) - 1) / t)
    else:
        factor = jnp.sqrt(jnp.log1p(t) / t)
    return r * jnp.where(small, 1.0 if loss == "huber" else 1.0 - s / 4, factor)[:, None]


def computed_once(*arrays):
    """The arrays (of one shape), computed in one loop.

    XLA's CPU backend gives every elementwise output its own fusion, which recomputes all it needs of the
    shared terms (a Newton step's Jacobian, three times over for the step's three components; a recovery
    stage's 3×3 adjugate for each of its 13 coefficients), but fuses the operands of one variadic reduction
    into one multi-output loop that computes each shared term once. So each array is summed with a zero over a
    new axis of length 2, all in one `lax.reduce` (exact: `a + 0 = a`, up to the sign of a zero; differentiable).

    **Arguments:**

    - `arrays`: arrays of one shape and dtype.

    **Returns:**

    The same arrays, as a list.
    """
    # The zeros from `a` itself (`where(True, 0, a)`), so that they share its batch axes and sharding under a
    # caller's `vmap` of a sharded batch (`zeros_like` would be unbatched, and stacking a sharded array with a
    # replicated one is refused under explicit sharding).
    return jax.lax.reduce(
        [jnp.stack([a, jnp.where(True, 0.0, a)], axis=-1) for a in arrays],
        [jnp.zeros((), a.dtype) for a in arrays],
        lambda xs, ys: [a + b for a, b in zip(xs, ys, strict=True)],
        (arrays[0].ndim,),
    )

"""Rigid motions of the floor (a rotation about the vertical Y axis and a translation in X and Z), and
Kovar, Gleicher and Pighin's closed-form alignment of two weighted point clouds.

Convention used throughout jaxmotion: `Alignment(theta, x0, z0)` maps a point `p` to
`R_y(theta) p + (x0, 0, z0)`, with `R_y(theta) (x, y, z) = (x cos θ + z sin θ, y, −x sin θ + z cos θ)`.
"""

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float


def safe_sqrt(x: Array) -> Array:
    """`sqrt(max(x, 0))` whose gradient is zero, not infinite or NaN, at `x <= 0`."""
    positive = x > 0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, x, 1)), 0)


def safe_atan2(y: Array, x: Array) -> Array:
    """`atan2(y, x)`, zero with a zero gradient where `x = y = 0` (plain `atan2` has a NaN gradient there)."""
    degenerate = (x == 0) & (y == 0)
    return jnp.where(degenerate, 0, jnp.arctan2(jnp.where(degenerate, 0, y), jnp.where(degenerate, 1, x)))


def rotate_y(vectors: Float[Array, "*batch 3"], theta: Float[Array, "*batch"]) -> Float[Array, "*batch 3"]:
    """Rotate vectors about the vertical (Y) axis.

    **Arguments:**

    - `vectors`: vectors `(x, y, z)` in the last axis.
    - `theta`: the angle in radians, with the shape of `vectors` less its last axis.

    **Returns:**

    `(x cos θ + z sin θ, y, −x sin θ + z cos θ)`, shaped like `vectors`.
    """
    if jnp.shape(theta) != vectors.shape[:-1]:
        raise ValueError(f"theta has shape {jnp.shape(theta)}; rotate_y needs {vectors.shape[:-1]}")
    c, s = jnp.cos(theta), jnp.sin(theta)
    x, y, z = vectors[..., 0], vectors[..., 1], vectors[..., 2]
    return jnp.stack([c * x + s * z, y, c * z - s * x], axis=-1)


class Alignment(eqx.Module):
    """A rigid motion of the floor, or an array of them: `p ↦ R_y(theta) p + (x0, 0, z0)`.

    `point_cloud_distance(..., return_alignment=True)` returns one per pair of windows: the motion that carries
    B's window onto A's.
    """

    theta: Float[Array, "*shape"]
    x0: Float[Array, "*shape"]
    z0: Float[Array, "*shape"]

    def __check_init__(self):
        if not (jnp.shape(self.theta) == jnp.shape(self.x0) == jnp.shape(self.z0)):
            raise ValueError(
                f"Alignment fields differ in shape: theta {jnp.shape(self.theta)}, x0 {jnp.shape(self.x0)}, "
                f"z0 {jnp.shape(self.z0)}"
            )

    def apply(self, points: Float[Array, "*batch 3"]) -> Float[Array, "*batch 3"]:
        """Move points by this (single, scalar) alignment.

        **Arguments:**

        - `points`: points `(x, y, z)` in the last axis, any leading shape. For an array of alignments, use
            `jax.vmap`.

        **Returns:**

        `R_y(theta) p + (x0, 0, z0)` for every point `p`.
        """
        if jnp.ndim(self.theta) != 0:
            raise ValueError(
                f"Alignment.apply needs a single alignment, got theta of shape {jnp.shape(self.theta)}"
            )
        theta = jnp.broadcast_to(self.theta, points.shape[:-1])
        shift = jnp.stack([self.x0, jnp.zeros_like(self.x0), self.z0])
        return rotate_y(points, theta) + shift.reshape((1,) * (points.ndim - 1) + (3,))


def floor_alignment(
    p: Float[Array, "n 3"], q: Float[Array, "n 3"], weights: Float[Array, " n"] | None = None
) -> tuple[Float[Array, ""], Alignment]:
    """Kovar, Gleicher and Pighin's distance between two corresponding point clouds, minimised in closed form
    over the floor motions of the second.

    **Arguments:**

    - `p`, `q`: corresponding points (metres, Y up); `q[i]` is matched with `p[i]`.
    - `weights`: a non-negative weight per point with a positive sum (default: all `1/n`).

    **Returns:**

    `(distance, alignment)`: `min over T of Σ w_i ‖p_i − T q_i‖²` over floor motions `T`, and the minimising
    `T` as an `Alignment` (θ from `atan2`, so the minimum rather than the maximum of Kovar's `atan` form).
    """
    if p.ndim != 2 or p.shape[-1] != 3 or q.shape != p.shape:
        raise ValueError(f"p and q must both have shape (n, 3); got {p.shape} and {q.shape}")
    n = p.shape[0]
    w = jnp.full((n,), 1 / n, dtype=p.dtype) if weights is None else jnp.asarray(weights)
    if w.shape != (n,):
        raise ValueError(f"weights must have shape ({n},), got {w.shape}")
    total = jnp.sum(w)
    pxz, qxz = p[:, [0, 2]], q[:, [0, 2]]
    mp = w @ pxz / total
    mq = w @ qxz / total
    pc, qc = pxz - mp[None, :], qxz - mq[None, :]
    a = jnp.sum(w * (pc[:, 0] * qc[:, 0] + pc[:, 1] * qc[:, 1]))
    b = jnp.sum(w * (pc[:, 0] * qc[:, 1] - pc[:, 1] * qc[:, 0]))
    spread = jnp.sum(w * (jnp.sum(pc**2, axis=1) + jnp.sum(qc**2, axis=1) + (p[:, 1] - q[:, 1]) ** 2))
    distance = jnp.maximum(spread - 2 * safe_sqrt(a**2 + b**2), 0)
    theta = safe_atan2(b, a)
    c, s = jnp.cos(theta), jnp.sin(theta)
    x0 = mp[0] - (c * mq[0] + s * mq[1])
    z0 = mp[1] - (c * mq[1] - s * mq[0])
    return distance, Alignment(theta, x0, z0)

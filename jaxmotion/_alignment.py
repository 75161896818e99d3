"""Rigid motions of the floor (a rotation about the vertical Y axis and a translation in X and Z), and
Kovar, Gleicher and Pighin's closed-form alignment of two weighted point clouds.

Convention used throughout jaxmotion: `Alignment(theta, x0, z0)` maps a point `p` to
`R_y(theta) p + (x0, 0, z0)`, with `R_y(theta) (x, y, z) = (x cos θ + z sin θ, y, −x sin θ + z cos θ)`.
"""

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from ._misc import namespace, safe_sqrt


def safe_atan2(y: Array, x: Array) -> Array:
    """`atan2(y, x)`, zero with a zero gradient where `x = y = 0` (plain `atan2` has a NaN gradient there).

    In float32 it is computed by `_atan2_float32`, which vectorises; float64 keeps `jnp.arctan2`.
    """
    degenerate = (x == 0) & (y == 0)
    y, x = jnp.where(degenerate, 0, y), jnp.where(degenerate, 1, x)
    atan2 = _atan2_float32 if jnp.result_type(y, x) == jnp.float32 else jnp.arctan2
    return jnp.where(degenerate, 0, atan2(y, x))


@jax.custom_jvp
def _atan2_float32(y: Array, x: Array) -> Array:
    """`atan2` from arithmetic and selects only, to float32 accuracy (a few 1e-7 rad, like `jnp.arctan2`).

    XLA's CPU `atan2` is a scalar call per element (about 28 ns); this one vectorises (about 2 ns), which
    makes the all-pairs alignments of `point_cloud_distance` several times faster. Cephes' single-precision
    arctangent: `t = min(|x|, |y|) / max(|x|, |y|)` in [0, 1], reduced to |u| <= tan(π/8) by
    `atan(t) = π/4 + atan((t − 1) / (t + 1))`, then an odd polynomial; octant and quadrant by symmetry.
    """
    ax, ay = jnp.abs(x), jnp.abs(y)
    big = jnp.maximum(ax, ay)
    t = jnp.minimum(ax, ay) / jnp.where(big == 0, 1, big)
    reduced = t > math.tan(math.pi / 8)
    u = jnp.where(reduced, (t - 1) / (t + 1), t)
    z = u * u
    poly = (((8.05374449538e-2 * z - 1.38776856032e-1) * z + 1.99777106478e-1) * z - 3.33329491539e-1) * z
    angle = jnp.where(reduced, math.pi / 4, 0) + (u + u * poly)
    angle = jnp.where(ay > ax, math.pi / 2 - angle, angle)
    angle = jnp.where(x < 0, math.pi - angle, angle)
    return jnp.where(y < 0, -angle, angle)


@_atan2_float32.defjvp
def _atan2_float32_jvp(primals, tangents):
    # The exact derivative, not the polynomial's; scaled by the larger magnitude, as x² + y² under- or
    # overflows float32 beyond 1e∓19.
    (y, x), (dy, dx) = primals, tangents
    big = jnp.maximum(jnp.abs(x), jnp.abs(y))
    big = jnp.where(big == 0, 1, big)
    xs, ys = x / big, y / big
    return _atan2_float32(y, x), (xs * dy - ys * dx) / (big * (xs * xs + ys * ys))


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
    B's window onto A's; `TransitionDatabase.alignment` holds them per pair of windows, and synthesis and path
    following compose them along a walk. Fields may be JAX or numpy arrays; the methods compute with numpy when
    every field involved is numpy (host-side graph work, which should not compile per shape), else with JAX.
    Indexing (`alignment[i, j]`) indexes every field.
    """

    theta: Float[ArrayLike, "*shape"]
    x0: Float[ArrayLike, "*shape"]
    z0: Float[ArrayLike, "*shape"]

    def __check_init__(self):
        if not (jnp.shape(self.theta) == jnp.shape(self.x0) == jnp.shape(self.z0)):
            raise ValueError(
                f"Alignment fields differ in shape: theta {jnp.shape(self.theta)}, x0 {jnp.shape(self.x0)}, "
                f"z0 {jnp.shape(self.z0)}"
            )

    @staticmethod
    def identity(shape: tuple[int, ...] = ()) -> "Alignment":
        """The identity floor motion (numpy zeros of `shape`)."""
        return Alignment(np.zeros(shape), np.zeros(shape), np.zeros(shape))

    @property
    def shape(self) -> tuple[int, ...]:
        return jnp.shape(self.theta)

    def __getitem__(self, index) -> "Alignment":
        return Alignment(self.theta[index], self.x0[index], self.z0[index])

    def rotate(self, vectors: Float[ArrayLike, "*batch 3"]) -> Float[ArrayLike, "*batch 3"]:
        """Turn vectors (velocities, momenta) by the rotation alone: `R_y(theta) v`.

        **Arguments:**

        - `vectors`: `(x, y, z)` in the last axis; the alignment's shape broadcasts against the leading axes.

        **Returns:**

        The turned vectors, of the broadcast shape.
        """
        xp = namespace(self.theta, vectors)
        c, s = xp.cos(self.theta), xp.sin(self.theta)
        x, y, z = vectors[..., 0], vectors[..., 1], vectors[..., 2]
        return xp.stack([c * x + s * z, xp.broadcast_to(y, (c * x).shape), c * z - s * x], axis=-1)

    def apply(self, points: Float[ArrayLike, "*batch 3"]) -> Float[ArrayLike, "*batch 3"]:
        """Move points by this alignment.

        **Arguments:**

        - `points`: points `(x, y, z)` in the last axis; the alignment's shape broadcasts against the leading
            axes (a single alignment moves every point; one per point moves each by its own).

        **Returns:**

        `R_y(theta) p + (x0, 0, z0)` for every point `p`.
        """
        xp = namespace(self.theta, points)
        turned = self.rotate(points)
        zero = xp.zeros_like(turned[..., 1])
        return turned + xp.stack([self.x0 + zero, zero, self.z0 + zero], axis=-1)

    def compose(self, other: "Alignment") -> "Alignment":
        """`self ∘ other`: the floor motion that applies `other` first, then `self` (shapes broadcast).

        **Arguments:**

        - `other`: an `Alignment`.

        **Returns:**

        The `Alignment` with `theta = theta_1 + theta_2` and shift `R_y(theta_1) t_2 + t_1`.
        """
        xp = namespace(self.theta, other.theta)
        c, s = xp.cos(self.theta), xp.sin(self.theta)
        return Alignment(
            self.theta + other.theta,
            c * other.x0 + s * other.z0 + self.x0,
            -s * other.x0 + c * other.z0 + self.z0,
        )

    def inverse(self) -> "Alignment":
        """The floor motion that undoes this one: `p ↦ R_y(−theta) (p − t)`."""
        xp = namespace(self.theta)
        c, s = xp.cos(self.theta), xp.sin(self.theta)
        return Alignment(-self.theta, -(c * self.x0 - s * self.z0), -(s * self.x0 + c * self.z0))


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

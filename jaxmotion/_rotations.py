"""Rotation algebra: axis and Euler rotations, quaternions, the rotation log and exp, slerp."""

import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from ._misc import namespace

_AXES = {"X": 0, "Y": 1, "Z": 2}

# Below this squared norm a rotation vector or quaternion axis is treated as zero (series branch).
_TINY = 1e-24
# Floor of the discarded branches of Shepperd's method (the chosen one's leading term is at least 1).
_LEADING_FLOOR = 1e-12
# Quaternions closer than this in 1 - |q0 . q1| are slerped as normalised linear interpolation.
_NEAR_QUATERNION = 1e-9


def axis_rotation(axis: str, angle: Float[ArrayLike, "*batch"]) -> Float[ArrayLike, "*batch 3 3"]:
    """Rotation matrices about one coordinate axis (numpy in, numpy out; otherwise JAX).

    **Arguments:**

    - `axis`: `"X"`, `"Y"` or `"Z"`.
    - `angle`: angles in radians, any shape.

    **Returns:**

    Rotation matrices, shape `angle.shape + (3, 3)`, right-handed (`R @ x` rotates `x` by `angle`).
    """
    if axis.upper() not in _AXES:
        raise ValueError(f"axis_rotation: `axis` must be X, Y or Z, got {axis!r}")
    i = _AXES[axis.upper()]
    j, k = (i + 1) % 3, (i + 2) % 3
    xp = namespace(angle)
    angle = xp.asarray(angle)
    c, s = xp.cos(angle), xp.sin(angle)
    one, zero = xp.ones_like(c), xp.zeros_like(c)
    rows = [[zero] * 3 for _ in range(3)]
    rows[i][i] = one
    rows[j][j], rows[j][k] = c, -s
    rows[k][j], rows[k][k] = s, c
    return xp.stack([xp.stack(r, axis=-1) for r in rows], axis=-2)


def euler_to_matrix(angles: Float[ArrayLike, "*batch n"], order: str) -> Float[ArrayLike, "*batch 3 3"]:
    """Compose rotations about the axes in `order` as the matrix product in that order (BVH convention).

    numpy in, numpy out; otherwise JAX.

    `euler_to_matrix(a, "ZXY") = Rz(a[..., 0]) @ Rx(a[..., 1]) @ Ry(a[..., 2])`: the rotation applied to a
    point last is listed first. Angles in radians; `order` may repeat axes or have fewer than three.

    **Arguments:**

    - `angles`: `(..., n)` angles, radians.
    - `order`: `n` axis letters.

    **Returns:**

    `(..., 3, 3)` rotation matrices (the identity for `n = 0`).
    """
    xp = namespace(angles)
    angles = xp.asarray(angles)
    if angles.shape[-1] != len(order):
        raise ValueError(f"euler_to_matrix: {angles.shape[-1]} `angles` for `order` {order!r}")
    result = xp.broadcast_to(xp.eye(3, dtype=angles.dtype), angles.shape[:-1] + (3, 3))
    for n, axis in enumerate(order):
        result = result @ axis_rotation(axis, angles[..., n])
    return result


def matrix_to_euler(matrix: Float[ArrayLike, "*batch 3 3"], order: str) -> Float[ArrayLike, "*batch 3"]:
    """Inverse of `euler_to_matrix` for three distinct axes: angles with the middle one in [-π/2, π/2].

    numpy in, numpy out; otherwise JAX.

    **Arguments:**

    - `matrix`: `(..., 3, 3)` rotation matrices.
    - `order`: three distinct axis letters, e.g. `"ZXY"`.

    **Returns:**

    `(..., 3)` angles in radians, in `order`.
    """
    order = order.upper()
    if sorted(order) != ["X", "Y", "Z"]:
        raise ValueError(f"matrix_to_euler: `order` must be three distinct axes, got {order!r}")
    i, j, k = (_AXES[a] for a in order)
    # +1 for cyclic orders (XYZ, YZX, ZXY), -1 otherwise.
    sign = 1.0 if (j - i) % 3 == 1 else -1.0
    xp = namespace(matrix)
    m = xp.asarray(matrix)
    middle = xp.arcsin(xp.clip(sign * m[..., i, k], -1.0, 1.0))
    first = xp.arctan2(-sign * m[..., j, k], m[..., k, k])
    last = xp.arctan2(-sign * m[..., i, j], m[..., i, i])
    return xp.stack([first, middle, last], axis=-1)


def matrix_to_quaternion(matrix: Float[Array, "*batch 3 3"]) -> Float[Array, "*batch 4"]:
    """Unit quaternions `(w, x, y, z)` of rotation matrices (Shepperd's method, stable for every angle).

    **Arguments:**

    - `matrix`: `(..., 3, 3)` rotation matrices.

    **Returns:**

    `(..., 4)` unit quaternions; the sign is whichever the stable branch gives.
    """
    m = jnp.asarray(matrix)
    m00, m01, m02 = m[..., 0, 0], m[..., 0, 1], m[..., 0, 2]
    m10, m11, m12 = m[..., 1, 0], m[..., 1, 1], m[..., 1, 2]
    m20, m21, m22 = m[..., 2, 0], m[..., 2, 1], m[..., 2, 2]
    trace = m00 + m11 + m22
    candidates = jnp.stack(
        [
            jnp.stack([1 + trace, m21 - m12, m02 - m20, m10 - m01], axis=-1),
            jnp.stack([m21 - m12, 1 + m00 - m11 - m22, m01 + m10, m02 + m20], axis=-1),
            jnp.stack([m02 - m20, m01 + m10, 1 - m00 + m11 - m22, m12 + m21], axis=-1),
            jnp.stack([m10 - m01, m02 + m20, m12 + m21, 1 - m00 - m11 + m22], axis=-1),
        ],
        axis=-2,
    )
    leading = jnp.stack([1 + trace, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], axis=-1)
    # The largest leading term is at least 1, so its branch never divides by a small number; the others are
    # guarded only to keep their (discarded) gradients finite.
    scale = 0.5 / jnp.sqrt(jnp.maximum(leading, _LEADING_FLOOR))
    candidates = candidates * scale[..., None]
    best = jax.nn.one_hot(jnp.argmax(leading, axis=-1), 4, dtype=m.dtype)
    q = jnp.sum(candidates * best[..., None], axis=-2)
    return q / jnp.linalg.norm(q, axis=-1, keepdims=True)


def quaternion_to_matrix(quaternion: Float[Array, "*batch 4"]) -> Float[Array, "*batch 3 3"]:
    """Rotation matrices of quaternions `(w, x, y, z)` (normalised first).

    **Arguments:**

    - `quaternion`: `(..., 4)` nonzero quaternions.

    **Returns:**

    `(..., 3, 3)` rotation matrices.
    """
    q = jnp.asarray(quaternion)
    w, x, y, z = jnp.moveaxis(q / jnp.linalg.norm(q, axis=-1, keepdims=True), -1, 0)
    rows = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]
    return jnp.stack([jnp.stack(r, axis=-1) for r in rows], axis=-2)


def rotation_log(matrix: Float[Array, "*batch 3 3"]) -> Float[Array, "*batch 3"]:
    """The rotation vector (axis times angle, angle in [0, π]) of rotation matrices; finite gradients at 0.

    **Arguments:**

    - `matrix`: `(..., 3, 3)` rotation matrices.

    **Returns:**

    `(..., 3)` rotation vectors `θ u` with `rotation_exp(θ u) = matrix`.
    """
    q = matrix_to_quaternion(matrix)
    q = jnp.where(q[..., :1] < 0, -q, q)
    w, v = q[..., 0], q[..., 1:]
    n2 = jnp.sum(v * v, axis=-1)
    small = n2 < _TINY
    n = jnp.sqrt(jnp.where(small, 1.0, n2))
    factor = jnp.where(small, 2.0 / w, 2.0 * jnp.arctan2(n, w) / n)
    return factor[..., None] * v


def rotation_exp(rotvec: Float[Array, "*batch 3"]) -> Float[Array, "*batch 3 3"]:
    """Rotation matrices of rotation vectors (Rodrigues' formula), with finite gradients at zero.

    **Arguments:**

    - `rotvec`: `(..., 3)` axis times angle, radians.

    **Returns:**

    `(..., 3, 3)` rotation matrices.
    """
    r = jnp.asarray(rotvec)
    t2 = jnp.sum(r * r, axis=-1)
    small = t2 < _TINY
    t = jnp.sqrt(jnp.where(small, 1.0, t2))
    a = jnp.where(small, 1.0 - t2 / 6.0, jnp.sin(t) / t)
    b = jnp.where(small, 0.5 - t2 / 24.0, (1.0 - jnp.cos(t)) / jnp.where(small, 1.0, t2))
    zero = jnp.zeros_like(r[..., 0])
    k = jnp.stack(
        [
            jnp.stack([zero, -r[..., 2], r[..., 1]], axis=-1),
            jnp.stack([r[..., 2], zero, -r[..., 0]], axis=-1),
            jnp.stack([-r[..., 1], r[..., 0], zero], axis=-1),
        ],
        axis=-2,
    )
    eye = jnp.broadcast_to(jnp.eye(3, dtype=k.dtype), k.shape)
    return eye + a[..., None, None] * k + b[..., None, None] * (k @ k)


def slerp(
    q0: Float[Array, "*batch 4"], q1: Float[Array, "*batch 4"], alpha: Float[Array, "*batch"]
) -> Float[Array, "*batch 4"]:
    """Spherical linear interpolation of unit quaternions along the shorter arc.

    **Arguments:**

    - `q0`, `q1`: `(..., 4)` unit quaternions.
    - `alpha`: interpolation parameter in [0, 1], shape `(...)`: 0 gives `q0`, 1 gives `q1` (up to sign).

    **Returns:**

    `(..., 4)` unit quaternions.
    """
    dot = jnp.sum(q0 * q1, axis=-1)
    q1 = jnp.where(dot[..., None] < 0, -q1, q1)
    dot = jnp.abs(dot)
    # Nearly equal quaternions: sin(θ) -> 0, where normalised linear interpolation is exact to rounding.
    # In float32 `1 - 1e-9` rounds to 1: the floor is a few of the dtype's epsilons, else equal quaternions
    # (dot exactly 1) divide 0 by 0.
    near = dot > 1 - max(_NEAR_QUATERNION, 4 * float(jnp.finfo(dot.dtype).eps))
    theta = jnp.arccos(jnp.where(near, 0.0, jnp.clip(dot, -1.0, 1.0)))
    sin_theta = jnp.where(near, 1.0, jnp.sin(theta))
    w0 = jnp.where(near, 1 - alpha, jnp.sin((1 - alpha) * theta) / sin_theta)
    w1 = jnp.where(near, alpha, jnp.sin(alpha * theta) / sin_theta)
    q = w0[..., None] * q0 + w1[..., None] * q1
    return q / jnp.linalg.norm(q, axis=-1, keepdims=True)

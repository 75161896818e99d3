"""Mirror points from an image curve: the paper's ODE, the specular (corrected) ODE, and `recover_curve`.

Every function here works in the camera-aligned world frame of the paper: world origin, axes parallel to the
camera's, the camera looking along +x3, the image point `m = (m1, m2)` (metric, on the plane at focal length
`f`) lying at `c + (m1, m2, f)`. `recover_curve` rotates the caller's world into that frame and back.
See `shared/notes/mirror-equations.md` for the derivation of the rows.
"""

from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from ._camera import Camera
from ._flow import savitzky_golay
from ._misc import check_shape, computed_once, safe_norm, safe_sqrt, tiny
from ._reflection import bisector
from ._rk4 import rk4


def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _components(a: Float[Array, "*batch k"]) -> tuple[Float[Array, "*batch"], ...]:
    """The last axis of `a` as a tuple of arrays (the scalar form the fields and diagnostics are written in)."""
    return tuple(a[..., k] for k in range(a.shape[-1]))


def _rows_times(points: Float[Array, "n 3"], matrix: Float[Array, "3 3"]) -> Float[Array, "n 3"]:
    """`points @ matrix`, written out: a 3-term sum per entry fuses with what surrounds it, where a dot of
    inner size 3 is a library call of its own (over a batch of curves, a tenth of the time)."""
    return sum(points[:, k, None] * matrix[None, k, :] for k in range(3))


def _while_true(ok: Bool[Array, " n"]) -> Bool[Array, " n"]:
    """Whether every entry up to each is true: `cumsum(~ok) == 0` as one reduction and a comparison (a
    cumulative sum is a reduction per entry on XLA's CPU backend)."""
    index = jnp.arange(ok.shape[0])
    return index < jnp.min(jnp.where(ok, ok.shape[0], index))


def _ray_components(m, m_dot, focal):
    """`camera_ray` on scalars (or arrays of them, elementwise): `(Vr, V̇r)` as triples."""
    s = jnp.sqrt(m[0] * m[0] + m[1] * m[1] + focal * focal)
    ray = (m[0] / s, m[1] / s, focal / s)
    along = (ray[0] * m_dot[0] + ray[1] * m_dot[1]) / s
    return ray, (m_dot[0] / s - along * ray[0], m_dot[1] / s - along * ray[1], -along * ray[2])


def camera_ray(
    m: Float[ArrayLike, "2"], m_dot: Float[ArrayLike, "2"], focal: Float[ArrayLike, ""]
) -> tuple[Float[Array, "3"], Float[Array, "3"]]:
    """The unit camera ray `Vr = (m1, m2, f)/s` of an image point and its derivative along the curve.

    **Arguments:**

    - `m`: metric image point `(m1, m2)`.
    - `m_dot`: its image flow `dm/dτ`.
    - `focal`: focal length `f`, in the unit of `m`.

    **Returns:**

    `(Vr, Vr_dot)` with `Vr_dot = (I − Vr Vrᵀ)(ṁ1, ṁ2, 0)/s`.
    """
    ray, ray_dot = _ray_components(m, m_dot, focal)
    return jnp.stack(ray), jnp.stack(ray_dot)


def paper_system(
    m: Float[ArrayLike, "2"],
    m_dot: Float[ArrayLike, "2"],
    centre: Float[ArrayLike, "3"],
    focal: Float[ArrayLike, ""],
) -> tuple[Float[Array, "5 3"], Float[Array, "5 3"], Float[Array, "5"]]:
    """The paper's linear system `A ẋ = B x + φ` (its equations [8–11]), exactly as the note writes it.

    `A = [Vr V̇rᵀ/‖V̇r‖² ; (f, 0, −m1) ; (0, f, −m2)]`, `B = [I₃ ; (0, 0, ṁ1) ; (0, 0, ṁ2)]`,
    `φ = [−L + Vr⟨L̇, V̇r⟩/‖V̇r‖² ; −c3 ṁ1 ; −c3 ṁ2]` with `L = c − ⟨c, Vr⟩Vr`. Every row of `A` is orthogonal to
    `Vr`, so its rank is 2: the system does not determine the depth along the camera ray.

    **Arguments:**

    - `m`, `m_dot`: the metric image point and its flow.
    - `centre`: the camera centre `c` (camera-aligned world frame).
    - `focal`: the focal length.

    **Returns:**

    `(A, B, phi)` of shapes `(5, 3)`, `(5, 3)`, `(5,)`.
    """
    ray, ray_dot = camera_ray(m, m_dot, focal)
    speed2 = jnp.sum(ray_dot * ray_dot)
    # A stationary image point (ṁ = 0) has no V̇r; its rows become zero instead of dividing by zero.
    inv_speed2 = jnp.where(speed2 > 0, 1.0 / jnp.where(speed2 > 0, speed2, 1.0), 0.0)
    foot = centre - jnp.dot(centre, ray) * ray
    foot_dot = -jnp.dot(centre, ray_dot) * ray - jnp.dot(centre, ray) * ray_dot
    zero = jnp.zeros_like(focal)
    A = jnp.concatenate(
        [
            jnp.outer(ray, ray_dot) * inv_speed2,
            jnp.stack([focal, zero, -m[0]])[None, :],
            jnp.stack([zero, focal, -m[1]])[None, :],
        ]
    )
    B = jnp.concatenate(
        [
            jnp.eye(3, dtype=A.dtype),
            jnp.stack([zero, zero, m_dot[0]])[None, :],
            jnp.stack([zero, zero, m_dot[1]])[None, :],
        ]
    )
    phi = jnp.concatenate(
        [
            -foot + ray * jnp.dot(foot_dot, ray_dot) * inv_speed2,
            jnp.stack([-centre[2] * m_dot[0], -centre[2] * m_dot[1]]),
        ]
    )
    return A, B, phi


def specular_system(
    x: Float[ArrayLike, "3"],
    m: Float[ArrayLike, "2"],
    m_dot: Float[ArrayLike, "2"],
    scene_point: Float[ArrayLike, "3"],
    centre: Float[ArrayLike, "3"],
    focal: Float[ArrayLike, ""],
) -> tuple[Float[Array, "6 3"], Float[Array, "6"]]:
    """The corrected system: the paper's five rows plus the tangency row `Nᵀẋ = 0`, as `M ẋ = b`.

    The blocks are scaled to unit norm (the first by ‖V̇r‖, each projection row by its length; the solution
    of a consistent system does not change), so the singular values of `M` measure its conditioning in a
    unit-free way. With `N` from the law of reflection, rank `M`
    is 3 wherever the camera ray is not tangent to the mirror.

    **Arguments:**

    - `x`: the current mirror point (the right-hand side and `N` depend on it).
    - `m`, `m_dot`: the metric image point and its flow.
    - `scene_point`: the known scene point `P(τ)`.
    - `centre`, `focal`: the camera centre and focal length.

    **Returns:**

    `(M, b)` of shapes `(6, 3)` and `(6,)`.
    """
    A, B, phi = paper_system(m, m_dot, centre, focal)
    normal = bisector(x, scene_point, centre)
    rows = jnp.concatenate([A, normal[None, :]])
    rhs = jnp.concatenate([B @ x + phi, jnp.zeros((1,), dtype=phi.dtype)])
    # One scale per block, not per row: the first block is rank one (Vr V̇rᵀ), and scaling its rows one by one
    # would divide by Vr_k, which crosses zero wherever the image curve crosses an image axis.
    ray, ray_dot = camera_ray(m, m_dot, focal)
    speed = safe_norm(ray_dot)
    scale = jnp.concatenate(
        [jnp.broadcast_to(speed, (3,)), 1.0 / safe_norm(rows[3:5]), jnp.ones((1,), dtype=rows.dtype)]
    )
    return rows * scale[:, None], rhs * scale


def paper_velocity(
    x: Float[ArrayLike, "3"],
    m: Float[ArrayLike, "2"],
    m_dot: Float[ArrayLike, "2"],
    centre: Float[ArrayLike, "3"],
    focal: Float[ArrayLike, ""],
) -> Float[Array, "3"]:
    """The paper's step [12], `ẋ = A⁺(B x + φ)`: `(AᵀA)⁻¹Aᵀ` does not exist (rank 2), so the pseudo-inverse
    (the minimum-norm least-squares solution, orthogonal to the camera ray) stands in for it.

    **Arguments:**

    - `x`: the current mirror point.
    - `m`, `m_dot`, `centre`, `focal`: as in `paper_system`.

    **Returns:**

    `ẋ`, shape `(3,)`.
    """
    A, B, phi = paper_system(m, m_dot, centre, focal)
    return jnp.linalg.pinv(A) @ (B @ x + phi)


def specular_velocity(
    x: Float[ArrayLike, "3"],
    m: Float[ArrayLike, "2"],
    m_dot: Float[ArrayLike, "2"],
    scene_point: Float[ArrayLike, "3"],
    centre: Float[ArrayLike, "3"],
    focal: Float[ArrayLike, ""],
) -> Float[Array, "3"]:
    """`ẋ` from the corrected 6×3 system by least squares (its 3×3 normal equations, solved in closed form).

    **Arguments:**

    As in `specular_system`.

    **Returns:**

    `ẋ`, shape `(3,)`.
    """
    M, b = specular_system(x, m, m_dot, scene_point, centre, focal)
    # The normal equations of the block-scaled system are well conditioned (κ(M) is a few units away from
    # grazing rays), and a closed-form 3×3 solve (adjugate) is far cheaper than a LAPACK QR per RK4 stage.
    gram = M.T @ M
    c0, c1, c2 = gram[:, 0], gram[:, 1], gram[:, 2]
    adjugate = jnp.stack([jnp.cross(c1, c2), jnp.cross(c2, c0), jnp.cross(c0, c1)])
    det = jnp.dot(c0, adjugate[0])
    safe = jnp.where(det != 0, det, 1.0)
    return adjugate @ (M.T @ b) / safe


def depth_velocity(
    depth: Float[ArrayLike, ""],
    m: Float[ArrayLike, "2"],
    m_dot: Float[ArrayLike, "2"],
    scene_point: Float[ArrayLike, "3"],
    centre: Float[ArrayLike, "3"],
    focal: Float[ArrayLike, ""],
) -> Float[Array, ""]:
    """The scalar depth form of the corrected system: with `x = c + λ Vr`, `λ̇ = −λ⟨N, V̇r⟩/⟨N, Vr⟩`.

    **Arguments:**

    - `depth`: λ, the distance from the camera centre to the mirror point along the ray.
    - `m`, `m_dot`, `scene_point`, `centre`, `focal`: as in `specular_system`.

    **Returns:**

    `λ̇`, a scalar. Where the ray grazes the mirror (`⟨N, Vr⟩ = 0`) the depth is not determined; the
    denominator is then guarded to stay finite, and `recover_curve` reports `⟨N, Vr⟩` as a diagnostic.
    """
    ray, ray_dot = camera_ray(m, m_dot, focal)
    normal = bisector(centre + depth * ray, scene_point, centre)
    cosine = jnp.dot(normal, ray)
    safe = jnp.where(jnp.abs(cosine) > tiny(cosine), cosine, tiny(cosine))
    return -depth * jnp.dot(normal, ray_dot) / safe


_METHODS = ("specular", "depth", "paper")


class _Samples(eqx.Module):
    """The curve's data at the samples, read at any τ by local cubic (4-point Lagrange) interpolation."""

    taus: Float[Array, " n"]
    m: Float[Array, "n 2"]
    m_dot: Float[Array, "n 2"]
    scene_points: Float[Array, "n 3"]

    def at_stages(self, steps: int, intervals: Int[Array, " k"]):
        """The data at the RK4 stage times of `steps` equal steps per interval of `intervals` (consecutive
        indices of intervals `[τ_i, τ_i+1]`, the tail clamped to the last, as `rk4` gives them): leading axes
        `(k + 1 + k (2 steps − 1), ...)`: first the `k + 1` samples that begin and end the intervals, then
        each interval's interior stages (stage `j` of interval `i` at `τ_i + j (τ_i+1 − τ_i) / (2 steps)`,
        `0 < j < 2 steps`), so that what is computed from the data is computed once per distinct time.
        (`_by_stage` arranges such values as `rk4`'s `inputs`.) The interpolation would reproduce the samples
        exactly, at a cost."""
        n, k = self.taus.shape[0], intervals.shape[0]
        # Each interval's stencil straddles it where it can: nodes i-1 .. i+2 for t in [τ_i, τ_i+1], i .. i+3
        # at the start, i-2 .. i+1 at the end.
        first = jnp.clip(intervals - 1, 0, n - 4)
        start, end = self.taus[intervals], self.taus[intervals + 1]
        fraction = jnp.arange(1, 2 * steps) / (2 * steps)
        t = start[:, None] + (end - start)[:, None] * fraction[None, :]
        nodes = [self.taus[first + j][:, None] for j in range(4)]
        weights = [jnp.ones_like(t) for _ in range(4)]
        for j in range(4):
            for i in range(4):
                if i != j:
                    weights[j] = weights[j] * (t - nodes[i]) / (nodes[j] - nodes[i])
        # Past the last interval (the clamped tail) the samples are the last one's: any finite data will do.
        samples = jnp.minimum(intervals[0] + jnp.arange(k + 1), n - 1)

        def at(a):
            interior = sum(w[..., None] * a[first + j][:, None] for j, w in enumerate(weights))
            return jnp.concatenate([a[samples], interior.reshape(-1, a.shape[-1])])

        return at(self.m), at(self.m_dot), at(self.scene_points)


class RecoveryResult(eqx.Enumeration):
    """The outcome of a `recover_curve` (compare with `==`: `out.result == RecoveryResult.successful`)."""

    successful = "Every sample was recovered from finite data."
    non_finite_input = (
        "An image point, flow or scene point, or the start `x0`, is NaN or infinite: the samples whose "
        "integration reaches it (from a little before it to the end of the curve) are not valid."
    )
    non_finite_solution = (
        "The integration gave a non-finite mirror point (a camera ray grazing the mirror?): that sample and "
        "every later one are not valid."
    )


class Recovery(eqx.Module):
    """Mirror points recovered along an image curve, with the conditioning of the system that gave them.

    **Fields:**

    - `taus`: the curve parameter at the samples, `(n,)`.
    - `mirror_points`: the recovered mirror points (world frame), `(n, 3)`.
    - `depths`: their distance from the camera centre, `(n,)`.
    - `singular_values`: at each sample, of the paper's 5×3 `A` as written for `method="paper"`, and of the
      block-scaled 6×3 corrected matrix for `"specular"` and `"depth"`, descending, `(n, 3)`.
    - `rank`: the number of singular values above `rank_rtol` times the largest, `(n,)`.
    - `condition`: the largest over the smallest singular value, `inf` where the smallest is exactly zero, `(n,)`.
    - `reflection_cosine`: `⟨N, Vr⟩` with `N` from the law of reflection at the recovered point; near zero the
      ray grazes the mirror and the depth is ill-determined, `(n,)`.
    (The last four are `None` when `recover_curve` ran with `diagnostics=False`.)
    - `valid`: whether each sample was recovered from finite data and is finite, `(n,)`. Where it is false
      every field holds a finite stand-in without meaning, and carries no derivative.
    - `result`: a `RecoveryResult`: `successful` when every sample is valid, else why not.
    - `method`: the system that was integrated.
    """

    taus: Float[Array, " n"]
    mirror_points: Float[Array, "n 3"]
    depths: Float[Array, " n"]
    singular_values: Float[Array, "n 3"] | None
    rank: Int[Array, " n"] | None
    condition: Float[Array, " n"] | None
    reflection_cosine: Float[Array, " n"] | None
    valid: Bool[Array, " n"]
    result: RecoveryResult
    method: str = eqx.field(static=True)


def _metric_data(camera, taus, image_points, scene_points, image_flow, *, pixels, flow_window, flow_order):
    """Image data in metric units and scene points in the camera-aligned frame; the flow estimated if absent."""
    if image_flow is None:
        image_points, image_flow = savitzky_golay(taus, image_points, window=flow_window, order=flow_order)
    if pixels:
        image_points = (image_points - camera.principal_point[None, :]) * camera.pixel_pitch
        image_flow = image_flow * camera.pixel_pitch
    scene_aligned = _rows_times(scene_points, camera.rotation)  # rows: Rᵀ P
    return _Samples(taus, image_points, image_flow, scene_aligned)


def _finite_inputs(taus, image_points, scene_points, image_flow, x0, flow_window):
    """The inputs with the non-finite ones held out, and which samples they leave valid.

    Integration is sequential, so each input from its first non-finite sample on is replaced by its last
    finite value (the flow by zero: the image point stands still and the integration freezes, finite). A
    mirror point depends on the samples up to two after it (the cubic stencil), and when the flow is estimated
    its image points on as far as the Savitzky–Golay window reaches; those must be finite for it to be valid.
    The stand-ins carry no derivative (the first `where` of the double-where pattern). A non-finite start is
    replaced by the origin and no sample is valid: the returned `moving` is then 0, and the fields, scaled by
    it, leave the state where it is, finite. (Held data would serve too, but would make every input depend on
    the start: under a `vmap` over starts, or a batch sharded over devices, the image data would be copied for
    each start and all that is computed from them computed for each; zero-length steps, the times for each,
    cost a fifth of a batch's time.)"""
    n = taus.shape[0]
    start_finite = jnp.all(jnp.isfinite(x0))
    reach = jnp.minimum(jnp.arange(n) + 2, n - 1)

    def hold(a, stand_in=None):
        keep = _while_true(jnp.all(jnp.isfinite(a), axis=1))
        last = jnp.maximum(jnp.sum(keep) - 1, 0)
        value = a[last] if stand_in is None else stand_in
        held = jax.lax.stop_gradient(jnp.where(keep[last], value, jnp.zeros_like(value)))
        return jnp.where(keep[:, None], a, held[None, :]), keep

    image_points, keep_image = hold(image_points)
    scene_points, keep_scene = hold(scene_points)
    valid = keep_scene[reach] & start_finite
    if image_flow is None:
        valid = valid & keep_image[jnp.clip(reach - flow_window // 2, 0, n - flow_window) + flow_window - 1]
    else:
        image_flow, keep_flow = hold(image_flow, jnp.zeros_like(image_flow[0]))
        valid = valid & keep_image[reach] & keep_flow[reach]
    x0 = jnp.where(start_finite, x0, jnp.zeros_like(x0))
    return image_points, scene_points, image_flow, x0, start_finite.astype(x0.dtype), valid


# The vector fields below split each system into what depends on the image data alone, computed for every
# RK4 stage of a chunk of intervals at once (`_stage_coefficients`), and the little that depends on the state.
# Both are written on scalars (tuples of components), so that every operation is elementwise, over a chunk's
# stage times and over a caller's batch: XLA fuses them into a few loops, where 3×3
# products, stacks and vmapped small matrices become a batched dot, a copy or a transpose per operation.
# Each coefficient reaches the loop as an array of its own, leading axes `(chunk, 2 steps + 1)`.


def _bisector_direction(x, scene_point, centre):
    """A positive multiple of `bisector(x, P, c)`, `|c − x| (P − x) + |P − x| (c − x)`: the fields use the
    normal only in ratios, where its length cancels, so this saves the three divisions of normalising."""
    to_scene = tuple(p - xi for p, xi in zip(scene_point, x, strict=True))
    to_centre = tuple(c - xi for c, xi in zip(centre, x, strict=True))
    scene_distance = safe_sqrt(_dot(to_scene, to_scene))
    centre_distance = safe_sqrt(_dot(to_centre, to_centre))
    return tuple(centre_distance * a + scene_distance * b for a, b in zip(to_scene, to_centre, strict=True))


def _ratio(a, b):
    """`a / b`, and `a` where `b = 0` (a camera ray grazing the mirror): finite, as the diagnostics report it."""
    return a / jnp.where(b != 0, b, 1.0)


def _specular_coefficients(m, m_dot, centre, focal):
    """The state-independent parts of the corrected system in closed form, 10 numbers `(a, β, b, Vr)` (the
    scene point `P` follows them, `_stage_coefficients`).

    The block-scaled rows of `specular_system` without the tangency row are `S A`, whose null vector is `Vr`;
    its normal equations `G₀ ẋ = K x + k` have `G₀ = ‖Vr‖² e eᵀ + r₄r₄ᵀ + r₅r₅ᵀ` (`e = V̇r/‖V̇r‖`, `r₄, r₅` the
    unit projection rows) and `K x + k = V̇r (⟨Vr, x⟩ + β) + q (x₃ − c₃)` with `q = ṁ₁r₄/‖(f, 0, −m₁)‖ +
    ṁ₂r₅/‖(0, f, −m₂)‖`. Its solution orthogonal to `Vr` is `y = a (⟨Vr, x⟩ + β) + b (x₃ − c₃)` with
    `a, b = (G₀ + Vr Vrᵀ)⁻¹ (V̇r, q)`; adding the tangency row `Nᵀẋ = 0` moves it along the ray, to
    `ẋ = y − Vr ⟨N, y⟩/⟨N, Vr⟩`, which solves `(G₀ + N Nᵀ) ẋ = K x + k`: the least-squares solution of
    `specular_velocity`, without a 3×3 solve per stage."""
    ray, ray_dot = _ray_components(m, m_dot, focal)
    speed2 = _dot(ray_dot, ray_dot)
    inv_speed2 = jnp.where(speed2 > 0, 1.0 / jnp.where(speed2 > 0, speed2, 1.0), 0.0)
    ray2 = _dot(ray, ray)
    norm4, norm5 = jnp.sqrt(focal * focal + m[0] * m[0]), jnp.sqrt(focal * focal + m[1] * m[1])
    row4, row5 = (focal / norm4, 0.0, -m[0] / norm4), (0.0, focal / norm5, -m[1] / norm5)
    q = tuple(m_dot[0] / norm4 * u + m_dot[1] / norm5 * v for u, v in zip(row4, row5, strict=True))
    c_ray, c_ray_dot = _dot(centre, ray), _dot(centre, ray_dot)
    # β = ⟨L̇, V̇r⟩/‖V̇r‖² − ⟨Vr, L⟩ with L = c − ⟨c, Vr⟩Vr, written out.
    beta = (-c_ray_dot * _dot(ray, ray_dot) - c_ray * speed2) * inv_speed2 * ray2 - c_ray * (1 - ray2)
    rows = (row4, row5)
    h = [
        [
            ray2 * ray_dot[i] * ray_dot[j] * inv_speed2 + sum(r[i] * r[j] for r in rows) + ray[i] * ray[j]
            for j in range(3)
        ]
        for i in range(3)
    ]
    # The inverse of the symmetric `G₀ + Vr Vrᵀ` by its adjugate (its eigenvalues are of order one).
    cross = lambda u, v: (u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0])
    adjugate = (cross(h[1], h[2]), cross(h[2], h[0]), cross(h[0], h[1]))
    inverse_det = 1 / _dot(h[0], adjugate[0])
    a = tuple(_dot(row, ray_dot) * inverse_det for row in adjugate)
    b = tuple(_dot(row, q) * inverse_det for row in adjugate)
    return (*a, beta, *b, *ray)


def _depth_coefficients(m, m_dot, centre, focal):
    """`(Vr, V̇r)`, 6 numbers: what `depth_velocity` needs besides the depth and the scene point."""
    ray, ray_dot = _ray_components(m, m_dot, focal)
    return (*ray, *ray_dot)


def _paper_coefficients(m, m_dot, centre, focal):
    """`(A⁺B, A⁺φ)`, 12 numbers: the paper's step [12] is the linear field `ẋ = A⁺B x + A⁺φ`."""

    def at(m, m_dot):
        A, B, phi = paper_system(m, m_dot, centre, focal)
        pinv = jnp.linalg.pinv(A)
        return jnp.concatenate([(pinv @ B).ravel(), pinv @ phi])

    coefficients = jax.vmap(at)(jnp.stack(m, axis=-1), jnp.stack(m_dot, axis=-1))
    return tuple(coefficients[..., k] for k in range(coefficients.shape[-1]))


_COEFFICIENTS = {
    "specular": _specular_coefficients,
    "depth": _depth_coefficients,
    "paper": _paper_coefficients,
}


def _stage_coefficients(method, data, centre, focal, steps, intervals):
    """The coefficients of `method` at every RK4 stage time of `intervals` (as `_Samples.at_stages` takes
    them), then the scene point: a tuple of arrays `(k, 2 steps + 1)`, `rk4`'s `inputs`. The coefficients
    depend on the image data alone: where those are shared by a batch of curves (a `vmap` over starts or
    scene points) they are computed once for all of them."""
    # The interpolated data once, in memory: without the barrier XLA recomputes the interpolation inside
    # each coefficient's loop.
    m, m_dot, scene_points = jax.lax.optimization_barrier(data.at_stages(steps, intervals))
    # Called on whole arrays, not vmapped over the stage times: under a caller's `vmap` a vmap inside would
    # move the batch axes apart, and XLA would transpose every coefficient array back.
    coefficients = computed_once(*_COEFFICIENTS[method](_components(m), _components(m_dot), centre, focal))
    stage_inputs = (*coefficients, *_components(scene_points))
    return tuple(_by_stage(c, intervals.shape[0], steps) for c in stage_inputs)


def _by_stage(values, k, steps):
    """Values at the distinct stage times of `k` intervals, ordered as `_Samples.at_stages` gives them, as an
    array `(k, 2 steps + 1)` of each interval's stages."""
    ends, interior = values[: k + 1], values[k + 1 :].reshape(k, 2 * steps - 1)
    return jnp.concatenate([ends[:-1, None], interior, ends[1:, None]], axis=1)


# Each field is scaled by `args[0]`, `moving`: 1, or 0 where the start was not finite (`_finite_inputs`);
# inside each field, within its one loop, where a wrapper's product would be a kernel more a stage.


def _specular_field(centre):
    def field(t, x, args):
        moving, u = args
        a, beta, b, ray, p = u[0:3], u[3], u[4:7], u[7:10], u[10:13]
        x = (x[0], x[1], x[2])
        along, height = _dot(ray, x) + beta, x[2] - centre[2]
        y = tuple(ai * along + bi * height for ai, bi in zip(a, b, strict=True))
        normal = _bisector_direction(x, p, centre)
        # `y − Vr ⟨N, y⟩/⟨N, Vr⟩`, a division per component and all in one loop (`computed_once`): a shared
        # quotient would be a loop of its own and each component another, four per stage where one will do.
        along_normal, cosine = _dot(normal, y), _dot(normal, ray)
        return jnp.stack(
            computed_once(
                *(moving * (yi - _ratio(ri * along_normal, cosine)) for yi, ri in zip(y, ray, strict=True))
            )
        )

    return field


def _depth_field(centre):
    def field(t, depth, args):
        moving, u = args
        ray, ray_dot, p = u[0:3], u[3:6], u[6:9]
        x = tuple(c + depth * r for c, r in zip(centre, ray, strict=True))
        normal = _bisector_direction(x, p, centre)
        return -moving * depth * _ratio(_dot(normal, ray_dot), _dot(normal, ray))

    return field


def _paper_field(centre):
    def field(t, x, args):
        moving, u = args
        return jnp.stack(
            [
                moving * (u[3 * i] * x[0] + u[3 * i + 1] * x[1] + u[3 * i + 2] * x[2] + u[9 + i])
                for i in range(3)
            ]
        )

    return field


_FIELDS = {"specular": _specular_field, "depth": _depth_field, "paper": _paper_field}


# Intervals whose stage coefficients are computed at once, inside the integration loop: enough to vectorise
# them, few enough that under a `vmap` over many curves they stay in cache (held for a whole batch of curves
# they took 600 MB, and faulting in their pages took longer than the integration).
_CHUNK = 16


def _integrate(method, data: _Samples, x0_aligned, moving, centre, focal, *, steps, checkpoint):
    """Mirror points (camera-aligned frame) at the samples, starting from `x0_aligned` at the first sample,
    the field scaled by `moving` (`_finite_inputs`)."""
    field = _FIELDS[method](tuple(centre[k] for k in range(3)))
    options = {
        "steps": steps,
        "checkpoint": checkpoint,
        "inputs": lambda intervals: _stage_coefficients(method, data, centre, focal, steps, intervals),
        "chunk": _CHUNK,
    }
    if method == "depth":
        ray0, _ = camera_ray(data.m[0], data.m_dot[0], focal)
        depths = rk4(field, jnp.dot(x0_aligned - centre, ray0), data.taus, moving, **options)
        rays = jax.vmap(lambda m, md: camera_ray(m, md, focal)[0])(data.m, data.m_dot)
        return centre[None, :] + depths[:, None] * rays
    return rk4(field, x0_aligned, data.taus, moving, **options)


def _singular_values(a: Float[Array, "n k 3"]) -> Float[Array, "n 3"]:
    """The singular values of a batch of `k × 3` matrices, descending, by one-sided Jacobi: column rotations
    that orthogonalise the three columns, whose norms are then the singular values. Elementwise over the
    batch, each column a list of its `k` entries over the batch (each a contiguous row, so the loops
    vectorise) and the column sums written out (XLA fuses a rotation into three loops, where a sum over a
    matrix axis is a reduction of its own, and a column per entry a loop per entry); a batched LAPACK SVD
    costs a library call per matrix. As accurate as LAPACK (error a few ulps of the largest singular value, so
    an exact rank deficiency shows as ~1e-16 relative, unlike the eigenvalues of `AᵀA`, ~1e-8)."""
    columns = [[a[:, i, j] for i in range(a.shape[1])] for j in range(3)]
    dtype = columns[0][0].dtype
    inner = lambda u, v: sum(ui * vi for ui, vi in zip(u, v, strict=True))

    def rotate(columns, p, q):
        u, v = columns[p], columns[q]
        alpha, beta, gamma = inner(u, u), inner(v, v), inner(u, v)
        # Rotate only where the pair is not yet orthogonal to working precision, |γ| > ε √(αβ), squared.
        eps = jnp.finfo(dtype).eps
        rotate = gamma * gamma > eps * eps * alpha * beta
        # The rotation `t = sign(ζ)/(|ζ| + √(1 + ζ²))`, `ζ = d/g`, `c = 1/√(1 + t²)`, `s = c t` (d = β − α,
        # g = 2γ), written with one root of each kind: with `r = √(d² + g²)`, `c = √(1/2 + |d|/2r)` and
        # `s = sign(d) g/(2 r c)`. XLA gives each quotient or root shared by several results a loop of its
        # own, recomputing the column sums, so the fewer of them, the fewer loops.
        d, g = beta - alpha, 2 * gamma
        r = jnp.sqrt(jnp.where(rotate, d * d + g * g, 1.0))
        c = jnp.where(rotate, jnp.sqrt(0.5 + jnp.abs(d) / (2 * r)), 1.0)
        s = jnp.where(rotate, jnp.where(d >= 0, g, -g) / (2 * r * c), 0.0)
        rotated = computed_once(
            *(c * ui - s * vi for ui, vi in zip(u, v, strict=True)),
            *(s * ui + c * vi for ui, vi in zip(u, v, strict=True)),
        )
        columns = list(columns)
        columns[p], columns[q] = rotated[: len(u)], rotated[len(u) :]
        return columns

    # Quadratic convergence: four sweeps reach working precision for three columns (LAPACK's values to 1.5e-15
    # of the largest on random, rank-deficient and badly scaled 6×3 matrices; three sweeps leave 1e-7).
    for _ in range(4):
        for p, q in ((0, 1), (0, 2), (1, 2)):
            columns = rotate(columns, p, q)
    norms = jnp.stack([safe_sqrt(inner(c, c)) for c in columns], axis=1)
    return -jnp.sort(-norms, axis=1)


def _specular_rows(m, m_dot, scene_point, x, centre, focal):
    """Four rows, as triples over the samples, whose singular values are those of `specular_system`'s
    block-scaled 6 × 3 matrix; the unit camera ray; and `⟨N, Vr⟩`. The matrix's first block `Vr ⊗ e`
    (`e = V̇r/‖V̇r‖`) is of rank one, `(Vr/‖Vr‖)(‖Vr‖ e)ᵀ`, so an orthogonal transformation of the rows makes
    it the one row `‖Vr‖ e` and zeros: the singular values are those of `[‖Vr‖ e; r₄; r₅; N]`."""
    ray, ray_dot = _ray_components(m, m_dot, focal)
    speed2 = _dot(ray_dot, ray_dot)
    scale = jnp.sqrt(_dot(ray, ray) / jnp.where(speed2 > 0, speed2, 1.0)) * (speed2 > 0)
    norm4, norm5 = jnp.sqrt(focal * focal + m[0] * m[0]), jnp.sqrt(focal * focal + m[1] * m[1])
    zero = jnp.zeros_like(m[0])
    normal = _bisector_direction(x, scene_point, centre)
    length = safe_sqrt(_dot(normal, normal))
    normal = tuple(a / jnp.where(length > 0, length, 1.0) for a in normal)
    rows = (
        tuple(scale * a for a in ray_dot),
        (focal / norm4, zero, -m[0] / norm4),
        (zero, focal / norm5, -m[1] / norm5),
        normal,
    )
    return rows, ray, _dot(normal, ray)


def _specular_singular_values(rows, ray) -> list[Float[Array, " n"]]:
    """The singular values of the rows `[‖Vr‖ e; r₄; r₅; N]` of `_specular_rows` in closed form, descending.

    The first three rows are orthogonal to the unit ray `Vr`: in the orthonormal basis `(r₄, Vr × r₄, Vr)`
    they have no third coordinate, so the Gram matrix is `G = [[P + n nᵀ, n₀ n], [n₀ nᵀ, n₀²]]`, `P` the 2 × 2
    Gram matrix of the three rows in the plane and `(n, n₀)` the coordinates of `N`. The eigenvalues of `G`
    from the trigonometric solution of its characteristic cubic are accurate to a few ulps of `‖G‖`: so are
    the two largest singular values, which the projection rows keep of order one (`r₄`, `r₅` are independent
    unit vectors). The smallest, zero where the ray grazes the mirror, is taken from the determinant instead,
    `σ₁σ₂σ₃ = √det G = √det P |n₀|` (the block triangular square root `[[C, 0], [nᵀ, n₀]]`, `CᵀC = P`), so that
    it is as accurate as LAPACK's (a few ulps of the largest) and an exact zero where `n₀` is. A handful of
    loops, where the Jacobi sweeps of `_singular_values` took sixty."""
    cross = lambda u, v: (u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0])
    first = rows[1]
    second = cross(ray, first)
    plane = [(_dot(row, first), _dot(row, second)) for row in rows[:3]]
    p11, p12, p22 = (sum(a[i] * a[j] for a in plane) for i, j in ((0, 0), (0, 1), (1, 1)))
    n1, n2, n0 = _dot(rows[3], first), _dot(rows[3], second), _dot(rows[3], ray)
    g11, g22, g33, g12, g13, g23 = p11 + n1 * n1, p22 + n2 * n2, n0 * n0, p12 + n1 * n2, n0 * n1, n0 * n2
    # The symmetric 3 × 3 eigenvalue problem in closed form (Smith 1961): G = q I + p B, det B = 2 cos 3φ.
    q = (g11 + g22 + g33) / 3
    b11, b22, b33 = g11 - q, g22 - q, g33 - q
    p = jnp.sqrt((b11 * b11 + b22 * b22 + b33 * b33 + 2 * (g12 * g12 + g13 * g13 + g23 * g23)) / 6)
    det_b = b11 * (b22 * b33 - g23 * g23) - g12 * (g12 * b33 - g23 * g13) + g13 * (g12 * g23 - b22 * g13)
    cosine = jnp.clip(det_b / (2 * jnp.where(p > 0, p, 1.0) ** 3), -1.0, 1.0)
    angle = jnp.arccos(cosine) / 3
    largest = q + 2 * p * jnp.cos(angle)
    smallest = q + 2 * p * jnp.cos(angle + 2 * jnp.pi / 3)
    middle = 3 * q - largest - smallest
    product = largest * middle
    least = (p11 * p22 - p12 * p12) * g33 / jnp.where(product > 0, product, 1.0)
    return [safe_sqrt(jnp.maximum(v, 0.0)) for v in (largest, middle, least)]


def _diagnostics(method, data: _Samples, points, centre, focal, rank_rtol):
    # Diagnostics carry no derivative.
    data, points, centre, focal = jax.lax.stop_gradient((data, points, centre, focal))
    if method == "paper":
        matrices = jax.vmap(lambda m, m_dot: paper_system(m, m_dot, centre, focal)[0])(data.m, data.m_dot)
        sv = _singular_values(matrices)
        ray, _ = _ray_components(_components(data.m), _components(data.m_dot), focal)
        normal = jax.vmap(bisector, in_axes=(0, 0, None))(points, data.scene_points, centre)
        cosine = _dot(_components(normal), ray)
    else:
        rows, ray, cosine = _specular_rows(
            *map(_components, (data.m, data.m_dot, data.scene_points, points)), tuple(centre), focal
        )
        # All in one loop (`computed_once`): each quotient and root shared by several results would be a loop.
        *sv, cosine = computed_once(*_specular_singular_values(rows, ray), cosine)
        sv = jnp.stack(sv, axis=1)
    rank = jnp.sum(sv > rank_rtol * sv[:, :1], axis=1)
    smallest = sv[:, -1]
    condition = jnp.where(smallest > 0, sv[:, 0] / jnp.where(smallest > 0, smallest, 1.0), jnp.inf)
    return sv, rank, condition, cosine


@eqx.filter_jit
def recover_curve(
    camera: Camera,
    taus: Float[ArrayLike, " n"],
    image_points: Float[ArrayLike, "n 2"],
    scene_points: Float[ArrayLike, "n 3"],
    x0: Float[ArrayLike, "3"],
    *,
    method: str = "specular",
    image_flow: Float[ArrayLike, "n 2"] | None = None,
    pixels: bool = True,
    steps: int = 1,
    flow_window: int = 11,
    flow_order: int = 3,
    checkpoint: bool = False,
    diagnostics: bool = True,
    rank_rtol: float = 1e-10,
) -> Recovery:
    """Recover the mirror points that reflect a known scene curve into a tracked image curve, by RK4.

    The ODE is integrated along τ from the known first mirror point `x0`, one or more RK4 steps between
    consecutive samples; between samples the image points, flow and scene points are read by local cubic
    interpolation (fourth order, like RK4). The image curve must be smooth: split a polygon at its corners
    and chain the pieces (`recover_path`).

    - `method="specular"`: the corrected system, the paper's rows plus the tangency row `Nᵀẋ = 0` with `N`
      from the law of reflection, solved by least squares. Needs no mirror model.
    - `method="depth"`: its scalar form `λ̇ = −λ⟨N, V̇r⟩/⟨N, Vr⟩` for the depth along the camera ray.
    - `method="paper"`: the paper's system [12] with the pseudo-inverse of its rank-2 `A` (the depth along
      the ray drifts; the scene points are not used).

    **Arguments:**

    - `camera`: the pinhole camera (intrinsics, centre, rotation).
    - `taus`: the curve parameter at the samples, strictly increasing, `(n,)`, `n >= 4`.
    - `image_points`: the tracked image points, `(n, 2)`, in pixels (or metric with `pixels=False`).
    - `scene_points`: the known scene points `P(τ)`, world frame, `(n, 3)`.
    - `x0`: the mirror point at `taus[0]`, world frame, `(3,)`.
    - `method`: `"specular"` (default), `"depth"` or `"paper"`.
    - `image_flow`: `dm/dτ` at the samples, in the unit of `image_points` per unit τ; when `None` it is
      estimated from `image_points` by `savitzky_golay` (which also smooths the points).
    - `pixels`: whether `image_points` and `image_flow` are in pixels (True) or metric image units.
    - `steps`: RK4 steps per sample interval.
    - `flow_window`, `flow_order`: the Savitzky–Golay window and degree when the flow is estimated.
    - `checkpoint`: checkpoint each interval for reverse-mode memory (see `rk4`).
    - `diagnostics`: compute the singular values, rank, condition and reflection cosine along the curve (an
      SVD per sample); with `False` those fields are `None`, for speed inside solvers and large batches.
    - `rank_rtol`: relative threshold for the numerical rank in the diagnostics.

    **Returns:**

    A `Recovery`. Differentiable with respect to `x0`, the camera, the image data and the scene points.
    """
    if method not in _METHODS:
        raise ValueError(f"recover_curve: `method` must be one of {_METHODS}, got {method!r}")
    taus = jnp.asarray(taus, dtype=float)
    if taus.ndim != 1 or taus.shape[0] < 4:
        raise ValueError(f"recover_curve: `taus` must have shape (n,) with n >= 4, got {taus.shape}")
    n = taus.shape[0]
    image_points = jnp.asarray(image_points, dtype=float)
    scene_points = jnp.asarray(scene_points, dtype=float)
    x0 = jnp.asarray(x0, dtype=float)
    check_shape("recover_curve: `image_points`", image_points, (n, 2))
    check_shape("recover_curve: `scene_points`", scene_points, (n, 3))
    check_shape("recover_curve: `x0`", x0, (3,))
    if image_flow is not None:
        image_flow = jnp.asarray(image_flow, dtype=float)
        check_shape("recover_curve: `image_flow`", image_flow, (n, 2))
    taus = eqx.error_if(
        taus,
        ~jnp.all(jnp.isfinite(taus)) | ~jnp.all(jnp.diff(taus) > 0),
        "recover_curve: `taus` must be finite and strictly increasing",
    )
    if image_flow is None and not (isinstance(flow_window, int) and 0 < flow_window <= n):
        raise ValueError(f"recover_curve: `flow_window` must be an int in [1, {n}], got {flow_window!r}")
    image_points, scene_points, image_flow, x0, moving, valid_input = _finite_inputs(
        taus, image_points, scene_points, image_flow, x0, flow_window
    )
    data = _metric_data(
        camera,
        taus,
        image_points,
        scene_points,
        image_flow,
        pixels=pixels,
        flow_window=flow_window,
        flow_order=flow_order,
    )
    centre = camera.rotation.T @ camera.centre
    focal = camera.focal_length
    x0_aligned = _rows_times(x0[None], camera.rotation)[0]  # Rᵀ x0
    points = _integrate(method, data, x0_aligned, moving, centre, focal, steps=steps, checkpoint=checkpoint)
    world = _rows_times(points, camera.rotation.T)
    # A non-finite point (from finite data) and every later one are not valid; they read as zero.
    finite = _while_true(jnp.all(jnp.isfinite(world), axis=1))
    valid = valid_input & finite
    result = RecoveryResult.where(
        jnp.all(valid),
        RecoveryResult.successful,
        RecoveryResult.where(
            jnp.all(valid_input), RecoveryResult.non_finite_solution, RecoveryResult.non_finite_input
        ),
    )
    world = jnp.where(finite[:, None], world, 0.0)
    depths = safe_norm(world - camera.centre[None, :])
    if not diagnostics:
        return Recovery(taus, world, depths, None, None, None, None, valid, result, method)
    sv, rank, condition, cosine = _diagnostics(method, data, points, centre, focal, rank_rtol)
    sv = jnp.where(finite[:, None], sv, 0.0)
    rank = jnp.where(finite, rank, 0)
    condition = jnp.where(finite, condition, jnp.inf)
    cosine = jnp.where(finite, cosine, 0.0)
    return Recovery(taus, world, depths, sv, rank, condition, cosine, valid, result, method)


def _next_start(out: Recovery) -> Float[Array, "3"]:
    """The last mirror point of a piece, as the next piece's start: NaN (so not valid) where it is not valid."""
    return jnp.where(out.valid[-1], out.mirror_points[-1], jnp.nan)


@eqx.filter_jit
def recover_path(
    camera: Camera,
    pieces: Sequence[tuple],
    x0: Float[ArrayLike, "3"],
    **options,
) -> tuple[Recovery, ...]:
    """Recover a piecewise-smooth image curve (a polygon's sides), each piece starting where the last ended.

    **Arguments:**

    - `camera`: the pinhole camera.
    - `pieces`: a sequence of `(taus, image_points, scene_points, image_flow)` tuples, one per smooth piece,
      as the arguments of `recover_curve` (`image_flow` may be `None`); each piece's first sample must be
      the previous piece's last (a shared corner).
    - `x0`: the mirror point at the first sample of the first piece.
    - `**options`: keyword arguments of `recover_curve` (`method`, `pixels`, `steps`, ...).

    **Returns:**

    One `Recovery` per piece.
    """
    if len(pieces) == 0:
        raise ValueError("recover_path: `pieces` is empty")
    for i, piece in enumerate(pieces):
        if len(piece) != 4:
            raise ValueError(
                f"recover_path: pieces[{i}] must be (taus, image_points, scene_points, image_flow)"
            )
    start = jnp.asarray(x0, dtype=float)
    pieces = [tuple(None if a is None else jnp.asarray(a, dtype=float) for a in piece) for piece in pieces]
    shapes = {tuple(None if a is None else a.shape for a in piece) for piece in pieces}
    if len(shapes) == 1:
        # Pieces of one shape (a polygon's sides) go through one `lax.scan`: one trace instead of one per piece.
        stacked = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *pieces)

        def body(start, piece):
            taus, image_points, scene_points, image_flow = piece
            out = recover_curve(
                camera, taus, image_points, scene_points, start, image_flow=image_flow, **options
            )
            return _next_start(out), out

        _, recovered = jax.lax.scan(body, start, stacked)
        return tuple(jax.tree_util.tree_map(lambda a, k=k: a[k], recovered) for k in range(len(pieces)))
    out = []
    for taus, image_points, scene_points, image_flow in pieces:
        out.append(
            recover_curve(camera, taus, image_points, scene_points, start, image_flow=image_flow, **options)
        )
        start = _next_start(out[-1])
    return tuple(out)

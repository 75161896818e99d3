"""The law of reflection and exact forward projection: scene point → mirror point → image point.

For a scene point P and camera centre c, the mirror point x satisfies F(x) = 0 and the law of reflection: the
unit normal N(x) is parallel to the bisector h of the directions from x to P and to c. `forward_project`
solves the square system

    r(x) = (N − ⟨N, ĥ⟩ ĥ) + F(x) / (‖∇F‖ ‖x − c‖) ĥ = 0,

whose first part (orthogonal to ĥ) is the reflection law and whose part along ĥ is the surface equation, by
Newton's method from the best of a grid of camera rays. The root carries implicit derivatives
(`lax.custom_root`); where the search failed the residual is replaced by the identity map, so the derivative
there is zero instead of a linear solve with a singular Jacobian.
There is no closed form: the forward projection of a non-central catadioptric camera with a quadric mirror
is a polynomial equation of degree 6 (camera on the axis) or 8 (Agrawal, Taguchi & Ramalingam 2010).
"""

import functools
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import optimistix as optx
from jax.sharding import PartitionSpec as P
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from ._camera import Camera
from ._mirrors import MirrorOfRevolution
from ._misc import computed_once, float_array, is_concrete, tiny, unit


class ProjectionStatus(eqx.Enumeration):
    """The status of each point of a `forward_project` (also exported as `jm.FOUND`, `jm.NOT_VISIBLE`,
    `jm.OUTSIDE_IMAGE`, `jm.NOT_CONVERGED`). Compare with `==`: `projection.status == ProjectionStatus.found`
    is a boolean array."""

    found = "The reflection was found and its image point lies in the image."
    not_visible = (
        "A reflection exists but cannot be seen (off the mirror's sheet or rim, occluded, behind the camera, or "
        "the scene point is behind the mirror)."
    )
    outside_image = "The reflection is visible but its image point falls outside the image."
    not_converged = (
        "The solver found no reflection point (the usual outcome when there is none facing the camera, as for "
        "most points hidden behind the mirror, or when no camera ray reaches the mirror)."
    )
    not_finite = "The scene point is not finite (NaN or infinite): it was left out of the solve."


FOUND = ProjectionStatus.found
NOT_VISIBLE = ProjectionStatus.not_visible
OUTSIDE_IMAGE = ProjectionStatus.outside_image
NOT_CONVERGED = ProjectionStatus.not_converged
NOT_FINITE = ProjectionStatus.not_finite


class Projection(eqx.Module):
    """The forward projection of `n` scene points.

    Every field is finite. Where `ok` is false the points are the solver's last iterate (or its start) and
    carry no meaning; `status` says why.

    **Fields:**

    - `mirror_points`: `(n, 3)`, the reflection points on the mirror.
    - `image_points`: `(n, 2)`, their metric image coordinates.
    - `ok`: `(n,)`, `status == ProjectionStatus.found`.
    - `status`: a `ProjectionStatus` per point (`(n,)`): `found`, `not_visible`, `outside_image`,
      `not_converged` or `not_finite`.
    - `reflection_residual`: `(n,)`, `‖N × ĥ‖`, the sine of the angle between the normal and the bisector.
    - `surface_residual`: `(n,)`, `|F| / ‖∇F‖`, about the distance to the surface in metres.
    - `steps`: `(n,)`, Newton (and Levenberg–Marquardt) steps taken.
    """

    mirror_points: Float[Array, "n 3"]
    image_points: Float[Array, "n 2"]
    ok: Bool[Array, " n"]
    status: ProjectionStatus
    reflection_residual: Float[Array, " n"]
    surface_residual: Float[Array, " n"]
    steps: Int[Array, " n"]


def bisector(
    x: Float[ArrayLike, "3"], scene_point: Float[ArrayLike, "3"], centre: Float[ArrayLike, "3"]
) -> Float[Array, "3"]:
    """The unit bisector of the directions from `x` to the scene point and to the camera centre.

    By the law of reflection it is the mirror's normal at the reflection point (up to sign).

    **Arguments:**

    - `x`: the mirror point, shape `(3,)`.
    - `scene_point`: P, shape `(3,)`.
    - `centre`: the camera centre c, shape `(3,)`.

    **Returns:** `unit(unit(P − x) + unit(c − x))`.
    """
    return unit(unit(scene_point - x) + unit(centre - x))


def reflection_residual(
    mirror: MirrorOfRevolution,
    x: Float[ArrayLike, "3"],
    scene_point: Float[ArrayLike, "3"],
    centre: Float[ArrayLike, "3"],
) -> Float[Array, "3"]:
    """The residual `r(x)` that `forward_project` drives to zero (see the module docstring).

    **Arguments:**

    - `mirror`: the mirror.
    - `x`: a candidate mirror point, shape `(3,)`.
    - `scene_point`: P, shape `(3,)`.
    - `centre`: the camera centre, shape `(3,)`.

    **Returns:** `r(x)`, shape `(3,)`, dimensionless.
    """
    column = lambda v: tuple(v[k, None] for k in range(3))
    return jnp.concatenate(_residual_columns(mirror, column(x), column(scene_point), centre))


# forward_project's default solvers (tolerances in metres on the step; see its docstring).
_NEWTON = optx.Newton(rtol=1e-12, atol=1e-14)
_LEVENBERG_MARQUARDT = optx.LevenbergMarquardt(rtol=1e-12, atol=1e-14)

# Points per tile of the initial-guess search: a tile's (points × grid) scores stay in cache.
_GUESS_TILE = 1024


class _GuessTable(eqx.Module):
    points: Float[Array, "g 3"]
    reflected: Float[Array, "g 3"]
    hit: Bool[Array, " g"]


@eqx.filter_jit
def _guess_table(camera: Camera, mirror: MirrorOfRevolution, grid: int) -> _GuessTable:
    """Mirror points and reflected directions of a `grid × grid` fan of camera rays across the image."""
    camera, mirror = jax.lax.stop_gradient((camera, mirror))
    lo, hi = camera.image_corners()
    s = (jnp.arange(grid) + 0.5) / grid
    m1, m2 = jnp.meshgrid(lo[0] + (hi[0] - lo[0]) * s, lo[1] + (hi[1] - lo[1]) * s)
    rays = jax.vmap(camera.ray)(jnp.stack([m1.ravel(), m2.ravel()], axis=1))
    t, hit = jax.vmap(mirror.intersect, in_axes=(None, 0))(camera.centre, rays)
    points = camera.centre[None, :] + t[:, None] * rays
    return _GuessTable(points, jax.vmap(mirror.reflect)(points, rays), hit)


def _first_argmax(scores: Float[Array, "t g"]) -> Int[Array, " t"]:
    """`jnp.argmax(scores, axis=1)` (the first index attaining the maximum) as one integer max: each score's
    bits, made monotone, with its low bits replaced by the reversed index. XLA lowers `argmax` on the CPU to a
    scalar (value, index) reduction, four times slower than the scores themselves; the packed key is a plain
    vectorised max. Scores closer than the dropped low bits (a relative 2⁻⁴⁴ for 256 rays) count as equal."""
    g = scores.shape[1]
    integer = jnp.dtype(f"int{8 * scores.dtype.itemsize}")
    bits = jax.lax.bitcast_convert_type(scores, integer)
    # Two's-complement order of the bits is the float order for positive scores and reversed for negative.
    key = jnp.where(bits < 0, bits ^ jnp.iinfo(integer).max, bits)
    mask = (1 << max(1, (g - 1).bit_length())) - 1
    key = (key & ~mask) | (mask - jnp.arange(g, dtype=integer))[None]
    return mask - (jnp.max(key, axis=1) & mask)


def _initial_guesses(table: _GuessTable, scene_points: Float[Array, "n 3"]) -> Float[Array, "n 3"]:
    """For each scene point, the grid mirror point whose reflected ray points most nearly at it."""
    q, d = table.points, table.reflected

    def best(points):
        # The score cos·|cos| of the angle between the ray (q, d) and P − q: ordered as the cosine, without
        # its square root. Written out per component rather than as a matrix product with the table, whose
        # (t × 2g) output would be a library call and a pass over memory of its own.
        to_scene = [points[:, k, None] - q[None, :, k] for k in range(3)]
        along = sum(to_scene[k] * d[None, :, k] for k in range(3))
        dist2 = sum(to_scene[k] ** 2 for k in range(3))
        score = along * jnp.abs(along) / jnp.maximum(dist2, tiny(dist2))
        return _first_argmax(jnp.where(table.hit[None], score, -jnp.inf))

    n = scene_points.shape[0]
    tile = min(n, _GUESS_TILE)
    padded = jnp.pad(scene_points, ((0, -n % tile), (0, 0)))
    index = jax.lax.map(best, padded.reshape(-1, tile, 3)).reshape(-1)[:n]
    return q[index]


# The solver works on tiles of points as triples of `(t,)` arrays, with the 3-vector algebra written out
# component by component: XLA then fuses a Newton step into a few elementwise loops, where vmapped per-point
# code (size-3 reductions, stacks and slices) breaks into dozens of passes over memory and recomputes shared
# terms inside its fusions.
def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _norm(a):
    squared = _dot(a, a)
    positive = squared > 0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, squared, 1.0)), 0.0)


def _scale(s, a):
    return tuple(s * ai for ai in a)


def _add(a, b):
    return tuple(ai + bi for ai, bi in zip(a, b, strict=True))


def _sub(a, b):
    return tuple(ai - bi for ai, bi in zip(a, b, strict=True))


def _reciprocal(norm):
    return 1 / jnp.where(norm > 0, norm, 1.0)


def _unit(a):
    return _scale(_reciprocal(_norm(a)), a)


def _cross(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _residual_columns(mirror, x, scene_points, centre, *, jacobian=False):
    """`reflection_residual` of the points `x` and `scene_points`, triples of `(t,)` arrays; with `jacobian`
    also its Jacobian `∂r/∂x`, as three columns (triples).

    The Jacobian is written out by the chain rule through the unit vectors (`d(a/|a|) = (I − â âᵀ) da / |a|`)
    and shares their reciprocal norms: about half the flops of three `jax.jvp`s of the residual, whose
    differentiated divisions and square roots XLA keeps apart."""
    points = jnp.stack(x, axis=-1)
    gradient = jax.vmap(mirror.gradient)
    g = gradient(points)
    g = (g[:, 0], g[:, 1], g[:, 2])
    f = jax.vmap(mirror.implicit)(points)
    g_norm, to_scene, to_centre = _norm(g), _sub(scene_points, x), _sub(centre, x)
    centre_norm = _norm(to_centre)
    inverse_g, inverse_scene, inverse_centre = (
        _reciprocal(a) for a in (g_norm, _norm(to_scene), centre_norm)
    )
    n = _scale(inverse_g, g)
    u, v = _scale(inverse_scene, to_scene), _scale(inverse_centre, to_centre)
    w = _add(u, v)
    inverse_w = _reciprocal(_norm(w))
    h = _scale(inverse_w, w)
    scale = g_norm * centre_norm
    s = f / jnp.where(scale > 0, scale, 1.0)
    nh = _dot(n, h)
    r = _add(_sub(n, _scale(nh, h)), _scale(s, h))
    if not jacobian:
        return r
    zero, one = jnp.zeros_like(x[0]), jnp.ones_like(x[0])
    columns = []
    for k in range(3):
        # The Hessian's column k (constant for a conic: XLA folds it).
        e = jnp.stack([one if i == k else zero for i in range(3)], axis=-1)
        hk = jax.jvp(gradient, (points,), (e,))[1]
        hk = (hk[:, 0], hk[:, 1], hk[:, 2])
        n_hk = _dot(n, hk)
        dn = _scale(inverse_g, _sub(hk, _scale(n_hk, n)))
        # u = (P − x)/|P − x| and v = (c − x)/|c − x| move with −x: du = (u u_k − e_k)/|P − x|, dv alike.
        dw = tuple(
            inverse_scene * (u[i] * u[k] - (i == k)) + inverse_centre * (v[i] * v[k] - (i == k))
            for i in range(3)
        )
        dh = _scale(inverse_w, _sub(dw, _scale(_dot(h, dw), h)))
        # s = F / (|∇F| |c − x|): ∂F/∂x_k = ∇F_k, ∂|∇F|/∂x_k = ⟨n, H_k⟩, ∂|c − x|/∂x_k = −v_k.
        ds = g[k] * inverse_g * inverse_centre - s * (n_hk * inverse_g - v[k] * inverse_centre)
        d_nh = _dot(dn, h) + _dot(n, dh)
        columns.append(_add(_add(dn, _scale(s - nh, dh)), _scale(ds - d_nh, h)))
    return r, columns


def _solve3(c0, c1, c2, b):
    """`J⁻¹ b` for the matrices `J = [c0 c1 c2]` given by their columns (triples), by the adjugate: a closed
    form of a few dozen flops, where a batched LAPACK LU of 3 × 3 matrices costs a library call per point. A
    singular `J` gives a non-finite result, which the callers treat as failure."""
    a0, a1, a2 = _cross(c1, c2), _cross(c2, c0), _cross(c0, c1)
    # Divisions rather than products with 1/det: within `computed_once` a division with one consumer fuses,
    # where a shared reciprocal would be a fusion of its own, recomputing the Jacobian.
    det = _dot(c0, a0)
    return (_dot(a0, b) / det, _dot(a1, b) / det, _dot(a2, b) / det)


def _newton_tile(mirror, scene_points, centre, x0, *, rtol, atol, max_steps, damped):
    """Newton's method (or, `damped`, Levenberg–Marquardt) on `reflection_residual` for a tile of points
    (triples of `(t,)` arrays) from `x0`, without derivatives; returns the points, success and steps per
    point.

    Termination per point is optimistix's Cauchy test: the last step is below `atol + rtol |x|` (max norm) and
    the residual it started from below `atol`. A point stops when it converges or its iterate is no longer
    finite; the tile stops when every point has, or after `max_steps`. Written out rather than vmapping
    `optx.root_find`: over 10⁵ points the generic solver's LU solves and bookkeeping cost several times the
    arithmetic, and a tile runs only as long as its own slowest point, not the slowest of all."""
    residual = functools.partial(_residual_columns, mirror, scene_points=scene_points, centre=centre)
    zero = jnp.zeros_like(x0[0])

    def step(state):
        x, converged, failed, steps, damping, k = state
        r, (c0, c1, c2) = residual(x, jacobian=True)
        if damped:
            # (JᵀJ + λ diag(JᵀJ)) δ = Jᵀ r; the step is kept only if it lowers ‖r‖, and λ adapts.
            g = [[_dot(u, v) for v in (c0, c1, c2)] for u in (c0, c1, c2)]
            columns = [tuple(g[i][j] * (1 + damping * (i == j)) for i in range(3)) for j in range(3)]
            dx = computed_once(*_solve3(*columns, (_dot(c0, r), _dot(c1, r), _dot(c2, r))))
            trial = _sub(x, dx)
            r_trial = residual(trial)
            better = _dot(r_trial, r_trial) < _dot(r, r)
            x_new = tuple(jnp.where(better, a, b) for a, b in zip(trial, x, strict=True))
            damping = jnp.where(better, damping / 3, damping * 4)
        else:
            dx = computed_once(*_solve3(c0, c1, c2, r))
            x_new = _sub(x, dx)
        small = functools.reduce(
            jnp.logical_and, [jnp.abs(d) < atol + rtol * jnp.abs(a) for d, a in zip(dx, x_new, strict=True)]
        )
        done = small & functools.reduce(jnp.logical_and, [jnp.abs(ri) < atol for ri in r])
        bad = ~functools.reduce(jnp.logical_and, [jnp.isfinite(a) for a in x_new])
        active = ~converged & ~failed
        return (
            tuple(jnp.where(active, a, b) for a, b in zip(x_new, x, strict=True)),
            converged | (active & done),
            failed | (active & bad & ~done),
            steps + active,
            damping,
            k + 1,
        )

    def keep_going(state):
        _, converged, failed, _, _, k = state
        return jnp.any(~converged & ~failed) & (k < max_steps)

    # The carry made from `x0` (`*_like`), so that under `shard_map` it varies over the devices as the
    # outputs of a step do.
    false = jnp.zeros_like(zero, bool)
    init = (x0, false, false, jnp.zeros_like(zero, int), jnp.full_like(zero, 1e-3), jnp.array(0))
    x, converged, _, steps, _, _ = jax.lax.while_loop(keep_going, step, init)
    x = jnp.stack(x, axis=-1)
    converged = converged & jnp.all(jnp.isfinite(x), axis=-1)
    return jnp.where(converged[:, None], x, jnp.stack(x0, axis=-1)), converged, steps


# Points per tile of the Newton search: small enough that a tile's state stays in cache and that a slow
# point holds up few others, large enough to amortise the loop's per-iteration cost (4096 points: Newton on
# 10⁵ points about 1.3 times faster than with 1024, on 2 cores).
_NEWTON_TILE = 4096


def _written_out(solver) -> tuple[str, float, float] | None:
    """`("newton" | "levenberg_marquardt", rtol, atol)` when `solver` is one `_newton_tile` reproduces:
    optimistix's `Newton` (Cauchy termination) or `LevenbergMarquardt`, with the default max norm. Other
    solvers run through `optx.root_find` / `optx.least_squares` instead."""
    if type(solver) is optx.Newton and solver.cauchy_termination and solver.norm is optx.max_norm:
        return "newton", solver.rtol, solver.atol
    if type(solver) is optx.LevenbergMarquardt and solver.norm is optx.max_norm:
        return "levenberg_marquardt", solver.rtol, solver.atol
    return None


def _residual_fn(x, args):
    mirror, scene_point, centre = args
    return reflection_residual(mirror, x, scene_point, centre)


def _search_optimistix(solver, centre, mirror, scene_point, x0, max_steps):
    """One point's solve by `optx.root_find` (which takes least-squares solvers too)."""
    problem = (mirror, scene_point, centre)
    sol = optx.root_find(_residual_fn, solver, x0, args=problem, max_steps=max_steps, throw=False)
    converged = (sol.result == optx.RESULTS.successful) & jnp.all(jnp.isfinite(sol.value))
    return jnp.where(converged, sol.value, x0), converged, sol.stats["num_steps"]


def _search(solver, camera, mirror, scene_points, x0, max_steps):
    """Solve for the reflection points `(n, 3)` without derivatives; returns the points, success, and steps.
    Newton and Levenberg–Marquardt run written out, tile by tile (`_newton_tile`); other solvers vmapped."""
    mirror, scene_points, centre = jax.lax.stop_gradient((mirror, scene_points, camera.centre))
    written = _written_out(solver)
    if written is None:
        search = jax.vmap(_search_optimistix, in_axes=(None, None, None, 0, 0, None))
        return search(solver, centre, mirror, scene_points, x0, max_steps)
    kind, rtol, atol = written
    n = scene_points.shape[0]
    tile = min(n, _NEWTON_TILE)
    # Padding repeats the last point, which costs its tile no extra steps.
    pad = lambda a: jnp.pad(a, ((0, -n % tile), (0, 0)), mode="edge").reshape(-1, tile, 3)
    columns = lambda a: (a[:, 0], a[:, 1], a[:, 2])

    def solve(args):
        p, x = args
        options = {"rtol": rtol, "atol": atol, "max_steps": max_steps, "damped": kind != "newton"}
        return _newton_tile(mirror, columns(p), columns(centre[None]), columns(x), **options)

    x, converged, steps = jax.lax.map(solve, (pad(scene_points), pad(x0)))
    return x.reshape(-1, 3)[:n], converged.reshape(-1)[:n], steps.reshape(-1)[:n]


def _tangent_solve(linear, y):
    jacobian = jax.jacfwd(linear)(y)
    return jnp.stack(_solve3(jacobian[:, 0], jacobian[:, 1], jacobian[:, 2], y))


def _implicit(camera, mirror, scene_point, root, converged):
    """The found root, now carrying implicit derivatives (forward and reverse mode) with respect to the
    mirror, the camera and the scene point: `dx = −J⁻¹ ∂r/∂θ dθ` by `lax.custom_root`, whose solve returns the
    root already found. Where the search failed the residual is the identity map `x − root`, so the
    derivative there is zero instead of a linear solve with a singular Jacobian."""
    root = jax.lax.stop_gradient(root)

    def guarded(x):
        return jnp.where(converged, reflection_residual(mirror, x, scene_point, camera.centre), x - root)

    return jax.lax.custom_root(guarded, root, lambda _, x0: x0, _tangent_solve)


# The camera's ray meets the mirror first at x when its first hit lies within this fraction of the distance.
_FIRST_HIT_RTOL = 1e-7
# A ray leaving x towards the scene point starts this far along (in units of the segment) so as not to hit x.
_LEAVING_T_MIN = 1e-9


def _classify(camera, mirror, x, scene_point, converged):
    """The status of a converged reflection point: visible from the camera and lit by the scene point?"""
    camera, mirror, x, scene_point = jax.lax.stop_gradient((camera, mirror, x, scene_point))
    c = camera.centre
    # (Vectors of 3 written out, as in the solver: vmapped, XLA gives each size-3 reduction a pass of its own.)
    distance = _norm(x - c)
    # The camera sees x first along its ray, and nothing of the mirror lies between x and the scene point.
    t_cam, hit_cam = mirror.intersect(c, jnp.stack(_unit(x - c)))
    unoccluded = hit_cam & (jnp.abs(t_cam - distance) <= _FIRST_HIT_RTOL * distance)
    t_out, hit_out = mirror.intersect(x, scene_point - x, t_min=_LEAVING_T_MIN)
    unshadowed = ~hit_out | (t_out >= 1.0)
    # On the normal's side as the camera: the sign of the product is the same with ∇F as with N = ∇F/‖∇F‖.
    g = mirror.gradient(x)
    same_side = _dot(g, scene_point - x) * _dot(g, c - x) > 0
    visible = mirror.on_sheet(x) & (camera.depth(x) > 0) & unoccluded & unshadowed & same_side
    m = camera.project(x)
    in_image = ProjectionStatus.where(camera.in_image(m), FOUND, OUTSIDE_IMAGE)
    return ProjectionStatus.where(
        ~converged, NOT_CONVERGED, ProjectionStatus.where(visible, in_image, NOT_VISIBLE)
    )


@eqx.filter_jit
def _forward_project(camera, mirror, scene_points, start, *, solver, fallback_solver, max_steps, fallback):
    """`forward_project` of finite scene points from `start`: a `_GuessTable` to search, or the initial
    guesses themselves, shape `(n, 3)` (a caller projecting through many nearby mirrors searches once)."""
    n = scene_points.shape[0]
    guesses = _initial_guesses(start, scene_points) if isinstance(start, _GuessTable) else start
    x, converged, steps = _search(solver, camera, mirror, scene_points, guesses, max_steps)
    if fallback > 0:
        # Newton diverges from poor starts (reflections grazing the rim); Levenberg–Marquardt is dearer but
        # far more robust, so it re-solves only the (at most) k points Newton failed on (skipped when Newton
        # failed nowhere).
        k = min(n, math.ceil(fallback * n))

        def retry_failed(state):
            x, converged, steps = state
            retry = jnp.argsort(converged)[:k]
            x_lm, converged_lm, steps_lm = _search(
                fallback_solver, camera, mirror, scene_points[retry], guesses[retry], max_steps
            )
            use = ~converged[retry] & converged_lm
            return (
                x.at[retry].set(jnp.where(use[:, None], x_lm, x[retry])),
                converged.at[retry].set(converged[retry] | use),
                steps.at[retry].add(jnp.where(use, steps_lm, 0)),
            )

        x, converged, steps = jax.lax.cond(
            jnp.all(converged), lambda state: state, retry_failed, (x, converged, steps)
        )
    x = jax.vmap(_implicit, in_axes=(None, None, 0, 0, 0))(camera, mirror, scene_points, x, converged)

    def report(x, scene_point, converged):
        status = _classify(camera, mirror, x, scene_point, converged)
        g = mirror.gradient(x)
        h = _unit(_add(_unit(scene_point - x), _unit(camera.centre - x)))  # `bisector`, written out
        sine = _norm(_cross(_unit(g), h))
        off_surface = jnp.abs(mirror.implicit(x)) / jnp.maximum(_norm(g), tiny(g))
        return camera.project(x), status, sine, off_surface

    m, status, sine, off_surface = jax.vmap(report)(x, scene_points, converged)
    return Projection(x, m, status == FOUND, status, sine, off_surface, steps)


def forward_project(
    camera: Camera,
    mirror: MirrorOfRevolution,
    scene_points: Float[ArrayLike, "n 3"],
    *,
    grid: int = 16,
    solver: optx.AbstractRootFinder = _NEWTON,
    fallback_solver: optx.AbstractRootFinder | optx.AbstractLeastSquaresSolver = _LEVENBERG_MARQUARDT,
    max_steps: int = 32,
    fallback: float = 0.125,
) -> Projection:
    """Project scene points through the mirror into the camera, exactly.

    For each scene point the mirror point at which the law of reflection sends it to the camera centre is
    found by Newton's method, started from the best of a `grid × grid` fan of camera rays across the image
    (the ray whose reflection points most nearly at the scene point). Differentiable with respect to the
    camera, the mirror and the scene points by implicit differentiation through the solve (forward and
    reverse mode). Jitted; vmapped over the points.

    **Arguments:**

    - `camera`: the `Camera`.
    - `mirror`: any `MirrorOfRevolution`.
    - `scene_points`: shape `(n, 3)`. Sharded over devices on an explicit mesh (`jax.sharding`), each device
      projects its own points (`jax.shard_map`; the `fallback` fraction is then counted per device).
    - `grid`: rays per image side for the initial guess (static).
    - `solver`: the optimistix root finder of the search (default Newton; `rtol`, `atol` are its tolerances
      on the step, relative and absolute in metres; `atol` also bounds the dimensionless residual). Newton
      and Levenberg–Marquardt with the default max norm run as a written-out kernel over tiles of points
      with the same termination test; other solvers run through `optx.root_find`, vmapped. The derivatives
      are implicit whatever the solver.
    - `fallback_solver`: the solver that re-solves, from the same start, the points where `solver` fails
      (default Levenberg–Marquardt, about three times dearer than Newton but far more robust).
    - `max_steps`: the step limit of each solve (static).
    - `fallback`: the fraction of the points (static, in [0, 1]) that may be re-solved with `fallback_solver`;
      0 switches the fallback off.

    **Returns:** a `Projection`. A non-finite scene point gets the status `not_finite` and no derivative
    (the gradient of a loss that masks it out with `ok` stays finite). Raises `ValueError` for badly shaped
    input, and, when called outside a JAX transformation, when no ray of the camera reaches the mirror.
    """
    scene_points = float_array(scene_points)
    if scene_points.ndim != 2 or scene_points.shape[1] != 3:
        raise ValueError(f"scene_points must have shape (n, 3), got {scene_points.shape}")
    if grid < 1 or max_steps < 1:
        raise ValueError(f"grid and max_steps must be positive, got grid={grid}, max_steps={max_steps}")
    if not 0 <= fallback <= 1:
        raise ValueError(f"fallback must be a fraction in [0, 1], got {fallback}")
    table = _guess_table(camera, mirror, grid)
    if is_concrete(table.hit) and not bool(jnp.any(table.hit)):
        raise ValueError(
            "no camera ray reaches the mirror: the mirror sheet does not face the camera (check the mirror's "
            "parameters and opening, and the camera's centre and rotation)"
        )
    project = functools.partial(
        _forward_project_finite,
        solver=solver,
        fallback_solver=fallback_solver,
        max_steps=max_steps,
        fallback=fallback,
    )
    sharded = _explicitly_sharded_points(scene_points)
    if sharded is not None:
        # Points sharded on an explicit mesh: each device projects its own (the tiling and the stand-in index the
        # point axis, which explicit sharding refuses); the tables and parameters are replicated.
        mesh, axes = sharded
        project = jax.shard_map(project, mesh=mesh, in_specs=(P(), P(), P(axes), P()), out_specs=P(axes))
    return project(camera, mirror, scene_points, table)


def _explicitly_sharded_points(scene_points) -> tuple | None:
    """`(mesh, axes)` where the point axis of `scene_points` is sharded over explicit mesh axes, else `None`.
    (JAX shards an axis explicitly only where its devices divide it, so each device gets the same count.)"""
    sharding = getattr(jax.typeof(scene_points), "sharding", None)
    spec = getattr(sharding, "spec", None)
    if not spec or spec[0] is None:
        return None
    return sharding.mesh, spec[0]


@eqx.filter_jit
def _forward_project_finite(camera, mirror, scene_points, table, **options):
    """`_forward_project` of the finite scene points; the others get the status `not_finite`."""
    finite = jnp.all(jnp.isfinite(scene_points), axis=1)
    # The first `where` of the double-where pattern: a non-finite point is swapped for a finite one before the
    # solve, or its NaN would reach the derivatives of every parameter (through the unselected branch of the
    # polish's guard, where a zero cotangent times a NaN Jacobian is NaN), even of a loss that masks it out.
    stand_in = scene_points[jnp.argmax(finite)]
    stand_in = jax.lax.stop_gradient(jnp.where(jnp.all(jnp.isfinite(stand_in)), stand_in, 0.0))
    projection = _forward_project(
        camera, mirror, jnp.where(finite[:, None], scene_points, stand_in[None, :]), table, **options
    )
    # (Enumeration.where takes a scalar predicate.)
    status = jax.vmap(lambda f, s: ProjectionStatus.where(f, s, NOT_FINITE))(finite, projection.status)
    return eqx.tree_at(lambda p: (p.ok, p.status), projection, (status == FOUND, status))

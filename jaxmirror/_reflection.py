"""The law of reflection and exact forward projection: scene point → mirror point → image point.

For a scene point P and camera centre c, the mirror point x satisfies F(x) = 0 and the law of reflection: the
unit normal N(x) is parallel to the bisector h of the directions from x to P and to c. `forward_project`
solves the square system

    r(x) = (N − ⟨N, ĥ⟩ ĥ) + F(x) / (‖∇F‖ ‖x − c‖) ĥ = 0,

whose first part (orthogonal to ĥ) is the reflection law and whose part along ĥ is the surface equation, by
Newton's method (optimistix) from the best of a grid of camera rays. A second, guarded solve started at the
root carries optimistix's implicit derivatives; where the search failed it is the identity map, so the
derivative there is zero instead of a linear solve with a singular Jacobian.
There is no closed form: the forward projection of a non-central catadioptric camera with a quadric mirror
is a polynomial equation of degree 6 (camera on the axis) or 8 (Agrawal, Taguchi & Ramalingam 2010).
"""

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import optimistix as optx
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from ._camera import Camera
from ._mirrors import MirrorOfRevolution
from ._misc import float_array, is_concrete, safe_norm, tiny, unit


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
    - `steps`: `(n,)`, Newton steps taken (search and polish together).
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
    g = mirror.gradient(x)
    n = unit(g)
    h = bisector(x, scene_point, centre)
    scale = safe_norm(g) * safe_norm(x - centre)
    return n - jnp.dot(n, h) * h + mirror.implicit(x) / jnp.where(scale > 0, scale, 1.0) * h


# forward_project's default solvers (tolerances in metres on the step; see its docstring).
_NEWTON = optx.Newton(rtol=1e-12, atol=1e-14)
_LEVENBERG_MARQUARDT = optx.LevenbergMarquardt(rtol=1e-12, atol=1e-14)

# Points per batch of the initial-guess search: a batch's (points × grid) scores stay in cache.
_GUESS_BATCH = 2048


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


def _initial_guess(table: _GuessTable, scene_point: Float[ArrayLike, "3"]) -> Float[Array, "3"]:
    """The grid mirror point whose reflected ray points most nearly at the scene point."""
    # Written with matrix-vector products so that batches of points become matrix products.
    along = table.reflected @ scene_point - jnp.sum(table.points * table.reflected, axis=1)
    dist2 = scene_point @ scene_point - 2 * (table.points @ scene_point) + jnp.sum(table.points**2, axis=1)
    cosine = jnp.where(table.hit, along * jax.lax.rsqrt(jnp.maximum(dist2, tiny(dist2))), -jnp.inf)
    # max, then the first index attaining it: much faster on CPU than argmax's variadic reduction.
    first = jnp.min(jnp.where(cosine == jnp.max(cosine), jnp.arange(cosine.shape[0]), cosine.shape[0] - 1))
    return table.points[first]


def _residual_fn(x, args):
    mirror, scene_point, centre = args
    return reflection_residual(mirror, x, scene_point, centre)


def _guarded_residual_fn(x, args):
    problem, converged, anchor = args
    # Where the search failed, the identity map x − anchor: its Jacobian is I, so the implicit derivative
    # (a linear solve with this Jacobian) is zero there instead of a solve with a singular or non-finite one.
    return jnp.where(converged, _residual_fn(x, problem), x - anchor)


def _search(solver, camera, mirror, scene_point, x0, max_steps):
    """Solve for the reflection point without derivatives; returns the point, success, and steps."""
    problem = jax.lax.stop_gradient((mirror, scene_point, camera.centre))
    sol = optx.root_find(_residual_fn, solver, x0, args=problem, max_steps=max_steps, throw=False)
    converged = (sol.result == optx.RESULTS.successful) & jnp.all(jnp.isfinite(sol.value))
    return jnp.where(converged, sol.value, x0), converged, sol.stats["num_steps"]


def _polish(solver, camera, mirror, scene_point, anchor, converged, max_steps):
    """Re-solve from the found root: the solve that optimistix differentiates implicitly (forward and reverse
    mode) with respect to the mirror, the camera and the scene point. It takes a step or two."""
    problem = (mirror, scene_point, camera.centre)
    sol = optx.root_find(
        _guarded_residual_fn,
        solver,
        anchor,
        args=(problem, converged, anchor),
        max_steps=max_steps,
        throw=False,
        adjoint=optx.ImplicitAdjoint(),
    )
    converged = converged & (sol.result == optx.RESULTS.successful) & jnp.all(jnp.isfinite(sol.value))
    return jnp.where(converged, sol.value, anchor), converged, sol.stats["num_steps"]


def _classify(camera, mirror, x, scene_point, converged):
    """The status of a converged reflection point: visible from the camera and lit by the scene point?"""
    camera, mirror, x, scene_point = jax.lax.stop_gradient((camera, mirror, x, scene_point))
    c = camera.centre
    n = mirror.normal(x)
    distance = safe_norm(x - c)
    # The camera sees x first along its ray, and nothing of the mirror lies between x and the scene point.
    t_cam, hit_cam = mirror.intersect(c, unit(x - c))
    unoccluded = hit_cam & (jnp.abs(t_cam - distance) <= 1e-7 * distance)
    t_out, hit_out = mirror.intersect(x, scene_point - x, t_min=1e-9)
    unshadowed = ~hit_out | (t_out >= 1.0)
    same_side = jnp.dot(n, scene_point - x) * jnp.dot(n, c - x) > 0
    visible = mirror.on_sheet(x) & (camera.depth(x) > 0) & unoccluded & unshadowed & same_side
    m = camera.project(x)
    in_image = ProjectionStatus.where(camera.in_image(m), FOUND, OUTSIDE_IMAGE)
    return ProjectionStatus.where(
        ~converged, NOT_CONVERGED, ProjectionStatus.where(visible, in_image, NOT_VISIBLE)
    )


@eqx.filter_jit
def _forward_project(camera, mirror, scene_points, table, *, solver, fallback_solver, max_steps, fallback):
    n = scene_points.shape[0]
    guesses = jax.lax.map(lambda p: _initial_guess(table, p), scene_points, batch_size=_GUESS_BATCH)
    search = jax.vmap(_search, in_axes=(None, None, None, 0, 0, None))
    x, converged, steps = search(solver, camera, mirror, scene_points, guesses, max_steps)
    if fallback > 0:
        # Newton diverges from poor starts (reflections grazing the rim); Levenberg–Marquardt is about three
        # times dearer but far more robust, so it re-solves only the (at most) k points Newton failed on.
        # (skipped when Newton failed nowhere.)
        k = min(n, math.ceil(fallback * n))

        def retry_failed(state):
            x, converged, steps = state
            retry = jnp.argsort(converged)[:k]
            x_lm, converged_lm, steps_lm = search(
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
    polish = jax.vmap(_polish, in_axes=(None, None, None, 0, 0, 0, None))
    x, converged, polish_steps = polish(solver, camera, mirror, scene_points, x, converged, max_steps)

    def report(x, scene_point, converged):
        status = _classify(camera, mirror, x, scene_point, converged)
        g = mirror.gradient(x)
        h = bisector(x, scene_point, camera.centre)
        sine = safe_norm(jnp.cross(unit(g), h))
        off_surface = jnp.abs(mirror.implicit(x)) / jnp.maximum(safe_norm(g), tiny(g))
        return camera.project(x), status, sine, off_surface

    m, status, sine, off_surface = jax.vmap(report)(x, scene_points, converged)
    return Projection(x, m, status == FOUND, status, sine, off_surface, steps + polish_steps)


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
    - `scene_points`: shape `(n, 3)`.
    - `grid`: rays per image side for the initial guess (static).
    - `solver`: the optimistix root finder of the search and of the differentiated polish (default Newton;
      `rtol`, `atol` are its tolerances on the step, relative and absolute in metres; `atol` also bounds the
      dimensionless residual).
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
    return _forward_project_finite(
        camera,
        mirror,
        scene_points,
        table,
        solver=solver,
        fallback_solver=fallback_solver,
        max_steps=max_steps,
        fallback=fallback,
    )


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

"""A conic mirror from scene points and their images: the paper's 9×9 system, and a well-posed n-point form.

The mirror is F(x) = x1² + x2² + A x3² + B x3 − C = 0; the j-th mirror point lies on the camera ray of its
image point, x_j = c + ((x3_j − c3) / v3_j) v_j, so its height x3_j is its only unknown. The paper adds the
reflection law Vi = Vr − 2⟨N, Vr⟩N with Vi = α_j (x_j − P_j) and counts 9 equations for the 9 unknowns
(x3_j, α_j, A, B, C) of three points. The normal N = ∇F/‖∇F‖, ∇F = (2 x1, 2 x2, 2 A x3 + B), does not contain
C, so that Jacobian has an exactly zero column and rank 8 at most (`conic_from_three_points` solves it as it
stands and shows this). The well-posed form asks, per point, for F(x_j) = 0 and N(x_j) × h_j = 0, with h_j the
unit bisector of the directions from x_j to P_j and to c (`conic_from_points`).

The unknowns are solved in a centred, dimensionless frame. A mirror patch a few centimetres across seen from
several centimetres away has heights x3 that vary little, so the columns x3², x3 and 1 of A, B and C are
nearly parallel; writing F = ρ² + A d² + B' d − C' with d = x3 − z̄ about the patch's mean height z̄, and
dividing lengths by the patch's RMS radius ℓ, removes that (`CentredFrame`, shared with `calibrate_conic`). Condition numbers and singular values refer to
this frame (unknowns d_j/ℓ, α_j ℓ, A, B'/ℓ, C'/ℓ²; residuals F/(‖∇F‖ ℓ), N × h and the reflection equation).
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import optimistix as optx
from jaxtyping import Array, ArrayLike, Float, Int

from ._camera import Camera
from ._mirrors import Conic
from ._misc import CentredFrame, check_points, finite_points, float_array, safe_norm, unit
from ._reflection import bisector
from ._solvers import block_arrow_jacobian, levenberg_marquardt

_DOGLEG = optx.Dogleg(rtol=1e-10, atol=1e-10, linear_solver=lx.SVD())
_LEVENBERG_MARQUARDT = optx.LevenbergMarquardt(rtol=1e-10, atol=1e-10)


class FitResult(optx.RESULTS):  # pyright: ignore
    """The outcome of a conic fit: optimistix's results, and two checks of our own at the solution."""

    rank_deficient = (
        "The Jacobian at the solution is rank-deficient (condition number above `max_condition`): the points do "
        "not determine the conic (coincident points, too few distinct points, or the paper's singular system)."
    )
    not_visible = (
        "At the solution a mirror point lies behind the camera or off the mirror's sheet, or its scene point "
        "behind the mirror: that reflection cannot be seen, so the fit is not a valid mirror."
    )
    poorly_determined = (
        "The solver converged, but the estimate's own standard deviation (from its covariance) exceeds "
        "`max_relative_sd` of |A|, |B| or |C|: the data do not determine the conic (for example a single scene "
        "curve seen by a camera on the mirror's axis, where every reflection lies in its ray's meridional "
        "plane), and the estimate may be far from the truth."
    )
    inconsistent_residuals = (
        "The residuals are too large for the stated pixel noise (a χ² test of the inliers' residuals against "
        "`noise`, at level `chi2_level`): gross outliers, a wrong model, or a noise level set too low."
    )
    non_finite_input = (
        "An image point or a scene point is NaN or infinite: such points were left out (swapped for a finite "
        "one), so the fit is not that of the data given."
    )


def raise_if_failed(fit, throw: bool):
    """`fit` (any result whose `result` is a `FitResult`), raising as optimistix does where `throw` and the
    result is not `successful`. Applied outside the jitted solves, so that `throw` does not recompile them."""
    return fit.result.error_if(fit, fit.result != FitResult.successful) if throw else fit


class _Data(eqx.Module):
    centre: Float[Array, "3"]
    directions: Float[Array, "n 3"]
    scene_points: Float[Array, "n 3"]
    opening: int = eqx.field(static=True)


def _encode(heights: Float[ArrayLike, " n"], A, B, C, frame: CentredFrame) -> Float[Array, " k"]:
    """The frame's unknowns (d_j/ℓ, A, B'/ℓ, C'/ℓ²) of mirror heights and a conic."""
    return jnp.concatenate([(heights - frame.pivot) / frame.scale, frame.local(A, B, C)])


def _decode(u: Float[ArrayLike, " k"], n: int, frame: CentredFrame):
    """Heights and (A, B, C) from the frame's unknowns (the inverse of `_encode`)."""
    A, B, C = frame.physical(u[n : n + 3])
    return frame.pivot + frame.scale * u[:n], A, B, C


def _ray_points(data: _Data, heights: Float[ArrayLike, " n"]) -> Float[Array, "n 3"]:
    v, c = data.directions, data.centre
    return c[None, :] + ((heights - c[2]) / v[:, 2])[:, None] * v


def _gradient(x: Float[ArrayLike, "n 3"], A, B) -> Float[Array, "n 3"]:
    return jnp.stack([2 * x[:, 0], 2 * x[:, 1], 2 * A * x[:, 2] + B], axis=-1)


def _bisectors(data: _Data, x: Float[ArrayLike, "n 3"]) -> Float[Array, "n 3"]:
    return jax.vmap(bisector, in_axes=(0, 0, None))(x, data.scene_points, data.centre)


def _literal_residuals(u: Float[ArrayLike, " 9"], args) -> Float[Array, " 9"]:
    """The paper's 9 equations α_j (x_j − P_j) − (Vr − 2⟨N, Vr⟩N); unknowns (d_j/ℓ, A, B'/ℓ, C'/ℓ², α_j ℓ)."""
    data, frame = args
    heights, A, B, _ = _decode(u, 3, frame)
    alphas = u[6:] / frame.scale
    x = _ray_points(data, heights)
    normals = unit(_gradient(x, A, B))
    rays = unit(data.directions)
    reflected = rays - 2 * jnp.sum(normals * rays, axis=-1, keepdims=True) * normals
    return (alphas[:, None] * (x - data.scene_points) - reflected).reshape(-1)


def _wellposed_residuals(u: Float[ArrayLike, " k"], args) -> Float[Array, " m"]:
    """Per point F(x_j)/(‖∇F‖ ℓ) and N(x_j) × h_j, the point's four rows together (they depend on its own
    height and on A, B, C only: a block-arrow Jacobian); unknowns (d_j/ℓ, A, B'/ℓ, C'/ℓ²)."""
    data, frame = args
    n = data.directions.shape[0]
    heights, A, B, C = _decode(u, n, frame)
    x = _ray_points(data, heights)
    # F and ∇F in the local frame (exactly the same functions, with less cancellation)
    d = x[:, 2] - frame.pivot
    local_B, local_C = u[-2] * frame.scale, u[-1] * frame.scale**2
    gradient = jnp.stack([2 * x[:, 0], 2 * x[:, 1], 2 * A * d + local_B], axis=-1)
    implicit = x[:, 0] ** 2 + x[:, 1] ** 2 + A * d**2 + local_B * d - local_C
    norm = safe_norm(gradient)
    norm = jnp.where(norm > 0, norm, 1.0)
    cross = jnp.cross(gradient / norm[:, None], _bisectors(data, x))
    return jnp.concatenate([(implicit / (norm * frame.scale))[:, None], cross], axis=1).reshape(-1)


def _linear_conic(x: Float[ArrayLike, "n 3"], data: _Data, frame: CentredFrame) -> Float[Array, "3"]:
    """(A, B'/ℓ, C'/ℓ²) for fixed mirror points: F(x_j) = 0 and ∇F ∥ h_j are linear in them (least squares)."""
    h = _bisectors(data, x)
    h1, h2, h3 = h[:, 0], h[:, 1], h[:, 2]
    x1, x2, d = x[:, 0] / frame.scale, x[:, 1] / frame.scale, (x[:, 2] - frame.pivot) / frame.scale
    ones, zeros = jnp.ones_like(d), jnp.zeros_like(d)
    # F/ℓ² = 0 and the first two components of (∇F/ℓ) × h = 0, ∇F/ℓ = (2 x1, 2 x2, 2 A d + b)
    rows = jnp.concatenate(
        [
            jnp.stack([d**2, d, -ones], axis=-1),
            jnp.stack([-2 * d * h2, -h2, zeros], axis=-1),
            jnp.stack([2 * d * h1, h1, zeros], axis=-1),
        ]
    )
    rhs = jnp.concatenate([-(x1**2 + x2**2), -2 * x2 * h3, 2 * x1 * h3])
    return jnp.linalg.lstsq(rows, rhs)[0]


def _camera_rays(camera: Camera, image_points: Float[ArrayLike, "n 2"], pixels: bool) -> Float[Array, "n 3"]:
    metric = jax.vmap(camera.pixel_to_metric)(image_points) if pixels else image_points
    return jax.vmap(camera.ray)(metric)


class _Start(eqx.Module):
    u: Float[Array, "*starts k"]  # batched over starts where several are tried
    frame: CentredFrame


def _depth_starts(data: _Data, count: int) -> _Start:
    """`count` starts (batched) at common depths along every ray, 2 % to 800 % of the distance to the scene.

    Without a guess the mirror's distance is unknown; each depth comes with the conic that best fits its
    points linearly, convex or concave as the bisectors there say. The depths reach well beyond the scene
    points: a camera looking up into a concave mirror (or at a distant convex one) sees scene points nearer
    than the mirror, and from depths short of the mirror the dogleg ends at `max_steps`.
    """
    rays = unit(data.directions)
    reach = jnp.median(safe_norm(data.scene_points - data.centre[None, :]))

    def at_depth(depth):
        x = data.centre[None, :] + depth * rays
        frame = CentredFrame.of(x, data.centre)
        return _Start(
            jnp.concatenate([(x[:, 2] - frame.pivot) / frame.scale, _linear_conic(x, data, frame)]), frame
        )

    return jax.vmap(at_depth)(jnp.geomspace(0.02, 8.0, count) * reach)


def _guess_start(data: _Data, init: Conic) -> _Start:
    """The start (batch of one) where the guessed conic's sheet meets the camera rays."""
    rays = unit(data.directions)
    t, hit = jax.vmap(init.intersect, in_axes=(None, 0))(data.centre, rays)

    def nearest(ray):
        # A ray that misses the guess starts where F along it, a quadratic a t² + b t + F(c), is least.
        b = jnp.dot(init.gradient(data.centre), ray)
        a = init.implicit(data.centre + ray) - init.implicit(data.centre) - b
        t_min = -b / jnp.where(a > 0, 2 * a, 1.0)
        return jnp.where((a > 0) & (t_min > 0), t_min, jnp.inf)

    t = jnp.where(hit, t, jax.vmap(nearest)(rays))
    known = jnp.isfinite(t)
    reach = jnp.median(safe_norm(data.scene_points - data.centre[None, :]))
    mean_known = jnp.sum(jnp.where(known, t, 0.0)) / jnp.maximum(jnp.sum(known), 1)
    t = jnp.where(known, t, jnp.where(jnp.any(known), mean_known, 0.1 * reach))
    x = data.centre[None, :] + t[:, None] * rays
    frame = CentredFrame.of(x, data.centre)
    return jax.tree.map(lambda a: a[None], _Start(_encode(x[:, 2], init.A, init.B, init.C, frame), frame))


def _starts(data: _Data, init: Conic | None, count: int) -> _Start:
    if init is None:
        return _depth_starts(data, count)
    if count == 0:
        return _guess_start(data, init)
    return jax.tree.map(
        lambda a, b: jnp.concatenate([a, b]), _guess_start(data, init), _depth_starts(data, count)
    )


def _literal_alphas(u: Float[ArrayLike, " 6"], data: _Data, frame: CentredFrame) -> Float[Array, " 3"]:
    """α_j from the normals of a start: the least-squares fit of α (x − P) to the reflected ray."""
    heights, A, B, _ = _decode(u, 3, frame)
    x = _ray_points(data, heights)
    normals = unit(_gradient(x, A, B))
    rays = unit(data.directions)
    reflected = rays - 2 * jnp.sum(normals * rays, -1, keepdims=True) * normals
    offsets = x - data.scene_points
    return jnp.sum(reflected * offsets, -1) / jnp.sum(offsets * offsets, -1)


class _Solved(eqx.Module):
    """One solution, re-expressed in the centred frame of its own mirror points."""

    u: Float[Array, " k"]
    frame: CentredFrame
    heights: Float[Array, " n"]
    abc: Float[Array, "3"]
    alphas: Float[Array, " a"]
    mirror_points: Float[Array, "n 3"]
    solver_result: optx.RESULTS
    result: FitResult
    condition_number: Float[Array, ""]
    singular_values: Float[Array, " k"]
    cost: Float[Array, ""]
    num_steps: Int[Array, ""]


def _written_out(solver) -> bool:
    """Whether `solver` runs written out (`_solvers.levenberg_marquardt`): optimistix's `Dogleg` or
    `LevenbergMarquardt` with the default max norm (their linear solver is then an SVD least squares, and
    Levenberg–Marquardt's damping Marquardt's, as in `calibrate_conic`)."""
    return type(solver) in (optx.Dogleg, optx.LevenbergMarquardt) and solver.norm is optx.max_norm


def _solve(residuals, solver, start: _Start, data: _Data, max_steps, block_arrow: bool):
    """The solution from one start, its `optx.RESULTS` and the steps taken. With `block_arrow` (residuals in
    per-point blocks, each depending on its own height and A, B, C) the written-out dogleg steps through the
    Jacobian's blocks (`_solvers.block_arrow_jacobian`: O(n) per step instead of O(n³))."""
    args = (data, start.frame)
    if _written_out(solver):
        dogleg = type(solver) is optx.Dogleg
        flat = lambda u, data, frame: residuals(u, (data, frame))
        structured = block_arrow_jacobian(flat, data.directions.shape[0]) if block_arrow and dogleg else None
        return levenberg_marquardt(
            flat,
            start.u,
            args,
            rtol=solver.rtol,
            atol=solver.atol,
            max_steps=max_steps,
            value_and_jacobian=structured,
            dogleg=dogleg,
        )
    if isinstance(solver, optx.AbstractRootFinder):
        solution = optx.root_find(residuals, solver, start.u, args=args, max_steps=max_steps, throw=False)
    else:
        solution = optx.least_squares(residuals, solver, start.u, args=args, max_steps=max_steps, throw=False)
    return solution.value, solution.result, solution.stats["num_steps"]


def _solve_and_check(residuals, solver, start: _Start, data: _Data, max_steps, max_condition, block_arrow):
    n = data.directions.shape[0]
    value, solver_result, num_steps = _solve(residuals, solver, start, data, max_steps, block_arrow)
    heights, A, B, C = _decode(value[: n + 3], n, start.frame)
    alphas = value[n + 3 :] / start.frame.scale
    x = _ray_points(data, heights)
    frame = CentredFrame.of(x, data.centre)
    u = jnp.concatenate([_encode(heights, A, B, C, frame), alphas * frame.scale])
    r = residuals(u, (data, frame))
    # a diagnostic: no derivatives (they would differentiate the residuals twice, and an SVD)
    singular_values = jnp.linalg.svd(
        jax.jacfwd(residuals)(*jax.lax.stop_gradient((u, (data, frame)))), compute_uv=False
    )
    smallest = singular_values[-1]
    condition = jnp.where(smallest > 0, singular_values[0] / jnp.where(smallest > 0, smallest, 1.0), jnp.inf)
    normals = _gradient(x, A, B)
    in_front = (heights - data.centre[2]) / data.directions[:, 2] > 0
    same_side = (
        jnp.sum(normals * (data.scene_points - x), -1) * jnp.sum(normals * (data.centre[None, :] - x), -1) > 0
    )
    on_sheet = data.opening * normals[:, 2] < 0
    visible = jnp.all(in_front & same_side & on_sheet)
    result = FitResult.promote(solver_result)
    result = FitResult.where(condition <= max_condition, result, FitResult.rank_deficient)
    result = FitResult.where(visible | (result != FitResult.successful), result, FitResult.not_visible)
    return _Solved(
        u,
        frame,
        heights,
        jnp.stack([A, B, C]),
        alphas,
        x,
        solver_result,
        result,
        condition,
        singular_values,
        0.5 * jnp.sum(r * r),
        num_steps,
    )


def _best(residuals, solver, starts: _Start, data: _Data, max_steps: int, max_condition, block_arrow: bool):
    """Solve from every start (vmapped); keep the one that passes our checks with the least cost."""
    solve = lambda start: _solve_and_check(
        residuals, solver, start, data, max_steps, max_condition, block_arrow
    )
    if starts.u.shape[0] == 1:
        # one start (a local fit): no vmap, under which the solver's conditionals would run both branches
        return solve(jax.tree.map(lambda a: a[0], starts))
    solved = jax.vmap(solve)(starts)
    cost = jnp.where(jnp.isfinite(solved.cost), solved.cost, jnp.inf)
    passed = solved.result == FitResult.successful
    best = jnp.where(jnp.any(passed), jnp.argmin(jnp.where(passed, cost, jnp.inf)), jnp.argmin(cost))
    return jax.tree.map(lambda a: a[best], solved)


def _data(camera: Camera, image_points, scene_points, pixels: bool, opening: int) -> _Data:
    return _Data(camera.centre, _camera_rays(camera, image_points, pixels), scene_points, opening)


class ConicFit(eqx.Module):
    """A conic fitted to scene points and their images.

    **Fields:**

    - `conic`: the fitted `Conic`.
    - `heights`: the heights x3_j of the mirror points (the paper's unknown depths), shape `(n,)`.
    - `mirror_points`: the mirror points x_j on the camera rays, shape `(n, 3)`.
    - `result`: a `FitResult`: `FitResult.successful` only when the solver converged, the Jacobian has full
      rank and every reflection is visible; `non_finite_input` when a point is NaN or infinite (the fit is
      then that of the other points, with the first finite one counted again in its place).
    - `solver_result`: what optimistix's solver itself reported.
    - `condition_number`: of the Jacobian of the residuals at the solution (in the centred frame).
    - `singular_values`: of that Jacobian, largest first.
    - `cost`: half the sum of the squared residuals at the solution (dimensionless).
    - `num_steps`: the solver's steps (for the start kept).
    """

    conic: Conic
    heights: Float[Array, " n"]
    mirror_points: Float[Array, "n 3"]
    result: FitResult
    solver_result: optx.RESULTS
    condition_number: Float[Array, ""]
    singular_values: Float[Array, " k"]
    cost: Float[Array, ""]
    num_steps: Int[Array, ""]


def conic_from_points(
    camera: Camera,
    image_points: Float[ArrayLike, "n 2"],
    scene_points: Float[ArrayLike, "n 3"],
    *,
    init: Conic | None = None,
    starts: int = 16,
    pixels: bool = True,
    opening: int = 1,
    solver: optx.AbstractLeastSquaresSolver = _DOGLEG,
    max_steps: int = 256,
    max_condition: float = 1e10,
    throw: bool = True,
) -> ConicFit:
    """Fit the conic mirror to n ≥ 2 scene points and their images (the well-posed least squares).

    Per point the residuals are F(x_j)/(‖∇F‖ ℓ) and N(x_j) × h_j, with x_j on the camera ray of the j-th
    image point and h_j the unit bisector of the directions from x_j to its scene point and to the camera
    centre; the unknowns are the heights x3_j and (A, B, C). Dogleg from every start (vmapped); the start
    that passes the checks with the least cost is kept. Differentiable with respect to the camera and the
    data (implicitly, through the solve).

    **Arguments:**

    - `camera`: the `Camera`.
    - `image_points`: the image points, shape `(n, 2)`, in pixels (metric with `pixels=False`, as in
      `Projection.image_points`).
    - `scene_points`: the known scene points, shape `(n, 3)`.
    - `init`: a guess of the conic, giving one start: the heights where its sheet meets the camera rays (or
      comes nearest to them). `None`: no such start.
    - `starts`: the number of further starts, at common depths along the rays from 2 % to 800 % of the
      distance to the scene, the mirror nearer or farther than the scene points (each with the conic that fits those points linearly); `0` with `init` for a
      purely local fit from `init`.
    - `pixels`: the unit of `image_points`.
    - `opening`: the fitted conic's sheet (see `Conic`) when `init` is `None`; `init.opening` otherwise.
    - `solver`: the optimistix least-squares solver (default dogleg with an SVD linear solve, `rtol = atol =
      1e-10`: with the camera on the axis the cost has a long curved valley in which Levenberg–Marquardt takes
      hundreds of steps, dogleg tens). `optx.Dogleg` and `optx.LevenbergMarquardt` with the default max norm
      run written out (`_solvers.levenberg_marquardt`: one `jacfwd` of the residuals per step and, for the
      dogleg, whatever the `linear_solver`, the minimum-norm least-squares step through the Jacobian's
      block-arrow structure, each point's rows depending on its own height and on A, B, C: the heights
      eliminated point by point and an SVD of the remaining 4n × 3 system, O(n) per step), which compiles and
      runs several times faster than `optx.least_squares`; other solvers run through optimistix.
    - `max_steps`: the solver's step limit.
    - `max_condition`: a condition number above this gives `FitResult.rank_deficient`.
    - `throw`: raise (as optimistix does) when `result` is not `FitResult.successful`; pass `False` to get the
      `ConicFit` with its `result` instead (for example under `vmap`, where one failure would raise for all).

    **Returns:**

    A `ConicFit`: the conic, the heights, the mirror points, the result and the condition number.
    """
    if init is not None and not isinstance(init, Conic):
        raise ValueError(f"conic_from_points: `init` must be a Conic or None, got {type(init).__name__}")
    if starts < (1 if init is None else 0):
        raise ValueError(
            f"conic_from_points: `starts` must be at least {1 if init is None else 0}, got {starts}"
        )
    # One compilation whatever `throw` and `max_condition` (a Python float would be static under `filter_jit`).
    fit = _conic_from_points(
        camera,
        image_points,
        scene_points,
        init=init,
        starts=starts,
        pixels=pixels,
        opening=opening,
        solver=solver,
        max_steps=max_steps,
        max_condition=float_array(max_condition),
    )
    return raise_if_failed(fit, throw)


@eqx.filter_jit
def _conic_from_points(
    camera, image_points, scene_points, *, init, starts, pixels, opening, solver, max_steps, max_condition
):
    """`conic_from_points` without its `throw`."""
    image_points, scene_points = check_points(image_points, scene_points, 2, "conic_from_points")
    image_points, scene_points, finite = finite_points(image_points, scene_points)
    data = _data(camera, image_points, scene_points, pixels, opening if init is None else init.opening)
    starts_ = _starts(data, init, starts)
    solved = _best(_wellposed_residuals, solver, starts_, data, max_steps, max_condition, block_arrow=True)
    return ConicFit(
        Conic(*solved.abc, opening=data.opening),
        solved.heights,
        solved.mirror_points,
        FitResult.where(jnp.all(finite), solved.result, FitResult.non_finite_input),
        solved.solver_result,
        solved.condition_number,
        solved.singular_values,
        solved.cost,
        solved.num_steps,
    )


class LiteralConicFit(eqx.Module):
    """The paper's 9×9 system, solved as it stands.

    **Fields:**

    - `conic`, `heights`, `mirror_points`, `result`, `solver_result`, `condition_number`, `cost`,
      `num_steps`: as in `ConicFit`. `result` is `FitResult.rank_deficient`: C does not enter the equations.
    - `alphas`: the factors α_j of Vi = α_j (x_j − P_j), shape `(3,)`.
    - `singular_values`: the nine singular values of the Jacobian at the solution; the last is zero.
    """

    conic: Conic
    heights: Float[Array, " 3"]
    mirror_points: Float[Array, "3 3"]
    alphas: Float[Array, " 3"]
    result: FitResult
    solver_result: optx.RESULTS
    condition_number: Float[Array, ""]
    singular_values: Float[Array, " 9"]
    cost: Float[Array, ""]
    num_steps: Int[Array, ""]


@eqx.filter_jit
def conic_from_three_points(
    camera: Camera,
    # Any count: the body says the paper's system takes exactly three points.
    image_points: Float[ArrayLike, "n 2"],
    scene_points: Float[ArrayLike, "n 3"],
    *,
    init: Conic | None = None,
    starts: int = 16,
    pixels: bool = True,
    opening: int = 1,
    solver: optx.AbstractRootFinder | optx.AbstractLeastSquaresSolver = _LEVENBERG_MARQUARDT,
    max_steps: int = 256,
    max_condition: float = 1e10,
) -> LiteralConicFit:
    """Solve the paper's nine equations Vi = Vr − 2⟨N, Vr⟩N, Vi = α_j (x_j − P_j), for three points.

    The unknowns are (x3_j, α_j) for the three points and (A, B, C). The system is singular, since C does not
    enter it: the solver may well report success, but C stays where the start put it, and `result` is
    `FitResult.rank_deficient`. Kept to show that; fit with `conic_from_points`.

    **Arguments:**

    - `camera`, `image_points` (shape `(3, 2)`), `scene_points` (shape `(3, 3)`), `init`, `starts`, `pixels`,
      `opening`, `max_steps`, `max_condition`: as in `conic_from_points`.
    - `solver`: an optimistix least-squares solver (default Levenberg–Marquardt, `rtol = atol = 1e-10`,
      written out as in `conic_from_points`: Marquardt's damping, the damped normal equations by a dense
      solve) or root finder (for example `optx.Newton`).

    **Returns:**

    A `LiteralConicFit`, with the nine singular values of the Jacobian at the solution.
    """
    image_points, scene_points = check_points(image_points, scene_points, 3, "conic_from_three_points")
    if image_points.shape[0] != 3:
        raise ValueError(
            f"conic_from_three_points: the paper's system takes exactly 3 points, got {image_points.shape[0]}"
        )
    if starts < (1 if init is None else 0):
        raise ValueError(
            f"conic_from_three_points: `starts` must be at least {1 if init is None else 0}, got {starts}"
        )
    data = _data(camera, image_points, scene_points, pixels, opening if init is None else init.opening)
    starts_ = _starts(data, init, starts)
    alphas = jax.vmap(lambda s: _literal_alphas(s.u, data, s.frame))(starts_)
    starts_ = _Start(
        jnp.concatenate([starts_.u, alphas * starts_.frame.scale[:, None]], axis=1), starts_.frame
    )
    solved = _best(_literal_residuals, solver, starts_, data, max_steps, max_condition, block_arrow=False)
    return LiteralConicFit(
        Conic(*solved.abc, opening=data.opening),
        solved.heights,
        solved.mirror_points,
        solved.alphas,
        solved.result,
        solved.solver_result,
        solved.condition_number,
        solved.singular_values,
        solved.cost,
        solved.num_steps,
    )

"""Initial values for `recover_curve`: a known start on the camera ray, the start that closes a contour, the
point of a known conic on an image point's ray, and the start on a conic fitted to a few points of the curve
(through `conic_from_points` of `_conic_fit.py`).
"""

from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from ._camera import Camera
from ._conic_fit import ConicFit, conic_from_points
from ._mirrors import Conic
from ._recovery import Recovery, recover_path


def point_on_ray(
    camera: Camera, image_point: Float[ArrayLike, "2"], depth: Float[ArrayLike, ""], *, pixels: bool = True
) -> Float[Array, "3"]:
    """The point at distance `depth` from the camera centre along the ray of an image point.

    **Arguments:**

    - `camera`: the camera.
    - `image_point`: the image point, `(2,)`, in pixels (or metric with `pixels=False`).
    - `depth`: the distance from the centre, in metres.
    - `pixels`: the unit of `image_point`.

    **Returns:**

    The world point `c + depth · Vr`, `(3,)`.
    """
    image_point = jnp.asarray(image_point, dtype=float)
    if image_point.shape != (2,):
        raise ValueError(f"point_on_ray: `image_point` must have shape (2,), got {image_point.shape}")
    m = camera.pixel_to_metric(image_point) if pixels else image_point
    return camera.centre + jnp.asarray(depth, dtype=float) * camera.ray(m)


def conic_initial_point(
    camera: Camera, conic: Conic, image_point: Float[ArrayLike, "2"], *, pixels: bool = True
) -> tuple[Float[Array, "3"], Bool[Array, ""]]:
    """The mirror point of an image point on a fitted conic: the initial value for `recover_curve`.

    **Arguments:**

    - `camera`: the `Camera`.
    - `conic`: the conic (for example `conic_from_points(...).conic`).
    - `image_point`: the image point, shape `(2,)`, in pixels (metric with `pixels=False`).
    - `pixels`: the unit of `image_point`.

    **Returns:**

    `(x, hit)`: where the camera ray of the image point meets the conic's sheet, shape `(3,)`, and whether it
    does (`x` is the camera centre, and meaningless, where it does not).
    """
    image_point = jnp.asarray(image_point, dtype=float)
    if image_point.shape != (2,):
        raise ValueError(f"conic_initial_point: `image_point` must have shape (2,), got {image_point.shape}")
    ray = camera.ray(camera.pixel_to_metric(image_point) if pixels else image_point)
    t, hit = conic.intersect(camera.centre, ray)
    return camera.centre + jnp.where(hit, t, 0.0) * ray, hit


_GAUSS_NEWTON = optx.GaussNewton(rtol=1e-10, atol=1e-14)


class ContourResult(optx.RESULTS):  # pyright: ignore
    """The outcome of `closed_contour_start`: optimistix's results, and our check that the curve closes."""

    undetermined = (
        "The curve closes, but the closing condition hardly depends on the start depth (`sensitivity` below "
        "`min_sensitivity`): the contour does not determine the start. The paper's rank-2 system closes for "
        "every start depth."
    )
    not_closed = (
        "The solver stopped, but the recovered curve does not close: the gap between its end and its start is "
        "above `gap_tol` (relative to the depth). The closing condition is too weakly conditioned here, or the "
        "start guess is too far."
    )


class ClosedContour(eqx.Module):
    """The start of a closed contour found by matching its start and end, and how well that is determined.

    **Fields:**

    - `start`: the mirror point at the contour's first sample, `(3,)`.
    - `depth`: its distance from the camera centre.
    - `gap`: `‖x(end) − x(start)‖` of the curve recovered from `start`, in metres.
    - `sensitivity`: `‖∂(x(end) − x(start))/∂depth‖` at the solution, dimensionless: the closure gap opened
      by a unit error of the start depth. Near zero the contour barely constrains the start (ill-conditioned);
      `1 / sensitivity` is the start-depth error that a closure gap of one metre leaves undetected.
    - `relative_depth_error_per_gap`: `1 / (sensitivity · depth)`: the relative depth error per metre of gap.
    - `steps`: solver iterations.
    - `result`: `ContourResult.successful`, an optimistix failure, or `ContourResult.not_closed`.
    - `pieces`: the recovery of each piece from `start` (without diagnostics).
    """

    start: Float[Array, "3"]
    depth: Float[Array, ""]
    gap: Float[Array, ""]
    sensitivity: Float[Array, ""]
    relative_depth_error_per_gap: Float[Array, ""]
    steps: Int[Array, ""]
    result: ContourResult
    pieces: tuple[Recovery, ...]


def closed_contour_start(
    camera: Camera,
    pieces: Sequence[tuple],
    depth_guess: Float[ArrayLike, ""],
    *,
    method: str = "specular",
    solver: optx.AbstractLeastSquaresSolver = _GAUSS_NEWTON,
    max_steps: int = 50,
    gap_tol: float = 1e-6,
    min_sensitivity: float = 1e-7,
    throw: bool = True,
    **options,
) -> ClosedContour:
    """Find the start depth at which the curve recovered around a closed contour comes back to its start.

    The contour is given as smooth pieces (a polygon's sides; a smooth closed curve is one piece) whose last
    sample images the same scene point as the first. For a start depth λ0 along the first sample's ray, the
    curve is recovered around the contour and the gap `x(end) − x(start)` is driven to zero by
    Levenberg–Marquardt (optimistix) over λ0.

    **Arguments:**

    - `camera`: the camera.
    - `pieces`: `(taus, image_points, scene_points, image_flow)` per piece, as for `recover_path`.
    - `depth_guess`: the initial guess of the start depth (distance from the camera centre), metres.
    - `method`: the recovery system (`"specular"`, `"depth"` or `"paper"`).
    - `solver`: the optimistix least-squares solver over the start depth, in units of `depth_guess` (default
      Gauss–Newton, `rtol = 1e-10`, `atol = 1e-14`: its tolerances are relative to the guess).
    - `max_steps`: the solver's iteration limit.
    - `gap_tol`: the largest closure gap, relative to the depth, accepted as closed.
    - `min_sensitivity`: the smallest `sensitivity` (see `ClosedContour`) accepted as determining the start.
    - `throw`: raise (as optimistix does) when `result` is not `ContourResult.successful`; `False` returns the
      `ClosedContour` with its `result`.
    - `**options`: more keyword arguments of `recover_curve` (`pixels`, `steps`, ...).

    **Returns:**

    A `ClosedContour` (with `throw=False`, check `result == ContourResult.successful` before trusting
    `start`).
    """
    if len(pieces) == 0:
        raise ValueError("closed_contour_start: `pieces` is empty")
    if "image_flow" in options:
        raise ValueError("closed_contour_start: give `image_flow` in the pieces, not as an option")
    contour = _closed_contour(
        camera, tuple(pieces), depth_guess, method, solver, max_steps, gap_tol, min_sensitivity, options
    )
    if throw:
        contour = contour.result.error_if(contour, contour.result != ContourResult.successful)
    return contour


@eqx.filter_jit
def _closed_contour(
    camera, pieces, depth_guess, method, solver, max_steps, gap_tol, min_sensitivity, options
):
    first_points = jnp.asarray(pieces[0][1], dtype=float)
    pixels = options.get("pixels", True)
    # The depth is solved in units of the guess, so the tolerances are relative.
    scale = jnp.asarray(depth_guess, dtype=float)

    def start_of(u):
        return point_on_ray(camera, first_points[0], scale * u[0], pixels=pixels)

    def closure(u):
        start = start_of(u)
        recovered = recover_path(camera, pieces, start, method=method, diagnostics=False, **options)
        gap = (recovered[-1].mirror_points[-1] - start) / scale
        return gap, (gap, recovered)

    def gap_vector(u, _):
        return closure(u)[0]

    sol = optx.least_squares(gap_vector, solver, jnp.ones(1), max_steps=max_steps, throw=False)
    u = sol.value
    start = start_of(u)
    depth = scale * u[0]
    jacobian, (gap_scaled, recovered) = jax.jacfwd(closure, has_aux=True)(u)
    gap = scale * jnp.linalg.norm(gap_scaled)
    sensitivity = jnp.linalg.norm(jacobian)
    relative_per_gap = 1.0 / jnp.maximum(sensitivity * depth, jnp.finfo(float).tiny)
    solved = sol.result == optx.RESULTS.successful
    result = ContourResult.where(
        solved & (gap > gap_tol * depth), ContourResult.not_closed, ContourResult.promote(sol.result)
    )
    result = ContourResult.where(
        solved & (gap <= gap_tol * depth) & (sensitivity < min_sensitivity),
        ContourResult.undetermined,
        result,
    )
    return ClosedContour(
        start, depth, gap, sensitivity, relative_per_gap, sol.stats["num_steps"], result, recovered
    )


class ConicStart(eqx.Module):
    """The start of a curve on a conic mirror fitted to a few of its scene points and their images.

    **Fields:**

    - `start`: where the camera ray of the curve's first sample meets the fitted conic, `(3,)`.
    - `hit`: whether it meets it (`start` is meaningless otherwise).
    - `fit`: the `ConicFit` (the conic, its result code and conditioning).
    """

    start: Float[Array, "3"]
    hit: Bool[Array, ""]
    fit: ConicFit


def conic_start(
    camera: Camera,
    image_points: Float[ArrayLike, "n 2"],
    scene_points: Float[ArrayLike, "n 3"],
    *,
    samples: int = 3,
    pixels: bool = True,
    **fit_options,
) -> ConicStart:
    """The initial value from the conic mirror through a few points of the curve (the paper's section 3.3).

    `samples` evenly spaced samples of the curve, the first included, go to `conic_from_points` (the
    well-posed form: per point, on the mirror and reflecting by the law of reflection); the start is where
    the first sample's ray meets the fitted conic (`conic_initial_point`).

    **Arguments:**

    - `camera`: the camera.
    - `image_points`: the curve's image points, `(n, 2)`, in pixels (or metric with `pixels=False`).
    - `scene_points`: its scene points, `(n, 3)`.
    - `samples`: how many samples to fit (static, `2 <= samples <= n`; the paper uses three).
    - `pixels`: the unit of `image_points`.
    - `**fit_options`: keyword arguments of `conic_from_points`.

    **Returns:**

    A `ConicStart`; check `hit` (and, with `throw=False` among the options, `fit.result ==
    FitResult.successful`).
    """
    image_points = jnp.asarray(image_points, dtype=float)
    scene_points = jnp.asarray(scene_points, dtype=float)
    n = image_points.shape[0]
    if not isinstance(samples, int) or not 2 <= samples <= n:
        raise ValueError(f"conic_start: `samples` must be an int in [2, {n}], got {samples!r}")
    index = np.round(np.linspace(0, n - 1, samples)).astype(int)
    fit = conic_from_points(camera, image_points[index], scene_points[index], pixels=pixels, **fit_options)
    start, hit = conic_initial_point(camera, fit.conic, image_points[0], pixels=pixels)
    return ConicStart(start, hit, fit)

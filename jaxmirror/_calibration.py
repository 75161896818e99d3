"""Calibration of a conic mirror (and optionally the camera) by gradient, and the Cramér–Rao bound.

`calibrate_conic` minimises the reprojection error in pixels, Σ_j ‖π(P_j; θ) − u_j‖², where π is the exact
`forward_project` (differentiated implicitly through its Newton solve) and θ = (A, B, C) plus, on request,
the camera centre and focal length. For Gaussian pixel noise of standard deviation σ it is the maximum
likelihood estimate; no unbiased estimator has a smaller covariance than the Cramér–Rao bound σ² (JᵀJ)⁻¹,
J = ∂π/∂θ at the truth (`cramer_rao_bound`).

The parameters are solved in the centred frame `CentredFrame` (A, B'/ℓ, C'/ℓ² about the mean height of the
mirror points, ℓ their RMS radius), camera centre offsets in units of ℓ and the focal length relative to its
start, so that Levenberg–Marquardt's damping treats them alike. Covariances are reported in the physical
parameters, in the order of `Calibration.names`.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import optimistix as optx
from jax.custom_derivatives import SymbolicZero
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from ._camera import Camera
from ._conic_fit import FitResult, _camera_rays, _Data, _guess_start, raise_if_failed
from ._mirrors import Conic
from ._misc import (
    LOSSES,
    OUTLIER_SCALES,
    CentredFrame,
    check_points,
    finite_points,
    float_array,
    is_concrete,
    robust_residuals,
    safe_sqrt,
)
from ._reflection import _LEVENBERG_MARQUARDT as _PROJECTION_FALLBACK
from ._reflection import _NEWTON as _PROJECTION_SOLVER
from ._reflection import _forward_project, _guess_table, _initial_guesses, forward_project
from ._solvers import levenberg_marquardt as _levenberg_marquardt

_LEVENBERG_MARQUARDT = optx.LevenbergMarquardt(rtol=1e-10, atol=1e-10)
# Singular values of J below this fraction of the largest count as zero in (JᵀJ)⁻¹.
_SINGULAR_RTOL = 1e-15
_CAMERA_PARAMETERS = {"centre": ("c1", "c2", "c3"), "focal_length": ("f",)}


def _names(fit_camera: tuple[str, ...]) -> tuple[str, ...]:
    for name in fit_camera:
        if name not in _CAMERA_PARAMETERS:
            raise ValueError(
                f"calibrate_conic: `fit_camera` may name {tuple(_CAMERA_PARAMETERS)}, got {name!r}"
            )
    return ("A", "B", "C") + tuple(
        p for name in _CAMERA_PARAMETERS if name in fit_camera for p in _CAMERA_PARAMETERS[name]
    )


def _physical(camera: Camera, conic: Conic, names: tuple[str, ...]) -> Float[Array, " p"]:
    values = {"A": conic.A, "B": conic.B, "C": conic.C, "f": camera.focal_length}
    values.update(zip(("c1", "c2", "c3"), camera.centre, strict=True))
    return jnp.stack([values[name] for name in names])


def _rebuild(theta: Float[ArrayLike, " p"], camera: Camera, conic: Conic, names: tuple[str, ...]):
    """The camera and conic with the physical parameters `theta` (the others from `camera`, `conic`)."""
    values = dict(zip(names, theta, strict=True))
    centre = jnp.stack([values.get(k, camera.centre[i]) for i, k in enumerate(("c1", "c2", "c3"))])
    camera = eqx.tree_at(
        lambda c: (c.centre, c.focal_length), camera, (centre, values.get("f", camera.focal_length))
    )
    return camera, Conic(values["A"], values["B"], values["C"], opening=conic.opening)


class _Scaling(eqx.Module):
    """Affine map between the solver's dimensionless unknowns and the physical parameters: A, B, C in the
    centred frame, camera centre offsets in units of its scale, the focal length relative to its start."""

    frame: CentredFrame
    focal_length: Float[Array, ""]
    origin: Float[Array, " p"]
    names: tuple[str, ...] = eqx.field(static=True)

    def _units(self) -> Float[Array, " q"]:
        return jnp.stack([self.focal_length if name == "f" else self.frame.scale for name in self.names[3:]])

    def to_physical(self, u: Float[ArrayLike, " p"]) -> Float[Array, " p"]:
        if len(self.names) == 3:
            return self.frame.physical(u)
        return jnp.concatenate([self.frame.physical(u[:3]), self.origin[3:] + u[3:] * self._units()])

    def from_physical(self, theta: Float[ArrayLike, " p"]) -> Float[Array, " p"]:
        local = self.frame.local(theta[0], theta[1], theta[2])
        if len(self.names) == 3:
            return local
        return jnp.concatenate([local, (theta[3:] - self.origin[3:]) / self._units()])


def _reprojection_of(theta, camera: Camera, conic: Conic, scene_points, names, start):
    """Predicted pixels (n, 2) and the `Projection` for the physical parameters `theta`; `start` is
    `forward_project`'s guess grid (an int), or its initial guesses (n, 3) for finite scene points."""
    camera, conic = _rebuild(theta, camera, conic, names)
    if isinstance(start, int):
        projection = forward_project(camera, conic, scene_points, grid=start)
    else:
        # forward_project with its defaults, without its guess search
        projection = _forward_project(
            camera,
            conic,
            scene_points,
            start,
            solver=_PROJECTION_SOLVER,
            fallback_solver=_PROJECTION_FALLBACK,
            max_steps=32,
            fallback=0.125,
        )
    return jax.vmap(camera.metric_to_pixel)(projection.image_points), projection


def _reprojection(theta, camera: Camera, conic: Conic, scene_points, names, start):
    """Predicted pixels (n, 2) and visibility (n,) for the physical parameters `theta`."""
    predicted, projection = _reprojection_of(theta, camera, conic, scene_points, names, start)
    return predicted, projection.ok


@eqx.filter_jit
def _pixels_and_tangents(theta, tangents, camera: Camera, conic: Conic, scene_points, names, start):
    """Predicted pixels (n, 2), visibility (n,), mirror points (n, 3) for the physical parameters `theta`,
    and the pixels' derivatives along the columns of `tangents` (p, q), shape (n, 2, q), from one trace.

    Every `forward_project` of `calibrate_conic` (the start, the solver's steps, the statistics) and of
    `cramer_rao_bound` goes through this one jitted function with the same shapes, so that the program holds
    it once (traced and compiled once), not once per use."""

    def pixels(t):
        predicted, projection = _reprojection_of(t, camera, conic, scene_points, names, start)
        return predicted, (projection.ok, projection.mirror_points)

    push = lambda t: jax.jvp(pixels, (theta,), (t,), has_aux=True)
    predicted, derivatives, (ok, mirror_points) = jax.vmap(push, in_axes=1, out_axes=(None, -1, None))(
        tangents
    )
    return predicted, ok, mirror_points, derivatives


def _jacobian(theta, camera, conic, scene_points, names, start):
    """J = ∂(pixels)/∂θ, shape (2n, p), with the predicted pixels (n, 2) and visibility (n,) of one trace."""
    eye = jnp.eye(theta.shape[0], dtype=theta.dtype)
    predicted, ok, _, derivatives = _pixels_and_tangents(
        theta, eye, camera, conic, scene_points, names, start
    )
    return derivatives.reshape(-1, theta.shape[0]), predicted, ok


def _start_frame(camera: Camera, init: Conic, image_points, scene_points) -> CentredFrame:
    """The centred frame of the points where the camera rays of the image points meet `init` (where a ray
    misses it, where it comes nearest): about where the start's reflections lie, without a `forward_project`,
    which would be one more copy of it in the program (each use of it is compiled anew)."""
    rays = _camera_rays(camera, image_points, True)
    start = _guess_start(_Data(camera.centre, rays, scene_points, init.opening), init)
    return jax.tree.map(lambda a: a[0], start.frame)


def _inverse_normal_matrix(jacobian: Float[ArrayLike, "m p"]) -> tuple[Float[Array, "p p"], Float[Array, ""]]:
    """(JᵀJ)⁻¹ by the SVD of J (infinite where J has no rank), and J's condition number."""
    _, s, vt = jnp.linalg.svd(jacobian, full_matrices=False)
    positive = s > s[0] * _SINGULAR_RTOL
    inverse_squares = jnp.where(positive, 1.0 / jnp.where(positive, s, 1.0) ** 2, jnp.inf)
    covariance = (vt.T * inverse_squares[None, :]) @ vt
    # A rank-deficient J leaves an infinite variance along its null space, which 0·∞ would turn into NaN.
    covariance = jnp.where(jnp.all(positive), covariance, jnp.inf)
    condition = jnp.where(s[-1] > 0, s[0] / jnp.where(s[-1] > 0, s[-1], 1.0), jnp.inf)
    return covariance, condition


class Calibration(eqx.Module):
    """The result of `calibrate_conic`.

    **Fields:**

    - `conic`: the estimated `Conic`.
    - `camera`: the camera with the estimated centre and focal length (the input camera otherwise).
    - `parameters`: the estimated physical parameters, shape `(p,)`, in the order of `names`.
    - `names`: `("A", "B", "C")`, then `"c1", "c2", "c3"` and `"f"` for the camera parameters fitted (static).
    - `residuals`: predicted minus observed pixels at the estimate, shape `(n, 2)` (zero where a point is
      not seen). This field and those below it to `chi2_p_value` are statistics of the fit: they carry no
      derivatives (`parameters`, `conic` and `camera` do). They are over the `inliers` only.
    - `rms_residual`: the inliers' root mean square residual per coordinate, in pixels.
    - `covariance`: σ̂² (JᵀJ)⁻¹ at the estimate over the inliers' rows of J, σ̂² = ‖r‖² / (2k − p) for k
      inliers (σ² from `noise` when it is given), shape `(p, p)`.
    - `condition_number`: of J (physical parameters, inliers' rows).
    - `visible`: `(n,)`, whether each scene point is seen at the estimate.
    - `inliers`: `(n,)`, the points the statistics use: those finite and seen, and with a robust `loss` only
      those whose residual is at most 3 `loss_scale`.
    - `relative_sd`: the standard deviations of A, B, C from `covariance`, relative to their estimates,
      shape `(3,)`.
    - `chi2_p_value`: with `noise` given, the probability that χ² with 2k − p degrees of freedom exceeds
      the inliers' Σ‖r‖²/σ² (NaN-free; 1 without `noise`).
    - `result`: a `FitResult`: the solver's result, `rank_deficient` where J has no full rank, `not_visible`
      where a scene point is not seen at the estimate, `poorly_determined` where a `relative_sd` exceeds
      `max_relative_sd`, `inconsistent_residuals` where `chi2_p_value` is below `chi2_level`,
      `non_finite_input` where an image or scene point is NaN or infinite (it is left out of the fit).
    - `num_steps`: the solver's steps.
    """

    conic: Conic
    camera: Camera
    parameters: Float[Array, " p"]
    names: tuple[str, ...] = eqx.field(static=True)
    residuals: Float[Array, "n 2"]
    rms_residual: Float[Array, ""]
    covariance: Float[Array, "p p"]
    condition_number: Float[Array, ""]
    visible: Bool[Array, " n"]
    inliers: Bool[Array, " n"]
    relative_sd: Float[Array, " 3"]
    chi2_p_value: Float[Array, ""]
    result: FitResult
    num_steps: Int[Array, ""]


def calibrate_conic(
    camera: Camera,
    image_points: Float[ArrayLike, "n 2"],
    scene_points: Float[ArrayLike, "n 3"],
    *,
    init: Conic,
    fit_camera: tuple[str, ...] = (),
    solver: optx.AbstractLeastSquaresSolver = _LEVENBERG_MARQUARDT,
    max_steps: int = 256,
    max_condition: float = 1e12,
    max_relative_sd: float = 0.5,
    loss: str = "squared",
    loss_scale: float = 1.0,
    noise: float | None = None,
    chi2_level: float = 1e-3,
    grid: int = 16,
    throw: bool = True,
) -> Calibration:
    """Fit A, B, C (and optionally the camera's centre and focal length) by minimising reprojection error.

    The residuals are the pixel differences between `forward_project` of the scene points and the observed
    image points; Levenberg–Marquardt (optimistix) with the Jacobian by forward-mode differentiation through
    the forward projection's implicit solve. Jitted; vmap it over trials.

    **Arguments:**

    - `camera`: the camera; its centre and focal length are the start when fitted, fixed otherwise.
    - `image_points`: the observed image points in pixels, shape `(n, 2)`.
    - `scene_points`: the known scene points, shape `(n, 3)`.
    - `init`: the start for the conic (for example a `conic_from_points` fit); its `opening` is kept.
    - `fit_camera`: camera parameters to fit as well: any of `"centre"`, `"focal_length"`.
    - `solver`: the optimistix least-squares solver over the dimensionless unknowns (default
      Levenberg–Marquardt, `rtol = atol = 1e-10`).
    - `max_steps`: its step limit.
    - `max_condition`: a condition number of J above this gives `FitResult.rank_deficient`.
    - `max_relative_sd`: a standard deviation of A, B or C (from the covariance, relative to the estimate)
      above this gives `FitResult.poorly_determined`. With a camera on the mirror's axis and one scene curve
      the cost has a long flat valley: the solver walks far along it (a few hundred steps) to a minimum that
      may be several times the true A away, and this result says so.
    - `loss`: `"squared"` (least squares: the maximum likelihood estimate for Gaussian noise), or a robust
      loss of each point's residual norm, `"huber"` or `"cauchy"` (as scipy's `least_squares`), which bounds
      (Huber) or removes (Cauchy) the pull of gross outliers; minimised by the same solver through the
      residuals `r √(ρ(s)/s)`, `s = ‖r‖²/loss_scale²`.
    - `loss_scale`: the robust loss's scale δ in pixels: residuals well beyond it count less.
      About 2–3 times the pixel noise.
    - `noise`: the pixel noise's standard deviation, if known: then the inliers' residuals are tested against
      it (χ², `chi2_p_value`) and the covariance uses it.
    - `chi2_level`: a `chi2_p_value` below this gives `FitResult.inconsistent_residuals`.
    - `grid`: `forward_project`'s initial-guess grid, searched once on `init`'s mirror (every evaluation
      starts its Newton solves there).
    - `throw`: raise (as optimistix does) when `result` is not `FitResult.successful`; pass `False` to get the
      `Calibration` with its `result` instead (for example under `vmap`, where one failure raises for all).

    **Returns:**

    A `Calibration`: the estimate, its residuals, a covariance from JᵀJ, and the result.
    """
    if not isinstance(init, Conic):
        raise ValueError(f"calibrate_conic: `init` must be a Conic, got {type(init).__name__}")
    if loss not in LOSSES:
        raise ValueError(f"calibrate_conic: `loss` must be one of {LOSSES}, got {loss!r}")
    if is_concrete(loss_scale) and not loss_scale > 0:
        raise ValueError(f"calibrate_conic: `loss_scale` must be positive, got {loss_scale}")
    if noise is not None and is_concrete(noise) and not noise > 0:
        raise ValueError(f"calibrate_conic: `noise` must be positive, got {noise}")
    # One compilation whatever `throw` and the floats (a Python float would be static under `filter_jit`):
    # a fit with `throw=False` after one with `throw=True`, or at another `noise`, costs no 8 s compile.
    calibration = _calibrate_conic(
        camera,
        image_points,
        scene_points,
        init=init,
        fit_camera=fit_camera,
        solver=solver,
        max_steps=max_steps,
        max_condition=float_array(max_condition),
        max_relative_sd=float_array(max_relative_sd),
        loss=loss,
        loss_scale=float_array(loss_scale),
        noise=None if noise is None else float_array(noise),
        chi2_level=float_array(chi2_level),
        grid=grid,
    )
    return raise_if_failed(calibration, throw)


@eqx.filter_jit
def _calibrate_conic(
    camera,
    image_points,
    scene_points,
    *,
    init,
    fit_camera,
    solver,
    max_steps,
    max_condition,
    max_relative_sd,
    loss,
    loss_scale,
    noise,
    chi2_level,
    grid,
):
    """`calibrate_conic` without its `throw`."""
    image_points, scene_points = check_points(image_points, scene_points, 1, "calibrate_conic")
    names = _names(tuple(fit_camera))
    image_points, scene_points, finite = finite_points(image_points, scene_points)
    n, p = image_points.shape[0], len(names)
    if 2 * n < p:
        raise ValueError(f"calibrate_conic: {n} points give {2 * n} residuals for {p} parameters {names}")
    theta0 = _physical(camera, init, names)
    frame = _start_frame(*jax.lax.stop_gradient((camera, init, image_points, scene_points)))
    scaling = jax.lax.stop_gradient(_Scaling(frame, camera.focal_length, theta0, names))
    # Every evaluation starts Newton from the guesses of `init`'s grid, searched once here: the solver's
    # conics are near `init`, and the search (the grid's rays traced to the mirror, then n × grid² scores)
    # was a third of each evaluation's time.
    guesses = _initial_guesses(_guess_table(camera, init, grid), scene_points)

    context = jax.lax.stop_gradient((scaling, camera, init, finite, guesses))

    def raw(u, observed, scene, context):
        scaling, camera, init, finite, guesses = context
        predicted, ok = _reprojection(scaling.to_physical(u), camera, init, scene, names, guesses)
        # An unseen point has no prediction, a non-finite one was swapped for a stand-in: they drop out of the
        # sum and the result reports them.
        ok = ok & finite
        r = jnp.where(ok[:, None], predicted - observed, 0.0)
        return robust_residuals(loss, loss_scale, r).reshape(-1), (ok, r)

    # optimistix linearises the residuals (jax.linearize), and partial evaluation through forward_project's
    # implicit solve trips a lineax non-finite check; Jacobian-vector products built from jacfwd do not.
    # The context (scaling, fixed camera, start) is a plain argument so that no tracer is closed over.
    @jax.custom_jvp
    def reprojection_residuals(u, observed, scene, context):
        return raw(u, observed, scene, context)[0]

    def with_value(*primals):
        out, aux = raw(*primals)
        return out, (out, aux)

    def reprojection_jvp(primals, tangents):
        d_observed = tangents[1]
        # the context (3) is held fixed (stop_gradient); one jacfwd gives the value and both Jacobians
        argnums = tuple(k for k in (0, 2) if not isinstance(tangents[k], SymbolicZero))
        if argnums:
            jacobians, (out, (ok, r)) = jax.jacfwd(with_value, argnums=argnums, has_aux=True)(*primals)
        else:
            (out, (ok, r)), jacobians = raw(*primals), ()
        tangent = jnp.zeros_like(out)
        for k, jacobian in zip(argnums, jacobians, strict=True):
            tangent = tangent + jacobian.reshape(out.shape[0], -1) @ tangents[k].reshape(-1)
        if not isinstance(d_observed, SymbolicZero):
            # the residuals depend on the observations through r = predicted − observed only
            d_r = -jnp.where(ok[:, None], d_observed, 0.0)
            tangent = tangent + jax.jvp(lambda r: robust_residuals(loss, loss_scale, r), (r,), (d_r,))[
                1
            ].reshape(-1)
        return out, tangent

    reprojection_residuals.defjvp(reprojection_jvp, symbolic_zeros=True)

    u0 = scaling.from_physical(theta0)
    if type(solver) is optx.LevenbergMarquardt and solver.norm is optx.max_norm:
        # (the context is an argument: the implicit derivatives' rule may close over no tracer)
        residuals = lambda u, observed, scene, context: raw(u, observed, scene, context)[0]

        def value_and_jacobian(u, observed, scene, context):
            # `raw` and its Jacobian with respect to u (what jacfwd of `raw` computes), through
            # `_pixels_and_tangents` with the tangents of θ (the identity), then dθ/du (constant: θ is affine
            # in u); and, for the statistics at the solution, the pixels, their visibility and ∂(pixels)/∂θ
            scaling, camera, init, finite, guesses = context
            eye = jnp.eye(u.shape[0], dtype=u.dtype)
            predicted, visible, _, derivatives = _pixels_and_tangents(
                scaling.to_physical(u), eye, camera, init, scene, names, guesses
            )
            ok = visible & finite
            post = lambda q: robust_residuals(
                loss, loss_scale, jnp.where(ok[:, None], q - observed, 0.0)
            ).reshape(-1)
            push = lambda d: jax.jvp(post, (predicted,), (d,))
            to_u = derivatives @ jax.jacfwd(scaling.to_physical)(u)
            r, jacobian = jax.vmap(push, in_axes=-1, out_axes=(None, -1))(to_u)
            return r, jacobian, (derivatives.reshape(-1, u.shape[0]), predicted, visible)

        # the loop's last accepted evaluation gives the statistics' Jacobian, pixels and visibility (without
        # derivatives): no further `forward_project` in the program
        value, solver_result, num_steps, (jacobian, predicted, visible) = _levenberg_marquardt(
            residuals,
            u0,
            (image_points, scene_points, context),
            rtol=solver.rtol,
            atol=solver.atol,
            max_steps=max_steps,
            value_and_jacobian=value_and_jacobian,
            has_aux=True,
        )
        theta = scaling.to_physical(value)
    else:
        solution = optx.least_squares(
            lambda u, args: reprojection_residuals(u, *args, context),
            solver,
            u0,
            args=(image_points, scene_points),
            max_steps=max_steps,
            throw=False,
        )
        value, solver_result, num_steps = solution.value, solution.result, solution.stats["num_steps"]
        theta = scaling.to_physical(value)
        jacobian, predicted, visible = _jacobian(
            *jax.lax.stop_gradient((theta, camera, init, scene_points)), names, guesses
        )
    # The fit's statistics carry no derivatives: differentiating them would differentiate forward_project
    # twice, which only a user of the estimate's own derivatives (they are exact) would pay for.
    # The statistics are over the inliers: an unseen point has no residual (its prediction is the solver's
    # leftover), and with a robust loss the outliers it discounts are left out too.
    r = jnp.where(visible[:, None], predicted - jax.lax.stop_gradient(image_points), 0.0)
    inliers = visible & finite
    if loss != "squared":
        inliers = inliers & (jnp.sum(r * r, axis=1) <= (OUTLIER_SCALES * loss_scale) ** 2)
    r = jnp.where(inliers[:, None], r, 0.0)
    rows = jnp.repeat(inliers, 2)
    covariance, condition = _inverse_normal_matrix(jnp.where(rows[:, None], jacobian, 0.0))
    k = jnp.sum(inliers)
    dof = jnp.maximum(2 * k - p, 1)
    chi2 = jnp.sum(r * r) / (1.0 if noise is None else noise**2)
    variance = chi2 / dof if noise is None else noise**2
    covariance = covariance * variance
    chi2_p_value = jnp.asarray(1.0) if noise is None else jax.scipy.special.gammaincc(dof / 2, chi2 / 2)
    abc = jnp.abs(theta[:3])
    relative_sd = jnp.sqrt(jnp.diagonal(covariance)[:3]) / jnp.where(abc > 0, abc, 1.0)
    result = FitResult.promote(solver_result)
    result = FitResult.where(condition <= max_condition, result, FitResult.rank_deficient)
    result = FitResult.where(
        jnp.all(visible) | (result != FitResult.successful), result, FitResult.not_visible
    )
    result = FitResult.where(
        jnp.all(relative_sd <= max_relative_sd) | (result != FitResult.successful),
        result,
        FitResult.poorly_determined,
    )
    result = FitResult.where(
        (chi2_p_value >= chi2_level) | (result != FitResult.successful),
        result,
        FitResult.inconsistent_residuals,
    )
    result = FitResult.where(jnp.all(finite), result, FitResult.non_finite_input)
    fitted_camera, conic = _rebuild(theta, camera, init, names)
    calibration = Calibration(
        conic,
        fitted_camera,
        theta,
        names,
        r,
        jnp.sqrt(jnp.sum(r * r) / jnp.maximum(2 * k, 1)),
        covariance,
        condition,
        visible,
        inliers,
        relative_sd,
        chi2_p_value,
        result,
        num_steps,
    )
    return calibration


@eqx.filter_jit
def cramer_rao_bound(
    camera: Camera,
    mirror: Conic,
    scene_points: Float[ArrayLike, "n 3"],
    sigma: float | Float[ArrayLike, ""],
    *,
    fit_camera: tuple[str, ...] = (),
    grid: int = 16,
) -> Float[Array, "p p"]:
    """The Cramér–Rao bound σ² (JᵀJ)⁻¹ of the reprojection problem, J = ∂(pixels)/∂θ at the truth.

    The covariance of any unbiased estimate of θ = (A, B, C[, c1, c2, c3][, f]) from image points with
    independent Gaussian pixel noise of standard deviation `sigma` is at least this.

    **Arguments:**

    - `camera`, `mirror`: the true rig.
    - `scene_points`: shape `(n, 3)`.
    - `sigma`: the pixel noise's standard deviation.
    - `fit_camera`: as in `calibrate_conic`.
    - `grid`: `forward_project`'s initial-guess grid.

    **Returns:**

    The bound, shape `(p, p)`, in the parameter order of `Calibration.names` (infinite where J has no full
    rank).
    """
    scene_points = jnp.asarray(scene_points, dtype=float)
    if scene_points.ndim != 2 or scene_points.shape[1] != 3:
        raise ValueError(f"cramer_rao_bound: `scene_points` must have shape (n, 3), got {scene_points.shape}")
    names = _names(tuple(fit_camera))
    theta = _physical(camera, mirror, names)
    jacobian, _, _ = _jacobian(theta, camera, mirror, scene_points, names, grid)
    inverse, _ = _inverse_normal_matrix(jacobian)
    return jnp.asarray(sigma, dtype=float) ** 2 * inverse


def sheet_height(conic: Conic, radii: Float[ArrayLike, " k"]) -> Float[Array, " k"]:
    """The height x3 of the conic's mirror sheet at distances `radii` from the axis (`inf` where it has none).

    **Arguments:**

    - `conic`: the `Conic`; its `opening` picks the sheet.
    - `radii`: distances from the axis, shape `(k,)`.

    **Returns:**

    The heights, shape `(k,)`.
    """
    radii = jnp.asarray(radii, dtype=float)
    a, b, c = conic.A, conic.B, radii**2 - conic.C
    disc = b * b - 4 * a * c
    real = disc >= 0
    root = safe_sqrt(disc)
    # The sheet is where opening·(2 A z + B) < 0: the root z = (−b − o√disc)/(2a) = 2c/(−b + o√disc), each
    # form used where it has no cancellation (the second also covers the paraboloid, a = 0).
    o = conic.opening
    first = b * o > 0
    denominator = jnp.where(first, 2 * a, -b + o * root)
    numerator = jnp.where(first, -b - o * root, 2 * c)
    safe = denominator != 0
    z = jnp.where(safe, numerator / jnp.where(safe, denominator, 1.0), 0.0)
    real = real & safe
    on_sheet = real & (conic.opening * (2 * a * z + b) < 0)
    return jnp.where(on_sheet, z, jnp.inf)


def surface_error(estimate: Conic, truth: Conic, radii: Float[ArrayLike, " k"]) -> Float[Array, ""]:
    """The largest height difference between two conic mirrors at the given radii (`inf` if one has no sheet).

    **Arguments:**

    - `estimate`, `truth`: the conics.
    - `radii`: the part of the mirror that matters, as distances from the axis, shape `(k,)`.

    **Returns:**

    max_k |h_estimate(ρ_k) − h_truth(ρ_k)|, in the units of the conics.
    """
    difference = jnp.abs(sheet_height(estimate, radii) - sheet_height(truth, radii))
    return jnp.max(jnp.where(jnp.isnan(difference), jnp.inf, difference))

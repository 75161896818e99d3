"""Calibration of a whole catadioptric rig from K views of a planar pattern of unknown pose.

`calibrate_rig` minimises the reprojection error in pixels over every visible pattern point of every view,
Σ_k Σ_j v_kj ‖π(R_k X_j + t_k; θ) − u_kj‖², where π is `Rig.project` (the exact `forward_project`, then the
lens), θ the rig's parameters asked for (the conic, the mirror pose, the intrinsics) and (R_k, t_k) each
view's pattern pose, six degrees of freedom each. Levenberg–Marquardt (optimistix).

Block structure. A view's pose moves only its own points, and a point's pixels depend on its pose only
through its scene point P = R X + t. So the Jacobian is assembled from one batch of forward-mode derivatives
of a single projection of every point: one tangent per rig parameter and three scene-point tangents (the
same unit vector at every point: the points' solves are independent, so one tangent gives every point's own
column), chained with ∂P/∂(pose) per point. That is p + 3 tangents instead of p + 6K. The covariance is
computed blockwise as well: the rig parameters' marginal covariance from the Schur complement of the
block-diagonal pose blocks of JᵀJ, each pose's from its block and the coupling.

Start. The user gives the nominal rig (the manufacturer's mirror, untilted, nominal intrinsics) and no
poses: each observed pixel is traced back through the nominal rig (camera ray, mirror point, reflected ray).
Treating a view's rays as if they met in one point (their least-squares intersection, the central
approximation), the pattern's plane-to-ray homography gives its pose by a linear solve (DLT); the pose is
then refined on the non-central rays themselves (point-to-ray distances, Levenberg–Marquardt per view).
From the nominal rig a tilt of a degree or two turns the reflected rays far enough that these poses are
centimetres off, so a first solve over every unknown minimises the point-to-ray distances of the rays traced
back through the rig of the unknowns (cheap: no forward projection), and the reprojection solve starts where
it ends (noise-free, it ends at the truth and the second solve takes a step).

Gauge. A rotation of the whole scene about the mirror axis changes no image: `Rig`'s rotation is the swing
`exp([t1, t2, 0]×)` (no twist about the axis), which picks one member of each such family. A sphere is
symmetric about every axis through its centre: its tilt and offset are then one freedom (fit one), and with
the conic free the camera height c3 is one with B and C (`fit` refuses both).

Unknowns are scaled as in `calibrate_conic`: the conic in the centred frame of the mirror points, lengths in
units of their RMS radius ℓ, the focal length relative to its start, the principal point in units of
f / pitch pixels (so that it weighs like the tilt, in radians), rotations as rotation vectors about the
start (radians). Covariances are reported in the physical parameters, rotations as rotation vectors.
"""

import dataclasses
import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jax.custom_derivatives import SymbolicZero
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from ._conic_fit import FitResult, raise_if_failed
from ._mirrors import Conic
from ._misc import (
    LOSSES,
    OUTLIER_SCALES,
    CentredFrame,
    float_array,
    is_concrete,
    robust_residuals,
    safe_norm,
    tiny,
    unit,
)
from ._rig import Pose, Rig, rotation_matrix
from ._solvers import GEODESIC_H, geodesic_acceleration
from ._solvers import levenberg_marquardt as _written_out_lm

# The reprojection rounds' limit (`calibrate_rig`): each takes in the observed points seen at the last estimate.
_ROUNDS = 3
_LEVENBERG_MARQUARDT = optx.LevenbergMarquardt(rtol=1e-10, atol=1e-10)
_GROUPS = {
    "conic": ("A", "B", "C"),
    "tilt": ("t1", "t2"),
    "offset": ("c1", "c2"),
    "height": ("c3",),
    "focal_length": ("f",),
    "principal_point": ("u0", "v0"),
    "distortion": ("k1", "k2"),
}


def _names(fit: tuple[str, ...]) -> tuple[str, ...]:
    for group in fit:
        if group not in _GROUPS:
            raise ValueError(f"calibrate_rig: `fit` may name {tuple(_GROUPS)}, got {group!r}")
    if "conic" in fit and "height" in fit:
        raise ValueError(
            "calibrate_rig: `fit` cannot hold both 'conic' and 'height': an axial shift of the camera is an "
            "axial shift of the mirror, which the conic's B and C absorb (a gauge freedom); fit one of them"
        )
    return tuple(name for group in _GROUPS if group in fit for name in _GROUPS[group])


def _values(rig: Rig) -> dict[str, Array]:
    m = rig.mirror
    return {
        "A": m.A,
        "B": m.B,
        "C": m.C,
        "t1": rig.tilt[0],
        "t2": rig.tilt[1],
        "c1": rig.centre[0],
        "c2": rig.centre[1],
        "c3": rig.centre[2],
        "f": rig.focal_length,
        "u0": rig.principal_point[0],
        "v0": rig.principal_point[1],
        "k1": rig.distortion[0],
        "k2": rig.distortion[1],
    }


def _physical(rig: Rig, names: tuple[str, ...]) -> Float[Array, " p"]:
    values = _values(rig)
    return jnp.stack([values[name] for name in names])


def _rebuild(theta: Float[Array, " p"], rig: Rig, names: tuple[str, ...]) -> Rig:
    """`rig` with the physical parameters `theta` in the order of `names`."""
    values = _values(rig) | dict(zip(names, theta, strict=True))
    return eqx.tree_at(
        lambda r: (r.mirror, r.tilt, r.centre, r.focal_length, r.principal_point, r.distortion),
        rig,
        (
            Conic(values["A"], values["B"], values["C"], opening=rig.mirror.opening),
            jnp.stack([values["t1"], values["t2"]]),
            jnp.stack([values["c1"], values["c2"], values["c3"]]),
            values["f"],
            jnp.stack([values["u0"], values["v0"]]),
            jnp.stack([values["k1"], values["k2"]]),
        ),
    )


class _Scaling(eqx.Module):
    """Affine map between the solver's dimensionless unknowns and the physical parameters (see the module
    docstring); the conic in the centred frame, as in `calibrate_conic`."""

    frame: CentredFrame
    units: Float[Array, " p"]
    origin: Float[Array, " p"]
    names: tuple[str, ...] = eqx.field(static=True)

    @property
    def length(self) -> Float[Array, ""]:
        return self.frame.scale

    def to_physical(self, u: Float[Array, " p"]) -> Float[Array, " p"]:
        theta = self.origin + u * self.units
        if self.names[:3] == ("A", "B", "C"):
            theta = theta.at[:3].set(self.frame.physical(u[:3]))
        return theta

    def from_physical(self, theta: Float[Array, " p"]) -> Float[Array, " p"]:
        u = (theta - self.origin) / self.units
        if self.names[:3] == ("A", "B", "C"):
            u = u.at[:3].set(self.frame.local(theta[0], theta[1], theta[2]))
        return u


def _scaling(rig: Rig, names: tuple[str, ...], frame: CentredFrame) -> _Scaling:
    f = rig.focal_length
    length = frame.scale
    units = {"t1": 1.0, "t2": 1.0, "c1": length, "c2": length, "c3": length, "f": f, "k1": 1.0, "k2": 1.0}
    units |= {"u0": f / rig.pixel_pitch, "v0": f / rig.pixel_pitch, "A": 1.0, "B": 1.0, "C": 1.0}
    theta0 = _physical(rig, names)
    return _Scaling(frame, jnp.stack([jnp.asarray(units[n], float) for n in names]), theta0, names)


class _Problem(eqx.Module):
    """Everything but the unknowns: the start (rig and poses), the scaling, the pattern, the loss of the
    reprojection residuals (`robust_residuals`)."""

    rig: Rig
    rotations: Float[Array, "k 3 3"]
    translations: Float[Array, "k 3"]
    scaling: _Scaling
    pattern: Float[Array, "n 3"]
    grid: int = eqx.field(static=True)
    loss: str = eqx.field(static=True, default="squared")
    loss_scale: float | Float[Array, ""] = 1.0


def _view(problem: _Problem, rotation, translation, u: Float[Array, " 6"]) -> Float[Array, "n 3"]:
    """One view's pattern points in the mirror's frame, for its pose unknowns (a rotation vector about the
    start, a translation from it in units of ℓ)."""
    r = rotation_matrix(u[:3]) @ rotation
    return problem.pattern @ r.T + (translation + problem.scaling.length * u[3:])[None, :]


def _poses(problem: _Problem, pose_u: Float[Array, "k 6"]) -> Pose:
    rotations = jax.vmap(lambda r, u: rotation_matrix(u[:3]) @ r)(problem.rotations, pose_u)
    return Pose(rotations, problem.translations + problem.scaling.length * pose_u[:, 3:])


def _pixels(problem: _Problem, u: Float[Array, " p"], scene: Float[Array, "m 3"]):
    rig = _rebuild(problem.scaling.to_physical(u), problem.rig, problem.scaling.names)
    projection = rig.project(scene, grid=problem.grid)
    return projection.pixels, projection.ok


def _reprojection(problem: _Problem, u, scene: Float[Array, "m 3"], observed: Float[Array, "k n 2"]):
    """The reprojection residuals of the scene points (predicted minus observed pixels, `(m, 2)`, rescaled by
    the problem's robust loss), and where the points are seen."""
    pixels, ok = _pixels(problem, u, scene)
    return robust_residuals(problem.loss, problem.loss_scale, pixels - observed.reshape(-1, 2)), ok


def _ray_distances(
    problem: _Problem, u, scene: Float[Array, "m 3"], observed: Float[Array, "k n 2"], scales=None
):
    """The point-to-ray offsets of the scene points (units of ℓ, `(m, 3)`) from the rays of the observed pixels
    traced back through the rig of the unknowns, and where the camera rays meet the mirror: the reprojection
    problem's cheap cousin, with no forward projection to solve. With `scales` (`(m,)`, `_ray_scales`) the
    offsets are rescaled by the problem's robust loss."""
    rig = _rebuild(problem.scaling.to_physical(u), problem.rig, problem.scaling.names)
    x, d, hit = _traced_rays(rig, observed)
    x, d = x.reshape(-1, 3), d.reshape(-1, 3)
    offset = scene - x
    perpendicular = (offset - jnp.sum(offset * d, -1, keepdims=True) * d) / problem.scaling.length
    if scales is not None:
        perpendicular = robust_residuals(problem.loss, scales, perpendicular)
    return perpendicular, hit.reshape(-1)


def _ray_scales(problem: _Problem, u, pose_u, observed: Float[Array, "k n 2"]) -> Float[Array, " m"]:
    """The robust loss's scale in ray-offset units, point by point: `loss_scale` pixels times the offset's
    RMS derivative with respect to the point's observed pixel, at `(u, pose_u)`. Gross outliers then count
    as little in the ray-space stage as in the reprojection stage."""
    scene = jax.vmap(lambda r, t, v: _view(problem, r, t, v))(problem.rotations, problem.translations, pose_u)
    offsets = lambda o: _ray_distances(problem, u, scene.reshape(-1, 3), o)[0]
    # one unit tangent per pixel axis, shared by every point (each point's offset depends on its pixel only)
    axes = jnp.eye(2)[:, None, None, :] * jnp.ones(observed.shape)[None]
    derivatives = jax.vmap(lambda e: jax.jvp(offsets, (observed,), (e,))[1])(axes)
    gain = jnp.sqrt(jnp.sum(derivatives**2, (0, 2)) / 2)
    return problem.loss_scale * jnp.where(jnp.isfinite(gain) & (gain > 0), gain, 1.0)


class _Linearised(eqx.Module):
    """The residuals (c per point: 2 pixels, or 3 ray offsets) and their blocked Jacobian at one point: rig
    columns (k, n, c, p), pose columns (k, n, c, 6), and the mask of the points that count."""

    residuals: Float[Array, "k n c"]
    rig_jacobian: Float[Array, "k n c p"]
    pose_jacobian: Float[Array, "k n c 6"]
    used: Bool[Array, "k n"]
    ok: Bool[Array, "k n"]


def _linearise(problem: _Problem, u, pose_u, observed, visible, measure=_reprojection) -> _Linearised:
    """The residuals `measure(problem, u, scene, observed)` (`_reprojection` or `_ray_distances`) of every
    point and their blocked Jacobian, by one forward-mode pass of `p + 3` tangents."""
    k, n = visible.shape
    p = u.shape[0]
    view = jax.vmap(lambda r, t, v: _view(problem, r, t, v))
    scene = view(problem.rotations, problem.translations, pose_u)  # (k, n, 3)
    scene_of_pose = jax.vmap(jax.jacfwd(lambda r, t, v: _view(problem, r, t, v), argnums=2))(
        problem.rotations, problem.translations, pose_u
    )  # (k, n, 3, 6)
    flat = scene.reshape(k * n, 3)
    # p rig tangents, then the three unit scene tangents shared by every point
    rig_tangents = jnp.concatenate([jnp.eye(p), jnp.zeros((3, p))])
    scene_tangents = jnp.concatenate([jnp.zeros((p, 3)), jnp.eye(3)])[:, None, :] * jnp.ones((1, k * n, 1))

    def jvp(du, dscene):
        evaluate = lambda a, b: measure(problem, a, b, observed)
        (values, ok), (derivatives, _) = jax.jvp(evaluate, (u, flat), (du, dscene))
        return values, ok, derivatives

    values, ok, derivatives = jax.vmap(jvp, out_axes=(None, None, 0))(rig_tangents, scene_tangents)
    values, ok = values.reshape(k, n, -1), ok.reshape(k, n)
    derivatives = jnp.moveaxis(derivatives, 0, -1).reshape(k, n, values.shape[-1], p + 3)
    used = visible & ok
    mask = used[:, :, None, None]
    rig_jacobian = jnp.where(mask, derivatives[..., :p], 0.0)
    pose_jacobian = jnp.where(mask, derivatives[..., p:] @ scene_of_pose, 0.0)
    residuals = jnp.where(used[:, :, None], values, 0.0)
    return _Linearised(residuals, rig_jacobian, pose_jacobian, used, ok)


@jax.custom_jvp
def _residuals(u, pose_u, observed, visible, problem):
    scene = jax.vmap(lambda r, t, v: _view(problem, r, t, v))(problem.rotations, problem.translations, pose_u)
    k, n = visible.shape
    residuals, ok = _reprojection(problem, u, scene.reshape(k * n, 3), observed)
    used = (visible & ok.reshape(k, n))[:, :, None]
    return jnp.where(used, residuals.reshape(k, n, 2), 0.0).reshape(-1)


def _residuals_jvp(primals, tangents):
    # The problem (start, scaling, pattern) and the visibility are constants (stop_gradient): only the
    # unknowns and the observed pixels carry tangents. The blocked Jacobian is built once per point of
    # linearisation; the tangents (one per column when optimistix materialises J) are products with it.
    u, pose_u, observed, visible, problem = primals
    du, dpose, dobserved = tangents[:3]
    lin = _linearise(problem, u, pose_u, observed, visible)
    tangent = jnp.zeros_like(lin.residuals)
    if not isinstance(du, SymbolicZero):
        tangent = tangent + lin.rig_jacobian @ du
    if not isinstance(dpose, SymbolicZero):
        tangent = tangent + jnp.einsum("knij,kj->kni", lin.pose_jacobian, dpose)
    if not isinstance(dobserved, SymbolicZero):
        if problem.loss == "squared":
            tangent = tangent - jnp.where(lin.used[:, :, None], dobserved, 0.0)
        else:
            # through the loss's rescaling (the projection, independent of the observations, is recomputed)
            primal = lambda o: _residuals.fun(u, pose_u, o, visible, problem).reshape(lin.residuals.shape)
            tangent = tangent + jax.jvp(primal, (observed,), (dobserved,))[1]
    return lin.residuals.reshape(-1), tangent.reshape(-1)


_residuals.defjvp(_residuals_jvp, symbolic_zeros=True)


def _traced_rays(rig: Rig, observed: Float[Array, "k n 2"]):
    """Each pixel traced back through `rig`: the mirror point, the unit reflected direction, whether the camera
    ray meets the mirror."""
    camera = rig.camera
    k, n = observed.shape[:2]
    rays = jax.vmap(camera.ray)(rig.undistort(observed.reshape(k * n, 2)))
    t, hit = jax.vmap(rig.mirror.intersect, in_axes=(None, 0))(camera.centre, rays)
    x = camera.centre[None, :] + t[:, None] * rays
    d = jax.vmap(lambda xj, rj: unit(rig.mirror.reflect(xj, rj)))(x, rays)
    return x.reshape(k, n, 3), d.reshape(k, n, 3), hit.reshape(k, n)


def _central_pose(pattern, x, d, w):
    """A view's pose from its traced rays, as if they met in one point (the DLT of the plane-to-ray
    homography); `w` weighs (masks) the points."""
    projector = jnp.eye(3)[None] - d[:, :, None] * d[:, None, :]
    weighted = w[:, None, None] * projector
    viewpoint = jnp.linalg.solve(jnp.sum(weighted, 0), jnp.sum(weighted @ x[:, :, None], 0)[:, 0])
    # Hartley's normalisation of the pattern coordinates
    count = jnp.maximum(jnp.sum(w), 1.0)
    mean = jnp.sum(w[:, None] * pattern[:, :2], 0) / count
    spread = jnp.sqrt(jnp.sum(w * jnp.sum((pattern[:, :2] - mean[None, :]) ** 2, 1)) / count)
    q = jnp.concatenate([(pattern[:, :2] - mean[None, :]) / spread, jnp.ones((pattern.shape[0], 1))], 1)
    zero = jnp.zeros_like(q)
    d1, d2, d3 = d[:, 0:1], d[:, 1:2], d[:, 2:3]
    # d × (H q) = 0, three rows per point, in the unknowns vec(H) (row by row)
    rows = (
        jnp.concatenate(
            [
                jnp.concatenate([zero, -d3 * q, d2 * q], 1),
                jnp.concatenate([d3 * q, zero, -d1 * q], 1),
                jnp.concatenate([-d2 * q, d1 * q, zero], 1),
            ]
        )
        * jnp.tile(w, 3)[:, None]
    )
    h = jnp.linalg.svd(rows, full_matrices=False)[2][-1].reshape(3, 3)
    # H = λ [s r1, s r2, R μ + t − o]
    scale = 0.5 * (safe_norm(h[:, 0]) + safe_norm(h[:, 1])) / spread
    sign = jnp.where(jnp.sum(w * ((q @ h.T) * d).sum(1)) >= 0, 1.0, -1.0)
    h = sign * h / scale
    r1, r2 = h[:, 0] / spread, h[:, 1] / spread
    u_, _, vt = jnp.linalg.svd(jnp.stack([r1, r2, jnp.cross(r1, r2)], axis=1))
    rotation = u_ @ jnp.diag(jnp.array([1.0, 1.0, jnp.linalg.det(u_ @ vt)])) @ vt
    mean3 = jnp.concatenate([mean, jnp.zeros(1)])
    return rotation, h[:, 2] - rotation @ mean3 + viewpoint


def _ray_residuals(v, args):
    pattern, x, d, w, rotation, translation, length = args
    points = pattern @ (rotation_matrix(v[:3]) @ rotation).T + (translation + length * v[3:])[None, :]
    offset = points - x
    return (w[:, None] * (offset - jnp.sum(offset * d, 1, keepdims=True) * d) / length).reshape(-1)


def _least_squares(residuals, solver, y0, args, max_steps):
    """`residuals(y, *args)` minimised from `y0` (a vector): optimistix's Levenberg–Marquardt (default max
    norm) runs as `calibrate_conic`'s written-out loop (one `jacfwd` per step; optimistix's own linearises
    and materialises the Jacobian again in its linear solves, and compiles several times slower), other
    solvers through `optx.least_squares`. Returns the solution and the steps taken. The written-out loop
    carries geodesic acceleration: the ray-space problem has the reprojection problem's curved valleys."""
    if type(solver) is optx.LevenbergMarquardt and solver.norm is optx.max_norm:
        value, _, steps = _written_out_lm(
            residuals, y0, args, rtol=solver.rtol, atol=solver.atol, max_steps=max_steps, geodesic=True
        )
        return value, steps
    solution = optx.least_squares(
        lambda y, a: residuals(y, *a), solver, y0, args, max_steps=max_steps, throw=False
    )
    return solution.value, solution.stats["num_steps"]


def initial_poses(
    rig: Rig,
    pattern: Float[ArrayLike, "n 3"],
    image_points: Float[ArrayLike, "k n 2"],
    visible: Bool[ArrayLike, "k n"],
    *,
    max_steps: int = 64,
) -> tuple[Pose, Bool[Array, "k n"]]:
    """Each view's pattern pose from the pixels alone, through a nominal rig (no pose needed).

    Each pixel is traced back through `rig` to its reflected ray; the central approximation (the rays as if
    from their least-squares meeting point) gives the pose by the DLT of the plane-to-ray homography, then
    Levenberg–Marquardt on the point-to-ray distances of the true, non-central rays refines it.

    **Arguments:**

    - `rig`: the nominal rig.
    - `pattern`: the pattern's points in its own frame, `(n, 3)` with x3 = 0 (or `(n, 2)`).
    - `image_points`: `(k, n, 2)` pixels.
    - `visible`: `(k, n)`, which points are observed.
    - `max_steps`: of each view's refinement.

    **Returns:** `(poses, traced)`: the batched `Pose` (`(k, 3, 3)`, `(k, 3)`), and which observed pixels'
    camera rays meet the nominal mirror (the others take no part).
    """
    pattern, image_points, visible = _check_inputs(pattern, image_points, visible, "initial_poses")
    x, d, hit = _traced_rays(rig, image_points)
    w = (visible & hit).astype(x.dtype)
    rotations, translations = jax.vmap(_central_pose, in_axes=(None, 0, 0, 0))(pattern, x, d, w)
    length = jnp.sqrt(jnp.mean(pattern[:, 0] ** 2 + pattern[:, 1] ** 2))
    solver = optx.LevenbergMarquardt(rtol=1e-10, atol=1e-12)

    def refine(x, d, w, rotation, translation):
        args = (pattern, x, d, w, rotation, translation, length)
        value, _ = _least_squares(lambda v, *a: _ray_residuals(v, a), solver, jnp.zeros(6), args, max_steps)
        v = jnp.where(jnp.all(jnp.isfinite(value)), value, 0.0)
        return rotation_matrix(v[:3]) @ rotation, translation + length * v[3:]

    rotations, translations = jax.vmap(refine)(x, d, w, rotations, translations)
    return Pose(rotations, translations), visible & hit


def _check_inputs(pattern, image_points, visible, name):
    pattern = jnp.asarray(pattern, dtype=float)
    if pattern.ndim == 2 and pattern.shape[1] == 2:
        pattern = jnp.concatenate([pattern, jnp.zeros((pattern.shape[0], 1))], 1)
    if pattern.ndim != 2 or pattern.shape[1] != 3:
        raise ValueError(f"{name}: `pattern` must have shape (n, 3) or (n, 2), got {pattern.shape}")
    n = pattern.shape[0]
    image_points = jnp.asarray(image_points, dtype=float)
    if image_points.ndim != 3 or image_points.shape[1:] != (n, 2):
        raise ValueError(f"{name}: `image_points` must have shape (k, {n}, 2), got {image_points.shape}")
    visible = jnp.asarray(visible, dtype=bool)
    if visible.shape != image_points.shape[:2]:
        raise ValueError(f"{name}: `visible` must have shape {image_points.shape[:2]}, got {visible.shape}")
    # (numpy on the concrete value: a jnp operation inside a trace gives a tracer even of a constant)
    if is_concrete(pattern) and np.any(np.asarray(pattern)[:, 2] != 0.0):
        raise ValueError(
            f"{name}: `pattern` must be planar, its third coordinate zero (a pattern's own frame)"
        )
    return pattern, image_points, visible


def _ray_space_residuals(y, args, measure):
    """`measure` (`_ray_distances`) of every used point, flat (for the solvers other than the written-out
    one)."""
    u, pose_u = y
    problem, observed, used = args
    scene = jax.vmap(lambda r, t, v: _view(problem, r, t, v))(problem.rotations, problem.translations, pose_u)
    offsets, hit = measure(problem, u, scene.reshape(-1, 3), observed)
    keep = (used & hit.reshape(used.shape))[..., None]
    return jnp.where(keep, offsets.reshape(*used.shape, 3), 0.0).reshape(-1)


def _normal_equations(lin: _Linearised):
    """The blocks of JᵀJ and Jᵀr: the rig block U (p, p), the couplings W (k, p, 6), the pose blocks
    V (k, 6, 6), and the gradients (p,) and (k, 6)."""
    k, n, c, p = lin.rig_jacobian.shape
    jg = lin.rig_jacobian.reshape(k, c * n, p)
    jv = lin.pose_jacobian.reshape(k, c * n, 6)
    r = lin.residuals.reshape(k, c * n)
    return (
        jnp.einsum("kmp,kmq->pq", jg, jg),
        jnp.einsum("kmp,kmj->kpj", jg, jv),
        jnp.einsum("kmi,kmj->kij", jv, jv),
        jnp.einsum("kmp,km->p", jg, r),
        jnp.einsum("kmj,km->kj", jv, r),
    )


def _damped_solver(blocks, damping):
    """`(g_rig, g_pose) ↦ −(JᵀJ + λ D)⁻¹ (g_rig, g_pose)` (Marquardt's diagonal D of JᵀJ) by the Schur
    complement of the block-diagonal pose blocks: k 6 × 6 inverses and one p × p matrix, formed once for the
    step `−(JᵀJ + λ D)⁻¹ Jᵀr` and its geodesic acceleration, instead of a dense (p + 6k)-square solve."""
    u_block, w, v = blocks[:3]
    # a diagonal entry of zero (a view with no point used) is floored, so the damped matrix stays regular
    floor = 1e-12 * jnp.maximum(jnp.max(jnp.diagonal(u_block)), tiny(u_block))
    d_rig = jnp.maximum(jnp.diagonal(u_block), floor)
    d_pose = jnp.maximum(jnp.diagonal(v, axis1=1, axis2=2), floor)
    v_damped = v + jax.vmap(jnp.diag)(damping * d_pose + floor)
    v_inverse = jnp.linalg.inv(v_damped)
    schur = u_block + jnp.diag(damping * d_rig + floor) - jnp.einsum("kpi,kij,kqj->pq", w, v_inverse, w)

    def solve(g_rig, g_pose):
        rhs = g_rig - jnp.einsum("kpi,kij,kj->p", w, v_inverse, g_pose)
        du = -jnp.linalg.solve(schur, rhs)
        dpose = -jnp.einsum("kij,kj->ki", v_inverse, g_pose + jnp.einsum("kpj,p->kj", w, du))
        return du, dpose

    return solve


def _geodesic_acceleration(problem, measure, damped_solve, lin: _Linearised, y, step, observed):
    """`geodesic_acceleration` of the blocked step `(du, dpose)` at `y`, over the points used at `y`; zero
    where one of them is not seen at `y + hδ`."""
    (u, pose_u), (du, dpose) = y, step
    k, n = lin.used.shape
    h = GEODESIC_H
    scene = jax.vmap(lambda r, t, v: _view(problem, r, t, v))(
        problem.rotations, problem.translations, pose_u + h * dpose
    )
    values, ok = measure(problem, u + h * du, scene.reshape(k * n, 3), observed)
    values, ok = values.reshape(lin.residuals.shape), ok.reshape(k, n)
    moved = jnp.where(lin.used[:, :, None], values - lin.residuals, 0.0)
    along = lin.rig_jacobian @ du + jnp.einsum("knij,kj->kni", lin.pose_jacobian, dpose)
    rows = lin.residuals[0].size
    jg = lin.rig_jacobian.reshape(k, rows, -1)
    jv = lin.pose_jacobian.reshape(k, rows, 6)

    def solve(curvature):
        c = curvature.reshape(k, rows)
        return damped_solve(jnp.einsum("kmp,km->p", jg, c), jnp.einsum("kmj,km->kj", jv, c))

    a_rig, a_pose = geodesic_acceleration(solve, moved, along, (du, dpose))
    seen = jnp.all(ok | ~lin.used)
    return jnp.where(seen, jnp.concatenate([a_rig, a_pose.reshape(-1)]), 0.0)


def _optimality(measure, y, observed, problem, used):
    """`Jᵀr` of `measure`'s residuals at the flat unknowns `y` (rig, then poses), from the blocked
    linearisation (where a `jax.grad` through `_residuals` would trace its derivative rule, linearise and
    transpose it)."""
    k = used.shape[0]
    p = y.shape[0] - 6 * k
    lin = _linearise(problem, y[:p], y[p:].reshape(k, 6), observed, used, measure)
    _, _, _, g_rig, g_pose = _normal_equations(lin)
    return jnp.concatenate([g_rig, g_pose.reshape(-1)])


# The implicit function theorem on the optimality condition `Jᵀr = 0`, as `lax.custom_root` gives it, but as a
# `custom_jvp`, whose rule is traced only when the solution is differentiated (`custom_root` traces the
# condition and its linearisation on every call: a calibration traced in 5.5 s, now 2.0 s). Everything the
# rule reads is an argument: a `custom_jvp` may not close over the tracers of a surrounding `cond` or loop.
@functools.partial(jax.custom_jvp, nondiff_argnums=(0,))
def _implicit_solution(measure, y, observed, problem, used):
    """`y`, a solution of `measure`'s least squares for the pixels `observed`, with implicit derivatives with
    respect to them (those with respect to `problem` are not needed: it is held constant)."""
    return y


@_implicit_solution.defjvp
def _implicit_solution_jvp(measure, primals, tangents):
    y, observed, problem, used = primals
    condition = lambda x, o: _optimality(measure, x, o, problem, used)
    _, d_condition = jax.jvp(lambda o: condition(y, o), (observed,), (tangents[1],))
    hessian = jax.jacfwd(lambda x: condition(x, observed))(y)
    return y, -jnp.linalg.solve(hessian, d_condition)


def _levenberg_marquardt(
    problem: _Problem, y0, observed, used, *, rtol, atol, max_steps, measure=_reprojection, implicit=True
):
    """Levenberg–Marquardt on the residuals of `measure` (the reprojection's, or the ray-space stage's
    `_ray_distances`), written out with the block structure: each step
    linearises once (`_linearise`: one forward-mode pass of one projection of every point) and solves the
    damped normal equations by the Schur complement of the pose blocks (`_damped_solver`). The loop body holds
    the only projection of the solve: a step evaluates the trial point, accepts it (and its linearisation)
    if it lowers the cost without losing a point, and proposes the next trial from the accepted one, so the
    projection is compiled once. Each step carries Transtrum and Sethna's geodesic acceleration (2012,
    "Improvements to the Levenberg–Marquardt algorithm for nonlinear least-squares minimization"): the
    residuals' second directional derivative along the step `δ` (by a finite difference of one more
    projection, without derivatives) gives the correction `a = −(JᵀJ + λD)⁻¹ Jᵀ r″(δ)`, and the trial is
    `δ + a/2`, with `|a|` capped at `α |δ|` (α = 3/4). The rig's unknowns lie in long curved valleys (the
    conic's B and C, the tilt and the offset trade against the poses): the straight step `δ` climbs the
    valley's wall and LM crawls along it (hundreds of accepted steps of a third of the Gauss–Newton step
    each); following the curvature takes a few tens. Termination is optimistix's Cauchy test on the step and
    on the cost (`atol + rtol |·|`, max norm), as in `calibrate_conic`, also met by a trial that rounding
    makes no better than the point it came from (the point is kept). With `implicit`, the solution carries
    implicit derivatives with respect to the observed pixels through the optimality condition `Jᵀr = 0`
    (`_implicit_solution`), as optimistix's `ImplicitAdjoint` gives them; without, none (a start for another
    solve, whose own derivatives do not depend on it).

    Returns the rig unknowns, the pose unknowns, the accepted linearisation at the solution, an
    `optx.RESULTS` and the steps taken."""
    k = used.shape[0]
    p = y0[0].shape[0]
    flatten = lambda u, pose_u: jnp.concatenate([u, pose_u.reshape(-1)])
    split = lambda y: (y[:p], y[p:].reshape(k, 6))

    def solve(observed):
        observed = jax.lax.stop_gradient(observed)
        lin0 = jax.eval_shape(lambda *a: _linearise(*a, measure), problem, *y0, observed, used)
        zeros = jax.tree.map(lambda a: jnp.zeros(a.shape, a.dtype), lin0)
        blocks0 = jax.tree.map(
            lambda a: jnp.zeros(a.shape, a.dtype), jax.eval_shape(_normal_equations, zeros)
        )

        def step(state):
            trial, accepted, lin_accepted, blocks, cost_accepted, delta, damping, count, _ = state
            lin = _linearise(problem, *split(trial), observed, used, measure)
            cost = 0.5 * jnp.sum(lin.residuals**2)
            keeps_points = jnp.all(lin.used | ~lin_accepted.used)
            better = jnp.isfinite(cost) & (cost <= cost_accepted) & keeps_points
            small_step = jnp.max(jnp.abs(delta) / (atol + rtol * jnp.abs(trial))) < 1
            small_change = jnp.abs(cost_accepted - cost) < atol + rtol * cost
            converged = small_step & small_change & (count > 0)
            keep = lambda new, old: jax.tree.map(lambda a, b: jnp.where(better, a, b), new, old)
            accepted = keep(trial, accepted)
            lin_accepted = keep(lin, lin_accepted)
            blocks = keep(_normal_equations(lin), blocks)
            first = count == 0
            damping = jnp.where(
                first, damping, jnp.where(better, jnp.maximum(damping / 3, 1e-12), damping * 4)
            )
            cost_accepted = jnp.where(better, cost, cost_accepted)
            damped_solve = _damped_solver(blocks, damping)
            du, dpose = damped_solve(*blocks[3:])
            delta = flatten(du, dpose) + _geodesic_acceleration(
                problem, measure, damped_solve, lin_accepted, split(accepted), (du, dpose), observed
            )
            return (
                accepted + delta,
                accepted,
                lin_accepted,
                blocks,
                cost_accepted,
                delta,
                damping,
                count + 1,
                converged,
            )

        def keep_going(state):
            return ~state[8] & (state[7] < max_steps + 1)

        y = flatten(*jax.lax.stop_gradient(y0))
        init = (
            y,
            y,
            zeros,
            blocks0,
            jnp.asarray(jnp.inf, y.dtype),
            jnp.full_like(y, jnp.inf),
            jnp.asarray(1e-3, y.dtype),
            jnp.asarray(0),
            jnp.asarray(False),
        )
        _, accepted, lin, _, _, _, _, count, converged = jax.lax.while_loop(keep_going, step, init)
        return accepted, lin, count - 1, converged

    y, lin, steps, converged = solve(observed)
    result = optx.RESULTS.where(converged, optx.RESULTS.successful, optx.RESULTS.nonlinear_max_steps_reached)
    if not implicit:
        u, pose_u = split(jax.lax.stop_gradient(y))
        return u, pose_u, lin, result, steps

    y = _implicit_solution(measure, jax.lax.stop_gradient(y), observed, problem, used)
    u, pose_u = split(y)
    return u, pose_u, lin, result, steps


class RigCalibration(eqx.Module):
    """The result of `calibrate_rig`.

    **Fields:**

    - `rig`: the estimated `Rig` (the parameters not fitted as given).
    - `poses`: each view's estimated pattern pose (batched `Pose`, `(k, 3, 3)` and `(k, 3)`).
    - `parameters`: the rig parameters fitted, shape `(p,)`, in the order of `names`.
    - `names`: of the parameters, from `A B C`, `t1 t2` (tilt, rad), `c1 c2` (offset), `c3` (height), `f`,
      `u0 v0` (pixels), `k1 k2` (static). This and the fields above carry derivatives (with respect to the
      observed pixels, implicitly through the solve); the statistics below do not.
    - `covariance`: σ̂² times the rig parameters' block of (JᵀJ)⁻¹ (the Schur complement of the poses),
      σ̂² = ‖r‖² / (2 m − p − 6 k) over the m inliers, shape `(p, p)`.
    - `sd`: the parameters' standard deviations, shape `(p,)`.
    - `relative_sd`: each parameter's `sd` relative to its scale, shape `(p,)`: the larger of the
      estimate's magnitude and the parameter's unit, so that a parameter whose value is zero has a finite
      scale. The units: for A, B, C the values at which A x3², B x3, C reach ρ² (ρ², h²: the mean square
      radius and height of the mirror points traced through the start), ℓ (their RMS radius about the
      centre) for the offset and height, the start's focal length, f / pitch pixels for the principal
      point, 1 rad for the tilt, 1 for the distortion coefficients.
    - `pose_sd`: each view's pose standard deviations, `(k, 6)`: the rotation vector's three (rad), the
      translation's three (m).
    - `residuals`: predicted minus observed pixels, `(k, n, 2)`, zero where a point is not an inlier.
    - `rms_residual`: their root mean square per coordinate over the inliers, pixels.
    - `used`: `(k, n)`, the points observed, traced back at the start and seen at the estimate.
    - `inliers`: `(k, n)`, the points the statistics (and `residuals`) are over: the `used` ones, and with a
      robust `loss` only those whose residual is at most 3 `loss_scale`.
    - `condition_number`: of J in the solver's scaled unknowns.
    - `result`: a `FitResult`: the solver's, `rank_deficient` where J has no full rank, `not_visible` where
      an observed point is not seen at the estimate, `poorly_determined` where any parameter's `relative_sd`
      exceeds `max_relative_sd` (the data do not determine it).
    - `num_steps`: the solver's steps, both stages (ray space, then reprojection) together.
    """

    rig: Rig
    poses: Pose
    parameters: Float[Array, " p"]
    names: tuple[str, ...] = eqx.field(static=True)
    covariance: Float[Array, "p p"]
    sd: Float[Array, " p"]
    relative_sd: Float[Array, " p"]
    pose_sd: Float[Array, "k 6"]
    residuals: Float[Array, "k n 2"]
    rms_residual: Float[Array, ""]
    used: Bool[Array, "k n"]
    inliers: Bool[Array, "k n"]
    condition_number: Float[Array, ""]
    result: FitResult
    num_steps: Int[Array, ""]


def _restricted(lin: _Linearised, keep: Bool[Array, "k n"]) -> _Linearised:
    """`lin` over the points `keep` only (the others' rows zero)."""
    rows = keep[:, :, None]
    return _Linearised(
        jnp.where(rows, lin.residuals, 0.0),
        jnp.where(rows[..., None], lin.rig_jacobian, 0.0),
        jnp.where(rows[..., None], lin.pose_jacobian, 0.0),
        lin.used & keep,
        lin.ok,
    )


def _blocked_singular_values(
    rig_jacobian: Float[Array, "k m p"], pose_jacobian: Float[Array, "k m 6"]
) -> Float[Array, " q"]:
    """The singular values of the whole J, `(k m, p + 6 k)` with view `i`'s pose columns nonzero only in its own
    rows, by a blocked QR (J = Q R, so R's singular values are J's): each view's rows `[V_i G_i]` reduce to a
    `(6 + p)`-square triangle `[[A_i, B_i], [0, C_i]]`, the stacked `C_i` to one `p`-square `R_c`, and the SVD is
    of the `(p + 6 k)`-square `[[diag(A), B], [0, R_c]]`. A dense SVD of J itself took 15–70 ms on 2 cores
    (1080 × 68, LAPACK's threads contending), most of `calibrate_rig`'s statistics.

    **Arguments:**

    - `rig_jacobian`: each view's rig columns `G_i`.
    - `pose_jacobian`: each view's pose columns `V_i`.

    **Returns:** the `p + 6 k` singular values, largest first.
    """
    k, m, p = rig_jacobian.shape
    blocks = jnp.concatenate([pose_jacobian, rig_jacobian], -1)
    # zero rows change no singular value and give every view a square triangle
    blocks = jnp.pad(blocks, ((0, 0), (0, max(0, 6 + p - m)), (0, 0)))
    triangles = jnp.linalg.qr(blocks, mode="r")[:, : 6 + p]
    rest = jnp.linalg.qr(triangles[:, 6:, 6:].reshape(k * p, p), mode="r")[:p]
    pose_rows = jnp.concatenate(
        [
            (triangles[:, :6, None, :6] * jnp.eye(k)[:, None, :, None]).reshape(6 * k, 6 * k),
            triangles[:, :6, 6:].reshape(6 * k, p),
        ],
        1,
    )
    reduced = jnp.concatenate([pose_rows, jnp.concatenate([jnp.zeros((p, 6 * k)), rest], 1)])
    return jnp.linalg.svd(reduced, compute_uv=False)


def _blocked_inverse(lin: _Linearised):
    """(JᵀJ)⁻¹'s rig block (the inverse Schur complement over the poses) and the diagonals of its pose blocks,
    in the solver's units; and the condition number of J."""
    k, n, _, p = lin.rig_jacobian.shape
    jg = lin.rig_jacobian.reshape(k, 2 * n, p)
    jv = lin.pose_jacobian.reshape(k, 2 * n, 6)
    u_block = jnp.einsum("kmp,kmq->pq", jg, jg)
    w_blocks = jnp.einsum("kmp,kmj->kpj", jg, jv)
    v_blocks = jnp.einsum("kmi,kmj->kij", jv, jv)
    v_inverse = jnp.linalg.inv(v_blocks)
    schur = u_block - jnp.einsum("kpi,kij,kqj->pq", w_blocks, v_inverse, w_blocks)
    schur_inverse = jnp.linalg.inv(schur)
    coupling = jnp.einsum("kij,kpj->kip", v_inverse, w_blocks)  # V⁻¹ Wᵀ
    pose_inverse = v_inverse + jnp.einsum("kip,pq,kjq->kij", coupling, schur_inverse, coupling)
    s = _blocked_singular_values(jg, jv)
    condition = jnp.where(s[-1] > 0, s[0] / jnp.where(s[-1] > 0, s[-1], 1.0), jnp.inf)
    finite = jnp.all(jnp.isfinite(schur_inverse)) & jnp.all(jnp.isfinite(pose_inverse))
    condition = jnp.where(finite, condition, jnp.inf)
    return schur_inverse, jnp.diagonal(pose_inverse, axis1=1, axis2=2), condition


def _sd_scales(
    theta: Float[Array, " p"], scaling: _Scaling, points: Float[Array, "m 3"]
) -> Float[Array, " p"]:
    """The scale each parameter's standard deviation is relative to (`RigCalibration.relative_sd`): the
    larger of its magnitude and its unit. The conic's units are the values at which its terms A x3², B x3 and
    C reach ρ², the mirror points' mean square radius (x1² + x2² = A x3² + B x3 + C), at their RMS height: a
    zero A (a paraboloid) is then measured against what it would change."""
    radius2 = jnp.mean(points[:, 0] ** 2 + points[:, 1] ** 2)
    height = jnp.sqrt(jnp.mean(points[:, 2] ** 2))
    conic_units = {"A": radius2 / height**2, "B": radius2 / height, "C": radius2}
    units = jnp.stack(
        [conic_units[n] if n in conic_units else scaling.units[i] for i, n in enumerate(scaling.names)]
    )
    scale = jnp.maximum(jnp.abs(theta), units)
    return jnp.where(scale > 0, scale, 1.0)


def calibrate_rig(
    init: Rig,
    pattern: Float[ArrayLike, "n 3"],
    image_points: Float[ArrayLike, "k n 2"],
    visible: Bool[ArrayLike, "k n"] | None = None,
    *,
    fit: tuple[str, ...] = ("conic", "tilt", "offset", "focal_length"),
    poses: Pose | None = None,
    solver: optx.AbstractLeastSquaresSolver = _LEVENBERG_MARQUARDT,
    max_steps: int = 256,
    max_condition: float = 1e12,
    max_relative_sd: float | Float[ArrayLike, "..."] = 0.5,
    loss: str = "squared",
    loss_scale: float = 1.0,
    grid: int = 16,
    throw: bool = True,
) -> RigCalibration:
    """Calibrate a catadioptric rig from K views of a planar pattern: the conic, the mirror pose, the
    intrinsics asked for, and each view's 6-dof pattern pose.

    Levenberg–Marquardt (optimistix) on the pixel reprojection error of every visible point, with the
    blocked Jacobian of the module docstring. The start: the rig `init` (the nominal mirror, its nominal
    pose and intrinsics) and, unless `poses` is given, `initial_poses`. The rotation of the rig about the
    mirror axis is the gauge freedom, fixed (`Rig`'s tilt has no component about the axis). Jitted.

    **Arguments:**

    - `init`: the nominal `Rig`, the start of every parameter fitted and the value of the others.
    - `pattern`: the pattern's points in its own frame, `(n, 3)` with x3 = 0 (or `(n, 2)`), metres.
    - `image_points`: the observed pixels, `(k, n, 2)` (any finite value where not visible).
    - `visible`: `(k, n)`, which points are observed (default all).
    - `fit`: the parameter groups to fit: any of `"conic"` (A, B, C), `"tilt"` (t1, t2), `"offset"`
      (c1, c2), `"height"` (c3; not with `"conic"`, see `Rig`), `"focal_length"`, `"principal_point"`,
      `"distortion"` (k1, k2). The poses are always fitted.
    - `poses`: start poses (batched `Pose`), instead of `initial_poses`.
    - `solver`: the optimistix least-squares solver of both stages (default Levenberg–Marquardt,
      `rtol = atol = 1e-10`, over the dimensionless unknowns).
    - `max_steps`: the step limit of each stage.
    - `max_condition`: a condition number of J above this gives `FitResult.rank_deficient`.
    - `max_relative_sd`: a `relative_sd` of any parameter fitted above this gives
      `FitResult.poorly_determined`: a scalar or one threshold per parameter, shape `(p,)` in the order of
      `names` (varied without recompiling).
    - `loss`: `"squared"` (least squares), or a robust loss of each point's reprojection error, `"huber"` or
      `"cauchy"`, as `calibrate_conic`'s: the reprojection stage minimises the residuals `r √(ρ(s)/s)`,
      `s = ‖r‖²/loss_scale²`, and the ray-space stage before it the point-to-ray offsets with each point's
      scale the offset of `loss_scale` pixels there.
    - `loss_scale`: the robust loss's scale in pixels, about 2–3 times the pixel noise.
    - `grid`: `forward_project`'s initial-guess grid.
    - `throw`: raise (as optimistix does) when `result` is not `FitResult.successful`; `False` returns the
      `RigCalibration` with its `result` (under `vmap`, for example).

    **Returns:** a `RigCalibration`. A sphere is symmetric about every axis through its centre, so its tilt
    and offset are one freedom (a rotation of the camera about the centre): fit one of them, or the result is
    `FitResult.rank_deficient`.
    """
    if loss not in LOSSES:
        raise ValueError(f"calibrate_rig: `loss` must be one of {LOSSES}, got {loss!r}")
    if is_concrete(loss_scale) and not loss_scale > 0:
        raise ValueError(f"calibrate_rig: `loss_scale` must be positive, got {loss_scale}")
    # One compilation whatever `throw` and the float options (a Python float would be static under
    # `filter_jit`): a fit with `throw=False` after one with `throw=True` costs no half-minute compile.
    calibration = _calibrate_rig(
        init,
        pattern,
        image_points,
        visible,
        fit=fit,
        poses=poses,
        solver=solver,
        max_steps=max_steps,
        max_condition=float_array(max_condition),
        max_relative_sd=float_array(max_relative_sd),
        loss=loss,
        loss_scale=float_array(loss_scale),
        grid=grid,
    )
    return raise_if_failed(calibration, throw)


@eqx.filter_jit
def _calibrate_rig(
    init,
    pattern,
    image_points,
    visible,
    *,
    fit,
    poses,
    solver,
    max_steps,
    max_condition,
    max_relative_sd,
    loss,
    loss_scale,
    grid,
):
    """`calibrate_rig` without its `throw`."""
    if visible is None:
        visible = jnp.ones(jnp.shape(image_points)[:2], dtype=bool)
    pattern, image_points, visible = _check_inputs(pattern, image_points, visible, "calibrate_rig")
    names = _names(tuple(fit))
    k, n = visible.shape
    p = len(names)
    if jnp.ndim(max_relative_sd) not in (0, 1) or jnp.size(max_relative_sd) not in (1, p):
        raise ValueError(
            f"calibrate_rig: `max_relative_sd` must be a scalar or hold one threshold per parameter {names}, "
            f"got shape {jnp.shape(max_relative_sd)}"
        )
    if poses is None:
        poses, used = initial_poses(jax.lax.stop_gradient(init), pattern, image_points, visible)
    else:
        used = visible
    start = jax.lax.stop_gradient(init)
    x, _, _ = _traced_rays(start, image_points)
    # the frame of the traced mirror points (unused ones count as the mean point)
    mean = jnp.sum(jnp.where(used[..., None], x, 0.0), (0, 1)) / jnp.maximum(jnp.sum(used), 1)
    points = jnp.where(used[..., None], x, mean).reshape(-1, 3)
    frame = CentredFrame.of(points, start.centre)
    scaling = _scaling(start, names, frame)
    problem = jax.lax.stop_gradient(
        _Problem(start, poses.rotation, poses.translation, scaling, pattern, grid, loss, loss_scale)
    )
    y0 = (scaling.from_physical(_physical(start, names)), jnp.zeros((k, 6)))
    # First the rig and poses that best explain the rays (cheap): from the nominal rig a tilt of a degree or
    # two turns the reflected rays by tens of degrees, and so the central start's poses.
    flat0 = jnp.concatenate([y0[0], y0[1].reshape(-1)])
    split = lambda y: (y[:p], y[p:].reshape(k, 6))
    ray_measure = _ray_distances
    if loss != "squared":
        ray_measure = functools.partial(_ray_distances, scales=_ray_scales(problem, *y0, image_points))
    if type(solver) is optx.LevenbergMarquardt and solver.norm is optx.max_norm:
        # the blocked loop of the reprojection stage, on the ray offsets: p + 3 tangents a step, where the
        # dense loop's `jacfwd` took p + 6k and its solve was (p + 6k)-square
        u, pose_u, _, _, ray_steps = _levenberg_marquardt(
            problem,
            y0,
            image_points,
            used,
            rtol=solver.rtol,
            atol=solver.atol,
            max_steps=max_steps,
            measure=ray_measure,
            implicit=False,
        )
        rays = jnp.concatenate([u, pose_u.reshape(-1)])
    else:
        rays, ray_steps = _least_squares(
            lambda y, *args: _ray_space_residuals(split(y), args, ray_measure),
            solver,
            flat0,
            jax.lax.stop_gradient((problem, image_points, used)),
            max_steps,
        )
    y0 = split(jnp.where(jnp.all(jnp.isfinite(rays)), rays, flat0))

    def reproject(y0, used):
        if type(solver) is optx.LevenbergMarquardt and solver.norm is optx.max_norm:
            return _levenberg_marquardt(
                problem, y0, image_points, used, rtol=solver.rtol, atol=solver.atol, max_steps=max_steps
            )
        solution = optx.least_squares(
            lambda y, args: _residuals(y[0], y[1], args[0], args[1], args[2]),
            solver,
            y0,
            args=(image_points, used, problem),
            max_steps=max_steps,
            throw=False,
        )
        u, pose_u = solution.value
        lin = _linearise(*jax.lax.stop_gradient((problem, u, pose_u, image_points)), used)
        return u, pose_u, lin, solution.result, solution.stats["num_steps"]

    # Rounds: the points whose rays miss the nominal mirror (the rim's, on a rig tilted by degrees) are left out
    # of the first; the next starts from its estimate with every observed point seen there, until the set of
    # points stops changing (at most `_ROUNDS` rounds; a point lost at the last estimate gives `not_visible`). A point a
    # round lost is not taken in again: at the edge of the mirror's visible sheet a point can be seen at one
    # estimate and not at the next, and the round with it crawled along that edge to `max_steps`. The rim
    # carries most of what the data say about the conic: on a 3° / 5 mm ellipsoid the first round uses 484 of
    # 540 points, and its spread is 1.3–1.8 times the bound of all 540; on an untilted hyperboloid at 0.5 px a
    # second round's estimate sometimes sees rim points the first did not, which a third takes in. One
    # `lax.scan` over the rounds, each a `lax.cond`, traces the solve once; a round whose set is unchanged costs
    # nothing outside `vmap` (under it the `cond` is a select, and every round runs), and reverse mode works
    # through a scan, not through a `while_loop`.
    def round_(carry, _):
        def solve(carry):
            y, points, _, lost, _, _, steps, _ = carry
            u, pose_u, lin, solver_result, more = reproject(y, points)
            lost = lost | (points & ~lin.ok)
            seen = visible & lin.ok & ~lost
            return (u, pose_u), seen, points, lost, lin, solver_result, steps + more, jnp.any(seen != points)

        return jax.lax.cond(carry[-1], solve, lambda carry: carry, carry), None

    # the carry's linearisation before any round, by shape (tracing `_linearise`, not the whole solve again)
    shape = jax.eval_shape(lambda y: _linearise(problem, *y, image_points, used), y0)
    blank = jax.tree.map(lambda a: jnp.zeros(a.shape, a.dtype), shape)
    first = (
        y0,
        used,
        used,
        jnp.zeros_like(used),
        blank,
        optx.RESULTS.successful,
        jnp.asarray(0),
        jnp.asarray(True),
    )
    rounds, _ = jax.lax.scan(round_, first, length=_ROUNDS)
    y, _, used, _, lin, solver_result, reprojection_steps, _ = rounds
    u, pose_u = y
    theta = scaling.to_physical(u)
    rig = _rebuild(theta, start, names)
    estimated_poses = _poses(problem, pose_u)
    used_at_estimate = lin.used
    if loss != "squared":
        # The statistics are of the plain residuals over the inliers, as `calibrate_conic`'s: the robust
        # residuals' Jacobian would shrink an outlier's rows, not drop them.
        squared = dataclasses.replace(problem, loss="squared")
        lin = _linearise(squared, *jax.lax.stop_gradient((u, pose_u, image_points)), used)
        inliers = lin.used & (jnp.sum(lin.residuals**2, -1) <= (OUTLIER_SCALES * loss_scale) ** 2)
        lin = _restricted(lin, inliers)
    m = jnp.sum(lin.used)
    dof = jnp.maximum(2 * m - p - 6 * k, 1)
    inverse, pose_inverse, condition = _blocked_inverse(lin)
    sigma2 = jnp.sum(lin.residuals**2) / dof
    covariance_u, pose_variance = sigma2 * inverse, sigma2 * pose_inverse
    to_physical = jax.jacfwd(scaling.to_physical)(jax.lax.stop_gradient(u))
    covariance = to_physical @ covariance_u @ to_physical.T
    sd = jnp.sqrt(jnp.diagonal(covariance))
    length = scaling.length
    pose_sd = jnp.sqrt(pose_variance) * jnp.array([1.0, 1.0, 1.0, length, length, length])[None, :]
    relative_sd = sd / _sd_scales(jax.lax.stop_gradient(theta), scaling, jax.lax.stop_gradient(points))
    result = FitResult.promote(solver_result)
    result = FitResult.where(condition <= max_condition, result, FitResult.rank_deficient)
    seen = jnp.all(used_at_estimate == used)
    result = FitResult.where(seen | (result != FitResult.successful), result, FitResult.not_visible)
    result = FitResult.where(
        jnp.all(relative_sd <= max_relative_sd) | (result != FitResult.successful),
        result,
        FitResult.poorly_determined,
    )
    return RigCalibration(
        rig,
        estimated_poses,
        theta,
        names,
        covariance,
        sd,
        relative_sd,
        pose_sd,
        lin.residuals,
        jnp.sqrt(jnp.sum(lin.residuals**2) / jnp.maximum(2 * m, 1)),
        used_at_estimate,
        lin.used,
        condition,
        result,
        ray_steps + reprojection_steps,
    )


@eqx.filter_jit
def rig_cramer_rao_bound(
    rig: Rig,
    pattern: Float[ArrayLike, "n 3"],
    poses: Pose,
    sigma: float | Float[ArrayLike, ""],
    visible: Bool[ArrayLike, "k n"] | None = None,
    *,
    fit: tuple[str, ...] = ("conic", "tilt", "offset", "focal_length"),
    grid: int = 16,
) -> tuple[Float[Array, "p p"], Float[Array, "k 6"]]:
    """The Cramér–Rao bound of `calibrate_rig`'s problem at the true rig and poses.

    **Arguments:**

    - `rig`, `poses`: the truth.
    - `pattern`, `visible`, `fit`, `grid`: as in `calibrate_rig`.
    - `sigma`: the pixel noise's standard deviation.

    **Returns:** `(bound, pose_variance)`: the rig parameters' bound `(p, p)` in the order of
    `RigCalibration.names`, and each pose's variance bound `(k, 6)` (rotation vector rad², translation m²).
    """
    k = poses.translation.shape[0]
    n = jnp.shape(pattern)[0]
    if visible is None:
        visible = jnp.ones((k, n), dtype=bool)
    pattern, _, visible = _check_inputs(pattern, jnp.zeros((k, n, 2)), visible, "rig_cramer_rao_bound")
    names = _names(tuple(fit))
    problem_scaling = _scaling(rig, names, CentredFrame(jnp.asarray(0.0), jnp.asarray(1.0)))
    problem = _Problem(rig, poses.rotation, poses.translation, problem_scaling, pattern, grid)
    u = problem_scaling.from_physical(_physical(rig, names))
    lin = _linearise(problem, u, jnp.zeros((k, 6)), jnp.zeros((k, n, 2)), visible)
    inverse, pose_inverse, _ = _blocked_inverse(lin)
    to_physical = jax.jacfwd(problem_scaling.to_physical)(u)
    sigma2 = jnp.asarray(sigma, dtype=float) ** 2
    return sigma2 * to_physical @ inverse @ to_physical.T, sigma2 * pose_inverse

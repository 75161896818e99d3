"""The weighted hybrid frame metric, the data it is fitted on, and its closed form at candidate pairs."""

import functools
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from .._distances import point_cloud_distance
from .._misc import safe_sqrt
from .._transitions import TransitionDatabase


def _off() -> Array:
    return jnp.asarray(-np.inf, float)


def _one() -> Array:
    return jnp.asarray(1.0, float)


class MetricWeights(eqx.Module):
    """The weights of a hybrid frame metric, parameterised so that any real values are admissible.

    The metric is `point_cloud(joint_weights, frame_weights; velocity) + momentum_weights[0] * D_linear +
    momentum_weights[1] * D_angular`. Joint and window-frame weights are softmaxes of logits (positive, sum
    1: the overall scale of a metric does not matter to `soft_transition_weights`); the momentum weights
    are `exp(logit) * momentum_scale`, positive, where the fixed `momentum_scale` converts the momentum
    distances to the point cloud's units (it is not fitted). A logit of `-inf` switches a joint or a
    momentum term off.

    The velocity term (Clavet's and Holden's motion matching weigh joint velocities) joins the point cloud in
    one closed form: with `d` the joints' frame differences inside the window (`window - 1` per joint, in
    metres per frame), the point cloud's squared distance becomes
    `min over floor motions T of Σ w ‖p − T q‖² + velocity_weight Σ u ‖d − R_T d'‖²`, one rotation for both
    (velocities turn with the floor motion but do not move with it). `u` is uniform over the differences and
    `velocity_joint_weights` over the joints; `velocity_weight = exp(velocity_logit) * velocity_scale`.

    **Fields:**

    - `joint_logits`: `(joints,)`.
    - `frame_logits`: `(window,)`.
    - `momentum_logits`: `(2,)`, linear then angular.
    - `momentum_scale`: `(2,)` positive, not fitted.
    - `velocity_logit`: scalar (default `-inf`: no velocity term).
    - `velocity_joint_logits`: `(joints,)`, or `None` (default) for the point cloud's joint weights.
    - `velocity_scale`: scalar positive, not fitted (s² per frame², converts the velocities' squared
        distances to the point cloud's units).
    """

    joint_logits: Float[Array, " joints"]
    frame_logits: Float[Array, " window"]
    momentum_logits: Float[Array, "2"]
    momentum_scale: Float[Array, "2"]
    velocity_logit: Float[Array, ""] = eqx.field(default_factory=_off)
    velocity_joint_logits: Float[Array, " joints"] | None = None
    velocity_scale: Float[Array, ""] = eqx.field(default_factory=_one)

    def __check_init__(self):
        if self.joint_logits.ndim != 1 or self.frame_logits.ndim != 1:
            raise ValueError("joint_logits and frame_logits must be vectors")
        if self.momentum_logits.shape != (2,) or self.momentum_scale.shape != (2,):
            raise ValueError("momentum_logits and momentum_scale must have shape (2,)")
        if self.velocity_logit.shape != () or self.velocity_scale.shape != ():
            raise ValueError("velocity_logit and velocity_scale must be scalars")
        if (
            self.velocity_joint_logits is not None
            and self.velocity_joint_logits.shape != self.joint_logits.shape
        ):
            raise ValueError(
                f"velocity_joint_logits must have the shape {self.joint_logits.shape} of joint_logits, got "
                f"{self.velocity_joint_logits.shape}"
            )

    @property
    def velocity_joint_weights(self) -> Float[Array, " joints"]:
        if self.velocity_joint_logits is None:
            return self.joint_weights
        return jax.nn.softmax(self.velocity_joint_logits)

    @property
    def velocity_weight(self) -> Float[Array, ""]:
        return jnp.exp(self.velocity_logit) * jax.lax.stop_gradient(self.velocity_scale)

    @property
    def joint_weights(self) -> Float[Array, " joints"]:
        return jax.nn.softmax(self.joint_logits)

    @property
    def frame_weights(self) -> Float[Array, " window"]:
        return jax.nn.softmax(self.frame_logits)

    @property
    def momentum_weights(self) -> Float[Array, "2"]:
        return jnp.exp(self.momentum_logits) * jax.lax.stop_gradient(self.momentum_scale)


def uniform_weights(
    joints: int,
    window: int,
    *,
    momentum_scale: Float[Array, "2"] | None = None,
    momentum: float | None = None,
    active: Bool[Array, " joints"] | None = None,
    velocity: float | None = None,
    velocity_scale: float | Float[Array, ""] = 1.0,
) -> MetricWeights:
    """Kovar's metric: equal weights on every (active) joint and window frame.

    **Arguments:**

    - `joints`, `window`: sizes.
    - `momentum_scale`: see `MetricWeights` (default ones).
    - `momentum`: weight of each momentum term relative to `momentum_scale`; `None` switches them off.
    - `active`: joints that take part (default all); the others get weight 0.
    - `velocity`: weight of the velocity term relative to `velocity_scale` (its joints then get their own
        logits, equal to the point cloud's); `None` switches it off.
    - `velocity_scale`: see `MetricWeights`.

    **Returns:**

    A `MetricWeights`.
    """
    joint_logits = np.zeros(joints) if active is None else np.where(np.asarray(active), 0.0, -np.inf)
    level = -np.inf if momentum is None else np.log(momentum)
    # Strongly typed numpy-built leaves: every set of weights shares the compilations of the jitted functions.
    return MetricWeights(
        joint_logits=jnp.asarray(joint_logits, float),
        frame_logits=jnp.zeros(window, float),
        momentum_logits=jnp.full(2, level, float),
        momentum_scale=jnp.ones(2, float) if momentum_scale is None else jnp.asarray(momentum_scale, float),
        velocity_logit=jnp.asarray(-np.inf if velocity is None else np.log(velocity), float),
        velocity_joint_logits=None if velocity is None else jnp.asarray(joint_logits, float),
        velocity_scale=jnp.asarray(velocity_scale, float),
    )


class FittingProblem(eqx.Module):
    """The data a metric is fitted on: clips' joint positions, and candidate transitions with their costs.

    Windows follow `TransitionDatabase` (window `w` covers frames `start[w] .. start[w] + window - 1` of the
    concatenated clips). Candidate `c` leaves window `source[c]` for window `target[c]`; only candidates
    compete in the soft selection, so the metric is evaluated at `n` pairs, not at all `windows²`.

    **Fields:**

    - `positions`: joint positions of the concatenated clips, `(frames, joints, 3)`, metres.
    - `start`: first frame of each window, `(windows,)`.
    - `source`, `target`: the windows each candidate leaves and arrives on, `(n,)`.
    - `linear`, `angular`: the weight-free momentum distances of the candidates, `(n,)`.
    - `cost`: the total cost of each candidate (`TransitionCost.total`), `(n,)`.
    - `window`: frames per window (static).
    """

    positions: Float[Array, "frames joints 3"]
    start: Int[Array, " windows"]
    source: Int[Array, " n"]
    target: Int[Array, " n"]
    linear: Float[Array, " n"]
    angular: Float[Array, " n"]
    cost: Float[Array, " n"]
    window: int = eqx.field(static=True)

    def __check_init__(self):
        n = self.source.shape
        for name in ("target", "linear", "angular", "cost"):
            if getattr(self, name).shape != n:
                raise ValueError(
                    f"FittingProblem: `{name}` must have the shape {n} of `source`, got {getattr(self, name).shape}"
                )
        if self.positions.ndim != 3 or self.positions.shape[-1] != 3:
            raise ValueError(
                f"FittingProblem: `positions` must be (frames, joints, 3), got {self.positions.shape}"
            )


def fitting_problem(
    positions: Float[Array, "frames joints 3"],
    database: TransitionDatabase,
    pairs: tuple[Int[np.ndarray, " n"], Int[np.ndarray, " n"]],
    cost: Float[ArrayLike, " n"],
) -> FittingProblem:
    """A `FittingProblem` from a database, its clips' joint positions and costed candidate transitions.

    **Arguments:**

    - `positions`: joint positions of the concatenated clips (`forward_kinematics`), metres, on the joints to
        weight.
    - `database`: their `TransitionDatabase` (its windows and momentum distances are used).
    - `pairs`: `(i, j)`, the windows each candidate leaves and arrives on (the valid ones of
        `candidate_costs`).
    - `cost`: their total costs (`TransitionCost.total`).

    **Returns:**

    The `FittingProblem`.
    """
    if positions.shape[0] != sum(database.clip_frames):
        raise ValueError(
            f"positions have {positions.shape[0]} frames, the database {sum(database.clip_frames)}"
        )
    i, j = (np.asarray(x).reshape(-1) for x in pairs)
    return FittingProblem(
        positions=jnp.asarray(positions),
        start=jnp.asarray(database.start),
        source=jnp.asarray(i),
        target=jnp.asarray(j),
        linear=jnp.asarray(np.asarray(database.linear)[i, j]),
        angular=jnp.asarray(np.asarray(database.angular)[i, j]),
        cost=jnp.asarray(cost),
        window=database.window,
    )


def _check_weights(weights: "MetricWeights", joints: int, window: int) -> None:
    if weights.joint_logits.shape != (joints,) or weights.frame_logits.shape != (window,):
        raise ValueError(
            f"weights are for {weights.joint_logits.shape[0]} joints and a window of {weights.frame_logits.shape[0]}"
            f" frames; the data has {joints} joints and a window of {window}"
        )


class _PairMoments(NamedTuple):
    """The weight-free parts of Kovar's point-cloud distance at a list of pairs (see `_point_cloud`)."""

    floor: Float[Array, "windows points 2"]  # each window's (x, z), centred on the window's own mean
    products: Float[Array, "n 3 points"]  # per pair: x x' + z z', x z' - z x', |p|²_xz + |q|²_xz + (y - y')²
    velocity: Float[Array, "n 3 vpoints"]  # the same products of the frame differences (no centring)


def _pair_moments(problem: "FittingProblem") -> _PairMoments:
    frames = problem.start[:, None] + jnp.arange(problem.window)[None, :]
    points = problem.positions[frames].reshape(frames.shape[0], -1, 3)
    # The distance does not change when a window moves on the floor; centring keeps the products small, so
    # that subtracting the weighted centroids later loses no precision.
    centre = jnp.mean(points, axis=1, keepdims=True) * jnp.array([1.0, 0.0, 1.0])[None, None, :]
    points = points - centre
    steps = problem.positions[frames[:, 1:]] - problem.positions[frames[:, :-1]]
    steps = steps.reshape(frames.shape[0], -1, 3)

    def products(p, q):
        x, y, z = p[..., 0], p[..., 1], p[..., 2]
        x2, y2, z2 = q[..., 0], q[..., 1], q[..., 2]
        return jnp.stack(
            [x * x2 + z * z2, x * z2 - z * x2, x**2 + z**2 + x2**2 + z2**2 + (y - y2) ** 2], axis=1
        )

    return _PairMoments(
        floor=points[..., ::2],
        products=products(points[problem.source], points[problem.target]),
        velocity=products(steps[problem.source], steps[problem.target]),
    )


def _point_cloud(
    moments: _PairMoments, problem: "FittingProblem", weights: "MetricWeights"
) -> Float[Array, " n"]:
    """Kovar's aligned point-cloud distance (root mean square, metres) of each candidate pair.

    The closed form of `point_cloud_distance` at a list of pairs: with weights `w` summing to one over the
    window's frames and joints, and each window centred on its weighted floor centroid, the best rotation
    about the vertical leaves `sum w (|p|² + |q|²)_xz + sum w (y_p - y_q)² - 2 sqrt(a² + b²)`, where
    `b = sum w (x_p x_q + z_p z_q)` and `a = sum w (x_p z_q - z_p x_q)`. Every sum is linear in `w`, so the
    per-point products are computed once per fit and each step is a few matrix-vector products. The
    velocity term (see `MetricWeights`) adds its own sums, uncentred, to `a`, `b` and the spread.
    """
    w = (weights.frame_weights[:, None] * weights.joint_weights[None, :]).reshape(-1)
    sums = moments.products @ w  # (n, 3)
    centroid = jnp.einsum("wpc,p->wc", moments.floor, w)
    ci, cj = centroid[problem.source], centroid[problem.target]
    steps = problem.window - 1
    u = jnp.broadcast_to(weights.velocity_joint_weights / max(steps, 1), (steps, w.size // problem.window))
    velocity = weights.velocity_weight * (moments.velocity @ u.reshape(-1))  # (n, 3); zero when switched off
    b = sums[:, 0] - jnp.sum(ci * cj, axis=-1) + velocity[:, 0]
    a = sums[:, 1] - (ci[:, 0] * cj[:, 1] - ci[:, 1] * cj[:, 0]) + velocity[:, 1]
    spread = sums[:, 2] - jnp.sum(ci**2 + cj**2, axis=-1) + velocity[:, 2]
    return safe_sqrt(spread - 2 * safe_sqrt(a**2 + b**2))


def metric_distance(weights: "MetricWeights", problem: FittingProblem) -> Float[Array, " n"]:
    """The weighted hybrid distance of each candidate transition of the problem.

    `point_cloud(joint_weights, frame_weights) + w_linear * linear + w_angular * angular`, the point cloud
    in metres (root mean square after Kovar's floor alignment) computed at the candidates only.

    **Arguments:**

    - `weights`: the metric's `MetricWeights`, sized to the problem's joints and window.
    - `problem`: a `FittingProblem`.

    **Returns:**

    Distances, `(n,)`.
    """
    return _metric_distance(weights, _pair_moments(problem), problem)


def _metric_distance(weights, moments, problem):
    _check_weights(weights, problem.positions.shape[1], problem.window)
    momentum = weights.momentum_weights
    return (
        _point_cloud(moments, problem, weights) + momentum[0] * problem.linear + momentum[1] * problem.angular
    )


def metric_matrix(
    weights: "MetricWeights", positions: Float[Array, "frames joints 3"], database: TransitionDatabase
) -> Float[Array, "w w"]:
    """The weighted hybrid distance between all windows of a database (the tiled kernel, no gradient needed).

    The same metric as `metric_distance`, from `point_cloud_distance` with the weights and the database's
    weight-free momentum distances.

    **Arguments:**

    - `weights`: the `MetricWeights`.
    - `positions`: the joint positions of the database's concatenated clips (`forward_kinematics`), on the
        joints the weights are for.
    - `database`: the `TransitionDatabase`.

    **Returns:**

    Distances, `(w, w)`.
    """
    _check_weights(weights, positions.shape[1], database.window)
    if positions.shape[0] != sum(database.clip_frames):
        raise ValueError(
            f"positions have {positions.shape[0]} frames, the database {sum(database.clip_frames)}"
        )
    level = weights.velocity_logit
    if isinstance(level, jax.core.Tracer) or np.isfinite(np.asarray(level)):
        kernel = _gram_metric_matrix
    else:
        kernel = _metric_matrix
    return kernel(weights, positions, database.start, database.linear, database.angular, database.window)


def _window_sum(gram: Float[Array, "t t"], start: Int[Array, " w"], weights: Float[Array, " k"]):
    """`S[i, j] = Σ_f weights[f] gram[start_i + f, start_j + f]`: frame-pair sums turned into window-pair sums."""

    def add(total, f):
        frames = start + f
        return total + weights[f] * gram[frames][:, frames], None

    zero = jnp.zeros((start.shape[0],) * 2, gram.dtype)
    return jax.lax.scan(add, zero, jnp.arange(weights.shape[0]))[0]


@functools.partial(jax.jit, static_argnames=("window",))
def _gram_metric_matrix(weights, positions, start, linear, angular, window):
    """The metric between all windows, velocity term included, from frame-by-frame Gram matrices.

    With window weights `w[f, j] = frame_weights[f] joint_weights[j]`, every sum of the closed form is
    `Σ_f frame_weights[f] G[s_i + f, s_j + f]` for a frame-pair Gram matrix `G` over the joints (one matrix
    product per term, `T² J`), then `window` shifted gathers (`N² k`): O(N² (J + k)), as the tiled kernel.
    """
    # Floor coordinates relative to the mean keep the products (and so the cancellations) small.
    p = positions - (jnp.mean(positions, axis=(0, 1)) * jnp.array([1.0, 0.0, 1.0]))[None, None, :]

    def moments(p, joint_weights, frame_weights, centred):
        x, y, z = p[..., 0], p[..., 1], p[..., 2]
        wx, wy, wz = (joint_weights[None, :] * c for c in (x, y, z))
        b = _window_sum(wx @ x.T + wz @ z.T, start, frame_weights)
        a = _window_sum(wx @ z.T - wz @ x.T, start, frame_weights)
        cross = _window_sum(wy @ y.T, start, frame_weights)
        own = jnp.sum(wx * x + wy * y + wz * z, axis=1)
        frames = start[:, None] + jnp.arange(frame_weights.shape[0])[None, :]
        own = own[frames] @ frame_weights
        spread = own[:, None] + own[None, :] - 2 * cross
        if centred:
            cx, cz = (jnp.sum(c, axis=1)[frames] @ frame_weights for c in (wx, wz))
            b = b - (cx[:, None] * cx[None, :] + cz[:, None] * cz[None, :])
            a = a - (cx[:, None] * cz[None, :] - cz[:, None] * cx[None, :])
            spread = spread - (cx**2 + cz**2)[:, None] - (cx**2 + cz**2)[None, :]
        return a, b, spread

    a, b, spread = moments(p, weights.joint_weights, weights.frame_weights, True)
    if window > 1:
        steps = jnp.concatenate([p[1:] - p[:-1], jnp.zeros_like(p[:1])])
        uniform = jnp.full(window - 1, 1.0 / (window - 1), p.dtype)
        va, vb, vs = moments(steps, weights.velocity_joint_weights, uniform, False)
        mu = weights.velocity_weight
        a, b, spread = a + mu * va, b + mu * vb, spread + mu * vs
    momentum = weights.momentum_weights
    linear, angular = (jnp.where(jnp.isfinite(x), x, 0.0) for x in (linear, angular))
    distance = safe_sqrt(spread - 2 * safe_sqrt(a**2 + b**2))
    return distance + momentum[0] * linear + momentum[1] * angular


@functools.partial(jax.jit, static_argnames=("window",))
def _metric_matrix(weights, positions, start, linear, angular, window):
    d = point_cloud_distance(
        positions,
        window=window,
        joint_weights=weights.joint_weights,
        frame_weights=weights.frame_weights,
        dtype=positions.dtype,
    )
    momentum = weights.momentum_weights
    # Excluded pairs may hold +inf; a zero there keeps 0 * inf out (where a momentum term is switched off).
    linear, angular = (jnp.where(jnp.isfinite(x), x, 0.0) for x in (linear, angular))
    return safe_sqrt(d[start][:, start]) + momentum[0] * linear + momentum[1] * angular

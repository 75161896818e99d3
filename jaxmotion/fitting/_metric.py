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

    The point cloud's weight of joint `j` at window frame `f` (`cell_weights`, `(window, joints)`, summing to
    one) is by default separable, `frame_weights[f] joint_weights[j]` (rank one). Two richer options:

    - low rank (`rank_logits` and the two `rank_*_logits`): `Σ_r π_r a_r[f] b_r[j]`, with `π =
        softmax(rank_logits)` over `rank` components, component 0 the separable `(frame_weights,
        joint_weights)` and components `1 .. rank-1` softmaxes of the rows of `rank_frame_logits` and
        `rank_joint_logits`. Every component is separable, so the all-pairs kernel stays O(N² (J + k)) per
        component (`metric_matrix`).
    - full (`cell_logits`, `(window, joints)`): a softmax over all cells, no structure (`joint_logits` and
        `frame_logits` are then unused). The all-pairs kernel treats it as `window` separable components.

    **Fields:**

    - `joint_logits`: `(joints,)`.
    - `frame_logits`: `(window,)`.
    - `momentum_logits`: `(2,)`, linear then angular.
    - `momentum_scale`: `(2,)` positive, not fitted.
    - `velocity_logit`: scalar (default `-inf`: no velocity term).
    - `velocity_joint_logits`: `(joints,)`, or `None` (default) for the point cloud's joint weights.
    - `velocity_scale`: scalar positive, not fitted (s² per frame², converts the velocities' squared
        distances to the point cloud's units).
    - `rank_logits`: `(rank,)` logits of the low-rank components' shares, or `None` (default: rank one).
    - `rank_frame_logits`, `rank_joint_logits`: `(rank - 1, window)` and `(rank - 1, joints)`, the
        components beyond the separable one (both given with `rank_logits`, or all three `None`).
    - `cell_logits`: `(window, joints)`, the full per-joint, per-frame weight, or `None` (default).
    - `blend_logits`: `(lengths,)`, or `None` (default). Not part of the distance: the logits of a choice of
        blend length among a `FittingProblem`'s `blend_lengths`, fitted with the metric (the loss is then the
        expected cost of the selected transitions under `softmax(blend_logits)`, a mixture of the lengths'
        costs; `FittingProblem.blend_length` reads the chosen one).
    """

    joint_logits: Float[Array, " joints"]
    frame_logits: Float[Array, " window"]
    momentum_logits: Float[Array, "2"]
    momentum_scale: Float[Array, "2"]
    velocity_logit: Float[Array, ""] = eqx.field(default_factory=_off)
    velocity_joint_logits: Float[Array, " joints"] | None = None
    velocity_scale: Float[Array, ""] = eqx.field(default_factory=_one)
    rank_logits: Float[Array, " rank"] | None = None
    rank_frame_logits: Float[Array, "extra window"] | None = None
    rank_joint_logits: Float[Array, "extra joints"] | None = None
    cell_logits: Float[Array, "window joints"] | None = None
    blend_logits: Float[Array, " lengths"] | None = None

    def __check_init__(self):
        window, joints = self.frame_logits.shape[0], self.joint_logits.shape[0]
        low_rank = (self.rank_logits, self.rank_frame_logits, self.rank_joint_logits)
        if any(x is None for x in low_rank) and not all(x is None for x in low_rank):
            raise ValueError("rank_logits, rank_frame_logits and rank_joint_logits go together (all or none)")
        if self.rank_logits is not None:
            rank = self.rank_logits.shape[0] if self.rank_logits.ndim == 1 else -1
            if rank < 1:
                raise ValueError(
                    f"rank_logits must be a non-empty vector, got shape {self.rank_logits.shape}"
                )
            for name, size in (("rank_frame_logits", window), ("rank_joint_logits", joints)):
                if getattr(self, name).shape != (rank - 1, size):
                    raise ValueError(
                        f"{name} must have shape {(rank - 1, size)} (rank - 1 components), got "
                        f"{getattr(self, name).shape}"
                    )
            if self.cell_logits is not None:
                raise ValueError("give either the low-rank logits or cell_logits, not both")
        if self.cell_logits is not None and self.cell_logits.shape != (window, joints):
            raise ValueError(f"cell_logits must have shape {(window, joints)}, got {self.cell_logits.shape}")
        if self.blend_logits is not None and self.blend_logits.ndim != 1:
            raise ValueError(f"blend_logits must be a vector, got shape {self.blend_logits.shape}")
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

    @property
    def rank(self) -> int:
        """Separable components of `cell_weights` (the window for the full weight)."""
        if self.cell_logits is not None:
            return self.frame_logits.shape[0]
        return 1 if self.rank_logits is None else self.rank_logits.shape[0]

    @property
    def components(self) -> tuple[Float[Array, "rank window"], Float[Array, "rank joints"]]:
        """`(u, v)` with `cell_weights = Σ_r u[r] ⊗ v[r]` (the components' shares are folded into `u`)."""
        if self.cell_logits is not None:
            return jnp.eye(self.frame_logits.shape[0], dtype=self.cell_logits.dtype), self.cell_weights
        u, v = self.frame_weights[None, :], self.joint_weights[None, :]
        if self.rank_logits is None:
            return u, v
        u = jnp.concatenate([u, jax.nn.softmax(self.rank_frame_logits, axis=1)])
        v = jnp.concatenate([v, jax.nn.softmax(self.rank_joint_logits, axis=1)])
        return jax.nn.softmax(self.rank_logits)[:, None] * u, v

    @property
    def cell_weights(self) -> Float[Array, "window joints"]:
        """The point cloud's weight of each joint at each window frame, `(window, joints)`, summing to one."""
        if self.cell_logits is not None:
            return jax.nn.softmax(self.cell_logits.reshape(-1)).reshape(self.cell_logits.shape)
        u, v = self.components
        return jnp.einsum("rf,rj->fj", u, v)


def uniform_weights(
    joints: int,
    window: int,
    *,
    momentum_scale: Float[Array, "2"] | None = None,
    momentum: float | None = None,
    active: Bool[Array, " joints"] | None = None,
    velocity: float | None = None,
    velocity_scale: float | Float[Array, ""] = 1.0,
    rank: int = 1,
    cells: bool = False,
    blends: int | None = None,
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
    - `rank`: components of the low-rank per-joint, per-frame weight (see `MetricWeights`); above one, the
        extra components start uniform too (equal logits: a fit's starting noise tells them apart).
    - `cells`: give the full per-joint, per-frame weight (`cell_logits`) instead (with `rank` one).
    - `blends`: the number of blend lengths to choose among (`blend_logits`, equal: an even mixture);
        `None` (default) for none.

    **Returns:**

    A `MetricWeights`.
    """
    if not isinstance(rank, int) or rank < 1:
        raise ValueError(f"rank must be a positive int, got {rank!r}")
    if cells and rank != 1:
        raise ValueError(f"cells: the full weight has no rank to give, got rank={rank}")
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
        rank_logits=None if rank == 1 else jnp.zeros(rank, float),
        rank_frame_logits=None if rank == 1 else jnp.zeros((rank - 1, window), float),
        rank_joint_logits=None if rank == 1 else jnp.asarray(np.tile(joint_logits, (rank - 1, 1)), float),
        cell_logits=jnp.asarray(np.tile(joint_logits, (window, 1)), float) if cells else None,
        blend_logits=None if blends is None else jnp.zeros(blends, float),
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
    - `blend_cost`: `(lengths, n)`, each candidate's total cost blended over each of `blend_lengths`
        frames (`candidate_costs(blend=...)`), or `None` (default): what a fit of `blend_logits` chooses
        among.
    - `blend_lengths`: the lengths, frames (static), with `blend_cost`.
    """

    positions: Float[Array, "frames joints 3"]
    start: Int[Array, " windows"]
    source: Int[Array, " n"]
    target: Int[Array, " n"]
    linear: Float[Array, " n"]
    angular: Float[Array, " n"]
    cost: Float[Array, " n"]
    window: int = eqx.field(static=True)
    blend_cost: Float[Array, "lengths n"] | None = None
    blend_lengths: tuple[int, ...] | None = eqx.field(static=True, default=None)

    def __check_init__(self):
        n = self.source.shape
        if (self.blend_cost is None) != (self.blend_lengths is None):
            raise ValueError("FittingProblem: `blend_cost` and `blend_lengths` go together")
        if self.blend_cost is not None and self.blend_cost.shape != (len(self.blend_lengths), *n):
            raise ValueError(
                f"FittingProblem: `blend_cost` must have shape {(len(self.blend_lengths), *n)} (lengths, n), "
                f"got {self.blend_cost.shape}"
            )
        for name in ("target", "linear", "angular", "cost"):
            if getattr(self, name).shape != n:
                raise ValueError(
                    f"FittingProblem: `{name}` must have the shape {n} of `source`, got {getattr(self, name).shape}"
                )
        if self.positions.ndim != 3 or self.positions.shape[-1] != 3:
            raise ValueError(
                f"FittingProblem: `positions` must be (frames, joints, 3), got {self.positions.shape}"
            )

    def blend_length(self, weights: "MetricWeights") -> int:
        """The blend length a fit chose: the most likely of `blend_lengths` under `weights.blend_logits`."""
        if weights.blend_logits is None or self.blend_lengths is None:
            raise ValueError("blend_length: needs weights with blend_logits and a problem with blend_lengths")
        return self.blend_lengths[int(np.argmax(np.asarray(weights.blend_logits)))]

    def candidate_cost(self, weights: "MetricWeights") -> Float[Array, " n"]:
        """The candidates' costs the loss uses: `cost`, or the mixture of `blend_cost` under `blend_logits`."""
        if weights.blend_logits is None:
            return self.cost
        if self.blend_cost is None or weights.blend_logits.shape != (self.blend_cost.shape[0],):
            raise ValueError(
                f"blend_logits {weights.blend_logits.shape} need a problem with a `blend_cost` of as many "
                f"lengths, got {None if self.blend_cost is None else self.blend_cost.shape}"
            )
        return jax.nn.softmax(weights.blend_logits) @ self.blend_cost


def fitting_problem(
    positions: Float[Array, "frames joints 3"],
    database: TransitionDatabase,
    pairs: tuple[Int[np.ndarray, " n"], Int[np.ndarray, " n"]],
    cost: Float[ArrayLike, " n"],
    *,
    blend_costs: dict[int, Float[ArrayLike, " n"]] | None = None,
) -> FittingProblem:
    """A `FittingProblem` from a database, its clips' joint positions and costed candidate transitions.

    **Arguments:**

    - `positions`: joint positions of the concatenated clips (`forward_kinematics`), metres, on the joints to
        weight.
    - `database`: their `TransitionDatabase` (its windows and momentum distances are used).
    - `pairs`: `(i, j)`, the windows each candidate leaves and arrives on (the valid ones of
        `candidate_costs`).
    - `cost`: their total costs (`TransitionCost.total`).
    - `blend_costs`: blend length (frames) to the candidates' total costs at that length, for a fit of the
        blend length (see `FittingProblem`); default none.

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
        blend_cost=None if blend_costs is None else jnp.stack([jnp.asarray(c) for c in blend_costs.values()]),
        blend_lengths=None if blend_costs is None else tuple(int(k) for k in blend_costs),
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
    # The same products of the frame differences (no centring), averaged over the window's differences: the
    # velocity term's frame weights are uniform, so only its joint weights are left to apply.
    velocity: Float[Array, "n 3 joints"]


def _pair_moments(problem: "FittingProblem") -> _PairMoments:
    frames = problem.start[:, None] + jnp.arange(problem.window)[None, :]
    points = problem.positions[frames].reshape(frames.shape[0], -1, 3)
    # The distance does not change when a window moves on the floor; centring keeps the products small, so
    # that subtracting the weighted centroids later loses no precision.
    centre = jnp.mean(points, axis=1, keepdims=True) * jnp.array([1.0, 0.0, 1.0])[None, None, :]
    points = points - centre
    steps = problem.positions[frames[:, 1:]] - problem.positions[frames[:, :-1]]

    def products(p, q):
        x, y, z = p[..., 0], p[..., 1], p[..., 2]
        x2, y2, z2 = q[..., 0], q[..., 1], q[..., 2]
        return jnp.stack(
            [x * x2 + z * z2, x * z2 - z * x2, x**2 + z**2 + x2**2 + z2**2 + (y - y2) ** 2], axis=1
        )

    return _PairMoments(
        floor=points[..., ::2],
        products=products(points[problem.source], points[problem.target]),
        # (n, 3, window - 1, joints) averaged over the differences (none for a window of one frame).
        velocity=jnp.mean(products(steps[problem.source], steps[problem.target]), axis=2)
        if problem.window > 1
        else jnp.zeros((problem.source.shape[0], 3, problem.positions.shape[1]), problem.positions.dtype),
    )


def _point_cloud(
    moments: _PairMoments, problem: "FittingProblem", weights: "MetricWeights"
) -> Float[Array, " n"]:
    """Kovar's aligned point-cloud distance (root mean square, metres) of each candidate pair.

    The closed form of `point_cloud_distance` at a list of pairs: with weights `w` summing to one over the
    window's frames and joints, and each window centred on its weighted floor centroid, the best rotation
    about the vertical leaves `sum w (|p|² + |q|²)_xz + sum w (y_p - y_q)² - 2 sqrt(a² + b²)`, where
    `b = sum w (x_p x_q + z_p z_q)` and `a = sum w (x_p z_q - z_p x_q)`. Every sum is linear in `w`, so the
    per-point products are computed once per fit and each step is a few matrix-vector products, whatever
    the structure of `w` (`cell_weights`: separable, low rank or full). The velocity term (see `MetricWeights`) adds its own sums, uncentred, to `a`, `b` and the spread.
    """
    w = weights.cell_weights.reshape(-1)
    sums = moments.products @ w  # (n, 3)
    centroid = jnp.einsum("wpc,p->wc", moments.floor, w)
    ci, cj = centroid[problem.source], centroid[problem.target]
    velocity = weights.velocity_weight * (
        moments.velocity @ weights.velocity_joint_weights
    )  # (n, 3); 0 if off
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
    if weights.rank > 1 or isinstance(level, jax.core.Tracer) or np.isfinite(np.asarray(level)):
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

    With window weights `w[f, j] = u[f] v[j]`, every sum of the closed form is `Σ_f u[f] G[s_i + f, s_j + f]`
    for a frame-pair Gram matrix `G` over the joints weighted by `v` (one matrix product per term, `T² J`),
    then `window` shifted gathers (`N² k`): O(N² (J + k)), as the tiled kernel. A weight of several separable
    components (`MetricWeights.components`) sums the components' terms (all linear in `w`) before the
    centroids' products are taken off: O(rank N² (J + k)).
    """
    # Floor coordinates relative to the mean keep the products (and so the cancellations) small.
    p = positions - (jnp.mean(positions, axis=(0, 1)) * jnp.array([1.0, 0.0, 1.0]))[None, None, :]

    def moments(p, frame_weights, joint_weights, centred):
        a = b = spread = cx = cz = 0.0
        x, y, z = p[..., 0], p[..., 1], p[..., 2]
        # One separable component at a time: every sum is linear in the weight.
        for u, v in zip(frame_weights, joint_weights, strict=True):
            wx, wy, wz = (v[None, :] * c for c in (x, y, z))
            b = b + _window_sum(wx @ x.T + wz @ z.T, start, u)
            a = a + _window_sum(wx @ z.T - wz @ x.T, start, u)
            cross = _window_sum(wy @ y.T, start, u)
            own = jnp.sum(wx * x + wy * y + wz * z, axis=1)
            frames = start[:, None] + jnp.arange(u.shape[0])[None, :]
            own = own[frames] @ u
            spread = spread + own[:, None] + own[None, :] - 2 * cross
            if centred:
                cx = cx + jnp.sum(wx, axis=1)[frames] @ u
                cz = cz + jnp.sum(wz, axis=1)[frames] @ u
        if centred:
            b = b - (cx[:, None] * cx[None, :] + cz[:, None] * cz[None, :])
            a = a - (cx[:, None] * cz[None, :] - cz[:, None] * cx[None, :])
            spread = spread - (cx**2 + cz**2)[:, None] - (cx**2 + cz**2)[None, :]
        return a, b, spread

    a, b, spread = moments(p, *weights.components, True)
    if window > 1:
        steps = jnp.concatenate([p[1:] - p[:-1], jnp.zeros_like(p[:1])])
        uniform = jnp.full((1, window - 1), 1.0 / (window - 1), p.dtype)
        va, vb, vs = moments(steps, uniform, weights.velocity_joint_weights[None, :], False)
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

"""Kovar, Gleicher and Pighin's path synthesis (2002, section 5): branch and bound over motion-graph walks.

The error of a walk against a floor path is Kovar's integrated distance

    f(w) = Σ_i ‖P(s_i) − r_i‖²

over the walk's frames `i`: `r_i` is the root's floor projection `(x, z)` as `synthesize` plays it, `s_i` the
arc length the root has travelled, `P(s)` the path's point at arc length `s`. Frames after the root has
covered the path are not counted. A search from a state of the walk (node, floor transform, arc length)
considers every continuation of at least `horizon` frames (or that covers the path) and finds the one of least
error over its first `horizon` frames: depth first, best child first, and a partial walk is pruned as soon as
the error it has accumulated reaches that of the best complete one found (the error of a partial walk bounds
that of all its extensions from below, as the terms are non-negative). `follow_path` keeps the first `keep`
frames of the best walk and searches again from there.

The candidates are scored in batches by one jitted function: each edge's root trajectory is tabulated once,
in the floor frame of the transform before the edge (its blend, then its destination node), so that scoring
an edge from a state is a rigid motion of that table, a cumulative arc length and an interpolation on the
path.
"""

import operator
from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse
import scipy.sparse.csgraph
from jaxtyping import ArrayLike, Float, Int

from ._alignment import Alignment
from ._clips import concatenate
from ._graph import MotionGraph
from ._misc import HORIZONTAL, namespace, out_edges, safe_sqrt
from ._motion import Motion
from ._sparse_transitions import TransitionSet
from ._synthesis import Walk, _check_walk_graph, ease_weights
from ._transitions import TransitionDatabase


def floor_points(t: Alignment, xz: Float[ArrayLike, "*b n 2"]) -> Float[ArrayLike, "*b n 2"]:
    """Floor points `(x, z)` moved by `t` (an `Alignment` of the points' batch shape `*b`).

    **Arguments:**

    - `t`: the floor motion(s), one per row of points.
    - `xz`: `(*b, n, 2)` points `(x, z)`.

    **Returns:**

    The moved points, `(*b, n, 2)`.
    """
    xp = namespace(t.theta, xz)
    points = xp.stack([xz[..., 0], xp.zeros_like(xz[..., 0]), xz[..., 1]], axis=-1)
    return t[..., None].apply(points)[..., HORIZONTAL]


class EdgeTrajectories(eqx.Module):
    """Root floor trajectory of every edge of a motion graph, in the floor frame before the edge.

    **Fields:**

    - `points`: `(edges, frames, 2)`, the `(x, z)` root positions played by each edge (a transition's blended
        window, then the destination node's frames), zero-padded to the longest edge.
    - `count`: frames of each edge.
    - `transform`: the floor motion (an `Alignment` of shape `(edges,)`) each edge composes onto the walk's
        (its transition's alignment; the identity for a continuation).
    - `start_points`: `(nodes, frames, 2)` and `start_count`: each node's own frames (a walk's first node).
    - `arc`: the arc length each edge's root travels, from the source node's last frame on (exact in any
        walk, since an edge always follows its source node).
    """

    points: Float[ArrayLike, "e l 2"]
    count: Int[ArrayLike, " e"]
    transform: Alignment
    start_points: Float[ArrayLike, "v m 2"]
    start_count: Int[ArrayLike, " v"]
    arc: Float[ArrayLike, " e"]

    def __check_init__(self):
        if self.points.shape[:1] != self.count.shape or self.transform.shape != self.count.shape:
            raise ValueError("EdgeTrajectories: `points`, `count` and `transform` disagree on the edges")


def edge_trajectories(
    graph: MotionGraph, database: TransitionDatabase | TransitionSet, motion: Motion
) -> EdgeTrajectories:
    """Tabulate the root floor trajectory each edge of `graph` plays (as `synthesize` plays it).

    **Arguments:**

    - `graph`: the motion graph.
    - `database`: the database it was built on (windows' first frames and alignments).
    - `motion`: the database's clips, concatenated.

    **Returns:**

    The `EdgeTrajectories`.
    """

    if motion.num_frames != sum(database.clip_frames):
        raise ValueError(
            f"edge_trajectories: the motion has {motion.num_frames} frames, the database {sum(database.clip_frames)}"
        )
    if graph.clip_frames != database.clip_frames or graph.window != database.window:
        raise ValueError("edge_trajectories: `graph` was not built on `database`")
    k = database.window
    node_frames = graph.node_stop - graph.node_start
    transition = np.asarray(graph.edge_transition)
    if np.any(transition & (graph.edge_pair[:, 0] < 0)):
        raise ValueError("edge_trajectories: a transition edge has no database windows")
    blend = np.where(transition, k, 0)
    count = blend + node_frames[graph.edge_dst]
    length = int(count.max()) if count.size else 1
    slot = np.arange(length)
    # Per slot: the frame of A, the frame of B and the weight of A. Blended slots play A's window against
    # B's moved by the alignment; node slots play the destination's frames (weight 0 on A, B = the frame).
    start = np.asarray(database.start)
    i, j = (np.where(transition, graph.edge_pair[:, c], 0) for c in (0, 1))
    in_blend = slot[None] < blend[:, None]
    node_frame = graph.node_start[graph.edge_dst][:, None] + slot[None] - blend[:, None]
    frame_a = np.where(in_blend, start[i][:, None] + slot[None], 0)
    frame_b = np.where(in_blend, start[j][:, None] + slot[None], node_frame)
    frame_b = np.clip(np.where(slot[None] < count[:, None], frame_b, 0), 0, motion.num_frames - 1)
    alpha = np.asarray(ease_weights(k))
    weight = np.where(in_blend, alpha[np.minimum(slot, k - 1)][None], 0.0)

    def scatter(x):  # the transitions' alignments, zeros (the identity) for continuations
        out = np.zeros(i.shape, np.asarray(x).dtype)
        out[transition] = np.asarray(x)
        return out

    relative = jax.tree.map(scatter, database.pair_alignments()[i[transition], j[transition]])
    root = jnp.asarray(motion.root_translation)[:, jnp.array(HORIZONTAL)]
    before = root[np.maximum(graph.node_stop[graph.edge_src] - 1, 0)]
    points, transform, arc = _tabulate(
        root, before, frame_a, frame_b, weight, relative, slot[None] < count[:, None]
    )
    width = int(node_frames.max()) if node_frames.size else 1
    own = graph.node_start[:, None] + np.arange(width)[None]
    inside = np.arange(width)[None] < node_frames[:, None]
    start_points = jnp.where(inside[..., None], root[np.clip(own, 0, motion.num_frames - 1)], 0.0)
    return EdgeTrajectories(
        points=points,
        count=jnp.asarray(count),
        transform=transform,
        start_points=start_points,
        start_count=jnp.asarray(node_frames),
        arc=arc,
    )


@jax.jit
def _tabulate(root, before, frame_a, frame_b, weight, relative: Alignment, valid):
    relative = jax.tree.map(lambda x: jnp.asarray(x, dtype=root.dtype), relative)
    b = floor_points(relative, root[frame_b])
    w = jnp.asarray(weight, dtype=root.dtype)[..., None]
    points = jnp.where(valid[..., None], w * root[frame_a] + (1 - w) * b, 0.0)
    prev = jnp.concatenate([before[:, None], points[:, :-1]], axis=1)
    sq = jnp.where(valid, jnp.sum((points - prev) ** 2, axis=-1), 0.0)
    arc = jnp.sum(safe_sqrt(sq), axis=1)
    return points, relative, arc


class _Path(eqx.Module):
    points: Float[ArrayLike, "p 2"]
    arc: Float[ArrayLike, " p"]

    @property
    def length(self):
        return self.arc[-1]

    def at(self, s: Float[ArrayLike, "*b"]) -> Float[ArrayLike, "*b 2"]:
        s = jnp.clip(s, 0.0, self.arc[-1])
        return jnp.stack([jnp.interp(s, self.arc, self.points[:, c]) for c in (0, 1)], axis=-1)


def _as_path(path) -> _Path:
    path = np.asarray(path, dtype=np.float64)
    if path.ndim != 2 or path.shape[1] != 2 or path.shape[0] < 2:
        raise ValueError(f"`path` must have shape (p, 2) with p >= 2, got {path.shape}")
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])
    if arc[-1] <= 0:
        raise ValueError("`path` has zero length")
    return _Path(jnp.asarray(path), jnp.asarray(arc))


# A horizon that counts every frame of a walk.
_EVERY_FRAME = int(np.iinfo(np.int32).max)


class _State(eqx.Module):
    """A batch of partial walks: floor transform, last root point, arc length, error and frames so far."""

    transform: Alignment
    last: Float[ArrayLike, "b 2"]
    arc: Float[ArrayLike, " b"]
    error: Float[ArrayLike, " b"]
    frames: Int[ArrayLike, " b"]


def _score(path: _Path, points, count, state: _State, horizon) -> _State:
    """Play `points` (`count` valid rows each) from `state`; the error of the frames within the horizon."""
    xz = floor_points(state.transform, points)
    slot = jnp.arange(points.shape[1])
    valid = slot[None] < count[:, None]
    prev = jnp.concatenate([state.last[:, None], xz[:, :-1]], axis=1)
    diff = jnp.where(valid[..., None], xz - prev, 0.0)
    sq = jnp.sum(diff**2, axis=-1)
    # Guarded at a zero step (a standing root), so that gradients never see 1/0.
    step = safe_sqrt(sq)
    arc = state.arc[:, None] + jnp.cumsum(step, axis=1)
    counted = valid & (state.frames[:, None] + slot[None] < horizon) & (arc - step < path.length)
    error = jnp.sum(jnp.where(counted, jnp.sum((xz - path.at(arc)) ** 2, axis=-1), 0.0), axis=1)
    end = jnp.maximum(count - 1, 0)
    rows = jnp.arange(points.shape[0])
    return _State(
        transform=state.transform,
        last=jnp.where((count > 0)[:, None], xz[rows, end], state.last),
        arc=arc[rows, end],
        error=state.error + error,
        frames=state.frames + count,
    )


@jax.jit
def _extend(tables: EdgeTrajectories, path: _Path, state: _State, edges: Int[ArrayLike, " b"], horizon):
    """Each partial walk of `state` followed by one edge (a batch; jitted)."""
    moved = _score(path, tables.points[edges], tables.count[edges], state, horizon)
    return eqx.tree_at(lambda s: s.transform, moved, state.transform.compose(tables.transform[edges]))


@jax.jit
def _start_state(tables: EdgeTrajectories, path: _Path, start, transform: Alignment, horizon) -> _State:
    """The walk's first node played from the floor motion `transform` (a batch of one)."""
    first = tables.start_points[start][None]
    transform = jax.tree.map(lambda x: jnp.asarray(x, dtype=first.dtype)[None], transform)
    zero = _State(
        transform=transform,
        last=floor_points(transform, first[:, :1])[:, 0],
        arc=jnp.zeros(1, dtype=first.dtype),
        error=jnp.zeros(1, dtype=first.dtype),
        frames=jnp.zeros(1, dtype=jnp.int32),
    )
    return _score(path, first, tables.start_count[start][None], zero, horizon)


@jax.jit
def walk_error(
    tables: EdgeTrajectories,
    path: Float[ArrayLike, "p 2"],
    start: Int[ArrayLike, ""] | int,
    transform: Alignment,
    edges: Int[ArrayLike, "b n"],
    lengths: Int[ArrayLike, " b"],
    horizon: int | Int[ArrayLike, ""] = _EVERY_FRAME,
) -> tuple[Float[ArrayLike, " b"], Float[ArrayLike, " b"]]:
    """Kovar's path error of a batch of candidate walks from one start node (jitted, vmap-able).

    **Arguments:**

    - `tables`: from `edge_trajectories`.
    - `path`: `(p, 2)` floor points.
    - `start`: the walks' first node; `transform`: the floor motion placing it.
    - `edges`: `(b, n)` edges of each walk, the first `lengths[c]` of row `c` used.
    - `horizon`: frames counted (the start node's included).

    **Returns:**

    `(error, arc)`: each walk's `Σ ‖P(s_i) − r_i‖²` over its counted frames, and the arc length travelled.
    """
    arc = jnp.concatenate([jnp.zeros(1), jnp.cumsum(jnp.linalg.norm(jnp.diff(path, axis=0), axis=1))])
    path = jnp.asarray(path)
    line = _Path(path, arc)
    state = jax.tree.map(
        lambda x: jnp.broadcast_to(x, (edges.shape[0], *x.shape[1:])),
        _start_state(tables, line, start, transform, horizon),
    )

    def step(state, column):
        index, edge = column
        moved = _extend(tables, line, state, edge, horizon)
        used = index < lengths
        keep = lambda new, old: jnp.where(used.reshape((-1,) + (1,) * (new.ndim - 1)), new, old)
        return jax.tree.map(keep, moved, state), None

    state, _ = jax.lax.scan(step, state, (jnp.arange(edges.shape[1]), edges.T))
    return state.error, state.arc


class WalkSearch(eqx.Module):
    """The best continuation found by `search_walk`.

    **Fields:**

    - `edges`: its edges.
    - `error`: its path error over the horizon (from the search's state on).
    - `expansions`: partial walks expanded.
    - `optimal`: whether the search ran to the end (else it stopped at `max_expansions` with the best walk
        found so far).
    """

    edges: Int[np.ndarray, " n"]
    error: float
    expansions: int
    optimal: bool


class _Graph(eqx.Module):
    """A graph's out-edges per node as numpy, for the search's bookkeeping."""

    out: list
    dst: np.ndarray
    width: int

    def __init__(self, graph: MotionGraph):
        order, first = out_edges(graph.num_nodes, graph.edge_src)
        self.out = [order[first[v] : first[v + 1]] for v in range(graph.num_nodes)]
        self.dst = np.asarray(graph.edge_dst)
        self.width = max([o.size for o in self.out] + [1])


def _search(graph: _Graph, tables, path, node, state, horizon, max_expansions, batch) -> WalkSearch:
    """Depth-first branch and bound from one state (a batch of one) over walks of `horizon` more frames."""
    length = float(path.length)
    # Every partial walk is a row of these arrays; `parent` and `edge` spell out its edges. The stack holds
    # rows still to expand, the top expanded next. The jitted scorer always sees `size` rows (one compile).
    size = batch * graph.width
    capacity = 1 + max_expansions * graph.width
    # The row store is a `_State` of numpy buffers, `capacity` rows each; the start is row 0.
    store = jax.tree.map(lambda v: np.zeros((capacity, *np.shape(v)[1:]), np.asarray(v).dtype), state)
    for buffer, v in zip(jax.tree.leaves(store), jax.tree.leaves(state), strict=True):
        buffer[0] = np.asarray(v)[0]
    at, parent, via = np.zeros(capacity, np.int64), np.full(capacity, -1), np.full(capacity, -1)
    at[0], top, stack = node, 1, [0]
    best_error, best_row, expansions = np.inf, -1, 0
    while stack and expansions < max_expansions:
        popped = []
        while stack and len(popped) < batch:
            r = stack.pop()
            if store.error[r] < best_error:  # the bound: its extensions cannot do better
                popped.append(r)
        if not popped:
            break
        expansions += len(popped)
        edges = [graph.out[at[r]] for r in popped]
        parents = np.repeat(popped, [e.size for e in edges])
        edges = np.concatenate(edges)
        n = edges.size
        if n == 0:
            continue
        rows = np.concatenate([parents, np.zeros(size - n, np.int64)])
        child = _extend(
            tables,
            path,
            jax.tree.map(operator.itemgetter(rows), store),
            np.concatenate([edges, np.zeros(size - n, np.int64)]),
            horizon,
        )
        new = np.arange(top, top + n)
        for buffer, v in zip(jax.tree.leaves(store), jax.tree.leaves(child), strict=True):
            buffer[new] = np.asarray(v)[:n]
        at[new], parent[new], via[new], top = graph.dst[edges], parents, edges, top + n
        error = store.error[new]
        complete = (store.frames[new] >= horizon) | (store.arc[new] >= length)
        if np.any(complete):
            c = np.flatnonzero(complete)[np.argmin(error[complete])]
            if error[c] < best_error:
                best_error, best_row = float(error[c]), int(new[c])
        # Push the open children worst first, so that the best is expanded next (depth first, best child
        # first), which finds a good complete walk, and so a tight bound, early.
        open_ = np.flatnonzero(~complete & (error < best_error))
        stack.extend(new[open_[np.argsort(-error[open_], kind="stable")]].tolist())
    if best_row < 0:
        raise ValueError(
            f"search_walk: no walk of {horizon} frames from node {node} within {max_expansions} expansions"
            " (a dead end? prune the graph first, or raise `max_expansions`)"
        )
    edges, r = [], best_row
    while r > 0:
        edges.append(int(via[r]))
        r = int(parent[r])
    return WalkSearch(
        edges=np.asarray(edges[::-1], dtype=np.int64),
        error=best_error,
        expansions=expansions,
        optimal=not any(store.error[r] < best_error for r in stack),
    )


def search_walk(
    graph: MotionGraph,
    tables: EdgeTrajectories,
    path: Float[ArrayLike, "p 2"],
    *,
    node: int,
    transform: Alignment,
    last: Float[ArrayLike, "2"],
    arc: float = 0.0,
    horizon: int,
    max_expansions: int = 20_000,
    batch: int = 16,
) -> WalkSearch:
    """The continuation of least path error over `horizon` frames from a state of a walk (branch and bound).

    **Arguments:**

    - `graph`, `tables`: the motion graph and its `edge_trajectories`.
    - `path`: `(p, 2)` floor points `(x, z)`.
    - `node`: the node the walk has just played; `transform`: its floor motion; `last`: the root's last
        floor point; `arc`: the arc length travelled so far.
    - `horizon`: frames of the continuations compared (those that cover the path earlier end there).
    - `max_expansions`: stop after expanding this many partial walks (the result then says `optimal=False`).
    - `batch`: partial walks expanded per call of the jitted scorer.

    **Returns:**

    The `WalkSearch`.
    """
    if not isinstance(horizon, int) or horizon < 1:
        raise ValueError(f"search_walk: `horizon` must be a positive int, got {horizon!r}")
    if not 0 <= node < graph.num_nodes:
        raise ValueError(f"search_walk: `node` must be a node 0..{graph.num_nodes - 1}, got {node}")
    line = _as_path(path)
    dtype = tables.points.dtype
    state = _State(
        transform=jax.tree.map(lambda x: jnp.asarray(x, dtype=dtype)[None], transform),
        last=jnp.asarray(last, dtype=dtype)[None],
        arc=jnp.asarray([arc], dtype=dtype),
        error=jnp.zeros(1, dtype=dtype),
        frames=jnp.zeros(1, dtype=jnp.int32),
    )
    return _search(_Graph(graph), tables, line, node, state, horizon, max_expansions, batch)


class PathFollowing(eqx.Module):
    """A walk along a path from `branch_and_bound_walk`, and how its searches went.

    **Fields:**

    - `walk`: the `Walk`, its `transform` placing it on the path.
    - `error`: its path error `Σ ‖P(s_i) − r_i‖²` over all its frames (m²).
    - `searches`: searches run; `optimal`: how many of them ran to the end (the others stopped at
        `max_expansions`); `expansions`: partial walks expanded in all.
    """

    walk: Walk
    error: float
    searches: int
    optimal: int
    expansions: int


def place_on_path(
    graph: MotionGraph,
    database: TransitionDatabase | TransitionSet,
    motion: Motion,
    path: Float[np.ndarray, "p 2"],
    start: int,
) -> Alignment:
    """The floor motion that puts node `start`'s first frame on the path's first point, heading along the path
    (the heading of its clip over the next half second, or what is left of the clip).

    **Arguments:**

    - `graph`, `database`: the motion graph and its database.
    - `motion`: the database's clips, concatenated.
    - `path`: `(p, 2)` floor points `(x, z)`.
    - `start`: the walk's first node.

    **Returns:**

    The `Alignment` (numpy fields), a walk's `transform`.
    """
    path = np.asarray(path, dtype=np.float64)
    root = np.asarray(motion.root_translation, dtype=np.float64)[:, HORIZONTAL]
    clip_end = int(database.clip_offsets[graph.node_clip[start] + 1])
    first = int(graph.node_start[start])
    ahead = min(first + max(int(motion.frame_rate // 2), 1), clip_end - 1)
    dx, dz = root[ahead] - root[first]
    px, pz = path[1] - path[0]
    # On the floor, R_y(theta) turns a direction of angle atan2(z, x) by -theta.
    theta = np.asarray(np.arctan2(dz, dx) - np.arctan2(pz, px))
    turned = floor_points(Alignment(theta, np.zeros(()), np.zeros(())), root[first][None])[0]
    return Alignment(theta, *(np.asarray(v) for v in path[0] - turned))


def branch_and_bound_walk(
    graph: MotionGraph,
    database: TransitionDatabase | TransitionSet,
    motions: Sequence[Motion] | Motion,
    path: Float[np.ndarray, "p 2"],
    *,
    start: int = 0,
    horizon: int,
    keep: int,
    max_expansions: int = 20_000,
    max_steps: int = 100_000,
) -> PathFollowing:
    """Kovar's path synthesis: repeatedly the best walk of `horizon` frames, of which the first `keep` frames
    (whole edges, at least one) are kept, until the root has travelled the path's length.

    **Arguments:**

    - `graph`, `database`: the (pruned) motion graph and its database.
    - `motions`: the database's clips, in its order (or them already `concatenate`d).
    - `path`: `(p, 2)` floor points `(x, z)`, metres, `p >= 2`.
    - `start`: the first node, placed by `place_on_path`.
    - `horizon`: frames of the walks each search compares; `keep`: frames kept of each best walk.
    - `max_expansions`: per search (see `search_walk`).
    - `max_steps`: give up after this many edges (`ValueError`).

    **Returns:**

    The `PathFollowing`.
    """
    if not isinstance(keep, int) or not 1 <= keep:
        raise ValueError(f"follow_path: `keep` must be a positive int, got {keep!r}")
    if not isinstance(horizon, int) or horizon < 1:
        raise ValueError(f"follow_path: `horizon` must be a positive int, got {horizon!r}")
    _check_walk_graph(graph, start)
    motion = motions if isinstance(motions, Motion) else concatenate(motions)
    line = _as_path(path)
    path = np.asarray(line.points)
    tables = edge_trajectories(graph, database, motion)
    placed = place_on_path(graph, database, motion, path, start)
    everything = _EVERY_FRAME
    state = _start_state(tables, line, start, placed, everything)
    out = _Graph(graph)
    node, edges, searches, optimal, expansions = start, [], 0, 0, 0
    while float(state.arc[0]) < float(line.length):
        found = _search(out, tables, line, node, _restart(state), horizon, max_expansions, 16)
        searches, optimal, expansions = searches + 1, optimal + found.optimal, expansions + found.expansions
        played = 0
        for edge in found.edges.tolist():
            state = _extend(tables, line, state, jnp.asarray([edge]), everything)
            edges.append(edge)
            played += int(tables.count[edge])
            node = int(graph.edge_dst[edge])
            if played >= keep or float(state.arc[0]) >= float(line.length):
                break
        if len(edges) > max_steps:
            raise ValueError(f"follow_path: the path was not covered in {max_steps} edges")
    walk = Walk(start=start, edges=np.asarray(edges, dtype=np.int64), transform=placed)
    return PathFollowing(
        walk=walk, error=float(state.error[0]), searches=searches, optimal=optimal, expansions=expansions
    )


def _restart(state: _State) -> _State:
    """The state with its error and frame count zeroed: a search's horizon and bound start from there."""
    return eqx.tree_at(
        lambda s: (s.error, s.frames), state, (jnp.zeros_like(state.error), jnp.zeros_like(state.frames))
    )


class TurningLimits(eqx.Module):
    """How tightly walks of a motion graph can keep turning: the largest mean curvature over its cycles.

    A cycle played over and over is a rigid motion per lap; its heading turns by the sum `Θ` of its
    transitions' alignment angles while the root travels `L`, so `Θ / L` (rad/m) is the curvature it sustains.
    Positive `theta` turns the walker to its right (on the floor, from +x towards −z).

    **Fields:**

    - `right_curvature`, `left_curvature`: the largest sustained curvature to each side (rad/m, 0 if none).
    - `right_radius`, `left_radius`: their radii `1 / curvature` (m; `inf` if no cycle turns that way).
    """

    right_curvature: float
    left_curvature: float

    @property
    def right_radius(self) -> float:
        return 1 / self.right_curvature if self.right_curvature > 0 else float("inf")

    @property
    def left_radius(self) -> float:
        return 1 / self.left_curvature if self.left_curvature > 0 else float("inf")


def turning_limits(
    graph: MotionGraph, tables: EdgeTrajectories, *, tolerance: float = 1e-4, largest: float = 20.0
) -> TurningLimits:
    """The largest curvature each side that a cycle of the graph sustains (a maximum ratio cycle).

    A cycle with `Θ / L > λ` is a negative cycle under edge weights `λ L_e − Θ_e`; bisection on `λ` with
    scipy's Bellman-Ford, which raises on negative cycles.

    **Arguments:**

    - `graph`, `tables`: the motion graph and its `edge_trajectories`.
    - `tolerance`: of the bisection, rad/m.
    - `largest`: the bisection's upper end, rad/m.

    **Returns:**

    The `TurningLimits`.
    """
    length = np.asarray(tables.arc, dtype=np.float64)
    theta = np.asarray(tables.transform.theta, dtype=np.float64)
    src, dst, n = np.asarray(graph.edge_src), np.asarray(graph.edge_dst), graph.num_nodes

    def turns(weight: np.ndarray) -> bool:
        loop = src == dst
        if np.any(weight[loop] < 0):
            return True
        # The cheapest edge per node pair; a source node joined to every node finds cycles anywhere.
        u = np.concatenate([src[~loop], np.full(n, n)])
        v = np.concatenate([dst[~loop], np.arange(n)])
        w = np.concatenate([weight[~loop], np.ones(n)])
        order = np.lexsort((w, v, u))
        u, v, w = u[order], v[order], w[order]
        first = np.concatenate([[True], (u[1:] != u[:-1]) | (v[1:] != v[:-1])])
        # Explicit zeros would be dropped as non-edges; a tiny shift keeps them (far below the tolerance).
        w = np.where(w[first] == 0, 1e-300, w[first])
        matrix = scipy.sparse.csr_matrix((w, (u[first], v[first])), shape=(n + 1, n + 1))
        try:
            scipy.sparse.csgraph.bellman_ford(matrix, indices=n)
        except scipy.sparse.csgraph.NegativeCycleError:
            return True
        return False

    def largest_curvature(sign: float) -> float:
        if not turns(-sign * theta):
            return 0.0
        lo, hi = 0.0, largest
        while hi - lo > tolerance:
            mid = (lo + hi) / 2
            lo, hi = (mid, hi) if turns(mid * length - sign * theta) else (lo, mid)
        return lo

    return TurningLimits(right_curvature=largest_curvature(1.0), left_curvature=largest_curvature(-1.0))

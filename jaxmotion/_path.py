"""Path following (Kovar, Gleicher & Pighin 2002): a walk of a motion graph whose root follows a floor path.

Two searches: Kovar's branch and bound over walks of a fixed number of frames (`_path_search`, the default),
and a greedy one with a fixed look-ahead: at every node the first edge of the best continuation of `horizon`
edges is taken.
"""

from collections.abc import Sequence
from typing import Literal

import numpy as np
from jaxtyping import Float

from ._clips import concatenate
from ._graph import MotionGraph
from ._misc import HORIZONTAL, out_edges
from ._motion import Motion
from ._path_search import branch_and_bound_walk, place_on_path
from ._sparse_transitions import TransitionSet
from ._synthesis import Walk, _check_walk_graph, ease_weights
from ._transitions import TransitionDatabase


class _PathSearch:
    """Root floor trajectories of nodes and transitions, and the error of a walk against a path."""

    def __init__(self, graph, database, source, path):
        self.graph = graph
        # The root's floor position as a point at height 0: floor motions move it as they move the root.
        self.root = np.asarray(source.root_translation) * np.array([1.0, 0.0, 1.0])
        self.start = np.asarray(database.start)
        self.align = database.pair_alignments()
        self.alpha = np.asarray(ease_weights(database.window))
        self.k = database.window
        order, first = out_edges(graph.num_nodes, graph.edge_src)
        self.out = [order[first[v] : first[v + 1]] for v in range(graph.num_nodes)]
        self.path = path
        self.length = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])

    def target(self, s: np.ndarray) -> np.ndarray:
        s = np.clip(s, 0.0, self.length[-1])
        return np.stack(
            [np.interp(s, self.length, self.path[:, 0]), np.interp(s, self.length, self.path[:, 1])], -1
        )

    def step(self, transform, edge):
        """Floor positions played by following `edge` (its blend, then its destination node), new transform."""
        g = self.graph
        parts = []
        if g.edge_transition[edge]:
            i, j = g.edge_pair[edge]
            after = transform.compose(self.align[i, j])
            a = transform.apply(self.root[self.start[i] + np.arange(self.k)])[:, HORIZONTAL]
            b = after.apply(self.root[self.start[j] + np.arange(self.k)])[:, HORIZONTAL]
            parts.append(self.alpha[:, None] * a + (1 - self.alpha[:, None]) * b)
            transform = after
        v = g.edge_dst[edge]
        parts.append(transform.apply(self.root[g.node_start[v] : g.node_stop[v]])[:, HORIZONTAL])
        return np.concatenate(parts), transform

    def error(self, last, s, xz):
        """Squared distances to the path at equal arc length, and the arc length reached."""
        travelled = s + np.cumsum(np.linalg.norm(np.diff(np.concatenate([last[None], xz]), axis=0), axis=1))
        return np.sum((xz - self.target(travelled)) ** 2), travelled[-1]


def follow_path(
    graph: MotionGraph,
    database: TransitionDatabase | TransitionSet,
    motions: Sequence[Motion] | Motion,
    path: Float[np.ndarray, "p 2"],
    *,
    start: int = 0,
    method: Literal["branch_and_bound", "greedy"] = "branch_and_bound",
    horizon: int | None = None,
    keep: int | None = None,
    max_expansions: int = 20_000,
    max_steps: int = 10_000,
) -> Walk:
    """A walk whose root follows a path on the floor (Kovar et al.'s path synthesis).

    The walk is placed so that its start node begins at the path's first point heading along it
    (`place_on_path`); the error of a walk is Kovar's `Σ ‖P(s_i) − r_i‖²` between the root and the path point
    at the same arc length. It stops once the root has travelled the path's length.

    - `method="branch_and_bound"` (Kovar's): repeatedly the walk of `horizon` frames of least error (an exact
        branch and bound, `branch_and_bound_walk`), of which the first `keep` frames are kept.
    - `method="greedy"`: at every node, all continuations of `horizon` edges are scored by their mean squared
        error; the first edge of the best one is taken.

    **Arguments:**

    - `graph`: the (pruned) motion graph.
    - `database`, `motions`: as for `synthesize`.
    - `path`: `(p, 2)` floor points `(x, z)`, metres, `p >= 2`.
    - `start`: the first node.
    - `method`: the search.
    - `horizon`: frames compared per search (branch and bound; default 30), or edges looked ahead (greedy,
        which costs out-degree ** horizon per step; default 3).
    - `keep`: frames kept of each best walk (branch and bound only; default `horizon // 3`).
    - `max_expansions`: partial walks expanded per search at most (branch and bound only).
    - `max_steps`: give up after this many edges (`ValueError`).

    **Returns:**

    The `Walk`, its `transform` placing it on the path.
    """
    if method == "branch_and_bound":
        horizon = 30 if horizon is None else horizon
        keep = max(horizon // 3, 1) if keep is None and isinstance(horizon, int) else keep
        return branch_and_bound_walk(
            graph,
            database,
            motions,
            path,
            start=start,
            horizon=horizon,
            keep=keep,
            max_expansions=max_expansions,
            max_steps=max_steps,
        ).walk
    if method != "greedy":
        raise ValueError(f"follow_path: `method` must be 'branch_and_bound' or 'greedy', got {method!r}")
    if keep is not None:
        raise ValueError("follow_path: `keep` is for method='branch_and_bound' only")
    horizon = 3 if horizon is None else horizon
    path = np.asarray(path, dtype=np.float64)
    if path.ndim != 2 or path.shape[1] != 2 or path.shape[0] < 2:
        raise ValueError(f"follow_path: `path` must have shape (p, 2) with p >= 2, got {path.shape}")
    if not isinstance(horizon, int) or horizon < 1:
        raise ValueError(f"follow_path: `horizon` must be a positive int, got {horizon!r}")
    _check_walk_graph(graph, start)
    source = motions if isinstance(motions, Motion) else concatenate(motions)
    search = _PathSearch(graph, database, source, path)
    if search.length[-1] <= 0:
        raise ValueError("follow_path: `path` has zero length")
    placed = place_on_path(graph, database, source, path, start)

    transform = placed
    xz = transform.apply(search.root[graph.node_start[start] : graph.node_stop[start]])[:, HORIZONTAL]
    _, s = search.error(xz[0], 0.0, xz)
    last = xz[-1]
    node, edges = start, []
    while s < search.length[-1]:
        if len(edges) >= max_steps:
            raise ValueError(f"follow_path: the path was not covered in {max_steps} edges")
        choice = _best_first_edge(search, node, transform, last, s, horizon)
        xz, transform = search.step(transform, choice)
        _, s = search.error(last, s, xz)
        last = xz[-1]
        edges.append(choice)
        node = int(graph.edge_dst[choice])
    return Walk(start=start, edges=np.asarray(edges, dtype=np.int64), transform=placed)


def _best_first_edge(search: _PathSearch, node: int, transform, last, s: float, horizon: int) -> int:
    """The first edge of the continuation of `horizon` edges with the least mean squared path error."""
    best_error, best_edge = np.inf, -1
    # Depth-first over continuations; each entry: (node, transform, last point, arc length, error sum, frames,
    # first edge, depth).
    stack = [(node, transform, last, s, 0.0, 0, -1, 0)]
    while stack:
        v, t, p, arc, total, count, first, depth = stack.pop()
        if depth == horizon or (depth and arc >= search.length[-1]):
            if total / count < best_error:
                best_error, best_edge = total / count, first
            continue
        if search.out[v].size == 0:
            if depth:
                stack.append((v, t, p, arc, total, count, first, horizon))
            continue
        for edge in search.out[v].tolist():
            xz, after = search.step(t, edge)
            error, reached = search.error(p, arc, xz)
            stack.append(
                (
                    int(search.graph.edge_dst[edge]),
                    after,
                    xz[-1],
                    reached,
                    total + error,
                    count + xz.shape[0],
                    edge if depth == 0 else first,
                    depth + 1,
                )
            )
    if best_edge < 0:
        raise ValueError(f"follow_path: node {node} has no out-edge; prune the graph first")
    return best_edge

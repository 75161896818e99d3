"""Motion graphs (Kovar, Gleicher & Pighin 2002): clips cut at transitions, pruned, measured.

Nodes are pieces of clips: every clip is cut at each frame where a transition leaves it and each frame where
one arrives, and a node is the run of frames between two cuts. Edges are directed: a continuation joins
consecutive pieces of a clip, a transition joins the piece that ends just before the frame a transition leaves
to the piece that starts where it arrives (see `jaxmotion._transitions` for the frame convention). A walk
through the graph plays nodes and the blended transition windows between them.

The graph is combinatorial and small (hundreds to thousands of nodes), so it lives in numpy; the per-pair work
that precedes it (distances, minima, thresholds) is JAX.
"""

import equinox as eqx
import numpy as np
import scipy.sparse
import scipy.sparse.csgraph
from jaxtyping import ArrayLike, Bool, Float, Int

from ._misc import matrix_nonzero
from ._sparse_transitions import TransitionSet
from ._transitions import TransitionDatabase


class MotionGraph(eqx.Module):
    """A motion graph over the frames of a `TransitionDatabase`.

    **Fields:**

    - `node_clip`, `node_start`, `node_stop`: each node's clip and its frames `node_start .. node_stop - 1` in
        the concatenated frames.
    - `edge_src`, `edge_dst`: the nodes each directed edge joins.
    - `edge_transition`: whether each edge is a transition (else a continuation).
    - `edge_pair`: for a transition, the database windows `(i, j)` it blends (`-1` when not given); `(-1, -1)`
        for a continuation.
    - `edge_distance`: for a transition, its point-cloud distance (root-mean-square metres between the aligned
        windows); 0 for a continuation.
    - `clip_frames`, `window`: the database layout (static).
    """

    node_clip: Int[np.ndarray, " v"]
    node_start: Int[np.ndarray, " v"]
    node_stop: Int[np.ndarray, " v"]
    edge_src: Int[np.ndarray, " e"]
    edge_dst: Int[np.ndarray, " e"]
    edge_transition: Bool[np.ndarray, " e"]
    edge_pair: Int[np.ndarray, "e 2"]
    edge_distance: Float[np.ndarray, " e"]
    clip_frames: tuple[int, ...] = eqx.field(static=True)
    window: int = eqx.field(static=True)

    @property
    def num_nodes(self) -> int:
        return int(self.node_start.shape[0])

    @property
    def num_edges(self) -> int:
        return int(self.edge_src.shape[0])

    @property
    def num_transitions(self) -> int:
        return int(np.count_nonzero(self.edge_transition))

    @property
    def num_frames(self) -> int:
        """Frames held by the nodes (transition windows overlap them and are not counted again)."""
        return int(np.sum(self.node_stop - self.node_start))


class Pruning(eqx.Module):
    """What pruning a motion graph to its largest strongly connected component kept and lost.

    Counts `*_before` are of the full graph, `*_after` of the pruned one; `clip_frames_kept` is per clip.
    """

    components: int
    nodes_before: int
    nodes_after: int
    edges_before: int
    edges_after: int
    transitions_before: int
    transitions_after: int
    frames_before: int
    frames_after: int
    clip_frames_kept: Int[np.ndarray, " clips"]

    @property
    def frames_lost_fraction(self) -> float:
        return 1.0 - self.frames_after / max(self.frames_before, 1)


def graph_from_transitions(
    clip_frames: tuple[int, ...],
    window: int,
    leave: Int[np.ndarray, " t"],
    arrive: Int[np.ndarray, " t"],
    *,
    pairs: Int[np.ndarray, "t 2"] | None = None,
    distance: Float[np.ndarray, " t"] | None = None,
) -> MotionGraph:
    """Cut clips at transition frames and join the pieces.

    **Arguments:**

    - `clip_frames`: frames per clip, concatenated in this order.
    - `window`: frames per transition window.
    - `leave`: for each transition, the frame (concatenated) it leaves at: the previous node ends at `leave - 1`.
    - `arrive`: the frame it arrives at: the next node starts there.
    - `pairs`: the database windows of each transition (stored on the edges), default `-1`.
    - `distance`: each transition's distance (stored on the edges), default 0.

    **Returns:**

    The `MotionGraph`. Raises `ValueError` if a transition would leave at a clip's first frame or arrive at a
    clip's end (an empty node), or leaves and arrives at the same frame (a continuation).
    """
    offsets = np.concatenate([[0], np.cumsum(np.asarray(clip_frames, dtype=np.int64))])
    total = int(offsets[-1])
    leave = np.asarray(leave, dtype=np.int64).reshape(-1)
    arrive = np.asarray(arrive, dtype=np.int64).reshape(-1)
    if leave.shape != arrive.shape:
        raise ValueError(f"graph_from_transitions: `leave` {leave.shape} and `arrive` {arrive.shape} differ")
    t = leave.shape[0]
    pairs = np.full((t, 2), -1, dtype=np.int64) if pairs is None else np.asarray(pairs, dtype=np.int64)
    distance = np.zeros(t) if distance is None else np.asarray(distance, dtype=np.float64)
    if pairs.shape != (t, 2) or distance.shape != (t,):
        raise ValueError(f"graph_from_transitions: `pairs` must be ({t}, 2) and `distance` ({t},)")
    boundary = np.zeros(total + 1, dtype=bool)  # a lookup per frame: `np.isin` of every transition is slower
    boundary[offsets] = True
    for name, frames in (("leave", leave), ("arrive", arrive)):
        bad = boundary[np.clip(frames, 0, total)] | (frames < 0) | (frames > total)
        if np.any(bad):
            raise ValueError(
                f"graph_from_transitions: `{name}` frame {int(frames[bad][0])} is a clip boundary or outside the "
                f"{total} frames: the node before or after it would be empty"
            )
    if np.any(leave == arrive):
        raise ValueError(
            f"graph_from_transitions: a transition leaves and arrives at frame {int(leave[leave == arrive][0])}: "
            "that is a continuation"
        )
    # Cuts marked per frame, not sorted out of the transitions (`np.unique` and `np.searchsorted` of tens of
    # thousands of them took 9 of graph_from_transitions' 12 ms at 3856 windows): nodes start at the cuts,
    # and a transition leaves the node holding frame `leave - 1` for the one starting at `arrive`.
    cut = np.zeros(total, dtype=bool)
    cut[offsets[:-1]] = cut[leave] = cut[arrive] = True
    starts = np.flatnonzero(cut)
    node_of_frame = np.cumsum(cut) - 1
    node_clip = np.searchsorted(offsets, starts, side="right") - 1
    node_stop = np.append(starts[1:], total)
    inner = np.flatnonzero(~boundary[starts])
    src = np.concatenate([inner - 1, node_of_frame[leave - 1]])
    dst = np.concatenate([inner, node_of_frame[arrive]])
    return MotionGraph(
        node_clip=node_clip,
        node_start=starts,
        node_stop=node_stop,
        edge_src=src,
        edge_dst=dst,
        edge_transition=np.concatenate([np.zeros(inner.shape[0], dtype=bool), np.ones(t, dtype=bool)]),
        edge_pair=np.concatenate([np.full((inner.shape[0], 2), -1, dtype=np.int64), pairs]),
        edge_distance=np.concatenate([np.zeros(inner.shape[0]), distance]),
        clip_frames=tuple(int(n) for n in clip_frames),
        window=int(window),
    )


def motion_graph(
    transitions: TransitionDatabase | TransitionSet, mask: Bool[ArrayLike, "w w"] | None = None
) -> MotionGraph:
    """The motion graph of a set of transitions.

    **Arguments:**

    - `transitions`: a `TransitionDatabase` with a `mask`, or a `TransitionSet` (from `sparse_transitions`)
        alone: the same graph where both hold the same transitions, built from the set without any W × W step.
    - `mask`: with a database, which pairs `(i, j)` are transitions, e.g. `transition_mask(database,
        thresholds)`; `None` with a set.

    **Returns:**

    The full (unpruned) `MotionGraph`.
    """
    if isinstance(transitions, TransitionSet):
        if mask is not None:
            raise ValueError("motion_graph: a TransitionSet is its own transitions: pass no `mask`")
        i, j = transitions.pairs[:, 0], transitions.pairs[:, 1]
        return _graph_of_pairs(transitions, i, j, transitions.start, transitions.point_cloud)
    if mask is None:
        raise ValueError("motion_graph: a TransitionDatabase needs the `mask` of its transitions")
    database = transitions
    mask = np.asarray(mask)
    w = database.clip.shape[0]
    if mask.shape != (w, w):
        raise ValueError(f"motion_graph: `mask` must have shape ({w}, {w}), got {mask.shape}")
    i, j = matrix_nonzero(mask)
    point_cloud = np.asarray(database.point_cloud)
    return _graph_of_pairs(database, i, j, np.asarray(database.start), point_cloud[i, j])


def _graph_of_pairs(transitions, i, j, start, distance) -> MotionGraph:
    """The graph of the transitions `(i[n], j[n])` of a database or set, from host copies of its window
    `start`s and the transitions' point-cloud `distance`s (taken once by a sweep that builds many graphs)."""
    return graph_from_transitions(
        transitions.clip_frames,
        transitions.window,
        start[i],
        start[j] + transitions.window,
        pairs=np.stack([i, j], axis=1),
        distance=distance,
    )


def strongly_connected_components(
    num_nodes: int, src: Int[np.ndarray, " e"], dst: Int[np.ndarray, " e"]
) -> Int[np.ndarray, " v"]:
    """Strongly connected components of a directed graph (`scipy.sparse.csgraph.connected_components`).

    **Arguments:**

    - `num_nodes`: nodes are `0 .. num_nodes - 1`.
    - `src`, `dst`: the edges.

    **Returns:**

    A component label per node, `0 .. components - 1` (two nodes share a label exactly when each reaches
    the other), in the order scipy's Pearce-Tarjan search closes them: a reverse topological order of the
    condensation (every edge goes to an equal or lower label).
    """
    src = np.asarray(src, dtype=np.int64).reshape(-1)
    dst = np.asarray(dst, dtype=np.int64).reshape(-1)
    if src.shape != dst.shape:
        raise ValueError(f"strongly_connected_components: `src` {src.shape} and `dst` {dst.shape} differ")
    if src.size and (min(src.min(), dst.min()) < 0 or max(src.max(), dst.max()) >= num_nodes):
        raise ValueError(f"strongly_connected_components: an edge names a node outside 0..{num_nodes - 1}")
    if num_nodes == 0:
        return np.zeros(0, dtype=np.int64)
    adjacency = scipy.sparse.csr_array((np.ones(src.size), (src, dst)), shape=(num_nodes, num_nodes))
    _, labels = scipy.sparse.csgraph.connected_components(adjacency, directed=True, connection="strong")
    return labels.astype(np.int64)


def prune(graph: MotionGraph) -> tuple[MotionGraph, Pruning]:
    """Keep the largest strongly connected component, as Kovar et al. do, so that no walk gets stuck.

    The largest component is the one with most nodes; ties go to the one with most frames, then to the one
    holding the earliest frame.

    **Arguments:**

    - `graph`: a `MotionGraph`.

    **Returns:**

    `(pruned, pruning)`: the subgraph on the largest component's nodes (nodes renumbered in order, edges
    between kept nodes) and a `Pruning` report of what was lost.
    """
    labels = strongly_connected_components(graph.num_nodes, graph.edge_src, graph.edge_dst)
    components = int(labels.max()) + 1 if labels.size else 0
    frames = graph.node_stop - graph.node_start
    if components:
        count = np.bincount(labels, minlength=components)
        held = np.bincount(labels, weights=frames, minlength=components)
        earliest = np.full(components, np.iinfo(np.int64).max)
        np.minimum.at(earliest, labels, graph.node_start)
        best = np.lexsort((earliest, -held, -count))[0]
        keep = labels == best
    else:
        keep = np.zeros(0, dtype=bool)
    renumber = np.cumsum(keep) - 1
    keep_edge = keep[graph.edge_src] & keep[graph.edge_dst] if graph.num_edges else np.zeros(0, dtype=bool)
    pruned = MotionGraph(
        node_clip=graph.node_clip[keep],
        node_start=graph.node_start[keep],
        node_stop=graph.node_stop[keep],
        edge_src=renumber[graph.edge_src[keep_edge]],
        edge_dst=renumber[graph.edge_dst[keep_edge]],
        edge_transition=graph.edge_transition[keep_edge],
        edge_pair=graph.edge_pair[keep_edge],
        edge_distance=graph.edge_distance[keep_edge],
        clip_frames=graph.clip_frames,
        window=graph.window,
    )
    pruning = Pruning(
        components=components,
        nodes_before=graph.num_nodes,
        nodes_after=pruned.num_nodes,
        edges_before=graph.num_edges,
        edges_after=pruned.num_edges,
        transitions_before=graph.num_transitions,
        transitions_after=pruned.num_transitions,
        frames_before=graph.num_frames,
        frames_after=pruned.num_frames,
        clip_frames_kept=np.bincount(
            pruned.node_clip, weights=pruned.node_stop - pruned.node_start, minlength=len(graph.clip_frames)
        ).astype(np.int64),
    )
    return pruned, pruning


def density(graph: MotionGraph) -> float:
    """Graph density as the report defines it, `D = 2|E| / (|V|(|V| - 1))`, with `|E|` the directed edges.

    The formula is the undirected one; with directed edges counted it can exceed 1 (at most 2). 0 for a graph
    of fewer than two nodes.
    """
    v = graph.num_nodes
    return 2.0 * graph.num_edges / (v * (v - 1)) if v > 1 else 0.0


def average_transition_distance(graph: MotionGraph) -> float:
    """Mean over the graph's transition edges of their point-cloud distance.

    Each transition's distance is the root-mean-square distance in metres between the joint positions of the
    two windows it blends, after aligning them on the floor: the report's "distance between the poses".
    Continuations are not averaged. NaN when the graph has no transition (the mean is undefined).
    """
    d = graph.edge_distance[graph.edge_transition]
    return float(d.mean()) if d.size else float("nan")

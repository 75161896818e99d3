"""Motion synthesis from a motion graph: walks, Kovar's transition blending, BVH out.

A walk starts at a node and follows edges. Each node plays its frames; a transition edge from window `i` of
clip A to window `j` of clip B then plays the `k` blended frames

    frame p = blend(A[start_i + p], T_ij B[start_j + p], alpha(p)),   alpha(p) = 2 x³ − 3 x² + 1,  x = (p+1)/k

(Kovar, Gleicher & Pighin 2002): `alpha` eases from A (about 1 at `p = 0`) to B (exactly 0 at `p = k - 1`)
with zero slope at both ends; `T_ij` is the floor alignment of B's window onto A's from the point-cloud
kernel; root positions are blended linearly and every joint rotation (the root's included, after alignment)
by slerp. The alignments of the walk's transitions compose, so B continues where the blend left it.
"""

from collections.abc import Sequence
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from ._alignment import Alignment
from ._clips import concatenate
from ._graph import MotionGraph
from ._misc import out_edges
from ._motion import Motion
from ._rotations import matrix_to_quaternion, quaternion_to_matrix, slerp
from ._sparse_transitions import TransitionSet
from ._transitions import TransitionDatabase


def ease_weights(window: int) -> Float[Array, " window"]:
    """Kovar's blend weights of the frames being left, `alpha(p) = 2 x³ − 3 x² + 1` with `x = (p + 1) / k`.

    **Arguments:**

    - `window`: `k`, the frames of the blend.

    **Returns:**

    `alpha(0 .. k-1)`, decreasing from `1 - 3/k² + 2/k³` to exactly 0.
    """
    if not isinstance(window, int) or window < 1:
        raise ValueError(f"ease_weights: `window` must be a positive int, got {window!r}")
    x = jnp.arange(1, window + 1) / window
    return 2 * x**3 - 3 * x**2 + 1


class Walk(eqx.Module):
    """A walk in a motion graph: a start node, the edges followed from it, and where on the floor it is put.

    `transform` is the floor motion (an `Alignment`) applied to the start node's frames; the walk's
    transitions compose onto it.
    """

    start: int
    edges: Int[np.ndarray, " n"]
    transform: Alignment = eqx.field(default_factory=Alignment.identity)

    def nodes(self, graph: MotionGraph) -> np.ndarray:
        """The nodes visited, the start first."""
        return np.concatenate([[self.start], graph.edge_dst[self.edges]]).astype(np.int64)


def _check_walk_graph(graph: MotionGraph, start: int) -> None:
    if graph.num_nodes == 0:
        raise ValueError("the motion graph has no nodes")
    if not 0 <= start < graph.num_nodes:
        raise ValueError(f"`start` must be a node 0..{graph.num_nodes - 1}, got {start}")


def random_walk(graph: MotionGraph, *, steps: int, seed: int, start: int | None = None) -> Walk:
    """A seeded random walk: at every node an out-edge is drawn uniformly.

    **Arguments:**

    - `graph`: the motion graph, usually pruned (so that no node is a dead end).
    - `steps`: the number of edges to follow.
    - `seed`: seed of the numpy random generator; the same seed gives the same walk.
    - `start`: the first node (default: drawn uniformly).

    **Returns:**

    The `Walk`. `ValueError` if it reaches a node without out-edges.
    """
    rng = np.random.default_rng(seed)
    start = int(rng.integers(graph.num_nodes)) if start is None and graph.num_nodes else start
    _check_walk_graph(graph, start)
    order, first = out_edges(graph.num_nodes, graph.edge_src)
    node, edges = start, []
    for _ in range(steps):
        out = order[first[node] : first[node + 1]]
        if out.size == 0:
            raise ValueError(f"random_walk: node {node} has no out-edge; prune the graph first")
        edge = int(out[rng.integers(out.size)])
        edges.append(edge)
        node = int(graph.edge_dst[edge])
    return Walk(start=start, edges=np.asarray(edges, dtype=np.int64))


class Synthesis(eqx.Module):
    """A synthesised clip and, per output frame, where it came from.

    **Fields:**

    - `motion`: the `Motion`.
    - `source_a`, `source_b`: frames (in the concatenated clips) blended into each output frame; equal for a
        frame played unblended.
    - `alpha`: weight of `source_a` (1 for an unblended frame).
    - `transform_a`, `transform_b`: the floor motions (`Alignment`s of shape `(t,)`) applied to each source
        frame.
    - `blended`: whether each output frame belongs to a transition window.
    """

    motion: Motion
    source_a: Int[np.ndarray, " t"]
    source_b: Int[np.ndarray, " t"]
    alpha: Float[np.ndarray, " t"]
    transform_a: Alignment
    transform_b: Alignment
    blended: Bool[np.ndarray, " t"]


class _Schedule(NamedTuple):
    """Per output frame (or per run of frames, before concatenation): what `blend_frames` plays."""

    source_a: Int[np.ndarray, " t"]
    source_b: Int[np.ndarray, " t"]
    alpha: Float[np.ndarray, " t"]
    transform_a: Alignment
    transform_b: Alignment
    blended: Bool[np.ndarray, " t"]


def _schedule(graph: MotionGraph, database: TransitionDatabase | TransitionSet, walk: Walk) -> _Schedule:
    """Per output frame: source frames, blend weight, and the floor motions applied to A and to B."""
    k = database.window
    alpha = np.asarray(ease_weights(k))
    start = np.asarray(database.start)
    align = database.pair_alignments()
    transform = jax.tree.map(lambda x: np.asarray(x, dtype=np.float64), walk.transform)
    runs: list[_Schedule] = []

    def play(a, b, w, ta, tb, blended):
        n = len(a)
        spread = lambda t: jax.tree.map(lambda x: np.broadcast_to(x, (n,)), t)
        runs.append(_Schedule(a, b, w, spread(ta), spread(tb), np.full(n, blended)))

    node = walk.start
    for edge in [*walk.edges.tolist(), None]:
        frames = np.arange(graph.node_start[node], graph.node_stop[node])
        if edge is not None and graph.edge_src[edge] != node:
            raise ValueError(f"synthesize: edge {edge} does not leave node {node}: not a walk of this graph")
        play(frames, frames, np.ones(frames.size), transform, transform, False)
        if edge is None:
            break
        if graph.edge_transition[edge]:
            i, j = graph.edge_pair[edge]
            if i < 0:
                raise ValueError(f"synthesize: transition edge {edge} has no database windows")
            after = transform.compose(align[i, j])
            play(start[i] + np.arange(k), start[j] + np.arange(k), alpha, transform, after, True)
            transform = after
        node = int(graph.edge_dst[edge])
    return jax.tree.map(lambda *x: np.concatenate(x), *runs)


def _floor_rotation(theta: Float[Array, " t"]) -> Float[Array, "t 3 3"]:
    c, s, z, o = jnp.cos(theta), jnp.sin(theta), jnp.zeros_like(theta), jnp.ones_like(theta)
    return jnp.stack([jnp.stack([c, z, s], -1), jnp.stack([z, o, z], -1), jnp.stack([-s, z, c], -1)], -2)


@jax.jit
def blend_frames(
    rotations: Float[Array, "T J 3 3"],
    root: Float[Array, "T 3"],
    translations: Float[Array, "T J 3"] | None,
    a: Int[Array, " t"],
    b: Int[Array, " t"],
    alpha: Float[Array, " t"],
    ta: Alignment,
    tb: Alignment,
) -> tuple[Float[Array, "t J 3 3"], Float[Array, "t 3"], Float[Array, "t J 3"] | None]:
    """Kovar's blend of frames `a` and `b` of one motion, as `synthesize` plays them (jitted, vmap-able).

    Output frame `p` moves source frames `a[p]` and `b[p]` by the floor motions `ta[p]`, `tb[p]`, blends root positions and local translations linearly with
    weight `alpha[p]` on `a`, and slerps every joint rotation (the moved root's included).

    **Arguments:**

    - `rotations`, `root`, `translations`: a `Motion`'s `rotations`, `root_translation` and
        `joint_translations` (`None` if fixed).
    - `a`, `b`: source frame indices per output frame.
    - `alpha`: weight of `a` per output frame.
    - `ta`, `tb`: floor motions of the `a` and `b` frames, `Alignment`s of shape `(t,)`.

    **Returns:**

    `(rotations, root_translation, joint_translations)` of the output frames.
    """

    def moved(frames, t):
        r = _floor_rotation(t.theta)
        rot = rotations[frames].at[:, 0].set(r @ rotations[frames, 0])
        return matrix_to_quaternion(rot), t.apply(root[frames])

    qa, pa = moved(a, ta)
    qb, pb = moved(b, tb)
    joints = rotations.shape[1]
    q = slerp(qa, qb, jnp.broadcast_to((1 - alpha)[:, None], (alpha.shape[0], joints)))
    w = alpha[:, None]
    position = w * pa + (1 - w) * pb
    local = (
        None
        if translations is None
        else w[:, :, None] * translations[a] + (1 - w)[:, :, None] * translations[b]
    )
    return quaternion_to_matrix(q), position, local


def synthesize(
    motions: Sequence[Motion] | Motion,
    database: TransitionDatabase | TransitionSet,
    graph: MotionGraph,
    walk: Walk,
) -> Synthesis:
    """Play a walk: node frames as recorded, transitions blended (aligned, eased, slerped).

    **Arguments:**

    - `motions`: the clips the database was built from, in its order (or them already `concatenate`d).
    - `database`: the database, or the `TransitionSet` the graph was built from (for the alignments of
        transitions).
    - `graph`: the motion graph the walk is in.
    - `walk`: the walk.

    **Returns:**

    A `Synthesis`; its `motion` is named `"synthesis"` and has the clips' skeleton and frame rate.
    """
    source = motions if isinstance(motions, Motion) else concatenate(motions)
    if source.num_frames != sum(database.clip_frames):
        raise ValueError(
            f"synthesize: the motions have {source.num_frames} frames, the database {sum(database.clip_frames)}"
        )
    if graph.clip_frames != database.clip_frames or graph.window != database.window:
        raise ValueError("synthesize: `graph` was not built on `database`")
    _check_walk_graph(graph, walk.start)
    a, b, alpha, ta, tb, blended = _schedule(graph, database, walk)
    rotations, root, local = blend_frames(
        source.rotations, source.root_translation, source.joint_translations, a, b, alpha, ta, tb
    )
    motion = Motion(
        skeleton=source.skeleton,
        rotations=rotations,
        root_translation=root,
        frame_rate=source.frame_rate,
        joint_translations=local,
        name="synthesis",
    )
    return Synthesis(
        motion=motion, source_a=a, source_b=b, alpha=alpha, transform_a=ta, transform_b=tb, blended=blended
    )

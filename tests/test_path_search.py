"""Kovar's path search: its scoring against `synthesize`, its optimum against brute-force enumeration, its
turning limits against every simple cycle, and the walks it finds against the greedy search's."""

import itertools

import jax
import jax.numpy as jnp
import networkx as nx
import numpy as np
import pytest

import jaxmotion
from jaxmotion import _path_search as ps
from jaxmotion._transitions import window_layout

FPS, STEP, WINDOW, FRAMES = 30.0, 0.04, 5, 45  # 1.2 m/s
CURVATURES = (0.0, 0.35, -0.35, 0.15)  # rad/m of the clips' roots; positive turns left (+x towards +z)


def _clip(curvature: float, sway: float) -> np.ndarray:
    """Root positions `(frames, 3)` walking at 1.2 m/s along a curve of constant curvature, swaying sideways."""
    heading = curvature * STEP * np.arange(FRAMES)
    forward = np.stack([np.cos(heading), np.sin(heading)], -1)
    xz = np.concatenate([[[0.0, 0.0]], np.cumsum(STEP * forward[:-1], axis=0)])
    side = (
        np.stack([-forward[:, 1], forward[:, 0]], -1) * sway * np.sin(np.pi * np.arange(FRAMES) / 15)[:, None]
    )
    xz = xz + side
    return np.stack([xz[:, 0], np.full(FRAMES, 1.0), xz[:, 1]], -1)


@pytest.fixture(scope="module")
def small():
    """Four one-joint clips, their database (alignments of the root windows) and a pruned random graph."""
    roots = [_clip(c, 0.02) for c in CURVATURES]
    skeleton = jaxmotion.Skeleton(names=("root",), parents=(-1,), offsets=jnp.zeros((1, 3)))
    total = FRAMES * len(roots)
    source = jaxmotion.Motion(
        skeleton=skeleton,
        rotations=jnp.broadcast_to(jnp.eye(3), (total, 1, 3, 3)),
        root_translation=jnp.asarray(np.concatenate(roots)),
        frame_rate=FPS,
    )
    frames = (FRAMES,) * len(roots)
    clip, start, _ = window_layout(frames, WINDOW)
    w = clip.size
    # Random transitions (the pruned graph keeps 36 nodes and 51 edges), aligned as Kovar does: the floor
    # motion that carries window j's root points onto window i's.
    zero = jnp.zeros((w, w))
    probe = jaxmotion.TransitionDatabase(
        zero, zero, zero, jaxmotion.Alignment(zero, zero, zero), clip, start, frames, WINDOW
    )
    candidates = np.argwhere(np.asarray(probe.allowed()))
    i, j = candidates[np.random.default_rng(3).choice(len(candidates), 30, replace=False)].T
    windows = jnp.asarray(np.asarray(source.root_translation)[start[:, None] + np.arange(WINDOW)])
    distance, align = jax.vmap(jaxmotion.floor_alignment)(windows[i], windows[j])
    fields = [np.zeros((w, w)) for _ in range(4)]
    for field, value in zip(fields, (distance, align.theta, align.x0, align.z0), strict=True):
        field[i, j] = np.asarray(value)
    db = jaxmotion.TransitionDatabase(
        point_cloud=jnp.asarray(fields[0]),
        linear=jnp.zeros((w, w)),
        angular=jnp.zeros((w, w)),
        alignment=jaxmotion.Alignment(*(jnp.asarray(f) for f in fields[1:])),
        clip=jnp.asarray(clip),
        start=jnp.asarray(start),
        clip_frames=frames,
        window=WINDOW,
    )
    mask = np.zeros((w, w), bool)
    mask[i, j] = True
    graph, _ = jaxmotion.prune(jaxmotion.motion_graph(db, mask))
    return source, db, graph, ps.edge_trajectories(graph, db, source)


def _reference_error(root: np.ndarray, path: np.ndarray, frames: int) -> tuple[float, float]:
    """Kovar's error by a plain loop: arc length travelled, the path point at that arc length, squared."""
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    s, total = 0.0, 0.0
    for i in range(root.shape[0]):
        before = s
        if i:
            s += float(np.linalg.norm(root[i] - root[i - 1]))
        if i < frames and before < cum[-1]:
            at = min(s, cum[-1])
            target = np.array([np.interp(at, cum, path[:, 0]), np.interp(at, cum, path[:, 1])])
            total += float(np.sum((root[i] - target) ** 2))
    return total, s


PATH = np.array([[0.0, 0.0], [1.5, 0.3], [3.0, 1.2], [4.0, 2.5]])


def test_walk_error_matches_synthesize(small):
    source, db, graph, tables = small
    transform = jaxmotion.Alignment(np.asarray(0.3), np.asarray(0.2), np.asarray(-0.1))
    walks = [jaxmotion.random_walk(graph, steps=12, seed=s, start=1) for s in range(4)]
    assert sum(int(graph.edge_transition[w.edges].sum()) for w in walks) >= 4
    edges = np.stack([w.edges for w in walks])
    lengths = np.array([12, 12, 7, 3])
    for horizon in (25, 10_000):
        error, arc = ps.walk_error(tables, jnp.asarray(PATH), 1, transform, edges, lengths, horizon)
        for w, n, e, a in zip(walks, lengths, np.asarray(error), np.asarray(arc), strict=True):
            walk = jaxmotion.Walk(start=1, edges=w.edges[:n], transform=transform)
            root = np.asarray(jaxmotion.synthesize(source, db, graph, walk).motion.root_translation)[
                :, [0, 2]
            ]
            ref, s = _reference_error(root, PATH, horizon)
            assert e == pytest.approx(ref, rel=1e-10, abs=1e-12) and a == pytest.approx(s, rel=1e-10)


def _all_walks(graph, tables, node, frames):
    """Every edge sequence from `node` that plays at least `frames` frames, and no shorter prefix does."""
    out = [np.flatnonzero(graph.edge_src == v) for v in range(graph.num_nodes)]
    count = np.asarray(tables.count)
    walks, stack = [], [((), node, 0)]
    while stack:
        walk, v, played = stack.pop()
        if played >= frames:
            walks.append(walk)
            continue
        stack.extend(((*walk, int(e)), int(graph.edge_dst[e]), played + int(count[e])) for e in out[v])
    return walks


LONG_PATH = np.array([[0.0, 0.0], [2.0, 0.5], [4.0, 0.0], [6.0, 1.0]])


@pytest.mark.parametrize("batch", [1, 8])
def test_search_finds_the_brute_force_optimum(small, batch):
    source, db, graph, tables = small
    horizon, start = 40, 0  # 40 frames walk 1.6 m: no walk reaches the path's end (6.3 m)
    transform = ps.place_on_path(graph, db, source, LONG_PATH, start)
    path = jnp.asarray(LONG_PATH)
    alone = np.zeros((1, 1), np.int64), np.zeros(1, np.int64)
    own_error, own_arc = ps.walk_error(tables, path, start, transform, *alone)
    first = tables.start_points[start, : int(tables.start_count[start])]
    last = np.asarray(ps.floor_points(transform, first))[-1]
    found = ps.search_walk(
        graph,
        tables,
        LONG_PATH,
        node=start,
        transform=transform,
        last=last,
        arc=float(own_arc[0]),
        horizon=horizon,
        batch=batch,
    )
    assert found.optimal
    # Brute force: every walk of `horizon` frames after the start node, scored over the same frames.
    walks = _all_walks(graph, tables, start, horizon)
    width = max(len(w) for w in walks)
    edges = np.array([list(w) + [0] * (width - len(w)) for w in walks])
    lengths = np.array([len(w) for w in walks])
    limit = horizon + int(tables.start_count[start])
    error, _ = ps.walk_error(tables, path, start, transform, edges, lengths, limit)
    error = np.asarray(error) - float(own_error[0])
    assert len(walks) > 20
    best = int(np.argmin(error))
    assert found.error == pytest.approx(float(error[best]), rel=1e-9, abs=1e-12)
    assert tuple(found.edges.tolist()) == walks[best]
    print(f"{len(walks)} walks; the search expanded {found.expansions} partial walks (batch {batch})")


def test_turning_limits_are_the_best_simple_cycles(small):
    _, _, graph, tables = small
    limits = ps.turning_limits(graph, tables, tolerance=1e-7)
    g = nx.MultiDiGraph()
    for e in range(graph.num_edges):
        g.add_edge(int(graph.edge_src[e]), int(graph.edge_dst[e]), key=e)
    theta, arc = np.asarray(tables.transform.theta), np.asarray(tables.arc)
    best = {1.0: 0.0, -1.0: 0.0}
    for cycle in nx.simple_cycles(nx.DiGraph(g)):
        # Between consecutive nodes, any of the parallel edges: the best one for each side.
        hops = [list(g[u][v]) for u, v in zip(cycle, cycle[1:] + cycle[:1], strict=True)]
        for choice in itertools.product(*hops):
            ratio = theta[list(choice)].sum() / arc[list(choice)].sum()
            for sign in best:
                best[sign] = max(best[sign], sign * ratio)
    assert best[1.0] > 0 and best[-1.0] > 0
    assert limits.right_curvature == pytest.approx(best[1.0], abs=1e-6)
    assert limits.left_curvature == pytest.approx(best[-1.0], abs=1e-6)


def _deviation(path: np.ndarray, root: np.ndarray) -> tuple[float, float]:
    """Mean and largest distance from the root to the polyline (densely sampled)."""
    dense = np.concatenate([np.linspace(a, b, 200) for a, b in zip(path[:-1], path[1:], strict=True)])
    distance = np.min(np.linalg.norm(root[:, None] - dense[None], axis=-1), axis=1)
    return float(distance.mean()), float(distance.max())


def test_branch_and_bound_follows_an_s_curve_better_than_greedy(small):
    source, db, graph, tables = small
    limits = ps.turning_limits(graph, tables)
    # An S: 4 m curving left, then 4 m curving right, at 0.2 rad/m, within what the graph sustains.
    kappa = 0.2
    assert limits.left_curvature > kappa and limits.right_curvature > kappa
    s = np.linspace(0, 4, 40)
    heading = np.concatenate([kappa * s, kappa * (4 - s[1:])])
    step = np.diff(np.concatenate([[0.0], s, 4 + s[1:]]))[1:]
    xz = np.concatenate(
        [
            [[0.0, 0.0]],
            np.cumsum(step[:, None] * np.stack([np.cos(heading[:-1]), np.sin(heading[:-1])], -1), 0),
        ]
    )
    found = ps.branch_and_bound_walk(graph, db, source, xz, start=0, horizon=30, keep=10)
    default = jaxmotion.follow_path(graph, db, source, xz, start=0)
    assert np.array_equal(default.edges, found.walk.edges)  # follow_path's default is the branch and bound
    greedy = jaxmotion.follow_path(graph, db, source, xz, start=0, method="greedy", horizon=3)
    ours, theirs = (
        _deviation(
            xz, np.asarray(jaxmotion.synthesize(source, db, graph, w).motion.root_translation)[:, [0, 2]]
        )
        for w in (found.walk, greedy)
    )
    print(
        f"branch and bound: mean {ours[0]:.3f} m, max {ours[1]:.3f} m; greedy: {theirs[0]:.3f}, {theirs[1]:.3f}"
    )
    assert found.optimal == found.searches
    assert ours[0] < 0.15 and ours[1] < 0.5 and ours[0] < theirs[0]

import jax.numpy as jnp
import numpy as np
import pytest

import jaxmotion

WINDOW = 6
SLACK = 1.5


def test_ease_weights_are_kovars():
    k = 7
    p = np.arange(k)
    expect = 2 * ((p + 1) / k) ** 3 - 3 * ((p + 1) / k) ** 2 + 1
    alpha = np.asarray(jaxmotion.ease_weights(k))
    assert np.allclose(alpha, expect, atol=1e-15) and alpha[-1] == 0
    # Zero slope at both ends of the eased blend: the largest step is in the middle, 1.5 / k at most.
    assert np.max(np.abs(np.diff(np.concatenate([[1.0], alpha])))) <= 1.5 / k


@pytest.fixture(scope="module")
def setup(bandai_dir):
    names = ["walk_happy_002", "walk_active_002", "walk_angry_001"]
    motions = [jaxmotion.load(bandai_dir / f"{n}.bvh.gz") for n in names]
    source = jaxmotion.concatenate(motions)
    positions = np.asarray(jaxmotion.forward_kinematics(source)[0])
    offsets = np.concatenate([[0], np.cumsum([m.num_frames for m in motions])])
    clips = [positions[a:b] for a, b in zip(offsets[:-1], offsets[1:], strict=True)]
    zeros = [np.zeros((c.shape[0], 3)) for c in clips]
    db = jaxmotion.transition_database(clips, zeros, zeros, window=WINDOW, dtype=jnp.float64)
    minima = np.asarray(jaxmotion.local_minima(db.point_cloud, rows=db.clip, cols=db.clip)) & np.asarray(
        db.allowed()
    )
    tau = float(np.quantile(np.asarray(db.point_cloud)[minima], 0.3))
    graph = jaxmotion.motion_graph(db, jaxmotion.transition_mask(db, jaxmotion.Thresholds(point_cloud=tau)))
    pruned, _ = jaxmotion.prune(graph)
    return source, positions, db, pruned


def test_random_walk_is_seeded_and_a_walk(setup):
    _, _, _, graph = setup
    a = jaxmotion.random_walk(graph, steps=40, seed=3)
    b = jaxmotion.random_walk(graph, steps=40, seed=3)
    c = jaxmotion.random_walk(graph, steps=40, seed=4)
    assert np.array_equal(a.edges, b.edges) and a.start == b.start and not np.array_equal(a.edges, c.edges)
    nodes = a.nodes(graph)
    assert np.array_equal(graph.edge_src[a.edges], nodes[:-1])


def test_synthesised_bvh_loads_back_and_blends_are_smooth(setup, tmp_path):
    source, positions, db, graph = setup
    walk = jaxmotion.random_walk(graph, steps=30, seed=0)
    assert graph.edge_transition[walk.edges].sum() >= 3
    out = jaxmotion.synthesize(source, db, graph, walk)
    path = jaxmotion.write_bvh(tmp_path / "walk.bvh", out.motion)
    back = jaxmotion.load(path, fold_static_root=False)
    assert back.num_frames == out.motion.num_frames
    ours = np.asarray(jaxmotion.forward_kinematics(out.motion)[0])
    theirs = np.asarray(jaxmotion.forward_kinematics(back)[0])
    assert np.max(np.abs(ours - theirs)) < 1e-6

    # Unblended frames are the source frames moved by their floor motion.
    def moved(frames, transform):
        """Source joint positions moved on the floor: rotation about +Y by theta, then (x0, 0, z0)."""
        theta, x0, z0 = (transform[:, i, None] for i in range(3))
        p = positions[frames]
        c, s = np.cos(theta), np.sin(theta)
        return np.stack(
            [c * p[..., 0] + s * p[..., 2] + x0, p[..., 1], -s * p[..., 0] + c * p[..., 2] + z0], -1
        )

    # The floor motions as (theta, x0, z0) rows.
    transform_a, transform_b = (
        np.stack([t.theta, t.x0, t.z0], -1) for t in (out.transform_a, out.transform_b)
    )
    plain = ~out.blended
    assert np.max(np.abs(ours[plain] - moved(out.source_a[plain], transform_a[plain]))) < 1e-9

    # The stated bound, from writing a blended frame as alpha A' + (1 - alpha) B' (A', B' the aligned source
    # windows): from one output frame to the next a joint moves by at most the larger of its own steps in A'
    # and B', plus the change of the weight times the largest distance between the aligned windows' joints.
    # Joint rotations are slerped, not positions, so positions leave that straight line; the factor SLACK on
    # the second term covers it (measured, printed below).
    blended = np.flatnonzero(out.blended)
    starts = blended[np.flatnonzero(np.diff(np.concatenate([[-2], blended])) > 1)]
    alpha = np.concatenate([[1.0], np.asarray(jaxmotion.ease_weights(WINDOW))])  # frame before the blend: A
    worst = 0.0
    for s in starts:
        if s + WINDOW >= ours.shape[0]:
            continue
        e, j = out.source_a[s], out.source_b[s]
        a_win = moved(np.arange(e - 1, e + WINDOW), np.repeat(transform_a[s][None], WINDOW + 1, 0))
        b_win = moved(np.arange(j - 1, j + WINDOW + 1), np.repeat(transform_b[s][None], WINDOW + 2, 0))
        # The B frame before j may lie in another clip; it only enters with weight 0, so use j itself.
        b_win[0] = b_win[1]
        step_a = np.linalg.norm(
            np.diff(a_win, axis=0), axis=-1
        )  # (WINDOW, J): A'(e-1) -> ... -> A'(e+WINDOW-1)
        step_b = np.linalg.norm(np.diff(b_win, axis=0), axis=-1)[1:]  # B'(j) -> ... -> B'(j+WINDOW)
        gap = np.max(np.linalg.norm(a_win[1:] - b_win[1:-1], axis=-1))
        jump = np.linalg.norm(np.diff(ours[s - 1 : s + WINDOW + 1], axis=0), axis=-1)  # (WINDOW + 1, J)
        own = np.concatenate([step_a[:1], np.maximum(step_a[1:], step_b[:-1]), step_b[-1:]])
        change = np.abs(np.diff(np.concatenate([alpha, [0.0]])))[:, None]
        worst = max(worst, float(np.max((jump - own) / np.maximum(change * gap, 1e-12))))
        assert np.all(jump <= own + SLACK * change * gap + 1e-9)
    print(
        f"across {len(starts)} blends, the weight term needed a factor of at most {worst:.3f} (allowed {SLACK})"
    )


@pytest.mark.parametrize("method,horizon", [("branch_and_bound", 30), ("greedy", 2)])
def test_follow_path_starts_on_the_path_and_beats_random_walks(setup, method, horizon):
    source, _, db, graph = setup
    heading = 0.7
    path = np.array([[1.0, 2.0], [1.0 + 4.0 * np.cos(heading), 2.0 + 4.0 * np.sin(heading)]])
    walk = jaxmotion.follow_path(graph, db, source, path, start=0, method=method, horizon=horizon)

    def deviation(w):
        root = np.asarray(jaxmotion.synthesize(source, db, graph, w).motion.root_translation)[:, [0, 2]]
        along = (root - path[0]) @ (path[1] - path[0]) / 4.0
        d, r = path[1] - path[0], root - path[0]
        across = np.abs(d[0] * r[:, 1] - d[1] * r[:, 0]) / 4.0
        return root, along, float(np.sqrt(np.mean(across**2)))

    root, along, ours = deviation(walk)
    assert np.allclose(root[0], path[0], atol=1e-9)  # placed at the path's start
    assert along[-1] >= 4.0 - 0.2  # it walked the whole path (stops once its root travelled the length)
    others = []
    for seed in range(5):
        w = jaxmotion.random_walk(graph, steps=walk.edges.size, seed=seed, start=0)
        w = jaxmotion.Walk(start=w.start, edges=w.edges, transform=walk.transform)
        others.append(deviation(w)[2])
    # A straight line is easy: some random walks happen to follow it. The search must do better than the
    # typical one, and stay within a stride's sway of the line.
    assert ours <= np.median(others) and ours < 0.3, (ours, others)

"""The sparse transition set against the dense path (`transition_database` + `transition_mask`) on real clips."""

import jax.numpy as jnp
import numpy as np
import pytest

import jaxmotion

K = 10
METRICS = {
    "point_cloud": jaxmotion.Thresholds(point_cloud=0.05),
    "momentum": jaxmotion.Thresholds(linear=30.0, angular=3.0),
    "hybrid": jaxmotion.Thresholds(point_cloud=0.05, linear=30.0, angular=3.0),
}


@pytest.fixture(scope="module")
def clips(cmu_dir):
    """Three CMU walks at 30 fps, positions and momenta per clip."""
    files = [cmu_dir / f"{n}.amc.gz" for n in ("16_11", "16_15", "16_21")]
    library = jaxmotion.load_library(files, bones="keep", frame_rate=30.0)
    out = []
    for clip in library.clips:
        x = np.asarray(jaxmotion.forward_kinematics(clip)[0])
        body = jaxmotion.momentum(clip, jaxmotion.body_model(clip.skeleton))
        out.append((x, np.asarray(body.linear), np.asarray(body.angular)))
    return tuple(zip(*out, strict=True))


def dense(database, thresholds):
    i, j = np.nonzero(np.asarray(jaxmotion.transition_mask(database, thresholds)))
    fields = {n: np.asarray(getattr(database, n))[i, j] for n in ("point_cloud", "linear", "angular")}
    fields["theta"], fields["x0"], fields["z0"] = (
        np.asarray(getattr(database.alignment, n))[i, j] for n in ("theta", "x0", "z0")
    )
    fields["score"] = np.asarray(
        jaxmotion.normalised_distance(database.point_cloud, database.linear, database.angular, thresholds)
    )[i, j]
    return np.stack([i, j], axis=1), fields


def check(sparse, pairs, fields, atol):
    np.testing.assert_array_equal(sparse.pairs, pairs)
    for name in ("point_cloud", "linear", "angular", "score"):
        np.testing.assert_allclose(getattr(sparse, name), fields[name], rtol=atol, atol=atol, err_msg=name)
    for name in ("theta", "x0", "z0"):
        np.testing.assert_allclose(getattr(sparse.alignment, name), fields[name], atol=atol, err_msg=name)


def test_equal_to_the_dense_path_for_every_metric(clips):
    # Tiles of 48 windows, 8 a side: the symmetric tiles, their transposed views and the last, padded tile all
    # take part; float64 leaves no near-tie for rounding to decide. One compilation serves the three metrics
    # (thresholds are run-time values).
    database = jaxmotion.transition_database(*clips, window=K, dtype=jnp.float64)
    counts = {}
    for metric, thresholds in METRICS.items():
        pairs, fields = dense(database, thresholds)
        sparse = jaxmotion.sparse_transitions(*clips, thresholds, window=K, dtype=jnp.float64, tile=48)
        check(sparse, pairs, fields, 1e-9)
        np.testing.assert_array_equal(sparse.start, database.start)
        np.testing.assert_array_equal(sparse.clip, database.clip)
        counts[metric] = sparse.num_transitions
    assert all(n > 50 for n in counts.values()), counts


def test_float32_raw_momenta_and_a_buffer_too_small(clips):
    # The default float32 and one tile (the dense kernel's too, so the same rounding); momenta as recorded. The
    # buffer starts with room for one transition: the kernel counts what it could not keep and runs again.
    database = jaxmotion.transition_database(*clips, window=K, heading_invariant=False)
    for metric in ("point_cloud", "hybrid"):
        pairs, fields = dense(database, METRICS[metric])
        sparse = jaxmotion.sparse_transitions(
            *clips, METRICS[metric], window=K, heading_invariant=False, capacity=1
        )
        check(sparse, pairs, fields, 2e-5)


def test_bad_input_names_the_parameter(clips):
    x, p, ell = clips
    with pytest.raises(ValueError, match="no finite threshold"):
        jaxmotion.sparse_transitions(x, p, ell, jaxmotion.Thresholds(), window=K)
    with pytest.raises(ValueError, match="positive"):
        jaxmotion.sparse_transitions(x, p, ell, jaxmotion.Thresholds(point_cloud=-1.0), window=K)
    with pytest.raises(ValueError, match="scalar"):
        jaxmotion.sparse_transitions(x, p, ell, jaxmotion.Thresholds(*jnp.ones((3, 2))), window=K)
    with pytest.raises(ValueError, match="momenta"):
        jaxmotion.sparse_transitions(x, p[:2], ell, METRICS["hybrid"], window=K)
    with pytest.raises(ValueError, match="fewer than window"):
        jaxmotion.sparse_transitions(x, p, ell, METRICS["hybrid"], window=200)


@pytest.fixture(scope="module")
def walks(bandai_dir):
    """Three Bandai walks, their dense database and sparse set (hybrid metric, float64) and both pruned graphs."""
    names = ["walk_happy_002", "walk_active_002", "walk_angry_001"]
    library = jaxmotion.load_library([bandai_dir / f"{n}.bvh.gz" for n in names], bones="keep")
    x, p, ell = [], [], []
    for clip in library.clips:
        x.append(np.asarray(jaxmotion.forward_kinematics(clip)[0]))
        body = jaxmotion.momentum(clip, jaxmotion.body_model(clip.skeleton))
        p.append(np.asarray(body.linear))
        ell.append(np.asarray(body.angular))
    thresholds = METRICS["hybrid"]
    database = jaxmotion.transition_database(x, p, ell, window=K, dtype=jnp.float64)
    sparse = jaxmotion.sparse_transitions(x, p, ell, thresholds, window=K, dtype=jnp.float64, tile=64)
    dense_graph = jaxmotion.motion_graph(database, jaxmotion.transition_mask(database, thresholds))
    sparse_graph = jaxmotion.motion_graph(sparse)
    return library.motion(), database, sparse, dense_graph, sparse_graph


def same_graph(a, b):
    for name in (
        "node_clip",
        "node_start",
        "node_stop",
        "edge_src",
        "edge_dst",
        "edge_transition",
        "edge_pair",
    ):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    np.testing.assert_allclose(a.edge_distance, b.edge_distance, rtol=1e-9, atol=1e-12)
    assert (a.clip_frames, a.window) == (b.clip_frames, b.window)


def test_graph_pruning_and_measures_from_the_set_equal_the_dense_path(walks):
    _, _, sparse, dense_graph, sparse_graph = walks
    assert sparse_graph.num_transitions == sparse.num_transitions > 50
    same_graph(sparse_graph, dense_graph)
    (dense_pruned, dense_report), (sparse_pruned, sparse_report) = map(
        jaxmotion.prune, (dense_graph, sparse_graph)
    )
    same_graph(sparse_pruned, dense_pruned)
    assert sparse_report.frames_after == dense_report.frames_after and sparse_report.components > 1
    assert jaxmotion.density(sparse_pruned) == jaxmotion.density(dense_pruned)
    np.testing.assert_allclose(
        jaxmotion.average_transition_distance(sparse_pruned),
        jaxmotion.average_transition_distance(dense_pruned),
        rtol=1e-9,
    )
    with pytest.raises(ValueError, match="mask"):
        jaxmotion.motion_graph(sparse, np.zeros((sparse.num_windows,) * 2, dtype=bool))


def test_walks_synthesis_paths_and_bvh_from_the_set_equal_the_dense_path(walks, tmp_path):
    source, database, sparse, dense_graph, _ = walks
    graph, _ = jaxmotion.prune(jaxmotion.motion_graph(sparse))
    dense_pruned, _ = jaxmotion.prune(dense_graph)
    walk = jaxmotion.random_walk(graph, steps=30, seed=0)
    np.testing.assert_array_equal(walk.edges, jaxmotion.random_walk(dense_pruned, steps=30, seed=0).edges)
    assert graph.edge_transition[walk.edges].sum() >= 3
    ours, theirs = (jaxmotion.synthesize(source, db, graph, walk) for db in (sparse, database))
    for name in ("rotations", "root_translation"):
        np.testing.assert_allclose(
            np.asarray(getattr(ours.motion, name)), np.asarray(getattr(theirs.motion, name)), atol=1e-9
        )
    # The synthesis from the set writes and reads back as BVH.
    back = jaxmotion.load(jaxmotion.write_bvh(tmp_path / "walk.bvh", ours.motion), fold_static_root=False)
    played = np.asarray(jaxmotion.forward_kinematics(ours.motion)[0])
    np.testing.assert_allclose(np.asarray(jaxmotion.forward_kinematics(back)[0]), played, atol=1e-6)
    path = np.array([[0.0, 0.0], [3.0, 1.0]])
    a = jaxmotion.follow_path(graph, sparse, source, path, horizon=2)
    b = jaxmotion.follow_path(graph, database, source, path, horizon=2)
    np.testing.assert_array_equal(a.edges, b.edges)
    # A pair that is no transition of the set is refused, not given some other transition's alignment.
    table = sparse.pair_alignments()
    i, j = sparse.pairs[0]
    np.testing.assert_allclose(table[i, j].theta, np.asarray(database.alignment.theta)[i, j], atol=1e-12)
    with pytest.raises(KeyError, match="not a transition"):
        table[i, i]

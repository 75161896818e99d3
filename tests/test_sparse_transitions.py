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

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _databases import database_from_fields

import jaxmotion
from jaxmotion._transitions import window_layout

NEIGHBOURS = [(di, dj) for di in (-1, 0, 1) for dj in (-1, 0, 1) if (di, dj) != (0, 0)]


def brute_minima(d, rows=None, cols=None):
    """Loop over entries: strictly below the neighbours before it in row-major order, no larger than after."""
    n, m = d.shape
    rows = np.zeros(n, int) if rows is None else rows
    cols = np.zeros(m, int) if cols is None else cols
    out = np.zeros((n, m), bool)
    for i in range(n):
        for j in range(m):
            if not np.isfinite(d[i, j]):
                continue
            ok = True
            for di, dj in NEIGHBOURS:
                a, b = i + di, j + dj
                if not (0 <= a < n and 0 <= b < m) or rows[a] != rows[i] or cols[b] != cols[j]:
                    continue
                before = di < 0 or (di == 0 and dj < 0)
                if (before and not d[i, j] < d[a, b]) or (not before and not d[i, j] <= d[a, b]):
                    ok = False
            out[i, j] = ok
    return out


def test_local_minima_of_known_wells():
    # Paraboloid wells of different depths: the minima are exactly the well centres.
    centres = [(3, 4, 0.0), (10, 15, 0.2), (17, 2, 0.5), (5, 18, 0.1)]
    i, j = np.mgrid[0:21, 0:22]
    d = np.min([(i - a) ** 2 + 1.3 * (j - b) ** 2 + c for a, b, c in centres], axis=0).astype(float)
    found = np.argwhere(np.asarray(jaxmotion.local_minima(d)))
    assert sorted(map(tuple, found)) == sorted((a, b) for a, b, _ in centres)


@pytest.mark.parametrize("seed", [0, 1])
def test_local_minima_random_with_ties_and_blocks(seed):
    rng = np.random.default_rng(seed)
    d = rng.integers(0, 4, size=(17, 13)).astype(float)  # many ties
    d[rng.random(d.shape) < 0.05] = np.inf
    rows = np.repeat([0, 1, 2], [5, 8, 4])
    cols = np.repeat([0, 1], [6, 7])
    assert np.array_equal(np.asarray(jaxmotion.local_minima(d)), brute_minima(d))
    assert np.array_equal(
        np.asarray(jaxmotion.local_minima(d, rows=rows, cols=cols)), brute_minima(d, rows, cols)
    )
    jitted = eqx.filter_jit(jaxmotion.local_minima)(d, rows=rows, cols=cols)
    assert np.array_equal(np.asarray(jitted), brute_minima(d, rows, cols))


@pytest.mark.parametrize("seed", [2, 3])
def test_local_minima_with_nan_and_inf_against_brute_force(seed):
    # A NaN neighbour is compared (and fails every comparison) unless it lies in another block; a NaN or +inf
    # entry is never a minimum.
    rng = np.random.default_rng(seed)
    d = rng.integers(0, 5, size=(19, 16)).astype(float)
    d[rng.random(d.shape) < 0.08] = np.nan
    d[rng.random(d.shape) < 0.05] = np.inf
    rows, cols = np.repeat([0, 1], [9, 10]), np.repeat([0, 1, 2], [4, 7, 5])
    expect = brute_minima(d, rows, cols)
    assert expect.any() and np.array_equal(
        np.asarray(jaxmotion.local_minima(d, rows=rows, cols=cols)), expect
    )


def test_local_minima_plateau_gives_one():
    i, j = np.mgrid[0:5, 0:5]
    d = 2.0 + 0.1 * ((i - 2) ** 2 + (j - 2) ** 2)
    d[2, 1:4] = 1.0  # a flat valley of three equal entries at the bottom of a bowl
    assert np.argwhere(np.asarray(jaxmotion.local_minima(d))).tolist() == [[2, 1]]


def test_local_minima_bad_shapes():
    with pytest.raises(ValueError, match="distance"):
        jaxmotion.local_minima(np.zeros(4))
    with pytest.raises(ValueError, match="rows"):
        jaxmotion.local_minima(np.zeros((4, 3)), rows=np.zeros(3, int))


def test_window_layout_matches_loop():
    frames, window = (7, 3, 9), 3
    clip, start, keep = window_layout(frames, window)
    expect = [(c, sum(frames[:c]) + f) for c, n in enumerate(frames) for f in range(n - window + 1)]
    assert list(zip(clip.tolist(), start.tolist(), strict=True)) == expect
    assert keep.shape == (sum(frames) - window + 1,) and int(keep.sum()) == len(expect)


def synthetic_database(seed=0, frames=(30, 24, 36), window=4):
    rng = np.random.default_rng(seed)
    clip, start, _ = window_layout(frames, window)
    w = clip.shape[0]
    # Smooth-ish fields so that minima are sparse, as in real distance matrices.
    t = np.arange(w)
    pc = 0.05 + 0.04 * np.abs(np.sin(0.4 * (t[:, None] - t[None, :]))) + 0.01 * rng.random((w, w))
    lin = 20 * np.abs(np.cos(0.3 * t[:, None] + 0.2 * t[None, :])) + rng.random((w, w))
    ang = 3 * rng.random((w, w))
    return database_from_fields(pc, lin, ang, frames, window)


def brute_allowed(db):
    offsets = db.clip_offsets
    c, s = np.asarray(db.clip), np.asarray(db.start)
    w = c.shape[0]
    out = np.zeros((w, w), bool)
    for i in range(w):
        for j in range(w):
            leave, arrive = s[i], s[j] + db.window
            empty = leave == offsets[c[i]] or arrive >= offsets[c[j] + 1]
            trivial = c[i] == c[j] and abs(s[i] - s[j]) <= db.window
            out[i, j] = not empty and not trivial
    return out


@pytest.mark.parametrize(
    "tau",
    [
        dict(point_cloud=0.07),
        dict(linear=8.0, angular=1.5),
        dict(point_cloud=0.08, linear=12.0, angular=2.0),
    ],
)
def test_transition_mask_against_brute_force(tau):
    db = synthetic_database()
    mask = np.asarray(jaxmotion.transition_mask(db, jaxmotion.Thresholds(**tau)))
    d = {"point_cloud": db.point_cloud, "linear": db.linear, "angular": db.angular}
    s = np.max([np.asarray(d[k]) / v for k, v in tau.items()], axis=0)
    clip = np.asarray(db.clip)
    expect = brute_minima(s, clip, clip) & brute_allowed(db)
    for k, v in tau.items():
        expect &= np.asarray(d[k]) <= v
    assert mask.any() and np.array_equal(mask, expect)


@pytest.mark.parametrize("block_rows", [1, 2, 7, 50, 1000])
@pytest.mark.parametrize("ties", [False, True])
def test_transition_mask_blocks_against_brute_force(block_rows, ties):
    # Blocks of rows that do not divide the windows (the last overlaps the one before it), one row each, and
    # one block: the rows above and below each block, and its seams, must compare as the full matrix does.
    db = synthetic_database(seed=4)
    if ties:  # coarse values: equal neighbours across the seams, where the tie rule decides
        db = database_from_fields(
            np.round(db.point_cloud, 2), np.round(db.linear), db.angular, db.clip_frames, db.window
        )
    tau = dict(point_cloud=0.08, linear=15.0)
    mask = jaxmotion.transition_mask(db, jaxmotion.Thresholds(**tau), block_rows=block_rows)
    s = np.maximum(np.asarray(db.point_cloud) / tau["point_cloud"], np.asarray(db.linear) / tau["linear"])
    clip = np.asarray(db.clip)
    expect = brute_minima(s, clip, clip) & brute_allowed(db) & (s <= 1.0)
    assert expect.any() and np.array_equal(np.asarray(mask), expect)


def test_transition_mask_with_nan_and_inf_distances_against_brute_force():
    # The mask is compiled with XLA's fast min/max, whose `minimum` and `maximum` drop NaN: a NaN distance must
    # still make its pair no transition and fail its neighbours' comparisons, as the rule (and numpy) say.
    db = synthetic_database(seed=5)
    rng = np.random.default_rng(5)
    pc, lin = np.array(db.point_cloud), np.array(db.linear)
    pc[rng.random(pc.shape) < 0.03] = np.nan
    lin[rng.random(lin.shape) < 0.03] = np.nan
    pc[rng.random(pc.shape) < 0.02] = np.inf
    db = database_from_fields(pc, lin, db.angular, db.clip_frames, db.window)
    tau = dict(point_cloud=0.08, linear=15.0)
    s = np.maximum(pc / tau["point_cloud"], lin / tau["linear"])  # NaN wherever either is
    clip = np.asarray(db.clip)
    expect = brute_minima(s, clip, clip) & brute_allowed(db) & (s <= 1.0)
    for block_rows in (None, 7):
        mask = jaxmotion.transition_mask(db, jaxmotion.Thresholds(**tau), block_rows=block_rows)
        assert expect.any() and np.array_equal(np.asarray(mask), expect)
    np.testing.assert_array_equal(
        np.isnan(jaxmotion.normalised_distance(pc, lin, db.angular, jaxmotion.Thresholds(**tau))), np.isnan(s)
    )


def test_transition_mask_vmap_equals_loop():
    db = synthetic_database(seed=3)
    pc = np.array([0.06, 0.07, 0.09])
    lin = np.array([10.0, math.inf, 15.0])
    batch = jax.vmap(jaxmotion.transition_mask, in_axes=(None, 0))(
        db, jaxmotion.Thresholds(pc, lin, jnp.full(3, 2.5))
    )
    for k in range(3):
        one = jaxmotion.transition_mask(db, jaxmotion.Thresholds(pc[k], lin[k], 2.5))
        assert np.array_equal(np.asarray(batch[k]), np.asarray(one))


def test_thresholds_metric_and_checks():
    assert jaxmotion.Thresholds(point_cloud=0.1).metric == "point_cloud"
    assert jaxmotion.Thresholds(linear=10.0, angular=2.0).metric == "momentum"
    assert jaxmotion.Thresholds(0.1, 10.0, 2.0).metric == "hybrid"
    with pytest.raises(ValueError, match="share one shape"):
        jaxmotion.Thresholds(point_cloud=np.ones(3), linear=np.ones(2))
    with pytest.raises(Exception, match="positive"):
        jaxmotion.transition_mask(synthetic_database(), jaxmotion.Thresholds(point_cloud=-1.0))


@pytest.mark.parametrize("heading_invariant", [True, False])
def test_transition_database_against_per_pair_loop(cmu_dir, heading_invariant):
    # The per-pair closed form of the distance tests, clip pair by clip pair: straddling windows dropped,
    # momenta compared at each window's middle frame, B's rotated by the pair's θ for a heading-invariant one.
    from test_distances import brute_force

    k = 5
    clips = []
    for name, first in (("16_11", 0), ("16_21", 40)):
        motion = jaxmotion.trim(jaxmotion.load(cmu_dir / f"{name}.amc.gz"), first, first + 100)
        positions, _ = jaxmotion.forward_kinematics(motion)
        body = jaxmotion.momentum(motion, jaxmotion.body_model(motion.skeleton))
        clips.append(tuple(np.asarray(x)[::4] for x in (positions, body.linear, body.angular)))
    db = jaxmotion.transition_database(
        *zip(*clips, strict=True), window=k, heading_invariant=heading_invariant, dtype=jnp.float64
    )
    windows = [c[0].shape[0] - k + 1 for c in clips]
    offsets = np.cumsum([0, *windows])
    frames = np.cumsum([0, *(c[0].shape[0] for c in clips)])
    np.testing.assert_array_equal(db.clip, np.repeat(np.arange(len(clips)), windows))
    np.testing.assert_array_equal(
        db.start, np.concatenate([f + np.arange(w) for f, w in zip(frames[:-1], windows, strict=True)])
    )
    for a, (pa, la, ma) in enumerate(clips):
        for b, (pb, lb, mb) in enumerate(clips):
            d, theta, x0, z0 = brute_force(pa, pb, k)
            block = np.s_[offsets[a] : offsets[a + 1], offsets[b] : offsets[b + 1]]
            # Squared: the root turns rounding at a zero diagonal (1e-17 m²) into 1e-8 m.
            np.testing.assert_allclose(db.point_cloud[block] ** 2, d, rtol=1e-10, atol=1e-14)
            np.testing.assert_allclose(db.alignment.theta[block], theta, atol=1e-10)
            np.testing.assert_allclose(db.alignment.x0[block], x0, atol=1e-10)
            np.testing.assert_allclose(db.alignment.z0[block], z0, atol=1e-10)
            for got, va, vb in ((db.linear, la, lb), (db.angular, ma, mb)):
                ua, ub = va[k // 2 : k // 2 + windows[a]], vb[k // 2 : k // 2 + windows[b]]
                t = theta if heading_invariant else np.zeros_like(theta)
                c, s = np.cos(t), np.sin(t)
                ux, uy, uz = ub[None, :, 0], ub[None, :, 1], ub[None, :, 2]
                rotated = np.stack([c * ux + s * uz, np.broadcast_to(uy, t.shape), c * uz - s * ux], -1)
                expected = np.linalg.norm(ua[:, None, :] - rotated, axis=-1)
                np.testing.assert_allclose(got[block], expected, rtol=1e-10, atol=1e-12)


def test_transition_database_confines_non_finite_frames_and_momenta(cmu_dir):
    """Issue #16: one NaN coordinate made every pair NaN (no transition anywhere, no warning), and a NaN
    momentum compared as a perfect 0."""
    k = 5
    clips = []
    for name, first in (("16_11", 0), ("16_21", 40)):
        motion = jaxmotion.trim(jaxmotion.load(cmu_dir / f"{name}.amc.gz"), first, first + 100)
        positions, _ = jaxmotion.forward_kinematics(motion)
        body = jaxmotion.momentum(motion, jaxmotion.body_model(motion.skeleton))
        clips.append([np.asarray(x)[::4].copy() for x in (positions, body.linear, body.angular)])
    clean = jaxmotion.transition_database(*zip(*clips, strict=True), window=k, dtype=jnp.float64)
    clips[0][0][10, 3, 2] = np.nan  # a position of clip 0's frame 10: its windows 6 .. 10
    clips[1][1][12, 0] = np.nan  # clip 1's linear momentum at frame 12, the middle frame of its window 10
    db = jaxmotion.transition_database(*zip(*clips, strict=True), window=k, dtype=jnp.float64)
    w = db.clip.shape[0]
    first_of_clip_1 = int(np.sum(np.asarray(db.clip) == 0))
    held = np.zeros(w, bool)
    held[6:11] = True
    no_motion = held[:, None] | held[None, :]
    momentum_row = np.zeros(w, bool)
    momentum_row[first_of_clip_1 + 10] = True
    no_linear = no_motion | momentum_row[:, None] | momentum_row[None, :]
    for name, unknown in (("point_cloud", no_motion), ("linear", no_linear), ("angular", no_motion)):
        got, ref = np.asarray(getattr(db, name)), np.asarray(getattr(clean, name))
        assert np.array_equal(np.isposinf(got), unknown) and not np.isnan(got).any(), name
        power = 2 if name == "point_cloud" else 1  # squared: the root turns 1e-17 m² of rounding into 1e-8 m
        np.testing.assert_allclose(got[~unknown] ** power, ref[~unknown] ** power, rtol=1e-9, atol=1e-14)
    assert np.array_equal(np.isnan(np.asarray(db.alignment.theta)), no_motion)

    # Transitions: found as before wherever no unknown entry is within reach of the local-minimum test.
    near = np.zeros((w, w), bool)
    for di, dj in [(0, 0), *NEIGHBOURS]:
        near |= np.roll(np.roll(no_linear, di, 0), dj, 1)
    for thresholds in (
        jaxmotion.Thresholds(point_cloud=float(np.quantile(clean.point_cloud, 0.3))),
        jaxmotion.Thresholds(
            linear=float(np.quantile(clean.linear, 0.3)), angular=float(np.quantile(clean.angular, 0.3))
        ),
    ):
        before = np.asarray(jaxmotion.transition_mask(clean, thresholds))
        after = np.asarray(jaxmotion.transition_mask(db, thresholds))
        assert after.sum() > 5 and not (after & no_linear).any()
        assert np.array_equal(after[~near], before[~near])

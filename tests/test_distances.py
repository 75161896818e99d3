"""All-pairs frame distances: point cloud (Kovar et al. 2002) and momentum, against per-pair numpy loops."""

import json
import os
import pathlib
import socket
import subprocess
import sys
import textwrap

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.optimize

import jaxmotion

REPO = pathlib.Path(__file__).resolve().parent.parent
K = 5  # window frames (at 30 fps)


@pytest.fixture(scope="module")
def clips(cmu_dir):
    """Two real CMU walks (16_11 at 0.96 m/s, 16_21 at 1.70 m/s): 55 frames each at 30 fps, with momenta."""
    out = []
    for name in ("16_11", "16_21"):
        motion = jaxmotion.trim(jaxmotion.load(cmu_dir / f"{name}.amc.gz"), 0, 220)
        positions, _ = jaxmotion.forward_kinematics(motion)
        body = jaxmotion.momentum(motion, jaxmotion.body_model(motion.skeleton))
        out.append(tuple(np.asarray(x)[::4] for x in (positions, body.linear, body.angular)))
    return out


def brute_force(a, b, k, joint_weights=None, frame_weights=None):
    """Kovar's closed form for every pair of windows, one pair at a time, with the paper's unit-sum weights."""
    joints = a.shape[1]
    v = np.full(joints, 1 / joints) if joint_weights is None else joint_weights
    u = np.full(k, 1 / k) if frame_weights is None else frame_weights
    w = (u[:, None] * v[None, :]).ravel()
    scale = w.sum()  # the kernel's D is Σ w ‖·‖² with the weights as given
    w = w / scale
    na, nb = a.shape[0] - k + 1, b.shape[0] - k + 1
    d, theta, x0, z0 = (np.zeros((na, nb)) for _ in range(4))
    for i in range(na):
        p = a[i : i + k].reshape(-1, 3)
        for j in range(nb):
            q = b[j : j + k].reshape(-1, 3)
            xb, zb, xq, zq = w @ p[:, 0], w @ p[:, 2], w @ q[:, 0], w @ q[:, 2]
            num = w @ (p[:, 0] * q[:, 2] - q[:, 0] * p[:, 2]) - (xb * zq - xq * zb)
            den = w @ (p[:, 0] * q[:, 0] + p[:, 2] * q[:, 2]) - (xb * xq + zb * zq)
            t = np.arctan2(num, den)  # atan2, not atan: the minimum rather than the maximum
            c, s = np.cos(t), np.sin(t)
            x0[i, j], z0[i, j] = xb - xq * c - zq * s, zb + xq * s - zq * c
            moved = np.stack(
                [c * q[:, 0] + s * q[:, 2] + x0[i, j], q[:, 1], -s * q[:, 0] + c * q[:, 2] + z0[i, j]], 1
            )
            d[i, j] = scale * (w @ np.sum((p - moved) ** 2, axis=1))
            theta[i, j] = t
    return d, theta, x0, z0


def numerical_minimum(p, q):
    """min over θ (scipy, from a grid) of the cloud distance, the translation given θ by least squares."""

    def cost(theta):
        c, s = np.cos(theta), np.sin(theta)
        moved = np.stack([c * q[:, 0] + s * q[:, 2], q[:, 1], -s * q[:, 0] + c * q[:, 2]], 1)
        shift, *_ = np.linalg.lstsq(
            np.tile(np.eye(2), (len(p), 1)), (p - moved)[:, [0, 2]].ravel(), rcond=None
        )
        return np.mean(np.sum((p - moved - np.array([shift[0], 0, shift[1]])) ** 2, axis=1))

    grid = np.linspace(-np.pi, np.pi, 73)
    best = grid[np.argmin([cost(t) for t in grid])]
    result = scipy.optimize.minimize_scalar(
        cost, bounds=(best - 0.1, best + 0.1), method="bounded", options={"xatol": 1e-12}
    )
    return result.fun, result.x


def wrap(angle):
    return np.angle(np.exp(1j * angle))


def test_float64_matches_per_pair_closed_form_and_numerical_minimum(clips):
    (a, _, _), (b, _, _) = clips
    rng = np.random.default_rng(0)
    v, u = rng.uniform(0.2, 1.0, a.shape[1]), rng.uniform(0.2, 1.0, K)
    d, alignment = jaxmotion.point_cloud_distance(
        a, b, window=K, joint_weights=v, frame_weights=u, return_alignment=True, dtype=jnp.float64
    )
    ref, theta, x0, z0 = brute_force(a, b, K, v, u)
    assert d.shape == ref.shape == (a.shape[0] - K + 1, b.shape[0] - K + 1)
    assert np.max(np.abs(d - ref) / ref) < 1e-10
    assert np.max(np.abs(wrap(alignment.theta - theta))) < 1e-9
    assert np.max(np.abs(alignment.x0 - x0)) < 1e-9 and np.max(np.abs(alignment.z0 - z0)) < 1e-9

    plain, plain_alignment = jaxmotion.point_cloud_distance(
        a, b, window=K, return_alignment=True, dtype=jnp.float64
    )
    for i, j in rng.integers(0, [d.shape[0], d.shape[1]], size=(12, 2)):
        best, at = numerical_minimum(a[i : i + K].reshape(-1, 3), b[j : j + K].reshape(-1, 3))
        assert abs(plain[i, j] - best) < 1e-10 * best
        assert abs(wrap(plain_alignment.theta[i, j] - at)) < 1e-5


@pytest.mark.parametrize("offset", [0.0, 1000.0])
def test_float32_within_1e_4_of_the_median(clips, offset):
    # 1 km from the origin the raw sums of products lose every digit in float32; local coordinates keep them.
    (a, _, _), (b, _, _) = clips
    shift = np.array([offset, 0.0, -offset])
    ref, *_ = brute_force(a, b, K)
    d32 = jaxmotion.point_cloud_distance(a + shift, b - shift, window=K, tile=24)
    assert d32.dtype == jnp.float32
    error = np.max(np.abs(np.asarray(d32, np.float64) - ref)) / np.median(ref)
    assert error < 1e-4, error


def test_moved_copy_has_zero_diagonal_and_alignment_undoes_the_move(clips):
    (a, _, _), _ = clips
    theta, shift = 2.3, np.array([4.0, 0.0, -7.5])
    c, s = np.cos(theta), np.sin(theta)
    rotation = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    moved = a @ rotation.T + shift
    d, alignment = jaxmotion.point_cloud_distance(
        a, moved, window=K, return_alignment=True, dtype=jnp.float64
    )
    ref, *_ = brute_force(a, a, K)
    assert np.max(np.abs(np.diag(d))) < 1e-12 * np.median(ref)
    off = ~np.eye(d.shape[0], dtype=bool)
    assert np.max(np.abs(d - ref)[off] / ref[off]) < 1e-10
    assert np.allclose(np.diag(alignment.theta), -theta, atol=1e-10)
    for i in (0, 17, d.shape[0] - 1):
        one = jax.tree.map(lambda x, i=i: x[i, i], alignment)
        assert np.max(np.abs(one.apply(jnp.asarray(moved[i : i + K])) - a[i : i + K])) < 1e-10
    d32 = jaxmotion.point_cloud_distance(a, moved, window=K)
    assert np.max(np.abs(np.diag(d32))) < 1e-4 * np.median(ref)


def test_gradients_match_finite_differences_and_are_finite_at_zero_distance(clips):
    (a, _, _), (b, _, _) = clips
    a, b = a[:20], b[:18]
    weights = jnp.asarray(np.random.default_rng(1).uniform(0.5, 1.5, a.shape[1]))
    frames = jnp.linspace(1.0, 0.5, K)
    pick = jnp.asarray(np.random.default_rng(2).normal(size=(a.shape[0] - K + 1, b.shape[0] - K + 1)))

    def loss(v, u):
        d = jaxmotion.point_cloud_distance(
            a, b, window=K, joint_weights=v, frame_weights=u, dtype=jnp.float64
        )
        return jnp.sum(pick * d)

    grad_v, grad_u = jax.grad(loss, argnums=(0, 1))(weights, frames)
    # Central differences with a large step: the sum cancels large terms, so small steps drown in rounding.
    eps = 1e-3
    for index in (0, 7, 30):
        e = jnp.zeros_like(weights).at[index].set(eps)
        fd = (loss(weights + e, frames) - loss(weights - e, frames)) / (2 * eps)
        assert abs(grad_v[index] - fd) < 1e-7 * max(abs(fd), 1e-3)
    e = jnp.zeros_like(frames).at[2].set(eps)
    fd = (loss(weights, frames + e) - loss(weights, frames - e)) / (2 * eps)
    assert abs(grad_u[2] - fd) < 1e-7 * max(abs(fd), 1e-3)

    # Zero distance: a clip against a moved copy of itself, and a degenerate cloud on the vertical axis
    # (a = b = 0 in the closed form). The distance stays zero for any weights, so the gradient is zero.
    c, s = np.cos(0.7), np.sin(0.7)
    moved = a @ np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]).T + np.array([1.0, 0.0, 2.0])
    pole = a * np.array([0.0, 1.0, 0.0])

    @jax.jit
    @jax.grad
    def diagonal(v, base, other):
        d, t = jaxmotion.point_cloud_distance(
            base, other, window=K, joint_weights=v, return_alignment=True, dtype=jnp.float64
        )
        return jnp.sum(jnp.diag(d)) + jnp.sum(jnp.diag(t.theta))

    g = diagonal(weights, a, moved)
    assert np.all(np.isfinite(g)) and np.max(np.abs(g)) < 1e-12
    assert np.all(np.isfinite(diagonal(weights, pole, pole)))


def test_tiled_equals_untiled_and_vmap_equals_loop(clips):
    (a, _, _), (b, _, _) = clips
    whole = jaxmotion.point_cloud_distance(a, b, window=K, return_alignment=True, dtype=jnp.float64)
    tiled = jaxmotion.point_cloud_distance(
        a, b, window=K, return_alignment=True, dtype=jnp.float64, tile=(7, 5)
    )
    for x, y in zip(jax.tree.leaves(whole), jax.tree.leaves(tiled), strict=True):
        assert np.max(np.abs(x - y)) < 1e-12
    batch = np.stack([b, b[::-1], b + 1.0])
    mapped = jax.vmap(lambda c: jaxmotion.point_cloud_distance(a, c, window=K, dtype=jnp.float64))(batch)
    for c, d in zip(batch, mapped, strict=True):
        assert np.max(np.abs(d - jaxmotion.point_cloud_distance(a, c, window=K, dtype=jnp.float64))) < 1e-12


@pytest.mark.parametrize("tile", [512, 7, (7, 5)])
def test_clip_against_itself_matches_brute_force(clips, tile):
    # Square tiles take the symmetric path (the upper triangle's tiles, overlapping at the end for 7, then
    # mirrored, the alignments inverted); (7, 5) computes every tile.
    (a, _, _), _ = clips
    ref, theta, x0, z0 = brute_force(a, a, K)
    d = jaxmotion.point_cloud_distance(a, window=K, dtype=jnp.float64, tile=tile)
    assert np.max(np.abs(d - ref)) < 1e-10 * np.median(ref)
    _, alignment = jaxmotion.point_cloud_distance(
        a, window=K, return_alignment=True, dtype=jnp.float64, tile=tile
    )
    assert np.max(np.abs(wrap(alignment.theta - theta))) < 1e-9
    assert np.max(np.abs(alignment.x0 - x0)) < 1e-9 and np.max(np.abs(alignment.z0 - z0)) < 1e-9


def brute_candidates(d, per_row, threshold, minima, exclude):
    """Each row's best local minima of `d`, from the dense matrix, entry by entry."""
    n, m = d.shape
    out = []
    for i in range(n):
        row = []
        for j in range(m):
            near = [(0, -1), (0, 1)] if minima == "row" else [(p, q) for p in (-1, 0, 1) for q in (-1, 0, 1)]
            if (
                all(
                    d[i, j] <= d[i + p, j + q]
                    for p, q in near
                    if (p, q) != (0, 0) and 0 <= i + p < n and 0 <= j + q < m
                )
                and d[i, j] < threshold
                and abs(i - j) >= exclude
            ):
                row.append((d[i, j], j))
        out.append(sorted(row)[:per_row])
    return out


@pytest.mark.parametrize(
    ("minima", "exclude", "same", "tile"),
    [("2d", 0, False, (9, 8)), ("row", 3, True, (9, 8)), ("2d", 1, True, 9)],
)
def test_candidates_are_the_dense_matrix_local_minima(clips, minima, exclude, same, tile):
    # A square tile on a clip against itself with "2d" minima takes the symmetric path (upper tiles only,
    # each also offering its columns' candidates to the rows below). A clip against itself excludes its
    # diagonal: a valley of zeros whose local minima are decided by rounding at 1e-17, which differs
    # between the dense matrix's tiles and the candidates' tiles.
    (a, _, _), (b, _, _) = clips
    b = a if same else b
    dense, alignment = jaxmotion.point_cloud_distance(
        a, b, window=K, dtype=jnp.float64, return_alignment=True
    )
    dense = np.asarray(dense)
    threshold = float(np.quantile(dense, 0.6))
    found = jaxmotion.point_cloud_candidates(
        a,
        None if same else b,
        window=K,
        per_row=3,
        threshold=threshold,
        minima=minima,
        exclude=exclude,
        tile=tile,
        dtype=jnp.float64,
    )
    expected = brute_candidates(dense, 3, threshold, minima, exclude)
    assert sum(len(r) for r in expected) > 10
    for i, row in enumerate(expected):
        count = len(row)
        assert list(found.index[i, :count]) == [j for _, j in row]
        assert np.allclose(found.distance[i, :count], [x for x, _ in row], rtol=1e-12)
        assert np.all(found.index[i, count:] == -1) and np.all(np.isinf(found.distance[i, count:]))
        cols = np.asarray(found.index[i, :count])
        assert np.allclose(found.alignment.theta[i, :count], alignment.theta[i, cols], atol=1e-10)
        assert np.allclose(found.alignment.x0[i, :count], alignment.x0[i, cols], atol=1e-10)
        assert np.allclose(found.alignment.z0[i, :count], alignment.z0[i, cols], atol=1e-10)


def test_float32_atan2_matches_numpy_with_the_exact_gradient():
    # The alignments' vectorised float32 atan2, over every octant, the axes and the octant boundaries, at
    # magnitudes from 1e-20 to 1e20, against numpy's float64 atan2 of the same float32 inputs.
    from jaxmotion._alignment import safe_atan2

    rng = np.random.default_rng(0)
    tiny = rng.choice([-1, 1], 2000) * 10.0 ** rng.uniform(-8, -3, 2000)
    angles = np.concatenate(
        [rng.uniform(-np.pi, np.pi, 20000), np.arange(-8, 9) * np.pi / 8, tiny, np.pi - tiny]
    )
    radii = 10.0 ** rng.uniform(-20, 20, angles.shape)
    y, x = (radii * np.sin(angles)).astype(np.float32), (radii * np.cos(angles)).astype(np.float32)
    got = jax.jit(safe_atan2)(jnp.asarray(y), jnp.asarray(x))
    assert got.dtype == jnp.float32
    expected = np.arctan2(y.astype(np.float64), x.astype(np.float64))
    error = np.angle(np.exp(1j * (np.asarray(got, np.float64) - expected)))  # ±π are the same angle
    assert np.max(np.abs(error)) < 4e-7
    small = (np.abs(expected) < 1e-3) & (expected != 0)
    assert np.max(np.abs(error[small] / expected[small])) < 3e-7
    assert safe_atan2(jnp.float32(0), jnp.float32(0)) == 0

    grad = jax.vmap(jax.grad(safe_atan2, argnums=(0, 1)))(jnp.asarray(y), jnp.asarray(x))
    radius2 = x.astype(np.float64) ** 2 + y.astype(np.float64) ** 2
    np.testing.assert_allclose(grad[0], x / radius2, rtol=1e-5)
    np.testing.assert_allclose(grad[1], -y / radius2, rtol=1e-5)
    assert jax.grad(safe_atan2, argnums=(0, 1))(jnp.float32(0), jnp.float32(0)) == (0, 0)


def _momenta(linear, angular):
    """A `Momentum` of the given momenta alone (the distances read no centre of mass)."""
    return jaxmotion.Momentum(linear=jnp.asarray(linear), angular=jnp.asarray(angular))


def test_momentum_distance_raw_and_heading_invariant(clips):
    (a, pa, la), (b, pb, lb) = clips
    lin, ang = jaxmotion.momentum_distance(_momenta(pa, la), _momenta(pb, lb), dtype=jnp.float64)
    ref_lin = np.array([[np.linalg.norm(x - y) for y in pb] for x in pa])
    ref_ang = np.array([[np.linalg.norm(x - y) for y in lb] for x in la])
    assert np.allclose(lin, ref_lin, rtol=1e-12) and np.allclose(ang, ref_ang, rtol=1e-12)
    lin32, _ = jaxmotion.momentum_distance(_momenta(pa, la), _momenta(pb, lb))
    assert lin32.dtype == jnp.float32 and np.max(np.abs(lin32 - ref_lin)) < 1e-5 * np.median(ref_lin)

    _, alignment = jaxmotion.point_cloud_distance(a, b, window=K, return_alignment=True, dtype=jnp.float64)
    offset = K // 2
    lin, ang = jaxmotion.momentum_distance(
        _momenta(pa, la), _momenta(pb, lb), alignment=alignment, offset=offset, dtype=jnp.float64
    )
    theta = np.asarray(alignment.theta)
    for i, j in [(0, 0), (3, 40), (45, 12), (20, 20)]:
        c, s = np.cos(theta[i, j]), np.sin(theta[i, j])
        rotation = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
        assert np.isclose(lin[i, j], np.linalg.norm(pa[i + offset] - rotation @ pb[j + offset]), rtol=1e-12)
        assert np.isclose(ang[i, j], np.linalg.norm(la[i + offset] - rotation @ lb[j + offset]), rtol=1e-12)
    # A walk turned about the vertical: raw distances see the turn, heading-invariant ones do not.
    c, s = np.cos(1.0), np.sin(1.0)
    turn = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    _, self_turned = jaxmotion.point_cloud_distance(
        a, a @ turn.T, window=K, return_alignment=True, dtype=jnp.float64
    )
    lin, ang = jaxmotion.momentum_distance(
        _momenta(pa, la),
        _momenta(pa @ turn.T, la @ turn.T),
        alignment=self_turned,
        offset=offset,
        dtype=jnp.float64,
    )
    raw, _ = jaxmotion.momentum_distance(
        _momenta(pa, la), _momenta(pa @ turn.T, la @ turn.T), dtype=jnp.float64
    )
    assert np.max(np.abs(np.diag(lin))) < 1e-9 * np.median(raw) and np.max(
        np.abs(np.diag(ang))
    ) < 1e-9 * np.median(raw)
    assert np.min(np.diag(np.asarray(raw))) > 0.1 * np.median(raw)
    g = jax.grad(
        lambda p: jnp.sum(jaxmotion.momentum_distance(_momenta(p, p), _momenta(p, p), dtype=jnp.float64)[0])
    )(jnp.asarray(pa))
    assert np.all(np.isfinite(g))


def test_momentum_distance_is_nan_only_where_a_momentum_is_not_finite(clips):
    """Issue #16: a guarded square root used to read NaN as 0, a perfect match."""
    (a, pa, la), (b, pb, lb) = clips
    pa, la, lb = pa.copy(), la.copy(), lb.copy()
    pa[3, 1], la[7, 0], lb[11, 2] = np.nan, np.inf, np.nan
    lin, ang = jaxmotion.momentum_distance(_momenta(pa, la), _momenta(pb, lb), dtype=jnp.float64)
    ref_lin = np.linalg.norm(pa[:, None] - pb[None], axis=-1)  # numpy: NaN in, NaN out
    with np.errstate(invalid="ignore"):
        ref_ang = np.linalg.norm(la[:, None] - lb[None], axis=-1)
    ref_ang[7] = np.nan  # inf - finite is inf in numpy; the kernel calls every non-finite input unknown
    for got, ref in ((lin, ref_lin), (ang, ref_ang)):
        got = np.asarray(got)
        assert np.array_equal(np.isnan(got), np.isnan(ref)) and np.isnan(ref).any()
        assert np.allclose(got[~np.isnan(ref)], ref[~np.isnan(ref)], rtol=1e-12)
        assert np.all(got[~np.isnan(ref)] > 0)
    # With alignments: NaN exactly at the pairs that compare a non-finite frame, or whose theta is NaN.
    _, alignment = jaxmotion.point_cloud_distance(a, b, window=K, return_alignment=True, dtype=jnp.float64)
    theta = np.asarray(alignment.theta).copy()
    theta[20, 30] = np.nan
    lin, ang = jaxmotion.momentum_distance(
        _momenta(pa, la), _momenta(pb, lb), alignment=theta, offset=0, dtype=jnp.float64
    )
    expected = np.zeros(theta.shape, bool)
    expected[3] = True
    expected[20, 30] = True
    assert np.array_equal(np.isnan(np.asarray(lin)), expected)
    expected[3] = False
    expected[7], expected[:, 11] = True, True
    assert np.array_equal(np.isnan(np.asarray(ang)), expected)

    # Gradients of the finite entries, taken through the kernel, are finite (the double `where`).
    def loss(p, q):
        d, _ = jaxmotion.momentum_distance(_momenta(p, p), _momenta(q, q), dtype=jnp.float64)
        return jnp.sum(jnp.where(jnp.isnan(d), 0, d))

    grads = jax.grad(loss, argnums=(0, 1))(jnp.asarray(pa), jnp.asarray(pb))
    assert np.all(np.isfinite(np.delete(np.asarray(grads[0]), 3, axis=0))) and np.all(np.isfinite(grads[1]))


def test_bad_input_names_the_parameter(clips):
    (a, pa, la), _ = clips
    with pytest.raises(ValueError, match="window"):
        jaxmotion.point_cloud_distance(a, window=0)
    with pytest.raises(ValueError, match="fewer than window"):
        jaxmotion.point_cloud_distance(a[:3], window=K)
    with pytest.raises(ValueError, match="joint_weights"):
        jaxmotion.point_cloud_distance(a, window=K, joint_weights=jnp.ones(3))
    with pytest.raises(ValueError, match="frame_weights"):
        jaxmotion.point_cloud_distance(a, window=K, frame_weights=jnp.ones(K + 1))
    with pytest.raises(ValueError, match="same joints"):
        jaxmotion.point_cloud_distance(a, a[:, :5], window=K)
    with pytest.raises(ValueError, match="frames, joints, 3"):
        jaxmotion.point_cloud_distance(a[..., :2], window=K)
    with pytest.raises(ValueError, match="dtype"):
        jaxmotion.point_cloud_distance(a, window=K, dtype=jnp.float16)
    with pytest.raises(ValueError, match="per_row"):
        jaxmotion.point_cloud_candidates(a, window=K, per_row=0)
    # Issue #16: weights that are zero in total, NaN or negative gave an all-NaN matrix, or were accepted.
    joints = a.shape[1]
    bad_weights = {
        "must not all be zero": np.zeros(joints),
        "must be finite": np.r_[np.nan, np.ones(joints - 1)],
        "must be non-negative": np.r_[-1.0, np.ones(joints - 1)],
    }
    # Traced (the weights of a fit), the same checks are run-time errors naming the parameter (equinox's
    # EquinoxRuntimeError is a RuntimeError).
    traced_joints = eqx.filter_jit(lambda v: jaxmotion.point_cloud_distance(a, window=K, joint_weights=v))
    traced_frames = eqx.filter_jit(lambda u: jaxmotion.point_cloud_distance(a, window=K, frame_weights=u))
    for message, w in bad_weights.items():
        for kernel in (jaxmotion.point_cloud_distance, jaxmotion.point_cloud_candidates):
            with pytest.raises(ValueError, match=f"joint_weights {message}"):
                kernel(a, window=K, joint_weights=w)
            with pytest.raises(ValueError, match=f"frame_weights {message}"):
                kernel(a, window=K, frame_weights=w[:K] if message != "must not all be zero" else np.zeros(K))
        with pytest.raises(RuntimeError, match=f"joint_weights {message}"):
            traced_joints(w)
        with pytest.raises(RuntimeError, match=f"frame_weights {message}"):
            traced_frames(w[:K] if message != "must not all be zero" else np.zeros(K))
    with pytest.raises(ValueError, match="joint_weights must be non-negative"):
        jaxmotion.transition_database(
            [a], [pa], [la], window=K, joint_weights=np.r_[-1.0, np.ones(joints - 1)]
        )
    # A single zero weight (a joint left out) is allowed: D then equals the matrix without that joint.
    one_out = np.r_[0.0, np.ones(joints - 1)]
    np.testing.assert_allclose(
        jaxmotion.point_cloud_distance(a, window=K, joint_weights=one_out, dtype=jnp.float64),
        jaxmotion.point_cloud_distance(a[:, 1:], window=K, joint_weights=one_out[1:], dtype=jnp.float64),
        rtol=1e-9,
        atol=1e-12,
    )
    with pytest.raises(ValueError, match="offset"):
        jaxmotion.momentum_distance(
            _momenta(pa, la), _momenta(pa, la), alignment=jnp.zeros((50, 50)), offset=10
        )
    with pytest.raises(ValueError, match="angular"):
        jaxmotion.momentum_distance(_momenta(pa, la[:4]), _momenta(pa, la))


SHARDED = """
import json, sys
import jax, jax.numpy as jnp, numpy as np
jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")
import jaxmotion
data = np.load(sys.argv[1])
a, b, pa, la = data["a"], data["b"], data["pa"], data["la"]
mesh = jax.make_mesh((4,), ("rows",))
report = {"devices": len(jax.devices())}
one = jaxmotion.point_cloud_distance(a, b, window=5, return_alignment=True, dtype=jnp.float64, tile=(6, 11))
four = jaxmotion.point_cloud_distance(a, b, window=5, return_alignment=True, dtype=jnp.float64, tile=(6, 11), mesh=mesh)
report["dense"] = max(float(jnp.max(jnp.abs(x - y))) for x, y in zip(jax.tree.leaves(one), jax.tree.leaves(four)))
report["dense_devices"] = len(four[0].sharding.device_set)
one = jaxmotion.point_cloud_candidates(a, window=5, per_row=4, exclude=3, tile=(6, 11), dtype=jnp.float64)
four = jaxmotion.point_cloud_candidates(a, window=5, per_row=4, exclude=3, tile=(6, 11), dtype=jnp.float64, mesh=mesh)
report["candidates_index"] = bool(jnp.all(one.index == four.index))
report["candidates_distance"] = float(jnp.max(jnp.where(one.index >= 0, jnp.abs(one.distance - four.distance), 0)))
M = lambda p, l: jaxmotion.Momentum(linear=p, angular=l)
one = jaxmotion.momentum_distance(M(pa, la), M(pa[::-1], la[::-1]), dtype=jnp.float64)
four = jaxmotion.momentum_distance(M(pa, la), M(pa[::-1], la[::-1]), dtype=jnp.float64, mesh=mesh)
report["momentum"] = max(float(jnp.max(jnp.abs(x - y))) for x, y in zip(one, four))
grad = lambda m: jax.grad(lambda v: jnp.sum(jaxmotion.point_cloud_distance(a, b, window=5, joint_weights=v, dtype=jnp.float64, mesh=m)))(jnp.ones(a.shape[1]))
report["grad"] = float(jnp.max(jnp.abs(grad(None) - grad(mesh))))
print(json.dumps(report))
"""


def test_sharded_over_four_devices_equals_unsharded(clips, tmp_path):
    (a, pa, la), (b, _, _) = clips
    np.savez(tmp_path / "clips.npz", a=a, b=b, pa=pa, la=la)
    script = tmp_path / "sharded.py"
    script.write_text(textwrap.dedent(SHARDED))
    # XLA reads the device count when jax starts, hence the fresh process.
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4", JAX_PLATFORMS="cpu")
    out = subprocess.run(
        [sys.executable, str(script), str(tmp_path / "clips.npz")],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    report = json.loads(out.stdout.strip().splitlines()[-1])
    assert report["devices"] == 4 and report["dense_devices"] == 4
    assert report["dense"] < 1e-12
    assert report["candidates_index"] and report["candidates_distance"] < 1e-12
    assert report["momentum"] < 1e-12 and report["grad"] < 1e-9


MULTIHOST = """
import json, sys
import jax, jax.numpy as jnp, numpy as np
jax.config.update("jax_enable_x64", True)
jax.config.update("jax_cpu_collectives_implementation", "gloo")
port, process = sys.argv[2], int(sys.argv[3])
jax.distributed.initialize(coordinator_address=f"localhost:{port}", num_processes=2, process_id=process)
import jaxmotion
data = np.load(sys.argv[1])
a, b = data["a"], data["b"]
mesh = jax.make_mesh((jax.device_count(),), ("rows",))
local = jax.local_devices()[0]
one = jaxmotion.point_cloud_distance(jax.device_put(a, local), jax.device_put(b, local), window=5, dtype=jnp.float64)
every = jaxmotion.point_cloud_distance(a, b, window=5, dtype=jnp.float64, mesh=mesh)
rows = sorted(s.index[0].indices(every.shape[0])[:2] for s in every.addressable_shards)
error = max(float(np.max(np.abs(np.asarray(s.data) - np.asarray(one)[s.index]))) for s in every.addressable_shards)
print(json.dumps({"devices": jax.device_count(), "local": jax.local_device_count(), "rows": rows, "error": error}))
"""


def test_rows_split_over_two_processes_with_jax_distributed(clips, tmp_path):
    # Two processes of two CPU devices each stand in for two hosts: one global mesh of four devices. The
    # four devices divide A's 48 windows, so D stays sharded: each process holds its own rows only.
    (a, _, _), (b, _, _) = clips
    a = a[: 48 + K - 1]
    np.savez(tmp_path / "clips.npz", a=a, b=b)
    script = tmp_path / "multihost.py"
    script.write_text(textwrap.dedent(MULTIHOST))
    with socket.socket() as probe:
        probe.bind(("localhost", 0))
        port = probe.getsockname()[1]
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", JAX_PLATFORMS="cpu")
    command = [sys.executable, str(script), str(tmp_path / "clips.npz"), str(port)]
    workers = [
        subprocess.Popen(
            command + [str(i)], cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
        )
        for i in range(2)
    ]
    reports = []
    for worker in workers:
        stdout, stderr = worker.communicate(timeout=300)
        assert worker.returncode == 0, stderr[-3000:]
        reports.append(json.loads(stdout.strip().splitlines()[-1]))
    assert all(r["devices"] == 4 and r["local"] == 2 and r["error"] < 1e-12 for r in reports)
    covered = sorted(rows for r in reports for rows in r["rows"])
    windows = a.shape[0] - K + 1
    assert covered[0][0] == 0 and covered[-1][1] >= windows
    assert all(x[1] == y[0] for x, y in zip(covered, covered[1:], strict=False)), covered


@pytest.mark.parametrize(("same", "tile"), [(False, (7, 5)), (True, 7)])
def test_a_non_finite_frame_is_confined_to_the_pairs_whose_windows_hold_it(clips, same, tile):
    """Issue #16: one NaN coordinate used to make every entry NaN (the height offset and the tiles' origins
    sum over all frames), so no candidate survived anywhere. Tiles of 7 (square: the symmetric path) and
    (7, 5) put the frame's windows across tile borders."""
    (a, _, _), (b, _, _) = clips
    a, b = a[:36], b[:40]
    b = a if same else b
    bad_a, bad_b = a.copy(), b.copy()
    bad_a[20, 4, 1] = np.nan
    if not same:
        bad_b[33, 0, 0] = np.inf
    else:
        bad_b = bad_a
    ref, theta, x0, z0 = brute_force(a, b, K)  # the clean clips, pair by pair
    held = lambda frame, n: (np.arange(n) <= frame) & (np.arange(n) > frame - K)
    rows = held(20, ref.shape[0])
    cols = held(20, ref.shape[1]) if same else held(33, ref.shape[1])
    unknown = rows[:, None] | cols[None, :]
    expected = np.where(unknown, np.inf, ref)
    d, alignment = jaxmotion.point_cloud_distance(
        bad_a, None if same else bad_b, window=K, return_alignment=True, dtype=jnp.float64, tile=tile
    )
    d = np.asarray(d)
    assert np.array_equal(np.isposinf(d), unknown) and not np.isnan(d).any()
    assert np.max(np.abs(d[~unknown] - ref[~unknown])) < 1e-10 * np.median(ref)
    for got, want in ((alignment.theta, theta), (alignment.x0, x0), (alignment.z0, z0)):
        got = np.asarray(got)
        assert np.array_equal(np.isnan(got), unknown)
        assert np.max(np.abs(wrap(got - want))[~unknown]) < 1e-9
    d32 = jaxmotion.point_cloud_distance(bad_a, None if same else bad_b, window=K, tile=tile)
    assert np.array_equal(np.isposinf(np.asarray(d32)), unknown)

    # Gradients: those of the finite entries equal the clean clips' (the same entries, summed).
    weights = jnp.asarray(np.random.default_rng(3).uniform(0.5, 1.5, a.shape[1]))

    def loss(v, p, q):
        out = jaxmotion.point_cloud_distance(p, q, window=K, joint_weights=v, dtype=jnp.float64, tile=tile)
        return jnp.sum(jnp.where(unknown, 0, out))

    bad_b_arg, b_arg = (None, None) if same else (bad_b, b)
    g_bad = jax.grad(loss, argnums=(0, 1))(weights, bad_a, bad_b_arg)
    g_clean = jax.grad(loss, argnums=(0, 1))(weights, a, b_arg)
    assert np.all(np.isfinite(g_bad[0])) and np.all(np.isfinite(g_bad[1]))
    np.testing.assert_allclose(g_bad[0], g_clean[0], rtol=1e-9)

    # Candidates: the local minima of the confined matrix; rows holding the frame have none.
    threshold = float(np.quantile(ref, 0.6))
    exclude = 1 if same else 0
    found = jaxmotion.point_cloud_candidates(
        bad_a,
        None if same else bad_b,
        window=K,
        per_row=3,
        threshold=threshold,
        exclude=exclude,
        tile=9 if same else (9, 8),
        dtype=jnp.float64,
    )
    want = brute_candidates(expected, 3, threshold, "2d", exclude)
    assert sum(len(r) for r in want) > 3 and all(not want[i] for i in np.flatnonzero(rows))
    for i, row in enumerate(want):
        assert list(found.index[i, : len(row)]) == [j for _, j in row]
        assert np.all(found.index[i, len(row) :] == -1)
        assert np.allclose(found.distance[i, : len(row)], [x for x, _ in row], rtol=1e-9)

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp
from test_bvh import numpy_fk, numpy_local_translations, world_points

import jaxmotion

ORDERS = ("XYZ", "XZY", "YXZ", "YZX", "ZXY", "ZYX")


@pytest.mark.parametrize("order", ORDERS)
def test_euler_matches_scipy_and_inverts(order):
    rng = np.random.default_rng(0)
    angles = rng.uniform([-np.pi, -1.5, -np.pi], [np.pi, 1.5, np.pi], size=(20, 3))
    expected = Rotation.from_euler(order, angles).as_matrix()
    # numpy in, numpy out; and the same under jit.
    np.testing.assert_allclose(jaxmotion.euler_to_matrix(angles, order), expected, atol=1e-12)
    np.testing.assert_allclose(jaxmotion.matrix_to_euler(expected, order), angles, atol=1e-9)
    in_jax = jax.jit(lambda a: jaxmotion.matrix_to_euler(jaxmotion.euler_to_matrix(a, order), order))
    np.testing.assert_allclose(in_jax(jnp.asarray(angles)), angles, atol=1e-9)


def test_rotation_log_exp_quaternion_against_scipy_and_finite_gradient_at_identity():
    rotations = Rotation.random(50, random_state=1)
    rotvec = rotations.as_rotvec()
    matrices = jnp.asarray(rotations.as_matrix())
    log, exp, quat = (
        jax.jit(jaxmotion.rotation_log),
        jax.jit(jaxmotion.rotation_exp),
        jax.jit(jaxmotion.matrix_to_quaternion),
    )
    np.testing.assert_allclose(log(matrices), rotvec, atol=1e-9)
    np.testing.assert_allclose(exp(jnp.asarray(rotvec)), rotations.as_matrix(), atol=1e-12)
    q = np.asarray(quat(matrices))
    scipy_q = rotations.as_quat()[:, [3, 0, 1, 2]]
    np.testing.assert_allclose(np.abs(np.sum(q * scipy_q, axis=1)), 1.0, atol=1e-12)
    np.testing.assert_allclose(
        jaxmotion.quaternion_to_matrix(jnp.asarray(q)), rotations.as_matrix(), atol=1e-12
    )
    # d/dε log(exp(ε v)) = v at ε = 0: finite, and exact.
    v = jnp.array([0.3, -0.2, 0.5])
    jac = jax.jit(jax.jacobian(lambda e: jaxmotion.rotation_log(jaxmotion.rotation_exp(e * v))))(0.0)
    np.testing.assert_allclose(jac, v, atol=1e-9)
    grad = jax.jit(jax.grad(lambda m: jnp.sum(jaxmotion.rotation_log(m) ** 2)))(jnp.eye(3))
    assert np.all(np.isfinite(grad))


def test_forward_kinematics_matches_numpy_loop_and_vmaps(cmu_dir, bandai_dir):
    for motion in (
        jaxmotion.load(cmu_dir / "16_12.amc.gz"),
        jaxmotion.load(bandai_dir / "walk_giant_001.bvh.gz"),
    ):
        short = jaxmotion.trim(motion, 10, 50)
        pos, ori = jaxmotion.forward_kinematics(short)
        ref_pos, ref_ori = numpy_fk(short.skeleton.parents, short.rotations, numpy_local_translations(short))
        np.testing.assert_allclose(pos, ref_pos, atol=1e-12)
        np.testing.assert_allclose(ori, ref_ori, atol=1e-12)
        # vmap over two stacked clips of the same skeleton equals one call per clip.
        other = jaxmotion.trim(motion, 60, 100)
        batch = jax.tree_util.tree_map(lambda a, b: jnp.stack([a, b]), short, other)
        stacked, _ = eqx.filter_vmap(jaxmotion.forward_kinematics)(batch)
        np.testing.assert_allclose(stacked[1], jaxmotion.forward_kinematics(other)[0], atol=1e-12)


def test_clips_in_one_frame_bucket_share_a_compilation_and_match_the_numpy_loop_at_every_frame(
    cmu_dir, bandai_dir
):
    from jaxmotion._clips import _resample
    from jaxmotion._kinematics import _forward_kinematics
    from jaxmotion._misc import frame_bucket as _frame_bucket

    # Powers of two from 64 up, by an independent formula; 70 and 101 frames are both padded to 128.
    for n in (1, 63, 64, 65, 70, 101, 128, 129, 580):
        assert _frame_bucket(n) == max(64, 2 ** int(np.ceil(np.log2(n))))
    for motion in (
        jaxmotion.load(cmu_dir / "16_31.amc.gz"),
        jaxmotion.load(bandai_dir / "walk_happy_002.bvh.gz"),
    ):
        compilations = []
        for length in (70, 101):
            clip = jaxmotion.trim(motion, 3, 3 + length)
            pos, ori = jaxmotion.forward_kinematics(clip)
            compilations.append(_forward_kinematics._cached._cache_size())
            assert pos.shape == (length, motion.skeleton.num_joints, 3)
            # Every frame, the last one included, against the joint-by-joint loop on the unpadded clip.
            ref_pos, ref_ori = numpy_fk(clip.skeleton.parents, clip.rotations, numpy_local_translations(clip))
            np.testing.assert_allclose(pos, ref_pos, rtol=0, atol=1e-12)
            np.testing.assert_allclose(ori, ref_ori, rtol=0, atol=1e-12)
            # Down to 29 fps (both new lengths in one bucket too): frame k is at k / 29 s.
            down = jaxmotion.resample(clip, 29.0)
            compilations.append(_resample._cached._cache_size())
            times = np.arange(down.num_frames) / 29.0
            source = Slerp(
                np.arange(length) / clip.frame_rate, Rotation.from_matrix(np.asarray(clip.rotations[:, 5]))
            )
            np.testing.assert_allclose(down.rotations[:, 5], source(times).as_matrix(), atol=1e-9)
            np.testing.assert_allclose(
                down.root_translation[:, 1],
                np.interp(
                    times, np.arange(length) / clip.frame_rate, np.asarray(clip.root_translation[:, 1])
                ),
                atol=1e-12,
            )
        # The second length compiled nothing new, neither kinematics nor resampling.
        assert compilations[2:] == compilations[:2]
        # Under an outer jit the kernel runs unpadded: the same numbers.
        np.testing.assert_allclose(
            eqx.filter_jit(jaxmotion.forward_kinematics)(clip)[0], pos, rtol=0, atol=1e-12
        )


def test_trim_and_resample(cmu_dir):
    motion = jaxmotion.trim(jaxmotion.load(cmu_dir / "16_15.amc.gz"), 0, 41)
    assert jaxmotion.trim(motion, -5).num_frames == 5
    with pytest.raises(ValueError, match="start"):
        jaxmotion.trim(motion, 30, 10)
    # Down to 30 fps from 120: every fourth frame, exactly.
    down = jaxmotion.resample(motion, 30.0)
    assert down.num_frames == 11 and down.frame_rate == 30.0
    np.testing.assert_allclose(down.rotations, motion.rotations[::4], atol=1e-12)
    np.testing.assert_allclose(down.root_translation, motion.root_translation[::4], atol=1e-12)
    # Up to 240 fps: midpoints are scipy's slerp of each joint and the mean of the translations.
    up = jaxmotion.resample(motion, 240.0)
    assert up.num_frames == 81
    times = np.arange(41) / 120.0
    for joint in (0, 3, 20):
        slerp = Slerp(times, Rotation.from_matrix(np.asarray(motion.rotations[:, joint])))
        np.testing.assert_allclose(
            up.rotations[:, joint], slerp(np.arange(81) / 240.0).as_matrix(), atol=1e-9
        )
    mid = 0.5 * (np.asarray(motion.root_translation[:-1]) + np.asarray(motion.root_translation[1:]))
    np.testing.assert_allclose(up.root_translation[1::2], mid, atol=1e-12)
    with pytest.raises(ValueError, match="frame_rate"):
        jaxmotion.resample(motion, 0.0)


def test_slerp_float32_of_equal_and_nearly_equal_quaternions():
    # In float32 the dot product of equal unit quaternions rounds to exactly 1 (an arccos of 0, 0 / 0 without
    # the dtype-aware floor): scipy's slerp, in float64, is the reference.
    rotations = Rotation.from_rotvec([[0.3, -0.2, 0.1], [0.3, -0.2, 0.1 + 2e-4], [0.3, -0.2, 0.1]])
    q = rotations.as_quat(scalar_first=True).astype(np.float32)
    alpha = np.float32(0.25) * np.ones(2, np.float32)
    out = np.asarray(jaxmotion.slerp(jnp.asarray(q[:2]), jnp.asarray(q[1:]), jnp.asarray(alpha)))
    assert out.dtype == np.float32 and np.all(np.isfinite(out))
    for n in range(2):
        expect = Slerp([0.0, 1.0], rotations[n : n + 2])([0.25]).as_quat(scalar_first=True)[0]
        np.testing.assert_allclose(np.abs(out[n] @ expect), 1.0, atol=1e-6)


def test_fold_root_keeps_world_poses(bandai_dir):
    raw = jaxmotion.trim(jaxmotion.read_bvh(bandai_dir / "walk_happy_001.bvh.gz"), 0, 30)
    # Give the root a real motion, so folding has something to compose.
    spin = jnp.asarray(Rotation.from_euler("y", np.linspace(0, 1, 30)[:, None]).as_matrix())
    moved = eqx.tree_at(
        lambda m: (m.rotations, m.root_translation),
        raw,
        (
            raw.rotations.at[:, 0].set(spin),
            raw.root_translation + jnp.linspace(0, 1, 30)[:, None] * jnp.array([[1.0, 0.0, 0.5]]),
        ),
    )
    folded = jaxmotion.fold_root(moved)
    np.testing.assert_allclose(world_points(folded)[1], world_points(moved)[1][:, 1:], atol=1e-12)


def test_types_name_the_bad_parameter():
    offsets = jnp.zeros((2, 3))
    with pytest.raises(ValueError, match="parents"):
        jaxmotion.Skeleton(names=("a", "b"), parents=(-1, 1), offsets=offsets)
    skeleton = jaxmotion.Skeleton(names=("a", "b"), parents=(-1, 0), offsets=offsets)
    with pytest.raises(ValueError, match="root_translation"):
        jaxmotion.Motion(skeleton, jnp.zeros((4, 2, 3, 3)), jnp.zeros((3, 3)), 30.0)
    with pytest.raises(ValueError, match="frame_rate"):
        jaxmotion.Motion(skeleton, jnp.zeros((4, 2, 3, 3)), jnp.zeros((4, 3)), 0.0)


def test_at_rate_decimates_exactly_where_resample_would_and_resamples_otherwise():
    rng = np.random.default_rng(3)
    skeleton = jaxmotion.Skeleton(
        names=("a", "b"), parents=(-1, 0), offsets=jnp.asarray(rng.normal(size=(2, 3)))
    )
    frames = 41
    rotations = jaxmotion.rotation_exp(jnp.asarray(rng.normal(scale=0.3, size=(frames, 2, 3))))
    root = jnp.asarray(rng.normal(size=(frames, 3)))
    for rate, ratio in ((120.0, 4), (30.00003, 1), (60.00006, 2)):
        motion = jaxmotion.Motion(skeleton, rotations, root, rate)
        ours = jaxmotion.at_rate(motion, 30.0)
        assert ours.frame_rate == 30.0
        # Every ratio-th frame, exactly; `resample` at the same integer ratio interpolates to the same frames.
        np.testing.assert_array_equal(ours.rotations, np.asarray(rotations)[::ratio])
        np.testing.assert_array_equal(ours.root_translation, np.asarray(root)[::ratio])
        reference = jaxmotion.resample(jaxmotion.Motion(skeleton, rotations, root, 30.0 * ratio), 30.0)
        np.testing.assert_allclose(ours.rotations, reference.rotations, atol=1e-12)
    # 29.97 fps is not 30 fps: a genuine resampling.
    motion = jaxmotion.Motion(skeleton, rotations, root, 29.97)
    ours = jaxmotion.at_rate(motion, 30.0)
    reference = jaxmotion.resample(motion, 30.0)
    assert ours.num_frames == reference.num_frames
    np.testing.assert_allclose(ours.root_translation, reference.root_translation, atol=1e-12)

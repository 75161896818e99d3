import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from test_bvh import numpy_fk, numpy_local_translations

import jaxmotion

T = 41


def _segment_state(motion, body):
    """World centres, orientations and inertias of the cylinders, by plain numpy."""
    pos, ori = numpy_fk(motion.skeleton.parents, motion.rotations, numpy_local_translations(motion))
    joints = np.array(body.joints)
    r = ori[:, joints]
    centres = pos[:, joints] + np.einsum("tbij,bj->tbi", r, 0.5 * np.asarray(body.end))
    return centres, r


def _rigid(motion, *, omega=None, velocity=None):
    """The first frame of `motion`, moved rigidly: spinning at `omega` about its COM, or translating."""
    body = jaxmotion.body_model(motion.skeleton)
    pose = jaxmotion.trim(motion, 0, 1)
    centres, _ = _segment_state(pose, body)
    m = np.asarray(body.mass)
    com = (m[:, None] * centres[0]).sum(0) / m.sum()
    times = (np.arange(T) - T // 2) / motion.frame_rate
    q = Rotation.from_rotvec(times[:, None] * (np.zeros(3) if omega is None else omega)).as_matrix()
    root0 = np.asarray(pose.root_translation[0])
    root = np.einsum("tij,j->ti", q, root0 - com) + com
    if velocity is not None:
        root = root + times[:, None] * velocity
    rotations = np.asarray(motion.rotations[:1]).repeat(T, axis=0)
    rotations[:, 0] = q @ rotations[0, 0]
    moved = jaxmotion.Motion(
        skeleton=motion.skeleton,
        rotations=jnp.asarray(rotations),
        root_translation=jnp.asarray(root),
        frame_rate=motion.frame_rate,
        joint_translations=None
        if motion.joint_translations is None
        else jnp.asarray(np.asarray(motion.joint_translations[:1]).repeat(T, axis=0)),
    )
    return moved, body


@pytest.fixture(scope="module")
def clips(cmu_dir, bandai_dir):
    return [jaxmotion.load(cmu_dir / "16_11.amc.gz"), jaxmotion.load(bandai_dir / "walk_angry_001.bvh.gz")]


def test_rigid_spin_gives_total_inertia_times_omega_and_no_linear_momentum(clips):
    omega = np.array([0.4, 1.5, -0.7])
    for clip in clips:
        moved, body = _rigid(clip, omega=omega)
        result = jaxmotion.momentum(moved, body)
        centres, r = _segment_state(moved, body)
        m = np.asarray(body.mass)
        t = T // 2
        com = (m[:, None] * centres[t]).sum(0) / m.sum()
        total = np.zeros((3, 3))
        for b in range(len(m)):
            h_vec = np.asarray(body.end[b])
            h, rad = np.linalg.norm(h_vec), float(body.radius[b])
            u = r[t, b] @ (h_vec / h if h > 0 else np.array([0.0, 1.0, 0.0]))
            i_t, i_a = m[b] * (3 * rad**2 + h**2) / 12, m[b] * rad**2 / 2
            d = centres[t, b] - com
            total += (
                i_t * (np.eye(3) - np.outer(u, u))
                + i_a * np.outer(u, u)
                + m[b] * (d @ d * np.eye(3) - np.outer(d, d))
            )
        # Central differences of a circle shrink velocities by sin(ωΔt)/(ωΔt) ≈ 1 − (ωΔt)²/6; ω itself is exact.
        sinc_error = (np.linalg.norm(omega) / moved.frame_rate) ** 2 / 6
        np.testing.assert_allclose(result.angular[t], total @ omega, rtol=1.5 * sinc_error)
        np.testing.assert_allclose(result.linear[1:-1], 0.0, atol=1e-9)
        np.testing.assert_allclose(result.com[t], com, atol=1e-12)


@pytest.mark.parametrize("scheme", ["central", "report"])
def test_rigid_translation_gives_mass_times_velocity_and_no_angular_momentum(clips, scheme):
    velocity = np.array([1.3, -0.2, 0.6])
    for clip in clips:
        moved, body = _rigid(clip, velocity=velocity)
        result = jaxmotion.momentum(moved, body, scheme=scheme)
        np.testing.assert_allclose(result.linear, np.broadcast_to(75.0 * velocity, (T, 3)), rtol=1e-9)
        np.testing.assert_allclose(result.com_velocity, np.broadcast_to(velocity, (T, 3)), rtol=1e-9)
        np.testing.assert_allclose(result.angular, 0.0, atol=1e-9)


def test_report_scheme_against_default_on_real_walks(clips):
    """How far the report's backward/Euler differences are from the default, on 1 s of each walk."""
    for clip in clips:
        short = jaxmotion.trim(clip, 0, int(clip.frame_rate))
        body = jaxmotion.body_model(short.skeleton)
        central = jaxmotion.momentum(short, body)
        report = jaxmotion.momentum(short, body, scheme="report")
        p, p_r = np.asarray(central.linear), np.asarray(report.linear)
        big_l, big_l_r = np.asarray(central.angular), np.asarray(report.angular)
        dp = np.linalg.norm(p - p_r, axis=1).mean() / np.linalg.norm(p, axis=1).mean()
        dl = np.linalg.norm(big_l - big_l_r, axis=1).mean() / np.linalg.norm(big_l, axis=1).mean()
        print(f"{clip.name}: report vs central, mean |Δp|/|p| = {dp:.3f}, mean |ΔL|/|L| = {dl:.3f}")
        # Backward differences lag by half a frame: close for p (smooth), not identical.
        assert 0 < dp < 0.15
        assert dl > 0.05


def _numpy_momentum(motion, body, scheme):
    """Centre of mass, p and L of every frame by numpy and scipy loops, on the clip as it is (no padding)."""
    centres, r = _segment_state(motion, body)
    n, dt = motion.num_frames, 1.0 / motion.frame_rate
    m = np.asarray(body.mass)
    if scheme == "central":
        # np.gradient: (x[t+1] - x[t-1]) / 2dt inside, one-sided first differences at both ends.
        v = np.gradient(centres, dt, axis=0, edge_order=1)
        pairs = [(min(t + 1, n - 1), max(t - 1, 0)) for t in range(n)]
        omega = np.stack(
            [
                Rotation.from_matrix(r[a] @ np.swapaxes(r[b], 1, 2)).as_rotvec() / ((a - b) * dt)
                for a, b in pairs
            ]
        )
    else:
        diff = np.diff(centres, axis=0) / dt
        v = np.concatenate([diff[:1], diff])
        # R = Rx Ry Rz is scipy's intrinsic "XYZ".
        theta = np.stack([Rotation.from_matrix(frame).as_euler("XYZ") for frame in r])
        step = (np.diff(theta, axis=0) + np.pi) % (2 * np.pi) - np.pi
        omega = np.concatenate([step[:1], step]) / dt
    com = np.einsum("b,tbi->ti", m, centres) / m.sum()
    linear = np.einsum("b,tbi->ti", m, v)
    com_velocity = linear / m.sum()
    angular = np.zeros((n, 3))
    for b in range(len(m)):
        h_vec, rad = np.asarray(body.end[b]), float(body.radius[b])
        h = np.linalg.norm(h_vec)
        u = h_vec / h if h > 0 else np.array([0.0, 1.0, 0.0])
        own = m[b] * (3 * rad**2 + h**2) / 12 * (np.eye(3) - np.outer(u, u)) + m[b] * rad**2 / 2 * np.outer(
            u, u
        )
        world = r[:, b] @ own @ np.swapaxes(r[:, b], 1, 2)
        angular += np.einsum("tij,tj->ti", world, omega[:, b])
        angular += m[b] * np.cross(centres[:, b] - com, v[:, b] - com_velocity)
    return com, linear, angular


@pytest.mark.parametrize("scheme", ["central", "report"])
def test_clips_in_one_frame_bucket_share_a_compilation_and_match_numpy_at_every_frame(clips, scheme):
    from jaxmotion._momentum import _momentum

    for clip in clips:
        body = jaxmotion.body_model(clip.skeleton)
        compilations = []
        # 70 and 101 frames are both padded to 128; the padding must not reach the last real frames.
        for length in (70, 101):
            short = jaxmotion.trim(clip, 5, 5 + length)
            result = jaxmotion.momentum(short, body, scheme=scheme)
            compilations.append(_momentum._cached._cache_size())
            com, linear, angular = _numpy_momentum(short, body, scheme)
            assert result.angular.shape == (length, 3)
            np.testing.assert_allclose(result.com, com, rtol=0, atol=1e-12)
            np.testing.assert_allclose(result.linear, linear, rtol=0, atol=1e-10)
            np.testing.assert_allclose(result.angular, angular, rtol=0, atol=1e-10)
        assert compilations[1] == compilations[0]
        # Under an outer jit the kernel runs unpadded: the same numbers.
        traced = eqx.filter_jit(jaxmotion.momentum)(short, body, scheme=scheme)
        np.testing.assert_allclose(traced.angular, result.angular, rtol=0, atol=1e-12)
        np.testing.assert_allclose(traced.linear, result.linear, rtol=0, atol=1e-12)


# JAX's default precision, float32, in a fresh process (this session runs in float64). With XLA:CPU's YNNPACK
# fusions, jaxlib 0.10.2's default, the spin term's batched sum came out wrong (up to 12 % of the angular
# momentum on these walks): `import jaxmotion` switches them off (`_xla_flags`).
FLOAT32_MOMENTUM = """
import sys, numpy as np, jaxmotion
clip = jaxmotion.load(sys.argv[1])
out = jaxmotion.momentum(clip, jaxmotion.body_model(clip.skeleton))
assert out.angular.dtype == np.float32, out.angular.dtype
np.savez(sys.argv[2], linear=np.asarray(out.linear), angular=np.asarray(out.angular))
"""


def test_float32_in_a_fresh_process_matches_numpy_at_every_frame(clips, cmu_dir, bandai_dir, tmp_path):
    import os
    import subprocess
    import sys

    for path, clip in zip(
        (cmu_dir / "16_11.amc.gz", bandai_dir / "walk_angry_001.bvh.gz"), clips, strict=True
    ):
        out = tmp_path / "momentum.npz"
        env = {k: v for k, v in os.environ.items() if k != "JAX_ENABLE_X64"}
        subprocess.run([sys.executable, "-c", FLOAT32_MOMENTUM, str(path), str(out)], env=env, check=True)
        got = np.load(out)
        _, linear, angular = _numpy_momentum(clip, jaxmotion.body_model(clip.skeleton), "central")
        # float32 rounding, amplified by the central differences: up to 1e-4 of each quantity's largest value.
        for name, expected in (("linear", linear), ("angular", angular)):
            np.testing.assert_allclose(
                got[name], expected, rtol=0, atol=1e-4 * np.abs(expected).max(), err_msg=name
            )


def test_gradient_is_finite_at_rest_and_matches_finite_differences(clips):
    clip = jaxmotion.trim(clips[1], 0, 12)
    body = jaxmotion.body_model(clip.skeleton)
    still = eqx.tree_at(
        lambda m: m.rotations, clip, jnp.broadcast_to(clip.rotations[:1], clip.rotations.shape)
    )

    def energy(rotvecs, motion):
        rotations = jaxmotion.rotation_exp(rotvecs) @ motion.rotations
        moved = eqx.tree_at(lambda m: m.rotations, motion, rotations)
        out = jaxmotion.momentum(moved, body)
        return jnp.sum(out.angular**2) + jnp.sum(out.linear**2) * 1e-3

    grad_fn = jax.jit(jax.grad(energy))
    zeros = jnp.zeros(clip.rotations.shape[:2] + (3,))
    assert np.all(np.isfinite(grad_fn(zeros, still)))
    g = grad_fn(zeros, clip)
    direction = jnp.asarray(np.random.default_rng(0).normal(size=zeros.shape))
    eps = 1e-5
    value = jax.jit(energy)
    fd = (value(eps * direction, clip) - value(-eps * direction, clip)) / (2 * eps)
    np.testing.assert_allclose(jnp.sum(g * direction), fd, rtol=1e-5)


def test_scheme_and_frames_are_checked(clips):
    body = jaxmotion.body_model(clips[1].skeleton)
    with pytest.raises(ValueError, match="scheme"):
        jaxmotion.momentum(clips[1], body, scheme="euler")
    with pytest.raises(ValueError, match="2 frames"):
        jaxmotion.momentum(jaxmotion.trim(clips[1], 0, 1), body)

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxmotion
from jaxmotion import fitting

WINDOW = 4


def kovar_distance(p, q, w):
    """Kovar, Gleicher & Pighin's aligned point-cloud distance, written out in numpy (RMS, metres)."""
    w = w / w.sum()
    x, z, x2, z2 = p[:, 0], p[:, 2], q[:, 0], q[:, 2]
    xb, zb, x2b, z2b = w @ x, w @ z, w @ x2, w @ z2
    theta = np.arctan2(
        w @ (x * z2 - x2 * z) - (xb * z2b - x2b * zb), w @ (x * x2 + z * z2) - (xb * x2b + zb * z2b)
    )
    c, s = np.cos(theta), np.sin(theta)
    qr = np.stack([c * x2 + s * z2, q[:, 1], -s * x2 + c * z2], axis=1)
    shift = w @ p - w @ qr
    return np.sqrt(w @ np.sum((p - qr - shift * np.array([1, 0, 1])) ** 2, axis=1))


def synthetic_problem(seed, relevant_joints, relevant_frames, joints=6, frames=90, cells=None):
    """Random poses whose transition cost is Kovar's distance on some joints and window frames only.

    The other joints and frames, and the momentum distances, are noise unrelated to the cost, so the best
    metric puts all its weight on the relevant joints and frames and none on momentum. `cells`, a
    `(WINDOW, joints)` weight, replaces the relevant joints and frames (a cost of any per-joint, per-frame
    weight).
    """
    rng = np.random.default_rng(seed)
    positions = rng.normal(size=(frames, joints, 3)) * np.array([0.3, 0.1, 0.3])
    start = np.arange(frames - WINDOW + 1)
    w_true = np.zeros((WINDOW, joints))
    w_true[np.ix_(relevant_frames, relevant_joints)] = 1.0
    w_true = (w_true if cells is None else np.asarray(cells, float)).reshape(-1)
    windows = [positions[s : s + WINDOW].reshape(-1, 3) for s in start]
    valid = np.abs(start[:, None] - start[None, :]) > WINDOW
    source, target = np.nonzero(valid)
    cost = np.array(
        [kovar_distance(windows[i], windows[j], w_true) for i, j in zip(source, target, strict=True)]
    )
    problem = fitting.FittingProblem(
        positions=jnp.asarray(positions),
        start=jnp.asarray(start),
        source=jnp.asarray(source),
        target=jnp.asarray(target),
        linear=jnp.asarray(rng.uniform(size=source.size)),
        angular=jnp.asarray(rng.uniform(size=source.size)),
        cost=jnp.asarray(cost),
        window=WINDOW,
    )
    return problem, valid, cost


# One problem and one fitting configuration for the recovery and the reproducibility tests: one compilation.
RELEVANT_JOINTS, RELEVANT_FRAMES = [0, 2, 3], [1, 2]
FIT = dict(steps=150, learning_rate=0.1, temperature=0.05, density=0.3)


@pytest.fixture(scope="module")
def recovery():
    problem, valid, cost = synthetic_problem(1, RELEVANT_JOINTS, RELEVANT_FRAMES)
    start = fitting.uniform_weights(6, WINDOW, momentum=1.0, momentum_scale=jnp.array([0.1, 0.1]))
    return problem, valid, cost, start


def test_point_cloud_kernels_match_kovar_closed_form():
    problem, valid, cost = synthetic_problem(0, [0, 1, 2], [0, 1], frames=30)
    weights = fitting.uniform_weights(6, WINDOW, active=jnp.array([1, 1, 1, 0, 0, 0], bool))
    weights = eqx.tree_at(lambda w: w.frame_logits, weights, jnp.array([0.0, 0.0, -jnp.inf, -jnp.inf]))
    # sqrt of the round-off of a zero distance is about 1e-8.
    np.testing.assert_allclose(fitting.metric_distance(weights, problem), cost, atol=1e-7)
    # The dense (tiled-kernel) matrix of the same metric, through a database of the same windows.
    w = valid.shape[0]
    zeros = jnp.zeros((w, w))
    database = jaxmotion.TransitionDatabase(
        point_cloud=zeros,
        linear=jnp.full((w, w), 2.0),
        angular=jnp.full((w, w), 3.0),
        alignment=jaxmotion.Alignment(zeros, zeros, zeros),
        clip=jnp.zeros(w, int),
        start=problem.start,
        clip_frames=(problem.positions.shape[0],),
        window=WINDOW,
    )
    hybrid = eqx.tree_at(lambda m: m.momentum_logits, weights, jnp.log(jnp.array([0.5, 0.25])))
    dense = np.asarray(fitting.metric_matrix(hybrid, problem.positions, database))
    i, j = np.nonzero(valid)
    np.testing.assert_allclose(dense[i, j], cost + 0.5 * 2.0 + 0.25 * 3.0, atol=1e-7)


def test_fitting_recovers_the_relevant_joints_and_frames(recovery):
    problem, valid, cost, start = recovery
    result = fitting.fit_metric_weights(problem, start, key=jax.random.key(0), **FIT)
    w = result.weights
    # Known best weights: equal on the relevant joints and frames (the cost's own), zero elsewhere.
    joints_true = np.isin(np.arange(6), RELEVANT_JOINTS) / len(RELEVANT_JOINTS)
    frames_true = np.isin(np.arange(WINDOW), RELEVANT_FRAMES) / len(RELEVANT_FRAMES)
    np.testing.assert_allclose(w.joint_weights, joints_true, atol=0.04)
    np.testing.assert_allclose(w.frame_weights, frames_true, atol=0.04)
    assert float(jnp.max(w.momentum_weights)) < 0.01, w.momentum_weights
    # The oracle: every row takes its cheapest valid transition and the `density` cheapest rows are kept.
    dense = np.full(valid.shape, np.inf)
    dense[valid] = cost
    best = np.sort(dense.min(axis=1))
    oracle = best[: int(0.3 * best.size)].mean()
    uniform = float(fitting.expected_transition_cost(start, problem, temperature=0.05, density=0.3))
    assert float(result.final_loss) < 0.75 * uniform
    assert float(result.final_loss) < 1.6 * oracle, (float(result.final_loss), oracle)


def test_fit_is_reproducible_with_a_seed_and_ties_joints(recovery):
    problem, _, _, start = recovery
    run = lambda seed, **kw: fitting.fit_metric_weights(problem, start, key=jax.random.key(seed), **FIT, **kw)
    a, b, c = run(7), run(7), run(8)
    np.testing.assert_array_equal(a.weights.joint_logits, b.weights.joint_logits)
    np.testing.assert_array_equal(a.loss, b.loss)
    assert not np.allclose(a.initial.joint_logits, c.initial.joint_logits)
    # The loss curve is the loss of the iterates: its first entry is the loss at the (perturbed) start.
    first = fitting.expected_transition_cost(a.initial, problem, temperature=0.05, density=0.3)
    np.testing.assert_allclose(a.loss[0], first, rtol=1e-12)
    # Tied joints keep one weight: joints 0 and 1 (one relevant, one not) and 4 and 5 (neither).
    tied = run(7, joint_groups=np.array([0, 0, 2, 3, 4, 4]))
    jw = np.asarray(tied.weights.joint_weights)
    assert jw[0] == jw[1] and jw[4] == jw[5]
    assert jw[0] != jw[4] and abs(jw[0] - jw[2]) > 0.05, jw
    with pytest.raises(ValueError, match="group 0"):
        fitting.fit_metric_weights(
            problem,
            eqx.tree_at(lambda w: w.joint_logits, start, jnp.arange(6.0)),
            key=jax.random.key(0),
            joint_groups=np.array([0, 0, 2, 3, 4, 4]),
            **FIT,
        )


def test_mirror_joint_groups():
    names = ("root", "lfemur", "rfemur", "lowerback", "Hand_L", "Hand_R", "LeftFoot", "RightFoot", "rtoes")
    assert fitting.mirror_joint_groups(names).tolist() == [0, 1, 1, 3, 4, 4, 6, 6, 8]


def small_problem():
    problem, _, _ = synthetic_problem(2, [0, 1], [0, 3], frames=40)
    return problem


def test_loss_gradient_matches_finite_differences():
    problem = small_problem()
    rng = np.random.default_rng(3)
    weights = fitting.MetricWeights(
        joint_logits=jnp.asarray(rng.normal(size=6) * 0.3),
        frame_logits=jnp.asarray(rng.normal(size=WINDOW) * 0.3),
        momentum_logits=jnp.asarray(rng.normal(size=2) - 1.0),
        momentum_scale=jnp.array([0.2, 0.1]),
    )
    loss = jax.jit(lambda w: fitting.expected_transition_cost(w, problem, temperature=0.1, density=0.4))
    grad = jax.jit(jax.grad(loss))(weights)
    assert np.all(np.asarray(grad.momentum_scale) == 0)  # the scale is fixed, not fitted
    eps = 1e-5
    for field in ("joint_logits", "frame_logits", "momentum_logits"):
        x = np.asarray(getattr(weights, field))
        numeric = []
        for k in range(x.size):
            e = np.zeros_like(x)
            e[k] = eps
            up = eqx.tree_at(lambda w, f=field: getattr(w, f), weights, jnp.asarray(x + e))
            down = eqx.tree_at(lambda w, f=field: getattr(w, f), weights, jnp.asarray(x - e))
            numeric.append((float(loss(up)) - float(loss(down))) / (2 * eps))
        np.testing.assert_allclose(getattr(grad, field), numeric, rtol=1e-5, atol=1e-9)


def test_soft_selection_tends_to_the_hard_rule():
    rng = np.random.default_rng(4)
    d = rng.uniform(size=(40, 30))
    valid = rng.uniform(size=d.shape) > 0.2
    cost = rng.uniform(size=d.shape)
    masked = np.where(valid, d, np.inf)
    best = masked.argmin(axis=1)
    kept = np.argsort(masked.min(axis=1))[:10]
    hard = cost[kept, best[kept]].mean()
    w = fitting.soft_transition_weights(
        jnp.asarray(d), temperature=1e-4, density=10 / 40, valid=jnp.asarray(valid)
    )
    assert np.all(np.asarray(w)[~valid] == 0)
    np.testing.assert_allclose(float(jnp.sum(w)), 1.0, rtol=1e-12)
    # The soft threshold is centred on the quantile, so the boundary rows count about half: allow one row.
    assert abs(float(jnp.sum(w * cost)) - hard) < 1.0 / 10
    # The selection ignores the overall scale of the metric.
    w2 = fitting.soft_transition_weights(
        jnp.asarray(7 * d), temperature=1e-4, density=0.25, valid=jnp.asarray(valid)
    )
    np.testing.assert_allclose(w2, w, atol=1e-12)


def windows_for(positions, contact):
    frames = positions.shape[0]
    zeros = jnp.zeros((frames, 3))
    return fitting.TransitionWindow(jnp.asarray(positions), zeros, zeros, jnp.asarray(contact))


def test_transition_cost_of_two_still_poses():
    # Two motionless poses, b shifted by d: the blend x = alpha a + (1 - alpha) b invents the acceleration
    # alpha'' (a - b), and a planted foot slides the whole shift |d_xz|.
    frames, dt = 12, 1 / 30
    rng = np.random.default_rng(5)
    pose = rng.normal(size=(3, 3))
    shift = np.array([0.05, 0.02, -0.03])
    alpha = np.clip(1 - (np.arange(frames) - 1) / (frames - 3), 0, 1)
    alpha = 2 * alpha**3 - 3 * alpha**2 + 1
    alpha = 1 - alpha
    a = np.broadcast_to(pose, (frames, 3, 3))
    b = a + shift
    blend = alpha[:, None, None] * a + (1 - alpha[:, None, None]) * b
    contact = np.ones((frames, 1))
    cost = fitting.transition_cost(
        windows_for(blend, contact),
        windows_for(a, contact),
        windows_for(b, contact),
        alpha=jnp.asarray(alpha),
        dt=dt,
        feet=(2,),
        mass=70.0,
    )
    np.testing.assert_allclose(cost.skate, np.hypot(shift[0], shift[2]), rtol=1e-12)
    second = (alpha[2:] - 2 * alpha[1:-1] + alpha[:-2]) / dt**2
    expected = np.sqrt(np.mean(second**2) * np.sum(shift**2))
    np.testing.assert_allclose(cost.acceleration, expected, rtol=1e-12)
    assert float(cost.linear) == 0 and float(cost.angular) == 0
    # Identical windows cost nothing, with finite gradients.
    same = windows_for(a, contact)
    zero = fitting.transition_cost(same, same, same, alpha=jnp.asarray(alpha), dt=dt, feet=(2,), mass=70.0)
    assert all(float(x) == 0 for x in jax.tree.leaves(zero))
    g = jax.jit(
        jax.grad(
            lambda p: fitting.transition_cost(
                windows_for(p, contact), same, same, alpha=jnp.asarray(alpha), dt=dt, feet=(2,), mass=70.0
            ).total(fitting.TransitionCost(1.0, 1.0, 1.0, 1.0))
        )
    )(jnp.asarray(a))
    assert np.all(np.isfinite(g))


def test_momentum_terms_are_the_excess_force_per_kilogram():
    frames, dt, mass = 8, 0.1, 50.0
    t = np.arange(frames) * dt
    alpha = np.linspace(1, 0, frames)
    positions = np.zeros((frames, 1, 3))
    contact = np.zeros((frames, 1))
    zeros = jnp.zeros((frames, 3))
    # Both sources move at constant momentum; the played motion carries a constant extra force F = 3 N.
    p_a = np.tile([1.0, 0.0, 0.0], (frames, 1))
    p_b = np.tile([0.0, 2.0, 0.0], (frames, 1))
    played = alpha[:, None] * p_a + (1 - alpha[:, None]) * p_b + np.outer(t, [0.0, 0.0, 3.0])
    w = lambda p, ang: fitting.TransitionWindow(
        jnp.asarray(positions), jnp.asarray(p), ang, jnp.asarray(contact)
    )
    blended = w(played, zeros)
    rate = (alpha[2:] - alpha[:-2]) / (2 * dt)
    cost = fitting.transition_cost(
        blended, w(p_a, zeros), w(p_b, zeros), alpha=jnp.asarray(alpha), dt=dt, feet=(0,), mass=mass
    )
    # Linear blending of constant momenta invents the force alpha' (p_a - p_b), plus the extra 3 N.
    invented = rate[:, None] * (p_a - p_b)[1:-1] + np.array([0.0, 0.0, 3.0])
    np.testing.assert_allclose(cost.linear, np.sqrt(np.mean(np.sum(invented**2, axis=1))) / mass, rtol=1e-12)
    assert float(cost.angular) == 0


def test_foot_contacts():
    dt = 0.1
    t = np.arange(20) * dt
    # Joint 0 stands on the floor, joint 1 walks at 1 m/s on the floor, joint 2 hovers 0.3 m above 0's floor.
    positions = np.zeros((20, 3, 3))
    positions[:, 1, 0] = t
    positions[:, 2, 1] = 0.3 + 0.2 * (t > 1.0)
    contact = fitting.foot_contacts(jnp.asarray(positions), feet=(0, 1, 2), dt=dt)
    # On its floor and still, each logistic ramp is 4 widths inside its threshold.
    np.testing.assert_allclose(contact[:, 0], (1 / (1 + np.exp(-4.0))) ** 2, rtol=1e-12)
    assert np.all(np.asarray(contact[:, 1]) < 0.01)
    # joint 2's floor is its own lowest point: in contact while low and still, not after it rises 0.2 m.
    assert np.all(np.asarray(contact[2:9, 2]) > 0.96) and np.all(np.asarray(contact[13:, 2]) < 0.01)
    # Clips concatenated: each keeps its own floor and its own one-sided velocities at its ends.
    second = positions[:7] + np.array([0.0, 0.5, 0.0])
    both = fitting.foot_contacts(
        jnp.asarray(np.concatenate([positions, second])), feet=(0, 1, 2), dt=dt, clip_frames=(20, 7)
    )
    alone = fitting.foot_contacts(jnp.asarray(second), feet=(0, 1, 2), dt=dt)
    np.testing.assert_allclose(both, np.concatenate([contact, alone]), rtol=1e-12)


def numpy_forward_kinematics(parents, offsets, rotations, root):
    """Joint positions by the textbook loop: x_j = x_p + R_p t_j, R_j = R_p r_j."""
    frames, joints = rotations.shape[:2]
    x = np.zeros((frames, joints, 3))
    r = np.zeros((frames, joints, 3, 3))
    for j, p in enumerate(parents):
        if p < 0:
            x[:, j], r[:, j] = root, rotations[:, j]
        else:
            x[:, j] = x[:, p] + np.einsum("tab,b->ta", r[:, p], offsets[j])
            r[:, j] = r[:, p] @ rotations[:, j]
    return x


def test_candidate_costs_on_a_real_clip_match_a_numpy_blend(cmu_dir):
    from scipy.spatial.transform import Rotation, Slerp

    motion = jaxmotion.load(cmu_dir / "16_15.amc.gz")
    # 30 fps (every 4th frame), first 60 frames: a short real walk.
    motion = jaxmotion.Motion(
        motion.skeleton, motion.rotations[:240:4], motion.root_translation[:240:4], 30.0
    )
    k, frames = 6, motion.num_frames
    names = motion.skeleton.names
    feet = tuple(names.index(n) for n in ("lfoot", "ltoes", "rfoot", "rtoes"))
    body = jaxmotion.body_model(motion.skeleton, mass=70.0)
    w = frames - k + 1
    # Only the layout and the alignments of the database matter here; one pair gets a floor motion.
    theta, x0, z0 = (np.zeros((w, w)) for _ in range(3))
    i, j = 5, 30
    theta[i, j], x0[i, j], z0[i, j] = 0.4, 0.3, -0.2
    zeros = jnp.zeros((w, w))
    database = jaxmotion.TransitionDatabase(
        point_cloud=zeros,
        linear=zeros,
        angular=zeros,
        alignment=jaxmotion.Alignment(jnp.asarray(theta), jnp.asarray(x0), jnp.asarray(z0)),
        clip=jnp.zeros(w, int),
        start=jnp.arange(w),
        clip_frames=(frames,),
        window=k,
    )
    costs, valid = fitting.candidate_costs(
        motion, database, pairs=(np.array([i, i, 0]), np.array([j, i, j])), feet=feet, body=body, batch_size=4
    )
    assert valid.tolist() == [
        True,
        False,
        False,
    ]  # (i, i) is a trivial transition, window 0 has no frame before

    rotations, root = np.asarray(motion.rotations), np.asarray(motion.root_translation)
    parents, offsets = motion.skeleton.parents, np.asarray(motion.skeleton.offsets)
    positions = numpy_forward_kinematics(parents, offsets, rotations, root)
    contact = np.asarray(fitting.foot_contacts(jnp.asarray(positions), feet=feet, dt=1 / 30))
    # The window's own blend, and a shorter one centred in the window (`blend=`): the same numpy blend
    # over that blend's span.
    shorter, _ = fitting.candidate_costs(
        motion, database, pairs=(np.array([i]), np.array([j])), feet=feet, body=body, batch_size=4, blend=3
    )
    for blend, measured in ((k, costs), (3, shorter)):
        offset = (k - blend) // 2
        x = np.arange(1, blend + 1) / blend
        alpha = np.concatenate([[1.0], 2 * x**3 - 3 * x**2 + 1, [0.0]])
        span_a = np.arange(i - 1 + offset, i + offset + blend + 1)
        span_b = np.arange(j - 1 + offset, j + offset + blend + 1)
        c, s = np.cos(0.4), np.sin(0.4)
        floor = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
        shift = np.array([0.3, 0.0, -0.2])
        rot_b = rotations[span_b].copy()
        rot_b[:, 0] = floor @ rot_b[:, 0]
        root_b = root[span_b] @ floor.T + shift
        played_rot = np.empty_like(rot_b)
        for t in range(blend + 2):
            for joint in range(len(parents)):
                pair = Rotation.from_matrix(np.stack([rotations[span_a[t], joint], rot_b[t, joint]]))
                played_rot[t, joint] = Slerp([0.0, 1.0], pair)(1 - alpha[t]).as_matrix()
        played_root = alpha[:, None] * root[span_a] + (1 - alpha[:, None]) * root_b
        played = numpy_forward_kinematics(parents, offsets, played_rot, played_root)
        a = positions[span_a]
        b = numpy_forward_kinematics(parents, offsets, rot_b, root_b)

        foot = played[:, list(feet)][..., [0, 2]]
        step = np.linalg.norm(np.diff(foot, axis=0), axis=-1)
        blended = alpha[:, None] * contact[span_a] + (1 - alpha[:, None]) * contact[span_b]
        skate = np.sum(0.5 * (blended[1:] + blended[:-1]) * step)
        np.testing.assert_allclose(measured.skate[0], skate, rtol=1e-9)

        def second(x):
            return (x[2:] - 2 * x[1:-1] + x[:-2]) * 30.0**2

        inner = alpha[1:-1, None, None]
        excess = second(played) - inner * second(a) - (1 - inner) * second(b)
        np.testing.assert_allclose(
            measured.acceleration[0], np.sqrt(np.mean(np.sum(excess**2, axis=-1))), rtol=1e-9
        )
        assert float(measured.acceleration[0]) > 1.0  # a real mismatch, far from round-off
    # Same two windows, a shorter blend: the same mismatch invented over fewer frames.
    assert float(shorter.acceleration[0]) > float(costs.acceleration[0])
    span_a = np.arange(i - 1, i + k + 1)
    # A window blended into itself invents nothing: only the skate of its own feet remains.
    for term in (costs.acceleration, costs.linear, costs.angular):
        assert abs(float(term[1])) < 1e-6, term
    own = positions[span_a][:, list(feet)][..., [0, 2]]
    c_a = contact[span_a]
    np.testing.assert_allclose(
        costs.skate[1],
        np.sum(0.5 * (c_a[1:] + c_a[:-1]) * np.linalg.norm(np.diff(own, axis=0), axis=-1)),
        rtol=1e-9,
    )


def test_nearest_candidates_pool_each_rows_nearest():
    rng = np.random.default_rng(6)
    distances = [rng.uniform(size=(12, 15)) for _ in range(3)]
    valid = rng.uniform(size=(12, 15)) > 0.3
    valid[0, :] = False
    valid[1, :] = False
    valid[1, 4] = True  # a row with fewer valid columns than per_row keeps them all
    rows, cols = fitting.nearest_candidates(distances, valid, per_row=3)
    expected = set()
    for d in distances:
        for r in range(12):
            ranked = sorted((d[r, c], c) for c in range(15) if valid[r, c])
            expected |= {(r, c) for _, c in ranked[:3]}
    assert set(zip(rows.tolist(), cols.tolist(), strict=True)) == expected
    assert len(rows) == len(expected)


def test_top_transitions_is_kovars_rule_at_a_count():
    # Two clips of 14 and 11 frames, windows of 3: 12 + 9 windows; a random distance image (no ties).
    k, frames = 3, (14, 11)
    clip = np.repeat([0, 1], [f - k + 1 for f in frames])
    offsets = np.array([0, frames[0]])
    start = np.concatenate([np.arange(f - k + 1) + o for f, o in zip(frames, offsets, strict=True)])
    w = start.size
    zeros = jnp.zeros((w, w))
    database = jaxmotion.TransitionDatabase(
        point_cloud=zeros,
        linear=zeros,
        angular=zeros,
        alignment=jaxmotion.Alignment(zeros, zeros, zeros),
        clip=jnp.asarray(clip),
        start=jnp.asarray(start),
        clip_frames=frames,
        window=k,
    )
    d = np.random.default_rng(7).uniform(size=(w, w))
    local = start - offsets[clip]
    n = np.asarray(frames)[clip]
    # Brute force: 8-neighbour minima within the clip-pair block, costable (a frame on both sides of the
    # blend, not a trivial jump within a clip), nearest first.
    candidates = []
    for i in range(w):
        for j in range(w):
            neighbours = [
                d[i + a, j + b]
                for a in (-1, 0, 1)
                for b in (-1, 0, 1)
                if (a or b)
                and 0 <= i + a < w
                and 0 <= j + b < w
                and clip[i + a] == clip[i]
                and clip[j + b] == clip[j]
            ]
            trivial = clip[i] == clip[j] and abs(start[i] - start[j]) <= k
            ok = 1 <= local[i] and local[i] + k <= n[i] - 1 and 1 <= local[j] and local[j] + k <= n[j] - 1
            if all(d[i, j] < x for x in neighbours) and ok and not trivial:
                candidates.append((d[i, j], i, j))
    candidates.sort()
    assert len(candidates) > 8
    for count in (1, 5, len(candidates), len(candidates) + 3):
        mask = fitting.top_transitions(database, d, count=count)
        expected = np.zeros((w, w), bool)
        for _, i, j in candidates[:count]:
            expected[i, j] = True
        np.testing.assert_array_equal(mask, expected)
    gate = d < np.median(d)
    mask = fitting.top_transitions(database, d, count=4, where=gate)
    expected = [(i, j) for _, i, j in candidates if gate[i, j]][:4]
    assert sorted(zip(*np.nonzero(mask), strict=True)) == sorted(expected)


def brute_force_with_velocity(p, q, w, u, mu):
    """min over floor motions of Σ w ‖p − T q‖² + mu Σ u ‖d − R d'‖², by scipy over the angle (the shift is
    the weighted centroid difference for each angle), square-rooted. `p`, `q`: (frames, joints, 3)."""
    import scipy.optimize

    d, d2 = np.diff(p, axis=0).reshape(-1, 3), np.diff(q, axis=0).reshape(-1, 3)
    p, q = p.reshape(-1, 3), q.reshape(-1, 3)

    def energy(theta):
        c, s = np.cos(theta), np.sin(theta)
        turn = lambda v: np.stack([c * v[:, 0] + s * v[:, 2], v[:, 1], -s * v[:, 0] + c * v[:, 2]], axis=1)
        qr = turn(q)
        shift = (w @ p - w @ qr) * np.array([1.0, 0.0, 1.0])
        return w @ np.sum((p - qr - shift) ** 2, axis=1) + mu * (u @ np.sum((d - turn(d2)) ** 2, axis=1))

    grid = np.linspace(-np.pi, np.pi, 721)
    best = grid[np.argmin([energy(t) for t in grid])]
    found = scipy.optimize.minimize_scalar(energy, bounds=(best - 0.01, best + 0.01), method="bounded")
    return np.sqrt(max(found.fun, 0.0))


def test_velocity_term_matches_brute_force_and_the_dense_kernels():
    problem, valid, _ = synthetic_problem(4, [0, 1], [0, 1], frames=24)
    rng = np.random.default_rng(5)
    joints = problem.positions.shape[1]
    weights = fitting.MetricWeights(
        joint_logits=jnp.asarray(rng.normal(size=joints) * 0.5),
        frame_logits=jnp.asarray(rng.normal(size=WINDOW) * 0.5),
        momentum_logits=jnp.log(jnp.array([0.5, 0.25])),
        momentum_scale=jnp.ones(2),
        velocity_logit=jnp.asarray(np.log(2.0)),
        velocity_joint_logits=jnp.asarray(rng.normal(size=joints)),
        velocity_scale=jnp.asarray(3.0),
    )
    ours = np.asarray(fitting.metric_distance(weights, problem))
    positions, start = np.asarray(problem.positions), np.asarray(problem.start)
    w = (np.asarray(weights.frame_weights)[:, None] * np.asarray(weights.joint_weights)[None, :]).reshape(-1)
    u = np.tile(np.asarray(weights.velocity_joint_weights) / (WINDOW - 1), WINDOW - 1)
    source, target = np.asarray(problem.source), np.asarray(problem.target)
    momentum = 0.5 * np.asarray(problem.linear) + 0.25 * np.asarray(problem.angular)
    for c in rng.choice(source.size, 12, replace=False):
        a, b = (positions[start[x] : start[x] + WINDOW] for x in (source[c], target[c]))
        reference = brute_force_with_velocity(a, b, w, u, 6.0) + momentum[c]
        assert ours[c] == pytest.approx(reference, rel=1e-6, abs=1e-9)
    # The dense Gram kernel: the same metric at every pair, and the tiled kernel's without velocities.
    n = valid.shape[0]
    database = jaxmotion.TransitionDatabase(
        point_cloud=jnp.zeros((n, n)),
        linear=jnp.asarray(np.where(valid, 1.0, 0.0)),
        angular=jnp.zeros((n, n)),
        alignment=jaxmotion.Alignment(*(jnp.zeros((n, n)),) * 3),
        clip=jnp.zeros(n, int),
        start=problem.start,
        clip_frames=(positions.shape[0],),
        window=WINDOW,
    )
    problem = eqx.tree_at(lambda q: (q.linear, q.angular), problem, (jnp.ones(source.size),) * 2)
    problem = eqx.tree_at(lambda q: q.angular, problem, jnp.zeros(source.size))
    dense = np.asarray(fitting.metric_matrix(weights, problem.positions, database))
    np.testing.assert_allclose(dense[source, target], fitting.metric_distance(weights, problem), atol=1e-9)
    faint = eqx.tree_at(lambda m: m.velocity_logit, weights, jnp.asarray(-800.0))  # exp underflows to 0
    off = eqx.tree_at(lambda m: m.velocity_logit, weights, jnp.asarray(-jnp.inf))  # the tiled kernel
    np.testing.assert_allclose(
        fitting.metric_matrix(faint, problem.positions, database),
        fitting.metric_matrix(off, problem.positions, database),
        atol=1e-7,
    )


def test_velocity_gradient_matches_finite_differences_and_the_fit_lowers_the_loss():
    problem = small_problem()
    rng = np.random.default_rng(8)
    weights = fitting.uniform_weights(6, WINDOW, momentum=0.3, velocity=0.5, velocity_scale=4.0)
    weights = eqx.tree_at(
        lambda w: (w.joint_logits, w.velocity_joint_logits),
        weights,
        (jnp.asarray(rng.normal(size=6) * 0.3), jnp.asarray(rng.normal(size=6) * 0.3)),
    )
    loss = jax.jit(lambda w: fitting.expected_transition_cost(w, problem, temperature=0.1, density=0.4))
    grad = jax.jit(jax.grad(loss))(weights)
    assert float(grad.velocity_scale) == 0  # fixed, not fitted
    eps = 1e-5
    for field in ("velocity_logit", "velocity_joint_logits"):
        x = np.atleast_1d(np.asarray(getattr(weights, field)))
        numeric = []
        for k in range(x.size):
            e = np.zeros_like(x)
            e[k] = eps
            shape = np.shape(getattr(weights, field))
            up, down = (
                eqx.tree_at(
                    lambda w, f=field: getattr(w, f), weights, jnp.asarray((x + sign * e).reshape(shape))
                )
                for sign in (1, -1)
            )
            numeric.append((float(loss(up)) - float(loss(down))) / (2 * eps))
        np.testing.assert_allclose(np.atleast_1d(getattr(grad, field)), numeric, rtol=1e-5, atol=1e-9)
    assert np.any(np.abs(np.asarray(grad.velocity_joint_logits)) > 1e-6)
    fit = fitting.fit_metric_weights(
        problem, weights, key=jax.random.key(0), steps=40, fit=("joints", "velocity"), noise=0.0
    )
    assert float(fit.final_loss) < float(fit.loss[0])
    moved = np.asarray(fit.weights.velocity_joint_logits) - np.asarray(weights.velocity_joint_logits)
    assert np.any(np.abs(moved) > 1e-3) and np.all(fit.weights.frame_logits == weights.frame_logits)


def test_several_densities_average_their_losses():
    problem = small_problem()
    weights = fitting.uniform_weights(6, WINDOW, momentum=0.3)
    cost = lambda d: float(fitting.expected_transition_cost(weights, problem, temperature=0.1, density=d))
    single = [cost(d) for d in (0.1, 0.4)]
    assert abs(single[0] - single[1]) > 1e-5  # the densities select differently
    assert cost((0.1, 0.4)) == pytest.approx(np.mean(single), rel=1e-12)


def low_rank_as_cells(cells):
    """The rank-`window` weights whose components are the rows of a full per-joint, per-frame weight.

    Component `r` puts frame weight 1 on frame `r` (logits `-inf` elsewhere: an exact zero) and the joint
    weights of row `r`; its share is the row's sum. So `cell_weights` is `cells / cells.sum()` exactly.
    """
    cells = np.asarray(cells, float)
    window, joints = cells.shape
    one_hot = np.where(np.eye(window, dtype=bool), 0.0, -np.inf)
    with np.errstate(divide="ignore"):
        rows = np.log(cells)
    return fitting.MetricWeights(
        joint_logits=jnp.asarray(rows[0]),
        frame_logits=jnp.asarray(one_hot[0]),
        momentum_logits=jnp.full(2, -jnp.inf),
        momentum_scale=jnp.ones(2),
        rank_logits=jnp.asarray(np.log(cells.sum(axis=1))),
        rank_frame_logits=jnp.asarray(one_hot[1:]),
        rank_joint_logits=jnp.asarray(rows[1:]),
    )


def dense_database(problem, valid):
    n = valid.shape[0]
    return jaxmotion.TransitionDatabase(
        point_cloud=jnp.zeros((n, n)),
        linear=jnp.zeros((n, n)),
        angular=jnp.zeros((n, n)),
        alignment=jaxmotion.Alignment(*(jnp.zeros((n, n)),) * 3),
        clip=jnp.zeros(n, int),
        start=problem.start,
        clip_frames=(problem.positions.shape[0],),
        window=WINDOW,
    )


def test_low_rank_and_full_cell_weights_match_kovar_and_each_other():
    problem, valid, _ = synthetic_problem(6, [0, 1], [0, 1], frames=24)
    rng = np.random.default_rng(9)
    joints = problem.positions.shape[1]
    source, target = np.asarray(problem.source), np.asarray(problem.target)
    positions, start = np.asarray(problem.positions), np.asarray(problem.start)
    database = dense_database(problem, valid)
    # A random full weight with a switched-off joint (joint 5) and a switched-off cell.
    cells = rng.uniform(0.1, 1.0, size=(WINDOW, joints))
    cells[:, 5] = 0.0
    cells[2, 1] = 0.0
    with np.errstate(divide="ignore"):
        full = fitting.MetricWeights(
            joint_logits=jnp.zeros(joints),
            frame_logits=jnp.zeros(WINDOW),
            momentum_logits=jnp.full(2, -jnp.inf),
            momentum_scale=jnp.ones(2),
            cell_logits=jnp.asarray(np.log(cells)),
        )
    low = low_rank_as_cells(cells)
    assert low.rank == WINDOW and full.rank == WINDOW
    np.testing.assert_allclose(low.cell_weights, cells / cells.sum(), rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(full.cell_weights, cells / cells.sum(), rtol=1e-12, atol=1e-15)
    # Rank = window reproduces the full weight, at the candidates and in the all-pairs kernel.
    at_pairs = np.asarray(fitting.metric_distance(full, problem))
    np.testing.assert_allclose(fitting.metric_distance(low, problem), at_pairs, rtol=1e-10, atol=1e-12)
    dense_full = np.asarray(fitting.metric_matrix(full, problem.positions, database))
    dense_low = np.asarray(fitting.metric_matrix(low, problem.positions, database))
    # sqrt of the round-off of a zero distance (the diagonal) is about 1e-8.
    np.testing.assert_allclose(dense_low, dense_full, rtol=1e-10, atol=1e-7)
    np.testing.assert_allclose(dense_full[source, target], at_pairs, atol=1e-9)
    # Both against Kovar's distance written out in numpy with that weight per point.
    for c in rng.choice(source.size, 10, replace=False):
        a, b = (positions[start[x] : start[x] + WINDOW].reshape(-1, 3) for x in (source[c], target[c]))
        assert at_pairs[c] == pytest.approx(kovar_distance(a, b, cells.reshape(-1)), rel=1e-9, abs=1e-9)
    # A random rank-2 weight: the pair form against numpy Kovar, the all-pairs kernel against the pair form.
    rank2 = fitting.MetricWeights(
        joint_logits=jnp.asarray(rng.normal(size=joints)),
        frame_logits=jnp.asarray(rng.normal(size=WINDOW)),
        momentum_logits=jnp.log(jnp.array([0.5, 0.25])),
        momentum_scale=jnp.ones(2),
        rank_logits=jnp.asarray(rng.normal(size=2)),
        rank_frame_logits=jnp.asarray(rng.normal(size=(1, WINDOW))),
        rank_joint_logits=jnp.asarray(rng.normal(size=(1, joints))),
    )
    softmax = lambda x: np.exp(x) / np.exp(x).sum()
    share = softmax(np.asarray(rank2.rank_logits))
    w = share[0] * np.outer(softmax(np.asarray(rank2.frame_logits)), softmax(np.asarray(rank2.joint_logits)))
    w += share[1] * np.outer(
        softmax(np.asarray(rank2.rank_frame_logits[0])), softmax(np.asarray(rank2.rank_joint_logits[0]))
    )
    ours = np.asarray(fitting.metric_distance(rank2, problem))
    momentum = 0.5 * np.asarray(problem.linear) + 0.25 * np.asarray(problem.angular)
    for c in rng.choice(source.size, 10, replace=False):
        a, b = (positions[start[x] : start[x] + WINDOW].reshape(-1, 3) for x in (source[c], target[c]))
        assert ours[c] == pytest.approx(kovar_distance(a, b, w.reshape(-1)) + momentum[c], rel=1e-9)
    database = eqx.tree_at(
        lambda d: d.linear, database, jnp.zeros_like(database.linear).at[source, target].set(problem.linear)
    )
    database = eqx.tree_at(
        lambda d: d.angular,
        database,
        jnp.zeros_like(database.angular).at[source, target].set(problem.angular),
    )
    dense = np.asarray(fitting.metric_matrix(rank2, problem.positions, database))
    np.testing.assert_allclose(dense[source, target], ours, atol=1e-9)
    # uniform_weights' low-rank and full starts are the uniform (separable) metric.
    base = fitting.uniform_weights(joints, WINDOW)
    for other in (
        fitting.uniform_weights(joints, WINDOW, rank=3),
        fitting.uniform_weights(joints, WINDOW, cells=True),
    ):
        np.testing.assert_allclose(other.cell_weights, base.cell_weights, rtol=1e-12)
    with pytest.raises(ValueError, match="rank - 1 components"):
        extra = dict(rank_frame_logits=jnp.zeros((2, WINDOW)), rank_joint_logits=jnp.zeros((2, joints)))
        dataclasses.replace(rank2, **extra)
    with pytest.raises(ValueError, match="cells"):
        fitting.uniform_weights(joints, WINDOW, rank=2, cells=True)


def test_low_rank_and_full_gradients_match_finite_differences():
    problem = small_problem()
    rng = np.random.default_rng(11)
    base = fitting.uniform_weights(6, WINDOW, momentum=0.3, rank=2)
    low = eqx.tree_at(
        lambda w: (w.joint_logits, w.rank_logits, w.rank_frame_logits, w.rank_joint_logits),
        base,
        tuple(
            jnp.asarray(rng.normal(size=x.shape) * 0.5)
            for x in (base.joint_logits, base.rank_logits, base.rank_frame_logits, base.rank_joint_logits)
        ),
    )
    full = fitting.uniform_weights(6, WINDOW, momentum=0.3, cells=True)
    full = eqx.tree_at(lambda w: w.cell_logits, full, jnp.asarray(rng.normal(size=(WINDOW, 6)) * 0.5))
    loss = jax.jit(lambda w: fitting.expected_transition_cost(w, problem, temperature=0.1, density=0.4))
    eps = 1e-5
    for weights, fields in (
        (low, ("rank_logits", "rank_frame_logits", "rank_joint_logits")),
        (full, ("cell_logits",)),
    ):
        grad = jax.jit(jax.grad(loss))(weights)
        for field in fields:
            x = np.asarray(getattr(weights, field))
            numeric = np.zeros(x.shape)
            for k in np.ndindex(x.shape):
                e = np.zeros_like(x)
                e[k] = eps
                up, down = (
                    eqx.tree_at(lambda w, f=field: getattr(w, f), weights, jnp.asarray(x + sign * e))
                    for sign in (1, -1)
                )
                numeric[k] = (float(loss(up)) - float(loss(down))) / (2 * eps)
            assert np.any(np.abs(numeric) > 1e-6), field
            np.testing.assert_allclose(getattr(grad, field), numeric, rtol=1e-5, atol=1e-9)
    with pytest.raises(ValueError, match="rank"):
        fitting.fit_metric_weights(
            problem, fitting.uniform_weights(6, WINDOW), key=jax.random.key(0), fit=("rank",)
        )


def test_a_non_separable_cost_is_fitted_better_by_low_rank_and_full_weights():
    """Cost = Kovar's distance on joints 0, 1 at frame 0 and joints 2, 3 at frame 3: a rank-2 weight that no
    separable one can give. With the same steps, the rank-2 and the full weights reach a lower loss than the
    separable one, and the rank-2 weight puts its mass on the true cells."""
    cells = np.zeros((WINDOW, 6))
    cells[0, :2] = cells[3, 2:4] = 1.0
    problem, _, _ = synthetic_problem(12, [], [], frames=60, cells=cells)
    fit = dict(steps=150, learning_rate=0.1, temperature=0.05, density=0.3, key=jax.random.key(1))
    losses = {}
    for name, start, groups in (
        ("separable", fitting.uniform_weights(6, WINDOW), ("joints", "frames")),
        ("rank 2", fitting.uniform_weights(6, WINDOW, rank=2), ("joints", "frames", "rank")),
        ("full", fitting.uniform_weights(6, WINDOW, cells=True), ("cells",)),
    ):
        result = fitting.fit_metric_weights(problem, start, fit=groups, **fit)
        losses[name] = float(result.final_loss)
        if name == "rank 2":
            on_true = float(jnp.sum(jnp.where(cells > 0, result.weights.cell_weights, 0.0)))
    assert losses["rank 2"] < 0.9 * losses["separable"], losses
    assert losses["full"] < 0.9 * losses["separable"], losses
    assert on_true > 0.8, on_true


def test_blend_length_is_fitted_as_a_mixture_of_the_lengths_costs():
    problem = small_problem()
    rng = np.random.default_rng(13)
    n = problem.cost.shape[0]
    # Three blend lengths: the problem's own cost, a dearer one, and one unrelated to the metric.
    rows = [problem.cost, 1.4 * problem.cost + 0.05, jnp.asarray(rng.uniform(0.5, 1.5, n))]
    blended = fitting.FittingProblem(
        **{f: getattr(problem, f) for f in ("positions", "start", "source", "target", "linear", "angular")},
        cost=problem.cost,
        window=problem.window,
        blend_cost=jnp.stack(rows),
        blend_lengths=(4, 3, 2),
    )
    weights = fitting.uniform_weights(6, WINDOW, momentum=0.3, blends=3)
    weights = eqx.tree_at(lambda w: w.blend_logits, weights, jnp.asarray(rng.normal(size=3)))
    loss = jax.jit(lambda w: fitting.expected_transition_cost(w, blended, temperature=0.1, density=0.4))
    # The loss is the mixture of the lengths' own losses (the selection does not depend on the length).
    plain = eqx.tree_at(lambda w: w.blend_logits, weights, None)
    own = [
        float(
            fitting.expected_transition_cost(
                plain, eqx.tree_at(lambda q: q.cost, problem, r), temperature=0.1, density=0.4
            )
        )
        for r in rows
    ]
    share = np.exp(np.asarray(weights.blend_logits)) / np.exp(np.asarray(weights.blend_logits)).sum()
    assert float(loss(weights)) == pytest.approx(share @ np.array(own), rel=1e-12)
    # Its gradient against finite differences, and against the softmax's: share * (own - loss).
    grad = np.asarray(jax.grad(loss)(weights).blend_logits)
    np.testing.assert_allclose(grad, share * (np.array(own) - share @ np.array(own)), rtol=1e-9, atol=1e-12)
    eps = 1e-5
    x = np.asarray(weights.blend_logits)
    for k in range(3):
        e = np.eye(3)[k] * eps
        up, down = (eqx.tree_at(lambda w: w.blend_logits, weights, jnp.asarray(x + s * e)) for s in (1, -1))
        assert grad[k] == pytest.approx((float(loss(up)) - float(loss(down))) / (2 * eps), rel=1e-5, abs=1e-9)
    # A fit of the length with the metric picks the cheapest one.
    start = fitting.uniform_weights(6, WINDOW, momentum=0.3, blends=3)
    fit = fitting.fit_metric_weights(
        blended, start, key=jax.random.key(0), steps=60, fit=("joints", "frames", "blend")
    )
    assert blended.blend_length(fit.weights) == 4 and float(fit.weights.blend_logits[0]) > 1.0
    assert float(jax.nn.softmax(fit.weights.blend_logits)[0]) > 0.9
    with pytest.raises(ValueError, match="blend_logits"):
        fitting.expected_transition_cost(start, problem, temperature=0.1, density=0.4)
    with pytest.raises(ValueError, match="blend_cost"):
        fitting.FittingProblem(
            **{
                f: getattr(problem, f)
                for f in ("positions", "start", "source", "target", "linear", "angular")
            },
            cost=problem.cost,
            window=problem.window,
            blend_cost=jnp.stack(rows),
            blend_lengths=(4, 3),
        )

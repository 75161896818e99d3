"""Clip libraries: one skeleton and one frame rate from files that disagree, checked against forward kinematics
of the clips as recorded."""

import numpy as np
import pytest

import jaxmotion
from jaxmotion._library import _drop_joint


def host(motion):
    import jax

    return jax.tree_util.tree_map(np.asarray, motion)


def positions(motion):
    return np.asarray(jaxmotion.forward_kinematics(motion)[0])


def by_name(motion, names):
    x = positions(motion)
    return x[:, [motion.skeleton.index(n) for n in names]]


def permuted(motion, order):
    """The clip with its joints listed in `order` (parents first), end sites following their joints."""
    skeleton = motion.skeleton
    where = {old: new for new, old in enumerate(order)}
    return jaxmotion.Motion(
        skeleton=jaxmotion.Skeleton(
            names=tuple(skeleton.names[j] for j in order),
            parents=tuple(-1 if skeleton.parents[j] < 0 else where[skeleton.parents[j]] for j in order),
            offsets=np.asarray(skeleton.offsets)[order],
            end_site_parents=tuple(where[p] for p in skeleton.end_site_parents),
            end_site_offsets=np.asarray(skeleton.end_site_offsets),
        ),
        rotations=np.asarray(motion.rotations)[:, order],
        root_translation=np.asarray(motion.root_translation),
        frame_rate=motion.frame_rate,
        joint_translations=None
        if motion.joint_translations is None
        else np.asarray(motion.joint_translations)[:, order],
        name=motion.name + "-permuted",
    )


@pytest.fixture(scope="module")
def bandai(bandai_dir):
    paths = sorted(bandai_dir.glob("*.bvh.gz"))[:2]
    return paths, [host(jaxmotion.load(p, fold_static_root=False)) for p in paths]


def test_moving_and_still_roots_fold_alike_and_exactly(bandai):
    # The case: in some Bandai files joint_Root moves. Make it move in one clip (a turn and a drift that
    # the whole body follows) and load both: one skeleton, and every remaining joint where it was.
    _, (still, other) = bandai
    t = other.num_frames
    angle = np.linspace(0, 0.5, t)
    turn = np.zeros((t, 3, 3))
    turn[:, 0, 0] = turn[:, 2, 2] = np.cos(angle)
    turn[:, 0, 2], turn[:, 2, 0], turn[:, 1, 1] = np.sin(angle), -np.sin(angle), 1
    moving = jaxmotion.Motion(
        skeleton=other.skeleton,
        rotations=np.concatenate([turn[:, None], other.rotations[:, 1:]], axis=1),
        root_translation=np.asarray(other.root_translation) + np.linspace([0, 0, 0], [1.0, 0.0, 2.0], t),
        frame_rate=other.frame_rate,
        joint_translations=other.joint_translations,
        name="moving-root",
    )
    # Loaded one by one, the moving root is kept and the still one folded: two skeletons.
    assert jaxmotion.fold_root(still).skeleton.names != moving.skeleton.names
    library = jaxmotion.load_library([still, moving], bones="keep")
    assert library.skeleton.names == still.skeleton.names[1:]
    assert all(c.skeleton.names == library.skeleton.names for c in library.clips)
    for original, clip in zip((still, moving), library.clips, strict=True):
        np.testing.assert_allclose(positions(clip), positions(original)[:, 1:], atol=1e-12)
    frames = np.cumsum([0, *library.clip_frames])
    together = positions(library.motion())
    for n, clip in enumerate(library.clips):
        np.testing.assert_allclose(together[frames[n] : frames[n + 1]], positions(clip), atol=1e-12)


def test_joints_matched_by_name_and_reordered(cmu_dir):
    clip = host(jaxmotion.trim(jaxmotion.load(cmu_dir / "16_11.amc.gz"), 0, 40))
    skeleton = clip.skeleton

    # A valid order (parents first) that lists the root's children in reverse: whole subtrees move.
    def subtree(j):
        return [j, *[x for c in skeleton.children(j) for x in subtree(c)]]

    order = [0, *[x for c in reversed(skeleton.children(0)) for x in subtree(c)]]
    assert order != list(range(skeleton.num_joints))
    library = jaxmotion.load_library([clip, permuted(clip, order)], bones="keep")
    a, b = library.clips
    assert b.skeleton.names == skeleton.names
    np.testing.assert_array_equal(b.rotations, clip.rotations)
    np.testing.assert_array_equal(b.skeleton.offsets, skeleton.offsets)
    assert sorted(b.skeleton.end_site_parents) == sorted(skeleton.end_site_parents)
    np.testing.assert_allclose(positions(b), positions(clip), atol=1e-12)


def test_differing_joints_named_and_shared_joints_kept_exactly(cmu_dir):
    clip = host(jaxmotion.trim(jaxmotion.load(cmu_dir / "16_11.amc.gz"), 0, 40))
    names = clip.skeleton.names
    middle = "lowerback"  # between the root and the upper body: its children must absorb it
    lacking = _drop_joint(clip, clip.skeleton.index(middle))
    with pytest.raises(ValueError, match=f"lacks {middle}") as error:
        jaxmotion.load_library([clip, lacking], bones="keep")
    assert "joints='shared'" in str(error.value)
    library = jaxmotion.load_library([clip, lacking], bones="keep", joints="shared")
    kept = tuple(n for n in names if n != middle)
    assert library.skeleton.names == kept
    for c in library.clips:
        np.testing.assert_allclose(positions(c), by_name(clip, kept), atol=1e-12)


def test_bone_lengths_kept_per_clip_or_retargeted(cmu_dir):
    clip = host(jaxmotion.trim(jaxmotion.load(cmu_dir / "16_11.amc.gz"), 0, 40))
    scale = 1.1  # a taller performer: every bone 10 % longer, the same rotations
    taller = jaxmotion.Motion(
        skeleton=jaxmotion.Skeleton(
            names=clip.skeleton.names,
            parents=clip.skeleton.parents,
            offsets=scale * np.asarray(clip.skeleton.offsets),
            end_site_parents=clip.skeleton.end_site_parents,
            end_site_offsets=scale * np.asarray(clip.skeleton.end_site_offsets),
        ),
        rotations=clip.rotations,
        root_translation=scale * np.asarray(clip.root_translation),
        frame_rate=clip.frame_rate,
        name="taller",
    )
    kept = jaxmotion.load_library([clip, taller], bones="keep")
    together = positions(kept.motion())
    np.testing.assert_allclose(together[: clip.num_frames], positions(clip), atol=1e-12)
    np.testing.assert_allclose(together[clip.num_frames :], scale * positions(clip), atol=1e-12)
    moved = jaxmotion.load_library([clip, taller], bones="retarget")
    assert jaxmotion.leg_length(taller.skeleton) == pytest.approx(scale * jaxmotion.leg_length(clip.skeleton))
    # On the reference's bones, with the root scaled by the leg-length ratio, the taller clip is the first.
    np.testing.assert_allclose(positions(moved.motion())[clip.num_frames :], positions(clip), atol=1e-12)


def test_common_frame_rate(cmu_dir):
    clip = host(jaxmotion.trim(jaxmotion.load(cmu_dir / "16_11.amc.gz"), 0, 81))
    assert clip.frame_rate == 120
    library = jaxmotion.load_library([clip], bones="keep", frame_rate=30.0)
    (quarter,) = library.clips
    assert quarter.frame_rate == 30.0 and quarter.num_frames == 21
    np.testing.assert_array_equal(quarter.rotations, np.asarray(clip.rotations)[::4])
    np.testing.assert_array_equal(quarter.root_translation, np.asarray(clip.root_translation)[::4])
    (odd,) = jaxmotion.load_library([clip], bones="keep", frame_rate=50.0).clips
    np.testing.assert_allclose(odd.rotations, jaxmotion.resample(clip, 50.0).rotations, atol=1e-12)
    with pytest.raises(ValueError, match="frame rates differ"):
        jaxmotion.load_library([clip, quarter], bones="keep")


def test_folder_of_files(bandai, bandai_dir):
    paths, motions = bandai
    library = jaxmotion.load_library(paths, bones="retarget")
    assert len(library.clips) == 2 and library.skeleton.names[0] == "Hips"
    assert library.clip_frames == tuple(m.num_frames for m in motions)
    whole = jaxmotion.load_library(bandai_dir, bones="keep")
    assert len(whole.clips) == len(list(bandai_dir.glob("*.bvh.gz")))
    with pytest.raises(ValueError, match="bones"):
        jaxmotion.load_library(paths, bones="first")

"""Forward kinematics: world positions and orientations of joints and end sites, batched over frames."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._misc import host_slice, kernel_frames, pad_frames
from ._motion import Motion, local_translations


def _matmul(a: Array, b: Array) -> Array:
    """Batched 3x3 products as broadcast-and-sum: XLA on CPU compiles this several times faster than `dot`."""
    return jnp.sum(a[..., :, :, None] * b[..., None, :, :], axis=-2)


def _matvec(a: Array, v: Array) -> Array:
    """Batched 3x3 matrix times 3-vector, as `_matmul`."""
    return jnp.sum(a * v[..., None, :], axis=-1)


def _level_tables(parents: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray]:
    """The joints below the root grouped by depth, as `(levels, width)` tables of joint and parent indices.

    Levels narrower than the widest are filled with scratch joints `J, J + 1, ...` (each index at most once
    per level), whose parent is the root.
    """
    depth = []
    for parent in parents:
        depth.append(0 if parent < 0 else depth[parent] + 1)
    levels = [[j for j, dj in enumerate(depth) if dj == d] for d in range(1, max(depth) + 1)]
    width = max((len(level) for level in levels), default=0)
    joints = np.array(
        [level + list(range(len(parents), len(parents) + width - len(level))) for level in levels], dtype=int
    ).reshape(len(levels), width)
    return joints, np.array(list(parents) + [0] * width)[joints]


def _forward_kinematics_batch(parents, rotations, translations):
    # One loop step per depth level, each a batched product over the level's joints: the same arithmetic as
    # unrolled levels, compiled about twice as fast (and far faster than one product per joint).
    joints, parents_of = _level_tables(parents)
    if joints.size == 0:
        return translations, rotations
    num_joints = len(parents)
    scratch = (rotations.shape[0], joints.shape[1])
    local_r = jnp.concatenate([rotations, jnp.zeros(scratch + (3, 3), rotations.dtype)], axis=1)
    local_x = jnp.concatenate([translations, jnp.zeros(scratch + (3,), translations.dtype)], axis=1)

    def level(d, state):
        world_r, world_x = state
        j, p = jnp.asarray(joints)[d], jnp.asarray(parents_of)[d]
        parent_r = world_r[:, p]
        world_x = world_x.at[:, j].set(world_x[:, p] + _matvec(parent_r, local_x[:, j]), unique_indices=True)
        world_r = world_r.at[:, j].set(_matmul(parent_r, local_r[:, j]), unique_indices=True)
        return world_r, world_x

    orientations, positions = jax.lax.fori_loop(0, len(joints), level, (local_r, local_x))
    return positions[:, :num_joints], orientations[:, :num_joints]


@eqx.filter_jit
def _forward_kinematics(parents, rotations, offsets, root_translation, joint_translations):
    translations = local_translations(offsets, root_translation, joint_translations)
    return _forward_kinematics_batch(parents, rotations, translations)


def forward_kinematics(motion: Motion) -> tuple[Float[Array, "T J 3"], Float[Array, "T J 3 3"]]:
    """Global joint positions and orientations of every frame (jitted, batched over frames).

    Joint `j` with parent `p`: `R_j = R_p @ rotations[j]`, `x_j = x_p + R_p @ t_j`, where `t_j` is the joint's
    local translation (`Motion.local_translations`) and the root's `R`, `x` are its rotation and
    `root_translation`. Clips of one skeleton share a compilation when their lengths round up to the same
    power of two (at least 64 frames): the frames are padded, and the padding is cut off the results.

    **Arguments:**

    - `motion`: the `Motion`.

    **Returns:**

    `(positions, orientations)`: `(T, J, 3)` metres in the world, `(T, J, 3, 3)` joint-to-world rotations.
    """
    frames = (motion.rotations, motion.root_translation, motion.joint_translations)
    rotations, root_translation, joint_translations = pad_frames(
        kernel_frames(motion.num_frames, *frames), *frames
    )
    positions, orientations = _forward_kinematics(
        motion.skeleton.parents, rotations, motion.skeleton.offsets, root_translation, joint_translations
    )
    real = slice(0, motion.num_frames)
    return host_slice(positions, real), host_slice(orientations, real)


def end_site_positions(
    motion: Motion, positions: Float[Array, "T J 3"], orientations: Float[Array, "T J 3 3"]
) -> Float[Array, "T E 3"]:
    """World positions of the skeleton's end sites, from `forward_kinematics(motion)`.

    **Arguments:**

    - `motion`: the `Motion`.
    - `positions`, `orientations`: the output of `forward_kinematics(motion)`.

    **Returns:**

    `(T, E, 3)` end-site positions, metres.
    """
    skeleton = motion.skeleton
    padded = pad_frames(kernel_frames(positions.shape[0], positions, orientations), positions, orientations)
    ends = _end_site_positions(skeleton.end_site_parents, skeleton.end_site_offsets, *padded)
    return host_slice(ends, slice(0, positions.shape[0]))


@eqx.filter_jit
def _end_site_positions(end_site_parents, end_site_offsets, positions, orientations):
    parents = jnp.asarray(end_site_parents, dtype=int)
    return positions[:, parents] + _matvec(orientations[:, parents], end_site_offsets[None])

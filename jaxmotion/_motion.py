import math

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import ArrayLike, Float

# BVH channel names, in the spelling the writer uses.
POSITION_CHANNELS = ("Xposition", "Yposition", "Zposition")
ROTATION_CHANNELS = ("Xrotation", "Yrotation", "Zrotation")


class Skeleton(eqx.Module):
    """A joint hierarchy in its rest pose. Metres, Y up.

    Joints are ordered so that every parent comes before its children (index 0 is the root). A joint's
    `offset` is its position in its parent's frame; the root's offset is its rest position, which the
    per-frame `Motion.root_translation` replaces.

    **Fields:**

    - `names`: joint names, unique.
    - `parents`: the parent index of each joint, `-1` for the root.
    - `offsets`: `(J, 3)` joint offsets from the parent, metres.
    - `end_site_parents`: for each end site (a leaf point with no joint, BVH `End Site`), its joint.
    - `end_site_offsets`: `(E, 3)` end-site offsets in their joint's frame, metres.
    - `channels`: optional BVH channel layout per joint (e.g. `("Zrotation", "Xrotation", "Yrotation")`), kept
        from a BVH file so that `write_bvh` writes the same layout; `None` means the writer's default.
    """

    names: tuple[str, ...] = eqx.field(static=True)
    parents: tuple[int, ...] = eqx.field(static=True)
    offsets: Float[ArrayLike, "J 3"]
    end_site_parents: tuple[int, ...] = eqx.field(static=True, default=())
    end_site_offsets: Float[ArrayLike, "E 3"] = eqx.field(default_factory=lambda: jnp.zeros((0, 3)))
    channels: tuple[tuple[str, ...], ...] | None = eqx.field(static=True, default=None)

    def __check_init__(self):
        n = len(self.names)
        if n == 0:
            raise ValueError("Skeleton: `names` is empty")
        if len(set(self.names)) != n:
            raise ValueError(f"Skeleton: `names` has duplicates: {sorted(self.names)}")
        if len(self.parents) != n:
            raise ValueError(f"Skeleton: {len(self.parents)} `parents` for {n} joints")
        if self.parents[0] != -1 or any(not (0 <= p < j) for j, p in enumerate(self.parents) if j > 0):
            raise ValueError(
                "Skeleton: `parents` must be -1 for joint 0 and an earlier joint for every other one, "
                f"got {self.parents}"
            )
        if self.offsets.shape != (n, 3):
            raise ValueError(f"Skeleton: `offsets` must have shape ({n}, 3), got {self.offsets.shape}")
        if self.end_site_offsets.shape != (len(self.end_site_parents), 3):
            raise ValueError(
                f"Skeleton: `end_site_offsets` must have shape ({len(self.end_site_parents)}, 3), "
                f"got {self.end_site_offsets.shape}"
            )
        if any(not (0 <= p < n) for p in self.end_site_parents):
            raise ValueError(f"Skeleton: `end_site_parents` must index joints, got {self.end_site_parents}")
        if self.channels is not None and len(self.channels) != n:
            raise ValueError(f"Skeleton: {len(self.channels)} `channels` entries for {n} joints")

    @property
    def num_joints(self) -> int:
        return len(self.names)

    def index(self, name: str) -> int:
        """The index of the joint called `name` (`ValueError` naming the known joints if there is none)."""
        try:
            return self.names.index(name)
        except ValueError:
            raise ValueError(f"no joint called {name!r}; the joints are {', '.join(self.names)}") from None

    def children(self, joint: int) -> tuple[int, ...]:
        """The indices of the joints whose parent is `joint`."""
        return tuple(j for j, p in enumerate(self.parents) if p == joint)


class Motion(eqx.Module):
    """A clip: a skeleton and its per-frame pose. Metres, Y up, seconds.

    Arrays are JAX arrays, except inside the readers and `load`, which work on numpy arrays on the host (no
    compilation per clip length) and hand back JAX arrays.

    Rotations are local rotation matrices: joint `j`'s orientation in the world is the product of the
    rotations from the root down to `j` (see `forward_kinematics`). Rotation matrices rather than quaternions
    because kinematics and inertia need them; `matrix_to_quaternion` and `slerp` interpolate.

    **Fields:**

    - `skeleton`: the `Skeleton`.
    - `rotations`: `(T, J, 3, 3)` local rotation matrices, each joint relative to its parent.
    - `root_translation`: `(T, 3)` the root's position in the world, metres.
    - `frame_rate`: frames per second.
    - `joint_translations`: optional `(T, J, 3)` per-frame local translations of every joint, for files that
        animate them (BVH position channels below the root); they replace `skeleton.offsets`. Column 0 (the
        root) is not used: the root's position is `root_translation`. `None` means the offsets are fixed.
    - `name`: where the clip came from (a file name), for messages and tables.
    """

    skeleton: Skeleton
    # Frame and joint counts are not bound across fields here: `__check_init__` checks them, naming the field.
    rotations: Float[ArrayLike, "_T _J 3 3"]
    root_translation: Float[ArrayLike, "_T 3"]
    frame_rate: float = eqx.field(static=True)
    joint_translations: Float[ArrayLike, "_T _J 3"] | None = None
    name: str = eqx.field(static=True, default="")

    def __check_init__(self):
        n = self.skeleton.num_joints
        if self.rotations.ndim != 4 or self.rotations.shape[1:] != (n, 3, 3):
            raise ValueError(
                f"Motion: `rotations` must have shape (T, {n}, 3, 3), got {self.rotations.shape}"
            )
        t = self.rotations.shape[0]
        if t == 0:
            raise ValueError("Motion: `rotations` has no frames")
        if self.root_translation.shape != (t, 3):
            raise ValueError(
                f"Motion: `root_translation` must have shape ({t}, 3), got {self.root_translation.shape}"
            )
        if self.joint_translations is not None and self.joint_translations.shape != (t, n, 3):
            raise ValueError(
                f"Motion: `joint_translations` must have shape ({t}, {n}, 3), got {self.joint_translations.shape}"
            )
        # Static, so always concrete: an infinite rate would make every time step 0 (NaN velocities).
        if not (math.isfinite(float(self.frame_rate)) and float(self.frame_rate) > 0):
            raise ValueError(f"Motion: `frame_rate` must be positive and finite, got {self.frame_rate}")

    @property
    def num_frames(self) -> int:
        return self.rotations.shape[0]

    @property
    def duration(self) -> float:
        """Seconds from the first to the last frame."""
        return (self.num_frames - 1) / self.frame_rate

    def local_translations(self) -> Float[ArrayLike, "T J 3"]:
        """Each joint's per-frame translation in its parent's frame (the root's: in the world), `(T, J, 3)`."""
        return local_translations(self.skeleton.offsets, self.root_translation, self.joint_translations)


def local_translations(offsets, root_translation, joint_translations):
    """`Motion.local_translations` from the arrays (numpy in, numpy out; usable inside `jit`)."""
    xp = np if isinstance(root_translation, np.ndarray) else jnp
    t = root_translation.shape[0]
    local = (
        joint_translations
        if joint_translations is not None
        else xp.broadcast_to(offsets[None], (t,) + offsets.shape)
    )
    return xp.concatenate([root_translation[:, None], local[:, 1:]], axis=1)

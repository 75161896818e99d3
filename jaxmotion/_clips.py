"""Editing clips: trimming, resampling, decimating to a frame rate, folding a static root, concatenating."""

from collections.abc import Sequence

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from ._misc import frame_bucket, host_slice, is_traced, kernel_frames, namespace, pad_frames
from ._motion import Motion, Skeleton, local_translations
from ._rotations import matrix_to_quaternion, quaternion_to_matrix, slerp


def trim(motion: Motion, start: int, stop: int | None = None) -> Motion:
    """Frames `start` to `stop - 1` of a clip (Python slice semantics, negative indices allowed).

    **Arguments:**

    - `motion`: the `Motion`.
    - `start`, `stop`: frame indices; `stop=None` keeps up to the end.

    **Returns:**

    The shorter `Motion`. `ValueError` naming `start`/`stop` if the range is empty.
    """
    frames = range(motion.num_frames)[slice(start, stop)]
    if len(frames) == 0:
        raise ValueError(f"trim: `start`={start}, `stop`={stop} select no frames of {motion.num_frames}")
    s = slice(frames.start, frames.stop)
    return Motion(
        skeleton=motion.skeleton,
        rotations=host_slice(motion.rotations, s),
        root_translation=host_slice(motion.root_translation, s),
        frame_rate=motion.frame_rate,
        joint_translations=host_slice(motion.joint_translations, s),
        name=motion.name,
    )


def resample(motion: Motion, frame_rate: float) -> Motion:
    """The clip at another frame rate over the same span: slerp for rotations, linear for translations.

    New frame `k` is at time `k / frame_rate`, up to the last original frame's time. Jitted; clips of one
    skeleton share a compilation when their old and new lengths round up to the same powers of two.

    **Arguments:**

    - `motion`: the `Motion`.
    - `frame_rate`: the new frames per second, positive.

    **Returns:**

    The resampled `Motion`.
    """
    if not float(frame_rate) > 0:
        raise ValueError(f"resample: `frame_rate` must be positive, got {frame_rate}")
    count = int(motion.duration * frame_rate + 1e-9) + 1
    frames = (motion.rotations, motion.root_translation, motion.joint_translations)
    size = kernel_frames(motion.num_frames, *frames)
    rotations, root_translation, joint_translations = _resample(
        *pad_frames(size, *frames),
        np.asarray(motion.num_frames),
        np.asarray(motion.frame_rate / frame_rate),
        count if size == motion.num_frames else frame_bucket(count),
    )
    new = slice(0, count)
    return Motion(
        skeleton=motion.skeleton,
        rotations=host_slice(rotations, new),
        root_translation=host_slice(root_translation, new),
        frame_rate=float(frame_rate),
        joint_translations=host_slice(joint_translations, new),
        name=motion.name,
    )


@eqx.filter_jit
def _resample(rotations, root_translation, joint_translations, num_frames, ratio, count):
    # Source indices stop at the clip's last real frame: the padding is never read.
    source = jnp.arange(count) * ratio
    i0 = jnp.clip(jnp.floor(source).astype(int), 0, num_frames - 1)
    i1 = jnp.minimum(i0 + 1, num_frames - 1)
    alpha = jnp.clip(source - i0, 0.0, 1.0)

    def lerp(x):
        a = alpha.reshape((count,) + (1,) * (x.ndim - 1))
        return (1 - a) * x[i0] + a * x[i1]

    q = matrix_to_quaternion(rotations)
    j = rotations.shape[1]
    resampled = quaternion_to_matrix(slerp(q[i0], q[i1], jnp.broadcast_to(alpha[:, None], (count, j))))
    return resampled, lerp(root_translation), None if joint_translations is None else lerp(joint_translations)


def fold_root(motion: Motion) -> Motion:
    """Merge the root joint into its only child, which becomes the root; world poses do not change.

    Works on numpy-backed motions with numpy (no compilation per clip length), otherwise with JAX.

    **Arguments:**

    - `motion`: a `Motion` whose root has exactly one child joint and no end site.

    **Returns:**

    A `Motion` with one joint fewer. `ValueError` if the root has several children or an end site.
    """
    skeleton = motion.skeleton
    if skeleton.children(0) != (1,) or 0 in skeleton.end_site_parents:
        raise ValueError(
            f"fold_root: the root {skeleton.names[0]!r} of `motion` must have exactly one child joint and no end site"
        )
    xp = namespace(motion.rotations)
    if motion.joint_translations is None:
        child_translation = xp.broadcast_to(skeleton.offsets[1], motion.root_translation.shape)
    else:
        child_translation = motion.joint_translations[:, 1]
    root_rotation = motion.rotations[:, 0]
    new_root_translation = motion.root_translation + xp.einsum("tij,tj->ti", root_rotation, child_translation)
    new_root_rotation = root_rotation @ motion.rotations[:, 1]
    rotations = xp.concatenate([new_root_rotation[:, None], motion.rotations[:, 2:]], axis=1)
    new_skeleton = Skeleton(
        names=skeleton.names[1:],
        parents=tuple(p - 1 for p in skeleton.parents[1:]),
        offsets=skeleton.offsets[1:],
        end_site_parents=tuple(p - 1 for p in skeleton.end_site_parents),
        end_site_offsets=skeleton.end_site_offsets,
        channels=None if skeleton.channels is None else skeleton.channels[1:],
    )
    return Motion(
        skeleton=new_skeleton,
        rotations=rotations,
        root_translation=new_root_translation,
        frame_rate=motion.frame_rate,
        joint_translations=None if motion.joint_translations is None else motion.joint_translations[:, 1:],
        name=motion.name,
    )


def concatenate(motions: Sequence[Motion]) -> Motion:
    """Clips of one skeleton and frame rate, one after another (the frame order of a `TransitionDatabase`).

    **Arguments:**

    - `motions`: the clips.

    **Returns:**

    One `Motion` holding all frames.
    """
    if not motions:
        raise ValueError("concatenate: no motions")
    first = motions[0]
    for m in motions[1:]:
        if m.skeleton.names != first.skeleton.names or m.skeleton.parents != first.skeleton.parents:
            raise ValueError(f"concatenate: {m.name!r} has another skeleton than {first.name!r}")
        if m.frame_rate != first.frame_rate:
            raise ValueError(
                f"concatenate: {m.name!r} is at {m.frame_rate} fps, {first.name!r} at {first.frame_rate}"
            )
    fields = [(m.rotations, m.root_translation, m.joint_translations) for m in motions]
    traced = is_traced(*(x for f in fields for x in f if x is not None))
    # Concrete clips are joined on the host: an eager `jnp.concatenate` (and each clip's `local_translations`)
    # compiles once per distinct list of clip lengths, seconds for a library of hundreds of clips.
    xp = jnp if traced else np
    join = lambda xs: (
        jnp.concatenate(xs) if traced else jnp.asarray(np.concatenate([np.asarray(x) for x in xs]))
    )
    translations = [m.joint_translations for m in motions]
    if any(t is None for t in translations):
        translations = (
            None
            if all(t is None for t in translations)
            else [
                local_translations(
                    xp.asarray(m.skeleton.offsets),
                    xp.asarray(m.root_translation),
                    None if m.joint_translations is None else xp.asarray(m.joint_translations),
                )
                for m in motions
            ]
        )
    return Motion(
        skeleton=first.skeleton,
        rotations=join([m.rotations for m in motions]),
        root_translation=join([m.root_translation for m in motions]),
        frame_rate=first.frame_rate,
        joint_translations=None if translations is None else join(translations),
        name="+".join(m.name for m in motions),
    )


# Relative tolerance within which a ratio of frame rates counts as an integer. Files store the frame time to a
# few digits (Bandai's 0.033333 s is 30.00003 fps; 120 fps CMU clips decimated twice read 60.00006 fps
# likewise), a relative error of about 1e-6, so 1e-4 accepts every such rate while no genuinely different
# rate (29.97 fps against 30: 1e-3) passes for it.
RATE_TOLERANCE = 1e-4


def at_rate(motion: Motion, frame_rate: float) -> Motion:
    """The clip at `frame_rate`, decimating exactly where the rates are in integer ratio.

    Where `motion.frame_rate / frame_rate` is an integer `n` to within `RATE_TOLERANCE` (relative), every
    `n`-th frame is kept: what `resample` computes at an integer ratio, without its interpolation and without
    compiling per clip length; the result is labelled `frame_rate` (so Bandai's 30.00003 fps clips read 30).
    Any other ratio goes through `resample`.

    **Arguments:**

    - `motion`: the `Motion`.
    - `frame_rate`: the frames per second wanted, positive.

    **Returns:**

    The `Motion` at `frame_rate`.
    """
    if not float(frame_rate) > 0:
        raise ValueError(f"at_rate: `frame_rate` must be positive, got {frame_rate}")
    ratio = motion.frame_rate / frame_rate
    step = round(ratio)
    if step < 1 or abs(ratio - step) > RATE_TOLERANCE * ratio:
        return resample(motion, frame_rate)
    every = slice(None, None, step)
    return Motion(
        skeleton=motion.skeleton,
        rotations=host_slice(motion.rotations, every),
        root_translation=host_slice(motion.root_translation, every),
        frame_rate=float(frame_rate),
        joint_translations=host_slice(motion.joint_translations, every),
        name=motion.name,
    )

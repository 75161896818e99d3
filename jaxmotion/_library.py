"""Clip libraries: many files, of one or several performers, as clips of one skeleton at one frame rate.

Files of one dataset disagree in small ways that break a motion graph built over all of them: a root joint
that moves in some files and not in others, joints listed in another order, joints some files lack, bone
lengths of another performer, another frame rate. `load_library` makes them agree, exactly where it can:

- roots: a root with a single child joint (and no end site) is folded into it in every file, whether it moves
  or not (`fold_root` is exact), so that one dataset gives one skeleton;
- joints are matched by name and reordered to the reference's order; clips whose joints differ raise an error
  naming the joints, or (`joints="shared"`) keep only the joints all share: a dropped joint is folded into its
  children (their rotations and per-frame translations absorb it), so the kept joints' poses are exact;
- bone lengths are an explicit choice: `"keep"` keeps every clip's own (positions exact, the point cloud
  compares the clips as recorded), `"retarget"` puts every clip on the reference skeleton's (rotations kept,
  root translation scaled by the ratio of the skeletons' leg lengths);
- frame rates: to a common rate, an integer ratio keeping every n-th frame exactly (a slice on the host, no
  compilation), any other ratio by `resample`.
"""

import os
import pathlib
from collections.abc import Sequence

import equinox as eqx
import jax
import numpy as np

from ._clips import RATE_TOLERANCE, at_rate, concatenate, fold_root
from ._errors import plain_name
from ._io import load
from ._motion import Motion, Skeleton, local_translations

_SUFFIXES = (".bvh", ".amc")


class Library(eqx.Module):
    """Clips that share one skeleton (joint names, order and hierarchy) and one frame rate.

    **Fields:**

    - `clips`: the `Motion`s, in file order. With `bones="keep"` each keeps its own bone lengths (its own
        `skeleton.offsets`); with `"retarget"` all have the reference's.
    - `skeleton`: the reference skeleton (its bone lengths are the clips' with `"retarget"`).
    - `frame_rate`: frames per second of every clip.
    - `bones`: `"keep"` or `"retarget"`.
    """

    clips: tuple[Motion, ...]
    skeleton: Skeleton
    frame_rate: float = eqx.field(static=True)
    bones: str = eqx.field(static=True)

    def __check_init__(self):
        if not self.clips:
            raise ValueError("Library: no clips")
        for clip in self.clips:
            if clip.skeleton.names != self.skeleton.names or clip.skeleton.parents != self.skeleton.parents:
                raise ValueError(f"Library: clip {clip.name!r} has another skeleton than the library's")
            if clip.frame_rate != self.frame_rate:
                raise ValueError(
                    f"Library: clip {clip.name!r} is at {clip.frame_rate} fps, not {self.frame_rate}"
                )

    @property
    def clip_frames(self) -> tuple[int, ...]:
        return tuple(c.num_frames for c in self.clips)

    def motion(self) -> Motion:
        """All clips one after another, as one `Motion` (the frame order of a transition database).

        With per-clip bone lengths, every frame carries its clip's offsets as `joint_translations`, so forward
        kinematics of the concatenation is exact for every clip.
        """
        if self.bones == "keep" and any(
            not np.array_equal(np.asarray(c.skeleton.offsets), np.asarray(self.skeleton.offsets))
            for c in self.clips
        ):
            clips = [
                Motion(
                    skeleton=self.skeleton,
                    rotations=c.rotations,
                    root_translation=c.root_translation,
                    frame_rate=c.frame_rate,
                    # On the host: `local_translations` of jax arrays compiles once per clip length.
                    joint_translations=local_translations(
                        np.asarray(c.skeleton.offsets),
                        np.asarray(c.root_translation),
                        None if c.joint_translations is None else np.asarray(c.joint_translations),
                    ),
                    name=c.name,
                )
                for c in self.clips
            ]
        else:
            clips = list(self.clips)
        return concatenate(clips)


def _files(source) -> list[pathlib.Path]:
    if isinstance(source, (str, os.PathLike)):
        folder = pathlib.Path(source)
        if not folder.is_dir():
            raise ValueError(f"load_library: {folder} is not a folder (pass a folder or a list of files)")
        files = sorted(p for p in folder.iterdir() if _suffix(p) in _SUFFIXES)
        if not files:
            raise ValueError(f"load_library: {folder} holds no .bvh or .amc file (gzip or not)")
        return files
    files = [pathlib.Path(p) for p in source]
    if not files:
        raise ValueError("load_library: no files given")
    return files


def _suffix(path: pathlib.Path) -> str:
    return pathlib.Path(plain_name(path)).suffix.lower()  # walk_001.bvh.gz reads as .bvh


def _host(motion: Motion) -> Motion:
    # numpy-backed, so that folding, reordering and slicing run on the host: eager JAX would compile each
    # operation anew for every clip length.
    return jax.tree_util.tree_map(np.asarray, motion)


def _fold_single_child_root(motion: Motion) -> Motion:
    skeleton = motion.skeleton
    if len(skeleton.children(0)) == 1 and 0 not in skeleton.end_site_parents:
        return fold_root(motion)
    return motion


def _parent_names(skeleton: Skeleton) -> dict[str, str | None]:
    return {
        n: (skeleton.names[p] if p >= 0 else None)
        for n, p in zip(skeleton.names, skeleton.parents, strict=True)
    }


def _drop_joint(motion: Motion, joint: int) -> Motion:
    """Fold a non-root joint into its children: each child's rotation becomes `R_joint R_child` and its
    per-frame translation `t_joint + R_joint t_child`; the joint's end sites are dropped. Kept poses are exact."""
    skeleton = motion.skeleton
    if joint == 0:
        raise ValueError(f"cannot drop the root {skeleton.names[0]!r}: it is not shared by all clips")
    rotations = np.array(motion.rotations)
    local = np.array(motion.local_translations())
    children = skeleton.children(joint)
    for c in children:
        local[:, c] = local[:, joint] + np.einsum("tij,tj->ti", rotations[:, joint], local[:, c])
        rotations[:, c] = rotations[:, joint] @ rotations[:, c]
    keep = [j for j in range(skeleton.num_joints) if j != joint]
    renumber = {old: new for new, old in enumerate(keep)}
    parents = tuple(
        -1
        if skeleton.parents[j] < 0
        else renumber[skeleton.parents[joint] if skeleton.parents[j] == joint else skeleton.parents[j]]
        for j in keep
    )
    offsets = np.asarray(skeleton.offsets)
    new_offsets = offsets[keep].copy()
    for c in children:
        new_offsets[renumber[c]] = offsets[joint] + offsets[c]  # rest pose: the joint's rotation is unknown
    sites = [e for e, p in enumerate(skeleton.end_site_parents) if p != joint]
    new_skeleton = Skeleton(
        names=tuple(skeleton.names[j] for j in keep),
        parents=parents,
        offsets=new_offsets,
        end_site_parents=tuple(renumber[skeleton.end_site_parents[e]] for e in sites),
        end_site_offsets=np.asarray(skeleton.end_site_offsets)[sites].reshape(-1, 3),
        channels=None if skeleton.channels is None else tuple(skeleton.channels[j] for j in keep),
    )
    return Motion(
        skeleton=new_skeleton,
        rotations=rotations[:, keep],
        root_translation=np.asarray(motion.root_translation),
        frame_rate=motion.frame_rate,
        joint_translations=local[:, keep],
        name=motion.name,
    )


def _reorder(motion: Motion, reference: Skeleton) -> Motion:
    """The clip with its joints (and end sites) in the reference's order; its own offsets kept."""
    skeleton = motion.skeleton
    mine, theirs = _parent_names(skeleton), _parent_names(reference)
    moved = [n for n in reference.names if mine[n] != theirs[n]]
    if moved:
        raise ValueError(
            f"load_library: in {motion.name!r} the joints {', '.join(moved)} have other parents than in the "
            f"reference ({', '.join(f'{n}: {mine[n]} vs {theirs[n]}' for n in moved)})"
        )
    order = [skeleton.index(n) for n in reference.names]
    if order == list(range(skeleton.num_joints)):
        return motion
    where = {old: new for new, old in enumerate(order)}
    sites = sorted(range(len(skeleton.end_site_parents)), key=lambda e: where[skeleton.end_site_parents[e]])
    translations = motion.joint_translations
    return Motion(
        skeleton=Skeleton(
            names=reference.names,
            parents=reference.parents,
            offsets=np.asarray(skeleton.offsets)[order],
            end_site_parents=tuple(where[skeleton.end_site_parents[e]] for e in sites),
            end_site_offsets=np.asarray(skeleton.end_site_offsets)[sites].reshape(-1, 3),
            channels=None if skeleton.channels is None else tuple(skeleton.channels[j] for j in order),
        ),
        rotations=np.asarray(motion.rotations)[:, order],
        root_translation=np.asarray(motion.root_translation),
        frame_rate=motion.frame_rate,
        joint_translations=None if translations is None else np.asarray(translations)[:, order],
        name=motion.name,
    )


def leg_length(skeleton: Skeleton) -> float:
    """The rest pose's height of the root above its lowest joint or end site (metres): the scale of a
    skeleton's root translation for retargeting."""
    offsets = np.asarray(skeleton.offsets)
    position = np.zeros((skeleton.num_joints, 3))
    for j, p in enumerate(skeleton.parents):
        if p >= 0:
            position[j] = position[p] + offsets[j]
    sites = position[list(skeleton.end_site_parents)] + np.asarray(skeleton.end_site_offsets)
    lowest = min(position[:, 1].min(), sites[:, 1].min() if len(sites) else np.inf)
    return float(-lowest)


def _retarget(motion: Motion, reference: Skeleton) -> Motion:
    scale = leg_length(reference) / leg_length(motion.skeleton)
    return Motion(
        skeleton=reference,
        rotations=np.asarray(motion.rotations),
        root_translation=scale * np.asarray(motion.root_translation),
        frame_rate=motion.frame_rate,
        joint_translations=None,
        name=motion.name,
    )


def load_library(
    source: str | os.PathLike | Sequence[str | os.PathLike | Motion],
    *,
    bones: str,
    joints: str = "same",
    frame_rate: float | None = None,
    reference: int | Skeleton = 0,
    skeleton: str | os.PathLike | Skeleton | None = None,
    **options,
) -> Library:
    """Load clips of one or several performers as a `Library`: one skeleton, one frame rate.

    **Arguments:**

    - `source`: a folder (every `.bvh` and `.amc` file in it, gzip-compressed or not, sorted by name), or a list of files or of
        already loaded `Motion`s.
    - `bones`: required, the caller's choice. `"keep"`: every clip keeps its own bone lengths (positions exact;
        the point cloud compares clips as recorded, so performers of other sizes look farther apart).
        `"retarget"`: every clip takes the reference skeleton's bone lengths, its rotations kept and its root
        translation scaled by the ratio of the skeletons' leg lengths (`leg_length`); animated joint
        translations are replaced by the reference's offsets.
    - `joints`: `"same"` (default) requires every clip to have the reference's joints (in any order) and
        raises a `ValueError` naming the joints that differ; `"shared"` keeps the joints all clips share,
        folding the others into their children (exact for the kept joints).
    - `frame_rate`: the common frame rate; `None` requires the clips to share one. An integer ratio keeps every
        n-th frame exactly; other ratios resample (slerp).
    - `reference`: the clip whose skeleton the library takes (index), or a `Skeleton`.
    - `skeleton`, `options`: passed to `load` for every file (`skeleton=` for `.amc`, `scale=`, ...).

    **Returns:**

    The `Library`.
    """
    if bones not in ("keep", "retarget"):
        raise ValueError(f"load_library: `bones` must be 'keep' or 'retarget', got {bones!r}")
    if joints not in ("same", "shared"):
        raise ValueError(f"load_library: `joints` must be 'same' or 'shared', got {joints!r}")
    if (
        isinstance(source, Sequence)
        and not isinstance(source, str)
        and source
        and isinstance(source[0], Motion)
    ):
        motions = [_host(m) for m in source]
    else:
        kw = dict(options, skeleton=skeleton) if skeleton is not None else dict(options)
        motions = []
        for path in _files(source):
            kw_file = {k: v for k, v in kw.items() if _suffix(path) == ".amc" or k != "skeleton"}
            motions.append(_host(load(path, fold_static_root=False, **kw_file)))
    motions = [_fold_single_child_root(m) for m in motions]
    if isinstance(reference, Skeleton):
        ref = _fold_single_child_root_skeleton(reference)
    else:
        if not isinstance(reference, int) or not 0 <= reference < len(motions):
            raise ValueError(
                f"load_library: `reference` must be a clip index 0..{len(motions) - 1} or a Skeleton"
            )
        ref = motions[reference].skeleton
    names = [set(m.skeleton.names) for m in motions]
    shared = set(ref.names).intersection(*names)
    differ = [
        (m.name, sorted(set(ref.names) - n), sorted(n - set(ref.names)))
        for m, n in zip(motions, names, strict=True)
    ]
    differ = [d for d in differ if d[1] or d[2]]
    if differ and joints == "same":
        lines = "; ".join(
            f"{name} lacks {', '.join(lacks) or 'none'} and has {', '.join(extra) or 'none'} besides"
            for name, lacks, extra in differ
        )
        raise ValueError(
            f"load_library: the clips' joints differ from the reference's: {lines}. Pass joints='shared' to keep "
            f"the {len(shared)} joints all clips share"
        )
    if joints == "shared":
        ref = _keep_joints(ref, shared)
        for n, m in enumerate(motions):
            for name in reversed(m.skeleton.names):
                if name not in shared:
                    m = _drop_joint(m, m.skeleton.index(name))
            motions[n] = m
    motions = [_reorder(m, ref) for m in motions]
    if frame_rate is None:
        rates = sorted({m.frame_rate for m in motions})
        if rates[-1] - rates[0] > RATE_TOLERANCE * rates[-1]:
            raise ValueError(
                f"load_library: the clips' frame rates differ ({rates[0]} to {rates[-1]}): pass `frame_rate=`"
            )
        frame_rate = motions[0].frame_rate
    if not float(frame_rate) > 0:
        raise ValueError(f"load_library: `frame_rate` must be positive, got {frame_rate}")
    motions = [_host(at_rate(m, frame_rate)) for m in motions]
    if bones == "retarget":
        motions = [_retarget(m, ref) for m in motions]
    return Library(
        clips=tuple(jax.device_put(m) for m in motions),
        skeleton=ref,
        frame_rate=float(frame_rate),
        bones=bones,
    )


def _fold_single_child_root_skeleton(skeleton: Skeleton) -> Skeleton:
    if len(skeleton.children(0)) != 1 or 0 in skeleton.end_site_parents:
        return skeleton
    one = Motion(
        skeleton=skeleton,
        rotations=np.tile(np.eye(3), (1, skeleton.num_joints, 1, 1)),
        root_translation=np.zeros((1, 3)),
        frame_rate=1.0,
    )
    return _fold_single_child_root(one).skeleton


def _keep_joints(skeleton: Skeleton, shared: set[str]) -> Skeleton:
    one = Motion(
        skeleton=skeleton,
        rotations=np.tile(np.eye(3), (1, skeleton.num_joints, 1, 1)),
        root_translation=np.zeros((1, 3)),
        frame_rate=1.0,
    )
    for name in reversed(skeleton.names):
        if name not in shared:
            one = _drop_joint(one, one.skeleton.index(name))
    return one.skeleton

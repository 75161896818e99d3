"""`load`: a clip from a file, the reader chosen by the suffix."""

import os
import pathlib

import jax
import numpy as np

from ._asf_amc import read_amc
from ._bvh import read_bvh
from ._clips import fold_root
from ._errors import plain_name
from ._motion import Motion, Skeleton


def load(
    path: str | os.PathLike,
    *,
    skeleton: str | os.PathLike | Skeleton | None = None,
    fold_static_root: bool = True,
    **options,
) -> Motion:
    """Read a motion-capture clip, choosing the reader from the file's suffix.

    **Arguments:**

    - `path`: a `.bvh` file, or an `.amc` file; either may be gzip-compressed (`16_11.amc.gz`).
    - `skeleton`: for `.amc`, the skeleton: an `.asf` path or a `Skeleton` from `read_asf`. By default the one
        `.asf` (or `.asf.gz`) file in the same folder (an error if there is none or several).
    - `fold_static_root`: if the root joint never moves (constant translation, identity rotation) and has a
        single child, fold it into that child, so that `root_translation` is the moving pelvis. The
        Bandai-Namco BVH files have such a `joint_Root`; without folding their root speed reads as zero.
    - `options`: passed to the reader (`scale=` for `read_bvh`, `frame_rate=` for `read_amc`).

    **Returns:**

    A `Motion`. Bad files raise `MotionFileError` naming the file and line.
    """
    path = pathlib.Path(path)
    suffix = pathlib.Path(plain_name(path)).suffix.lower()  # 16_11.amc.gz reads as .amc
    if suffix == ".bvh":
        if skeleton is not None:
            raise ValueError("load: `skeleton` only applies to .amc files")
        motion = read_bvh(path, **options)
    elif suffix == ".amc":
        if skeleton is None:
            candidates = sorted(p for p in path.parent.iterdir() if plain_name(p).lower().endswith(".asf"))
            if len(candidates) != 1:
                raise ValueError(
                    f"load: {path} needs its skeleton; found {len(candidates)} .asf files beside it "
                    f"({', '.join(c.name for c in candidates) or 'none'}): pass `skeleton=`"
                )
            skeleton = candidates[0]
        motion = read_amc(path, skeleton, **options)
    else:
        raise ValueError(f"load: cannot tell the format of {path} from its suffix {suffix!r} (.bvh or .amc)")
    if fold_static_root and _root_is_static(motion):
        # On host arrays: eager JAX would compile each operation anew for every clip length.
        motion = jax.device_put(fold_root(jax.tree_util.tree_map(np.asarray, motion)))
    return motion


# A root whose translation (metres) and rotation (matrix entries) vary by less than this is static.
_STATIC_TOLERANCE = 1e-9


def _root_is_static(motion: Motion) -> bool:
    skeleton = motion.skeleton
    if len(skeleton.children(0)) != 1 or 0 in skeleton.end_site_parents:
        return False
    translation = np.asarray(motion.root_translation)
    moves = np.max(np.abs(translation - translation[:1]))
    turns = np.max(np.abs(np.asarray(motion.rotations)[:, 0] - np.eye(3)))
    return bool(moves < _STATIC_TOLERANCE) and bool(turns < _STATIC_TOLERANCE)

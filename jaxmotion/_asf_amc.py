import dataclasses
import math
import os
import pathlib

import jax
import numpy as np

from ._errors import MotionFileError, check_reach, parse_number, plain_name, read_text_lines
from ._motion import Motion, Skeleton
from ._rotations import euler_to_matrix

_INCH = 0.0254
_ROTATION_DOFS = ("rx", "ry", "rz")
_TRANSLATION_DOFS = ("tx", "ty", "tz")


@dataclasses.dataclass
class _Bone:
    name: str
    line: int
    direction: list[float] | None = None
    length: float | None = None
    axis: list[float] | None = None
    axis_order: str = "XYZ"
    dofs: tuple[str, ...] = ()


@dataclasses.dataclass
class _Asf:
    skeleton: Skeleton
    degrees: bool
    # Per joint, in skeleton order: the axis rotation C (rest frame of the bone in the world) and the dof names.
    axes: np.ndarray
    dofs: tuple[tuple[str, ...], ...]
    scale: float


def _check_axis_order(path, line: int, order: str) -> None:
    if sorted(order.upper()) != ["X", "Y", "Z"]:
        raise MotionFileError(path, line, f"axis order {order!r} must name X, Y and Z once each")


def _axis_matrix(path, line: int, angles: list[float], order: str, degrees: bool) -> np.ndarray:
    """ASF `axis`/`orientation` rotation: the axes in `order` are applied first to last, C = R_last ... R_first."""
    _check_axis_order(path, line, order)
    a = np.deg2rad(angles) if degrees else np.asarray(angles)
    return euler_to_matrix(np.asarray(a, dtype=float)[::-1], order.upper()[::-1])


def _parse_asf(path: str | os.PathLike, scale: float | None) -> _Asf:
    if scale is not None and not (math.isfinite(scale) and scale > 0):
        raise ValueError(f"read_asf: `scale` must be positive, got {scale}")
    lines = read_text_lines(path)
    stripped = [text.split("#", 1)[0].split() for text in lines]
    units = {"length": 1.0, "angle": "deg"}
    units_line = None
    root = {"order": ("tx", "ty", "tz", "rx", "ry", "rz"), "axis": "XYZ", "position": [0.0] * 3}
    root["orientation"] = [0.0] * 3
    root_axis_line = root_position_line = 1
    bones: dict[str, _Bone] = {}
    hierarchy: list[tuple[int, list[str]]] = []
    section, bone, n = None, None, 0
    in_hierarchy_block = False
    for n, fields in enumerate(stripped, start=1):
        if not fields:
            continue
        head = fields[0]
        if head.startswith(":"):
            if bone is not None:
                raise MotionFileError(path, n, f"bone {bone.name!r} has no 'end'")
            section = head[1:].lower()
            fields = fields[1:]
            if not fields:
                continue
            head = fields[0]
        if section == "units":
            for key, value in zip(fields[::2], fields[1::2], strict=False):
                if key.lower() == "length":
                    units["length"] = parse_number(path, n, value, "units length")
                    units_line = n
                    # 1e-320 is positive, but metres per unit (0.0254 / length) would overflow to inf.
                    if not (units["length"] > 0 and math.isfinite(_INCH / units["length"])):
                        raise MotionFileError(
                            path, n, f"units length must be positive with a finite scale, found {value!r}"
                        )
                elif key.lower() == "angle":
                    if value.lower() not in ("deg", "rad"):
                        raise MotionFileError(path, n, f"units angle must be deg or rad, found {value!r}")
                    units["angle"] = value.lower()
            if len(fields) % 2:
                raise MotionFileError(path, n, f"units: {fields[-1]!r} has no value")
        elif section == "root":
            key, values = head.lower(), fields[1:]
            if key == "order":
                order = tuple(v.lower() for v in values)
                if len(set(order)) != len(order) or not set(order) <= set(_ROTATION_DOFS + _TRANSLATION_DOFS):
                    raise MotionFileError(path, n, f"root order {' '.join(values)!r} is not a set of TX..RZ")
                root["order"] = order
            elif key == "axis":
                if len(values) != 1:
                    raise MotionFileError(path, n, "root axis needs one order such as XYZ")
                root["axis"], root_axis_line = values[0], n
            elif key in ("position", "orientation"):
                if len(values) != 3:
                    raise MotionFileError(path, n, f"root {key} needs 3 numbers, found {len(values)}")
                root[key] = [parse_number(path, n, v, f"root {key}") for v in values]
                if key == "position":
                    root_position_line = n
            else:
                raise MotionFileError(path, n, f"unknown root entry {head!r}")
        elif section == "bonedata":
            key, values = head.lower(), fields[1:]
            if key == "begin":
                if bone is not None:
                    raise MotionFileError(path, n, f"bone {bone.name!r} has no 'end'")
                bone = _Bone(name="", line=n)
            elif bone is None:
                raise MotionFileError(path, n, f"expected 'begin' of a bone, found {head!r}")
            elif key == "end":
                _check_bone(path, bone, bones)
                bones[bone.name] = bone
                bone = None
            elif key == "name":
                if len(values) != 1:
                    raise MotionFileError(path, n, "a bone name must be one word")
                bone.name = values[0]
            elif key == "direction":
                if len(values) != 3:
                    raise MotionFileError(path, n, f"direction needs 3 numbers, found {len(values)}")
                bone.direction = [parse_number(path, n, v, "direction") for v in values]
            elif key == "length":
                if len(values) != 1:
                    raise MotionFileError(path, n, "length needs one number")
                bone.length = parse_number(path, n, values[0], "length")
            elif key == "axis":
                if len(values) != 4:
                    raise MotionFileError(path, n, "axis needs 3 angles and an order such as XYZ")
                bone.axis = [parse_number(path, n, v, "axis") for v in values[:3]]
                bone.axis_order = values[3]
                _check_axis_order(path, n, bone.axis_order)
            elif key == "dof":
                dofs = tuple(v.lower() for v in values)
                if len(set(dofs)) != len(dofs) or not set(dofs) <= set(_ROTATION_DOFS):
                    raise MotionFileError(
                        path,
                        n,
                        f"dof {' '.join(values)!r}: only rx, ry, rz (each once) are supported on bones",
                    )
                bone.dofs = dofs
            elif key in ("id", "limits", "bodymass", "cofmass") or head.startswith("("):
                continue
            else:
                raise MotionFileError(path, n, f"unknown bone entry {head!r}")
        elif section == "hierarchy":
            key = head.lower()
            if key == "begin":
                in_hierarchy_block = True
            elif key == "end":
                in_hierarchy_block = False
            elif not in_hierarchy_block:
                raise MotionFileError(path, n, f"expected 'begin' in :hierarchy, found {head!r}")
            else:
                hierarchy.append((n, fields))
        elif section is None:
            raise MotionFileError(path, n, f"expected a ':keyword' section, found {head!r}")
    if bone is not None:
        raise MotionFileError(path, len(lines), f"bone {bone.name!r} has no 'end'")
    if not hierarchy:
        raise MotionFileError(path, len(lines), "no :hierarchy")

    degrees = units["angle"] == "deg"
    scale = _INCH / units["length"] if scale is None else scale
    children: dict[str, list[str]] = {}
    parent_of: dict[str, str] = {}
    for line, fields in hierarchy:
        for name in fields:
            if name != "root" and name not in bones:
                raise MotionFileError(path, line, f"unknown bone {name!r} in :hierarchy")
        for child in fields[1:]:
            if child == "root" or child in parent_of:
                raise MotionFileError(path, line, f"bone {child!r} has a second parent")
            parent_of[child] = fields[0]
        children.setdefault(fields[0], []).extend(fields[1:])
    order, stack = [], ["root"]
    while stack:
        name = stack.pop()
        if name in order:
            raise MotionFileError(path, hierarchy[0][0], f"the :hierarchy has a cycle through {name!r}")
        order.append(name)
        stack.extend(reversed(children.get(name, [])))
    missing = sorted(set(bones) - set(order))
    if missing:
        raise MotionFileError(path, hierarchy[0][0], f"bones not connected to the root: {', '.join(missing)}")

    index = {name: j for j, name in enumerate(order)}
    vectors = {"root": np.zeros(3)}
    # Finite numbers can still overflow once scaled (a length of 1e300 in a file of small units).
    where = f" (units length {units['length']!r}, line {units_line})" if units_line else ""
    with np.errstate(over="ignore"):
        for name, b in bones.items():
            vectors[name] = np.asarray(b.direction) * b.length * scale
            if not np.all(np.isfinite(vectors[name])):
                raise MotionFileError(path, b.line, f"bone {name!r}: its length overflows in metres{where}")
        position = np.asarray(root["position"]) * scale
    if not np.all(np.isfinite(position)):
        raise MotionFileError(path, root_position_line, f"root position overflows in metres{where}")
    offsets = np.stack([position] + [vectors[parent_of[name]] for name in order[1:]])
    leaves = [name for name in order[1:] if not children.get(name)]
    with np.errstate(over="ignore"):
        reach = np.abs(offsets).sum() + sum(np.abs(vectors[name]).sum() for name in leaves)
    if not np.isfinite(reach):
        # Each bone is finite but the body is not: positions (sums of bones) would overflow.
        longest = max(bones.values(), key=lambda b: b.length).line if bones else root_position_line
        raise MotionFileError(
            path, units_line or longest, f"the skeleton's extent overflows in metres{where}"
        )
    axes = [_axis_matrix(path, root_axis_line, root["orientation"], root["axis"], degrees)]
    axes += [
        _axis_matrix(path, bones[name].line, bones[name].axis, bones[name].axis_order, degrees)
        for name in order[1:]
    ]
    skeleton = Skeleton(
        names=tuple(order),
        parents=tuple(-1 if name == "root" else index[parent_of[name]] for name in order),
        offsets=jax.device_put(offsets),
        end_site_parents=tuple(index[name] for name in leaves),
        end_site_offsets=jax.device_put(np.array([vectors[name] for name in leaves]).reshape(-1, 3)),
    )
    dofs = (root["order"],) + tuple(bones[name].dofs for name in order[1:])
    return _Asf(skeleton=skeleton, degrees=degrees, axes=np.stack(axes), dofs=dofs, scale=scale)


def _check_bone(path, bone: _Bone, bones: dict[str, _Bone]) -> None:
    if not bone.name:
        raise MotionFileError(path, bone.line, "bone without a name")
    if bone.name in bones or bone.name == "root":
        raise MotionFileError(path, bone.line, f"bone {bone.name!r} is defined twice")
    if bone.direction is None or bone.length is None:
        raise MotionFileError(path, bone.line, f"bone {bone.name!r} needs a direction and a length")
    if bone.axis is None:
        # No default: a missing `axis` would silently read as `0 0 0 XYZ`, a different rest frame.
        raise MotionFileError(path, bone.line, f"bone {bone.name!r} has no 'axis' line")
    norm = math.sqrt(sum(d * d for d in bone.direction))
    if bone.length < 0 or (norm == 0 and bone.length > 0):
        raise MotionFileError(path, bone.line, f"bone {bone.name!r} has a bad direction or length")
    if norm > 0:
        bone.direction = [d / norm for d in bone.direction]


def read_asf(path: str | os.PathLike, *, scale: float | None = None) -> Skeleton:
    """Read an ASF skeleton (Acclaim, CMU conventions).

    Joints are the root and every bone, parents first; joint `b` sits at the start of bone `b`, so its
    offset is its parent bone's `direction * length`, and each leaf bone's end is an end site. The rest
    pose has every local rotation equal to the identity (bone directions are given in the world).

    **Arguments:**

    - `path`: the `.asf` file.
    - `scale`: metres per file length unit. By default `0.0254 / L` for the file's `:units length L`
        (CMU files are in inches times `L`).

    **Returns:**

    The `Skeleton`. Bad input raises `MotionFileError` naming the file and line.
    """
    return _parse_asf(path, scale).skeleton


def read_amc(
    path: str | os.PathLike,
    skeleton: str | os.PathLike,
    *,
    frame_rate: float = 120.0,
    scale: float | None = None,
) -> Motion:
    """Read an AMC motion against its ASF skeleton (CMU conventions).

    Each bone's local rotation is `C M Cᵀ`, where `C` is the bone's `axis` rotation and `M` composes the
    frame's dof angles in the bone's `dof` order (the first listed is applied first); the root uses the
    `:root` order, axis and orientation. Bones without dofs may be absent from the frames; every bone
    with dofs must appear in every frame.

    **Arguments:**

    - `path`: the `.amc` file.
    - `skeleton`: its `.asf` file.
    - `frame_rate`: frames per second (AMC files do not say; CMU captures at 120).
    - `scale`: metres per file length unit, as in `read_asf`.

    **Returns:**

    A `Motion`. Bad input (in either file) raises `MotionFileError` naming the file and line.
    """
    if not (math.isfinite(frame_rate) and frame_rate > 0):
        raise ValueError(f"read_amc: `frame_rate` must be positive, got {frame_rate}")
    asf = _parse_asf(skeleton, scale)
    sk = asf.skeleton
    lines = read_text_lines(path)
    degrees = asf.degrees
    width = {name: len(d) for name, d in zip(sk.names, asf.dofs, strict=False)}
    frames: list[dict[str, list[str]]] = []
    frame_lines: list[int] = []
    frame_number = None
    for n, text in enumerate(lines, start=1):
        fields = text.split()
        if not fields or fields[0].startswith("#"):
            continue
        head = fields[0]
        if head.startswith(":"):
            if frames:
                raise MotionFileError(path, n, f"header keyword {head!r} after the first frame")
            if head.upper() == ":RADIANS":
                degrees = False
            elif head.upper() == ":DEGREES":
                degrees = True
            continue
        # ASCII digits only: `str.isdigit` also accepts superscripts ("²"), which `int` rejects.
        if len(fields) == 1 and head.isascii() and head.isdigit():
            number = int(head)
            if frame_number is not None and number != frame_number + 1:
                raise MotionFileError(path, n, f"frame {number} follows frame {frame_number}")
            if frames:
                _check_frame(path, frames[-1], frame_lines[-1], width)
            frame_number = number
            frames.append({})
            frame_lines.append(n)
            continue
        if not frames:
            raise MotionFileError(path, n, f"expected a frame number, found {head!r}")
        if head not in width:
            raise MotionFileError(path, n, f"unknown bone {head!r} (not in {pathlib.Path(skeleton).name})")
        if head in frames[-1]:
            raise MotionFileError(path, n, f"bone {head!r} appears twice in frame {frame_number}")
        if len(fields) - 1 != width[head]:
            raise MotionFileError(
                path,
                n,
                f"bone {head!r} has {len(fields) - 1} values, its dofs {asf.dofs[sk.index(head)]} need {width[head]}",
            )
        frames[-1][head] = [parse_number(path, n, v, f"bone {head}") for v in fields[1:]]
    if not frames:
        raise MotionFileError(path, len(lines), "no frames")
    _check_frame(path, frames[-1], frame_lines[-1], width)
    return _motion_from_frames(asf, frames, frame_rate, degrees, plain_name(path), path, frame_lines)


def _check_frame(path, frame: dict, line: int, width: dict[str, int]) -> None:
    missing = [name for name, w in width.items() if w and name not in frame]
    if missing:
        raise MotionFileError(path, line, f"frame has no values for {', '.join(missing)}")


def _motion_from_frames(asf: _Asf, frames, frame_rate, degrees, name, path, frame_lines) -> Motion:
    sk = asf.skeleton
    num_frames = len(frames)
    rotations = np.broadcast_to(np.eye(3), (num_frames, sk.num_joints, 3, 3)).copy()
    root_translation = np.broadcast_to(np.asarray(sk.offsets)[0], (num_frames, 3)).copy()
    for joint, (joint_name, dofs) in enumerate(zip(sk.names, asf.dofs, strict=False)):
        if not dofs:
            continue
        values = np.array([frame[joint_name] for frame in frames], dtype=np.float64)
        rotation_dofs = [k for k, d in enumerate(dofs) if d in _ROTATION_DOFS]
        for k, d in enumerate(dofs):
            if d in _TRANSLATION_DOFS:
                with np.errstate(over="ignore"):  # overflow is reported below, by `check_reach`
                    root_translation[:, _TRANSLATION_DOFS.index(d)] = values[:, k] * asf.scale
        if not rotation_dofs:
            continue
        angles = values[:, rotation_dofs]
        angles = np.deg2rad(angles) if degrees else angles
        order = "".join(dofs[k][1].upper() for k in rotation_dofs)
        # The first dof listed is applied first, so it is the rightmost factor.
        m = euler_to_matrix(angles[:, ::-1], order[::-1])
        c = asf.axes[joint]
        rotations[:, joint] = c @ m @ c.T
    local = np.concatenate(
        [
            root_translation[:, None],
            np.broadcast_to(np.asarray(sk.offsets)[None, 1:], (num_frames, sk.num_joints - 1, 3)),
        ],
        axis=1,
    )
    check_reach(path, local, np.asarray(sk.end_site_offsets), frame_lines)
    return Motion(
        skeleton=sk,
        rotations=jax.device_put(rotations),
        root_translation=jax.device_put(root_translation),
        frame_rate=float(frame_rate),
        name=name,
    )

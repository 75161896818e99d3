import math
import os
import pathlib

import jax
import numpy as np

from ._errors import MotionFileError, check_reach, parse_count, parse_number, plain_name, read_text_lines
from ._motion import POSITION_CHANNELS, ROTATION_CHANNELS, Motion, Skeleton
from ._rotations import euler_to_matrix, matrix_to_euler

_CHANNELS = {c.lower(): c for c in POSITION_CHANNELS + ROTATION_CHANNELS}
_DEFAULT_ROTATION_ORDER = "ZXY"


class _Tokens:
    """The whitespace-separated tokens of the HIERARCHY part, each with its line number."""

    def __init__(self, path, lines: list[str]):
        self.path = path
        self.items = [(tok, n) for n, text in enumerate(lines, start=1) for tok in text.split()]
        self.pos = 0

    def line(self) -> int:
        if self.pos < len(self.items):
            return self.items[self.pos][1]
        return self.items[-1][1] if self.items else 1

    def next(self, what: str) -> tuple[str, int]:
        if self.pos >= len(self.items):
            raise MotionFileError(self.path, self.line(), f"the file ends where {what} was expected")
        item = self.items[self.pos]
        self.pos += 1
        return item

    def expect(self, keyword: str) -> int:
        tok, line = self.next(repr(keyword))
        if tok.upper() != keyword.upper():
            raise MotionFileError(self.path, line, f"expected {keyword!r}, found {tok!r}")
        return line

    def numbers(self, count: int, what: str) -> list[float]:
        return [
            parse_number(self.path, line, tok, what) for tok, line in (self.next(what) for _ in range(count))
        ]


def read_bvh(path: str | os.PathLike, *, scale: float = 0.01) -> Motion:
    """Read a BVH file.

    Any channel count and order per joint, position channels on any joint (they replace that joint's offset;
    on the root they give `root_translation`), `End Site`s, CRLF line ends and tabs. Rotation channels
    compose in the listed order (`Zrotation Xrotation Yrotation` gives `Rz @ Rx @ Ry`), degrees.

    **Arguments:**

    - `path`: the `.bvh` file.
    - `scale`: metres per file unit (default `0.01`: the file is in centimetres).

    **Returns:**

    A `Motion` whose skeleton keeps the file's channel layout (`Skeleton.channels`). Bad input raises
    `MotionFileError` naming the file and line.
    """
    if not (math.isfinite(scale) and scale > 0):
        raise ValueError(f"read_bvh: `scale` must be positive, got {scale}")
    lines = read_text_lines(path)
    motion_line = next((n for n, text in enumerate(lines) if text.strip().upper() == "MOTION"), None)
    if motion_line is None:
        raise MotionFileError(path, len(lines), "no MOTION section")
    tokens = _Tokens(path, lines[:motion_line])
    names, parents, offsets, channels, channel_lines = [], [], [], [], []
    end_parents, end_offsets = [], []

    def open_joint(parent: int) -> None:
        name, line = tokens.next("a joint name")
        if name in names:
            raise MotionFileError(path, line, f"joint {name!r} appears twice")
        if name in ("{", "}"):
            raise MotionFileError(path, line, f"expected a joint name, found {name!r}")
        tokens.expect("{")
        tokens.expect("OFFSET")
        offset = tokens.numbers(3, f"OFFSET of {name}")
        layout: tuple[str, ...] = ()
        if tokens.pos < len(tokens.items) and tokens.items[tokens.pos][0].upper() == "CHANNELS":
            tokens.next("CHANNELS")
            count_tok, count_line = tokens.next("a channel count")
            count = parse_count(path, count_line, count_tok, f"channel count of {name}")
            layout = tuple(_channel(tokens, name) for _ in range(count))
            if len(set(layout)) != len(layout):
                raise MotionFileError(path, count_line, f"joint {name} lists a channel twice: {layout}")
            channel_lines.append(count_line)
        else:
            channel_lines.append(line)
        names.append(name)
        parents.append(parent)
        offsets.append(offset)
        channels.append(layout)
        stack.append(len(names) - 1)

    tokens.expect("HIERARCHY")
    tokens.expect("ROOT")
    stack: list[int] = []
    open_joint(-1)
    while stack:
        tok, line = tokens.next("'}', JOINT or End Site")
        keyword = tok.upper()
        if keyword == "JOINT":
            open_joint(stack[-1])
        elif keyword == "END":
            tokens.expect("Site")
            tokens.expect("{")
            tokens.expect("OFFSET")
            end_offsets.append(tokens.numbers(3, f"End Site OFFSET of {names[stack[-1]]}"))
            end_parents.append(stack[-1])
            tokens.expect("}")
        elif keyword == "}":
            stack.pop()
        else:
            raise MotionFileError(path, line, f"expected '}}', JOINT or End Site, found {tok!r}")
    if tokens.pos != len(tokens.items):
        tok, line = tokens.items[tokens.pos]
        raise MotionFileError(path, line, f"unexpected {tok!r} after the hierarchy (one ROOT per file)")

    num_frames, frame_time, data, row_lines = _read_frames(
        path, lines, motion_line + 1, sum(len(c) for c in channels)
    )
    skeleton = Skeleton(
        names=tuple(names),
        parents=tuple(parents),
        offsets=jax.device_put(np.array(offsets) * scale),
        end_site_parents=tuple(end_parents),
        end_site_offsets=jax.device_put(np.array(end_offsets, dtype=float).reshape(-1, 3) * scale),
        channels=tuple(channels),
    )
    return _motion_from_channels(skeleton, data, frame_time, scale, plain_name(path), path, row_lines)


def _channel(tokens: _Tokens, joint: str) -> str:
    tok, line = tokens.next(f"a channel name of {joint}")
    if tok.lower() not in _CHANNELS:
        raise MotionFileError(
            tokens.path,
            line,
            f"joint {joint}: unknown channel {tok!r} (expected one of {', '.join(_CHANNELS.values())})",
        )
    return _CHANNELS[tok.lower()]


def _header_value(path, lines: list[str], n: int, keyword: str) -> tuple[str, int]:
    """The value after `keyword:` on the next non-blank line at or after index `n`."""
    while n < len(lines) and not lines[n].strip():
        n += 1
    if n >= len(lines):
        raise MotionFileError(path, len(lines), f"the file ends where '{keyword}:' was expected")
    text = lines[n].strip()
    head, sep, value = text.partition(":")
    if not sep or " ".join(head.split()).lower() != keyword.lower():
        raise MotionFileError(path, n + 1, f"expected '{keyword}:', found {text[:40]!r}")
    if len(value.split()) != 1:
        raise MotionFileError(path, n + 1, f"'{keyword}:' needs exactly one value, found {value.strip()!r}")
    return value.strip(), n


def _read_frames(path, lines: list[str], n: int, width: int) -> tuple[int, float, np.ndarray, list[int]]:
    count_text, n = _header_value(path, lines, n, "Frames")
    num_frames = parse_count(path, n + 1, count_text, "'Frames:'", positive=True)
    time_text, n = _header_value(path, lines, n + 1, "Frame Time")
    frame_time = parse_number(path, n + 1, time_text, "Frame Time")
    # A frame time so small that its rate overflows (1e-320 s) would give `frame_rate = inf`.
    if not (frame_time > 0 and math.isfinite(1.0 / frame_time)):
        raise MotionFileError(
            path, n + 1, f"'Frame Time:' must be positive with a finite frame rate, found {time_text!r}"
        )
    rows, row_lines = [], []
    for m in range(n + 1, len(lines)):
        fields = lines[m].split()
        if not fields:
            continue
        if len(rows) == num_frames:
            raise MotionFileError(path, m + 1, f"more frame lines than 'Frames: {num_frames}'")
        if len(fields) != width:
            raise MotionFileError(
                path, m + 1, f"frame {len(rows) + 1} has {len(fields)} values, the channels need {width}"
            )
        rows.append(fields)
        row_lines.append(m + 1)
    if len(rows) < num_frames:
        raise MotionFileError(
            path,
            len(lines),
            f"the file ends after {len(rows)} of the {num_frames} frames 'Frames:' announces",
        )
    try:
        data = np.array(rows, dtype=np.float64).reshape(num_frames, width)
        bad = ~np.isfinite(data)
    except ValueError:
        bad = None
    if bad is None or bad.any():
        for fields, line in zip(rows, row_lines, strict=False):
            for tok in fields:
                parse_number(path, line, tok, "frame value")
    return num_frames, frame_time, data, row_lines


def _motion_from_channels(
    skeleton: Skeleton, data: np.ndarray, frame_time: float, scale: float, name: str, path, row_lines
):
    num_frames, num_joints = data.shape[0], skeleton.num_joints
    offsets = np.asarray(skeleton.offsets)
    translations = np.broadcast_to(offsets, (num_frames, num_joints, 3)).copy()
    rotations = np.broadcast_to(np.eye(3), (num_frames, num_joints, 3, 3)).copy()
    column, animated = 0, False
    by_order: dict[str, list[tuple[int, list[int]]]] = {}
    for joint, layout in enumerate(skeleton.channels):
        rotation_columns, order = [], ""
        for k, channel in enumerate(layout):
            if channel in POSITION_CHANNELS:
                with np.errstate(over="ignore"):  # overflow is reported below, by `check_reach`
                    translations[:, joint, POSITION_CHANNELS.index(channel)] = data[:, column + k] * scale
                animated |= joint > 0
            else:
                rotation_columns.append(column + k)
                order += channel[0]
        if order:
            by_order.setdefault(order, []).append((joint, rotation_columns))
        column += len(layout)
    check_reach(path, translations, np.asarray(skeleton.end_site_offsets), row_lines)
    # One batched conversion per distinct rotation order.
    for order, entries in by_order.items():
        joints = [j for j, _ in entries]
        angles = np.deg2rad(data[:, [c for _, cols in entries for c in cols]]).reshape(
            num_frames, len(joints), -1
        )
        rotations[:, joints] = euler_to_matrix(angles, order)
    return Motion(
        skeleton=skeleton,
        rotations=jax.device_put(rotations),
        root_translation=jax.device_put(translations[:, 0]),
        frame_rate=1.0 / frame_time,
        joint_translations=jax.device_put(translations) if animated else None,
        name=name,
    )


def _moving_joints(translations: np.ndarray) -> np.ndarray:
    """Which joints' local translations vary over the clip (the root always counts as moving)."""
    spread = np.max(np.abs(translations - translations[:1]), axis=0).max(axis=-1)
    moving = spread > 1e-9 * np.maximum(1.0, np.abs(translations).max(axis=(0, 2)))
    moving[0] = True
    return moving


def _writer_layout(motion: Motion, moving: np.ndarray) -> tuple[tuple[str, ...], ...]:
    """The channels each joint gets: the skeleton's rotation order where it has three axes (else ZXY), and
    position channels only on the root and on joints whose translation varies."""
    skeleton = motion.skeleton
    layout = []
    for joint in range(skeleton.num_joints):
        stored = skeleton.channels[joint] if skeleton.channels is not None else ()
        rotations = tuple(c for c in stored if c in ROTATION_CHANNELS)
        if sorted(c[0] for c in rotations) != ["X", "Y", "Z"]:
            rotations = tuple(f"{a}rotation" for a in _DEFAULT_ROTATION_ORDER)
        positions = tuple(c for c in stored if c in POSITION_CHANNELS)
        if len(positions) != 3:
            positions = POSITION_CHANNELS
        layout.append((positions if moving[joint] else ()) + rotations)
    return tuple(layout)


def write_bvh(
    path: str | os.PathLike, motion: Motion, *, scale: float = 0.01, digits: int = 12
) -> pathlib.Path:
    """Write a `Motion` as BVH.

    Every joint gets three rotation channels, in the skeleton's own order (kept from a BVH file) where it has
    one, else `Zrotation Xrotation Yrotation`. Position channels go on the root, and on any other joint only if
    its translation varies over the clip; a joint with position channels gets a zero OFFSET. Readers differ
    on position channels: some add them to the OFFSET (fairmotion), some replace it (this package); with a
    zero OFFSET both read the same positions. A joint without them has its constant translation as OFFSET.

    **Arguments:**

    - `path`: the file to write.
    - `motion`: the `Motion`.
    - `scale`: metres per file unit (default `0.01`: centimetres).
    - `digits`: significant digits of each number.

    **Returns:**

    The path written. A motion or skeleton holding a non-finite number raises `ValueError` naming the field
    and frame (the file would not read back).
    """
    if not (math.isfinite(scale) and scale > 0):
        raise ValueError(f"write_bvh: `scale` must be positive, got {scale}")
    skeleton = motion.skeleton
    _check_finite(motion)
    # On host arrays: eager JAX would compile the assembly anew for every clip length.
    translations = jax.tree_util.tree_map(np.asarray, motion).local_translations() / scale
    moving = _moving_joints(translations)
    layout = _writer_layout(motion, moving)
    fmt = f"%.{digits}g"
    offsets = np.where(moving[:, None], 0.0, translations[0])
    ends = {}
    for parent, offset in zip(
        skeleton.end_site_parents, np.asarray(skeleton.end_site_offsets) / scale, strict=False
    ):
        ends.setdefault(parent, []).append(offset)

    out = ["HIERARCHY"]

    def write_joint(joint: int, depth: int) -> None:
        pad = "  " * depth
        out.append(f"{pad}{'ROOT' if joint == 0 else 'JOINT'} {skeleton.names[joint]}")
        out.append(f"{pad}{{")
        out.append(f"{pad}  OFFSET " + " ".join(fmt % v for v in offsets[joint]))
        out.append(f"{pad}  CHANNELS {len(layout[joint])}" + "".join(f" {c}" for c in layout[joint]))
        for child in skeleton.children(joint):
            write_joint(child, depth + 1)
        for offset in ends.get(joint, []):
            out.extend(
                [f"{pad}  End Site", f"{pad}  {{", f"{pad}    OFFSET " + " ".join(fmt % v for v in offset)]
            )
            out.append(f"{pad}  }}")
        out.append(f"{pad}}}")

    write_joint(0, 0)
    rotations = np.asarray(motion.rotations)
    columns = []
    for joint in _hierarchy_order(skeleton):
        order = "".join(c[0] for c in layout[joint] if c in ROTATION_CHANNELS)
        angles = np.rad2deg(matrix_to_euler(rotations[:, joint], order)) if order else None
        for channel in layout[joint]:
            if channel in POSITION_CHANNELS:
                columns.append(translations[:, joint, POSITION_CHANNELS.index(channel)])
            else:
                columns.append(angles[:, order.index(channel[0])])
    data = np.stack(columns, axis=1)
    out += ["MOTION", f"Frames: {motion.num_frames}", f"Frame Time: {1.0 / motion.frame_rate!r}"]
    out += [" ".join(fmt % v for v in row) for row in data]
    path = pathlib.Path(path)
    path.write_text("\n".join(out) + "\n")
    return path


def _check_finite(motion: Motion) -> None:
    """`ValueError` naming the field, and the frame, of the first non-finite number: the file would be
    unreadable (`read_bvh` rejects non-finite values)."""
    fields = (
        ("rotations", motion.rotations),
        ("root_translation", motion.root_translation),
        ("joint_translations", motion.joint_translations),
    )
    for name, value in fields:
        if value is None:
            continue
        finite = np.isfinite(np.asarray(value)).reshape(value.shape[0], -1).all(axis=1)
        if not finite.all():
            frame = int(np.argmin(finite))
            raise ValueError(
                f"write_bvh: `motion.{name}` of {motion.name or 'the motion'} is not finite at frame {frame} "
                f"(0-based; {int((~finite).sum())} frames in all)"
            )
    for name in ("offsets", "end_site_offsets"):
        value = np.asarray(getattr(motion.skeleton, name))
        if not np.isfinite(value).all():
            row = int(np.argmin(np.isfinite(value).all(axis=1)))
            raise ValueError(f"write_bvh: `motion.skeleton.{name}` is not finite at row {row}")


def _hierarchy_order(skeleton: Skeleton) -> list[int]:
    """Joints in the order the writer visits them (depth first, children in index order)."""
    order, stack = [], [0]
    while stack:
        joint = stack.pop()
        order.append(joint)
        stack.extend(reversed(skeleton.children(joint)))
    return order

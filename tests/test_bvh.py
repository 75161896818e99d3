import collections
import gzip
import math
import pathlib
import re
import tempfile

import hypothesis
import hypothesis.strategies as st
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import jaxmotion

# From jaxmotion/data/README.md (measured there with an independent reader).
BANDAI_SPEED_RANGE = (0.91, 1.89)
BANDAI_SPEED_EXTREMES = {"walk_feminine_001.bvh.gz": 0.91, "walk_angry_001.bvh.gz": 1.89}


def numpy_fk(parents, rotations, translations):
    """Plain numpy forward kinematics, one joint at a time in file order."""
    rotations, translations = np.asarray(rotations), np.asarray(translations)
    pos, ori = np.zeros(translations.shape), np.zeros(rotations.shape)
    for k, p in enumerate(parents):
        if p < 0:
            ori[:, k], pos[:, k] = rotations[:, k], translations[:, k]
        else:
            ori[:, k] = ori[:, p] @ rotations[:, k]
            pos[:, k] = pos[:, p] + np.einsum("tij,tj->ti", ori[:, p], translations[:, k])
    return pos, ori


def numpy_local_translations(motion):
    """Per-frame joint translations: offsets, or the animated ones, with the root's world position."""
    t = motion.num_frames
    if motion.joint_translations is None:
        local = np.tile(np.asarray(motion.skeleton.offsets), (t, 1, 1))
    else:
        local = np.array(motion.joint_translations)
    local[:, 0] = np.asarray(motion.root_translation)
    return local


def world_points(motion):
    """Joints and end sites in the world, by the brute-force loop."""
    pos, ori = numpy_fk(motion.skeleton.parents, motion.rotations, numpy_local_translations(motion))
    end_offsets = np.asarray(motion.skeleton.end_site_offsets)
    ends = [pos[:, p] + ori[:, p] @ end_offsets[e] for e, p in enumerate(motion.skeleton.end_site_parents)]
    return pos, np.concatenate([pos, np.stack(ends, axis=1)], axis=1)


def test_every_bandai_file_loads_with_rigid_bones_feet_on_floor_and_readme_speeds(bandai_dir):
    files = sorted(bandai_dir.glob("*.bvh.gz"))
    assert len(files) == 16
    speeds = {}
    for path in files:
        raw = jaxmotion.read_bvh(path)
        assert raw.skeleton.num_joints == 22 and raw.skeleton.names[0] == "joint_Root"
        assert 135 <= raw.num_frames <= 277
        assert raw.frame_rate == pytest.approx(30.0, rel=1e-5)
        motion = jaxmotion.load(path)
        assert motion.skeleton.names[0] == "Hips" and motion.skeleton.num_joints == 21
        # Folding the static root must not move anything.
        np.testing.assert_allclose(world_points(motion)[1], world_points(raw)[1][:, 1:], atol=1e-12)
        pos, points = world_points(motion)
        parents = np.array(motion.skeleton.parents)
        lengths = np.linalg.norm(pos[:, 1:] - pos[:, parents[1:]], axis=-1)
        np.testing.assert_allclose(lengths, np.broadcast_to(lengths[:1], lengths.shape), atol=1e-6)
        lowest = points[..., 1].min(axis=1)
        assert -0.03 < np.percentile(lowest, 5) < 0.06, path.name
        root = np.asarray(motion.root_translation)
        speeds[path.name] = np.linalg.norm(np.diff(root[:, [0, 2]], axis=0), axis=1).sum() / motion.duration
    print("Bandai mean horizontal root speeds (m/s):", {k: round(v, 3) for k, v in speeds.items()})
    assert min(speeds.values()) == pytest.approx(BANDAI_SPEED_RANGE[0], abs=0.01)
    assert max(speeds.values()) == pytest.approx(BANDAI_SPEED_RANGE[1], abs=0.01)
    for name, speed in BANDAI_SPEED_EXTREMES.items():
        assert speeds[name] == pytest.approx(speed, abs=0.01)


def test_write_then_read_gives_the_same_motion(bandai_dir, tmp_path):
    for fold in (False, True):
        motion = jaxmotion.load(bandai_dir / "walk_happy_002.bvh.gz", fold_static_root=fold)
        again = jaxmotion.read_bvh(jaxmotion.write_bvh(tmp_path / "out.bvh", motion))
        assert again.skeleton.names == motion.skeleton.names
        assert again.skeleton.parents == motion.skeleton.parents
        # The rotation order is kept. The clip moves no joint but the pelvis (joint_Root stays put), so the
        # root and the pelvis have position channels, the others none.
        rotation_orders = lambda m: [
            tuple(c for c in ch if c.endswith("rotation")) for ch in m.skeleton.channels
        ]
        assert rotation_orders(again) == rotation_orders(motion)
        moving = [any(c.endswith("position") for c in ch) for ch in again.skeleton.channels]
        assert moving == [True] + [not fold] + [False] * (motion.skeleton.num_joints - 2)
        assert again.frame_rate == pytest.approx(motion.frame_rate, rel=1e-12)
        still = ~np.array(moving)
        np.testing.assert_allclose(again.skeleton.offsets[~still], 0.0, atol=1e-15)
        np.testing.assert_allclose(
            again.skeleton.offsets[still], motion.local_translations()[0, still], atol=1e-12
        )
        np.testing.assert_allclose(
            again.skeleton.end_site_offsets, motion.skeleton.end_site_offsets, atol=1e-12
        )
        np.testing.assert_allclose(again.rotations, motion.rotations, atol=1e-9)
        np.testing.assert_allclose(again.local_translations(), motion.local_translations(), atol=1e-12)


def _elementary(axis: str, degrees: np.ndarray) -> np.ndarray:
    """(T, 3, 3) rotations about one axis by the given angles."""
    a = np.deg2rad(degrees)
    c, s, o, z = np.cos(a), np.sin(a), np.ones_like(a), np.zeros_like(a)
    rows = {
        "X": [[o, z, z], [z, c, -s], [z, s, c]],
        "Y": [[c, z, s], [z, o, z], [-s, z, c]],
        "Z": [[c, -s, z], [s, c, z], [z, z, o]],
    }[axis]
    return np.moveaxis(np.array(rows), (0, 1), (-2, -1))


def _independent_bvh_positions(text: str, *, add_positions_to_offset: bool) -> tuple[list[str], np.ndarray]:
    """World joint positions (T, J, 3) in file units from a minimal BVH reader of its own: position channels
    either added to the OFFSET (fairmotion's reading) or replacing it (the other common reading)."""
    head, _, motion = text.partition("MOTION")
    tokens = head.split()
    names, parents, offsets, channels, stack, i = [], [], [], [], [], 0
    while i < len(tokens):
        tok = tokens[i]
        if tok in ("ROOT", "JOINT"):
            names.append(tokens[i + 1])
            parents.append(stack[-1] if stack else -1)
            stack.append(len(names) - 1)
            offsets.append(np.array(tokens[i + 4 : i + 7], dtype=float))
            assert tokens[i + 2] == "{" and tokens[i + 3] == "OFFSET" and tokens[i + 7] == "CHANNELS"
            count = int(tokens[i + 8])
            channels.append(tokens[i + 9 : i + 9 + count])
            i += 9 + count
        elif tok == "End":
            stack.append(None)  # its closing brace pops it
            i += 7  # End Site { OFFSET x y z
        elif tok == "}":
            stack.pop()
            i += 1
        else:
            i += 1
    lines = [line.split() for line in motion.strip().split("\n")[2:]]
    data = np.array(lines, dtype=float)
    frames, column = data.shape[0], 0
    world_pos, world_rot = [], []
    for joint, layout in enumerate(channels):
        local = np.broadcast_to(offsets[joint], (frames, 3)).copy()
        rot = np.broadcast_to(np.eye(3), (frames, 3, 3)).copy()
        for channel in layout:
            values = data[:, column]
            column += 1
            axis = "XYZ".index(channel[0])
            if channel.endswith("position"):
                local[:, axis] = local[:, axis] + values if add_positions_to_offset else values
            else:
                rot = rot @ _elementary(channel[0], values)
        if parents[joint] < 0:
            world_pos.append(local)
            world_rot.append(rot)
        else:
            p = parents[joint]
            world_pos.append(world_pos[p] + np.einsum("tij,tj->ti", world_rot[p], local))
            world_rot.append(world_rot[p] @ rot)
    assert column == data.shape[1]
    return names, np.stack(world_pos, axis=1)


def test_written_bandai_bvh_reads_the_same_whether_positions_add_to_or_replace_the_offset(
    bandai_dir, tmp_path
):
    for motion in (
        jaxmotion.trim(jaxmotion.read_bvh(bandai_dir / "walk_angry_001.bvh.gz"), 0, 40),  # static joint_Root
        jaxmotion.trim(jaxmotion.load(bandai_dir / "walk_angry_001.bvh.gz"), 0, 40),  # folded: pelvis is root
    ):
        ours = np.asarray(jaxmotion.forward_kinematics(motion)[0])
        text = jaxmotion.write_bvh(tmp_path / "angry.bvh", motion).read_text()
        for add in (True, False):
            names, positions = _independent_bvh_positions(text, add_positions_to_offset=add)
            assert tuple(names) == motion.skeleton.names
            np.testing.assert_allclose(positions * 0.01, ours, atol=1e-6)


SYNTHETIC = (
    "HIERARCHY\r\n"
    "ROOT\tpelvis\r\n{\r\n"
    "\tOFFSET 1 2 3\r\n"
    "\tCHANNELS 6 Zposition Xposition Yposition Xrotation Zrotation Yrotation\r\n"
    "\tJOINT\tspine\r\n\t{\r\n"
    "\t\tOFFSET 0 10 0\r\n"
    "\t\tCHANNELS 4 Yrotation Yposition Xrotation Zrotation\r\n"
    "\t\tEnd Site\r\n\t\t{\r\n\t\t\tOFFSET 0 5 0\r\n\t\t}\r\n"
    "\t}\r\n"
    "\tJOINT leg\r\n\t{\r\n"
    "\t\tOFFSET 0 -20 0\r\n"
    "\t\tCHANNELS 1 Zrotation\r\n"
    "\t\tEnd Site\r\n\t\t{\r\n\t\t\tOFFSET 3 -4 0\r\n\t\t}\r\n"
    "\t}\r\n"
    "}\r\n"
    "MOTION\r\n"
    "Frames:\t2\r\n"
    "Frame Time:\t0.04\r\n"
    "5 6 7 10 20 30 40 11 50 60 70\r\n"
    "-5 0 1 -10 5 80 -40 12 5 6 -90\r\n"
)


def test_channel_orders_counts_positions_crlf_and_tabs_against_scipy(tmp_path):
    path = tmp_path / "synthetic.bvh"
    path.write_bytes(SYNTHETIC.encode())
    motion = jaxmotion.read_bvh(path, scale=0.01)
    assert motion.skeleton.names == ("pelvis", "spine", "leg")
    assert motion.frame_rate == pytest.approx(25.0)
    rows = np.array([[5, 6, 7, 10, 20, 30, 40, 11, 50, 60, 70], [-5, 0, 1, -10, 5, 80, -40, 12, 5, 6, -90.0]])
    for f, row in enumerate(rows):
        # scipy: upper-case axes are intrinsic rotations, the matrix product in the listed order.
        r_root = Rotation.from_euler("XZY", row[3:6], degrees=True).as_matrix()
        r_spine = Rotation.from_euler("YXZ", [row[6], row[8], row[9]], degrees=True).as_matrix()
        r_leg = Rotation.from_euler("Z", row[10], degrees=True).as_matrix()
        root = np.array([row[1], row[2], row[0]]) * 0.01
        spine = root + r_root @ (np.array([0, row[7], 0]) * 0.01)
        leg = root + r_root @ np.array([0, -0.2, 0])
        spine_end = spine + r_root @ r_spine @ np.array([0, 0.05, 0])
        leg_end = leg + r_root @ r_leg @ np.array([0.03, -0.04, 0])
        pos, ori = jaxmotion.forward_kinematics(motion)
        ends = jaxmotion.end_site_positions(motion, pos, ori)
        np.testing.assert_allclose(pos[f], np.stack([root, spine, leg]), atol=1e-12)
        np.testing.assert_allclose(ends[f], np.stack([spine_end, leg_end]), atol=1e-12)
        np.testing.assert_allclose(ori[f, 1], r_root @ r_spine, atol=1e-12)
    # The written file keeps the layout and reads back to the same poses.
    again = jaxmotion.read_bvh(jaxmotion.write_bvh(tmp_path / "again.bvh", motion))
    # The root keeps its layout. The spine's translation varies, so it gets all three position channels (and
    # a zero OFFSET); one rotation channel cannot hold every rotation, so the still leg gets three, no position.
    assert again.skeleton.channels[0] == motion.skeleton.channels[0]
    assert again.skeleton.channels[1:] == (
        ("Xposition", "Yposition", "Zposition", "Yrotation", "Xrotation", "Zrotation"),
        ("Zrotation", "Xrotation", "Yrotation"),
    )
    np.testing.assert_allclose(again.skeleton.offsets[:2], 0.0, atol=1e-15)
    np.testing.assert_allclose(again.skeleton.offsets[2], [0.0, -0.2, 0.0], atol=1e-15)
    np.testing.assert_allclose(
        jaxmotion.forward_kinematics(again)[0], jaxmotion.forward_kinematics(motion)[0], atol=1e-12
    )


def _line_of(text: str, needle: str) -> int:
    return text[: text.index(needle)].count("\n") + 1


@pytest.mark.parametrize(
    ("mutate", "line_marker"),
    [
        (lambda t: t.replace("CHANNELS 4 Yrotation", "CHANNELS 5 Yrotation"), "End Site"),
        (lambda t: t.replace("5 6 7 10", "5 6 7"), "5 6 7"),
        (lambda t: t.replace("-40 12", "-40 1x2"), "-5 0 1"),
        (lambda t: t.replace("Frame Time:\t0.04\r\n", ""), "5 6 7"),
        (lambda t: t.replace("Frames:\t2", "Frames:\t3"), None),
        (lambda t: t.replace("Xrotation Zrotation Yrotation", "Xrotation Wrotation Yrotation"), "CHANNELS 6"),
        (lambda t: t.replace("OFFSET 0 -20 0", "OFFSET 0 -20"), "CHANNELS 1"),
        (lambda t: t.replace("Frame Time:\t0.04", "Frame Time:\tnan"), "Frame Time"),
        (lambda t: t[: t.index("\tJOINT leg")], None),
        # Issue #16: a rate that overflows, and Unicode digits that `str.isdigit` accepts and `int` rejects.
        (lambda t: t.replace("Frame Time:\t0.04", "Frame Time:\t1e-320"), "Frame Time"),
        (lambda t: t.replace("Frames:\t2", "Frames:\t\u00b2"), "Frames"),
        (lambda t: t.replace("CHANNELS 1 Zrotation", "CHANNELS \u00b9 Zrotation"), "CHANNELS \u00b9"),
    ],
)
def test_bad_input_names_file_and_line(tmp_path, mutate, line_marker):
    text = mutate(SYNTHETIC).replace("\r\n", "\n")
    path = tmp_path / "bad.bvh"
    path.write_text(text)
    with pytest.raises(jaxmotion.MotionFileError) as info:
        jaxmotion.read_bvh(path)
    error = info.value
    assert error.path == str(path) and str(path) in str(error)
    expected = text.count("\n") + 1 if line_marker is None else _line_of(text, line_marker)
    assert error.line == expected, str(error)
    assert isinstance(error, ValueError)


# Tokens that have broken the readers (issue #16): numbers that overflow once inverted or scaled, digits that
# `str.isdigit` accepts and `int` rejects (superscripts) or `float` accepts (Arabic-Indic), non-finite values.
TRICKY = [
    "1e-320",
    "1e-308",
    "1e300",
    "1e308",
    "-1e308",
    "\u00b2",
    "\u00b9\u2070",
    "\u0663",
    "nan",
    "-inf",
    "0",
    "-1",
    "9" * 400,
    "",
]


def _mutations(text: str):
    lines = text.split("\n")
    index = st.integers(0, len(lines) - 1)
    garbage = st.text(st.sampled_from("0123456789 .-+eE{}:\tabcXYZnan\r\u00b2\u0663"), max_size=12)
    # Token substitutions, from every token and (more often hit, fewer of them) from keyword lines.
    spans = [(n, m.start(), m.end()) for n, line in enumerate(lines) for m in re.finditer(r"\S+", line)]
    keyword_spans = [span for span in spans if re.search("[A-Za-z]", lines[span[0]])]
    # Header values: lines with a colon, and a one-token line after one (BVH `Frames:` and `Frame Time:`, an
    # AMC's first frame number, an ASF's section openings).
    colon = [n for n, line in enumerate(lines) if ":" in line]
    header = set(colon) | {n + 1 for n in colon if n + 1 < len(lines) and len(lines[n + 1].split()) == 1}
    header_spans = [span for span in spans if span[0] in header] or spans

    def substitute(a):
        (n, start, end), token = a
        return "\n".join(lines[:n] + [lines[n][:start] + token + lines[n][end:]] + lines[n + 1 :])

    return st.one_of(
        st.integers(0, len(text)).map(lambda n: text[:n]),
        index.map(lambda i: "\n".join(lines[:i] + lines[i + 1 :])),
        index.map(lambda i: "\n".join(lines[: i + 1] + lines[i:])),
        st.tuples(index, garbage).map(lambda a: "\n".join(lines[: a[0]] + [a[1]] + lines[a[0] + 1 :])),
        st.tuples(index, st.integers(0, 200), garbage).map(
            lambda a: "\n".join(
                lines[: a[0]] + [lines[a[0]][: a[1]] + a[2] + lines[a[0]][a[1] :]] + lines[a[0] + 1 :]
            )
        ),
        st.tuples(st.integers(0, len(text)), st.binary(min_size=1, max_size=4)).map(
            lambda a: text[: a[0]] + a[1].decode("latin-1") + text[a[0] :]
        ),
        st.tuples(st.sampled_from(spans), st.sampled_from(TRICKY)).map(substitute),
        st.tuples(st.sampled_from(keyword_spans), st.sampled_from(TRICKY)).map(substitute),
        st.tuples(st.sampled_from(header_spans), st.sampled_from(TRICKY)).map(substitute),
    )


def text_of(path: pathlib.Path) -> str:
    """A file's text, gunzipped by the standard library (not our reader) when it is a shipped `.gz` clip."""
    if path.suffix != ".gz":
        return path.read_text()
    with gzip.open(path, "rt", encoding="utf-8") as f:
        return f.read()


def _line_count(path: pathlib.Path) -> int:
    """Lines as the readers count them (LF, CRLF or CR), from the bytes (the readers' decoding)."""
    text = path.read_bytes().decode("utf-8", errors="replace")
    return len(text.replace("\r\n", "\n").replace("\r", "\n").split("\n"))


def all_points_finite(motion) -> bool:
    """Whether every joint and end site is finite in every frame (numpy forward kinematics: no compilation
    per mutant's shapes)."""
    pos, ori = numpy_fk(motion.skeleton.parents, motion.rotations, numpy_local_translations(motion))
    offsets = np.asarray(motion.skeleton.end_site_offsets)
    ends = [pos[:, p] + ori[:, p] @ offsets[e] for e, p in enumerate(motion.skeleton.end_site_parents)]
    return bool(np.all(np.isfinite(pos)) and all(np.all(np.isfinite(e)) for e in ends))


def mutation_test(read, original: pathlib.Path, suffix: str, examples: int, also_named=()):
    """Mutate a real file; `read` (a `load`) must either return a motion whose joints and end sites are all
    finite, or raise `MotionFileError` naming the mutated file (or one of `also_named`: an AMC that no longer
    fits its mutated skeleton) and a line of it, nothing else. A line of `None` (the whole file) is allowed
    only for a file that cannot be read at all."""
    text = text_of(original)
    folder = pathlib.Path(tempfile.mkdtemp())
    seen = collections.Counter()

    @hypothesis.settings(max_examples=examples, deadline=None, derandomize=True, database=None)
    @hypothesis.given(_mutations(text))
    def check(mutated):
        path = folder / f"mutated{suffix}"
        path.write_bytes(mutated.encode("utf-8", errors="surrogateescape"))
        try:
            motion = read(path)
        except jaxmotion.MotionFileError as error:
            named = {str(p): p for p in (path, *map(pathlib.Path, also_named))}
            assert error.path in named, str(error)
            if error.line is None:
                assert error.reason.startswith("cannot read the file"), str(error)
            else:
                assert isinstance(error.line, int), str(error)
                assert 1 <= error.line <= _line_count(named[error.path]), str(error)
            seen["error"] += 1
        else:
            assert all_points_finite(motion), f"non-finite positions from {mutated[:200]!r}"
            assert math.isfinite(motion.frame_rate) and motion.frame_rate > 0, motion.frame_rate
            seen["read"] += 1

    check()
    # Both outcomes occur: the mutants are neither all fatal nor all harmless.
    assert seen["error"] > examples // 10 and seen["read"] > 0, seen


def test_mutated_real_bvh_raises_only_motion_file_error(bandai_dir):
    source = bandai_dir / "walk_happy_002.bvh.gz"
    lines = text_of(source).split("\n")
    # A short real file (hierarchy and 20 frames) keeps each example fast.
    header = next(n for n, line in enumerate(lines) if line.startswith("Frame Time"))
    short = "\n".join(lines[: header + 1] + lines[header + 1 : header + 21]).replace(
        "Frames:\t135", "Frames:\t20"
    )
    folder = pathlib.Path(tempfile.mkdtemp())
    (folder / "short.bvh").write_text(short + "\n")
    assert jaxmotion.read_bvh(folder / "short.bvh").num_frames == 20
    mutation_test(jaxmotion.load, folder / "short.bvh", ".bvh", examples=200)


def test_motion_refuses_an_infinite_frame_rate_and_write_bvh_a_non_finite_motion(tmp_path):
    path = tmp_path / "synthetic.bvh"
    path.write_bytes(SYNTHETIC.encode())
    motion = jaxmotion.read_bvh(path)
    for rate in (np.inf, np.nan, 0.0):
        with pytest.raises(ValueError, match="frame_rate"):
            jaxmotion.Motion(motion.skeleton, motion.rotations, motion.root_translation, rate)
    rotations = np.asarray(motion.rotations).copy()
    rotations[1, 2, 0, 0] = np.nan
    bad = jaxmotion.Motion(motion.skeleton, rotations, motion.root_translation, motion.frame_rate)
    with pytest.raises(ValueError, match=r"rotations.*frame 1"):
        jaxmotion.write_bvh(tmp_path / "nan.bvh", bad)
    translation = np.asarray(motion.root_translation).copy()
    translation[0, 1] = np.inf
    bad = jaxmotion.Motion(motion.skeleton, motion.rotations, translation, motion.frame_rate)
    with pytest.raises(ValueError, match=r"root_translation.*frame 0"):
        jaxmotion.write_bvh(tmp_path / "inf.bvh", bad)
    assert not (tmp_path / "nan.bvh").exists() and not (tmp_path / "inf.bvh").exists()
    # The finite motion still writes and reads back.
    again = jaxmotion.read_bvh(jaxmotion.write_bvh(tmp_path / "ok.bvh", motion))
    np.testing.assert_allclose(again.root_translation, motion.root_translation, atol=1e-9)

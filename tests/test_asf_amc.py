import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from test_bvh import mutation_test, text_of, world_points

import jaxmotion

# jaxmotion/data/README.md: frames and mean horizontal root speed (m/s), measured with an independent reader.
CMU_TABLE = {
    "16_11": (534, 0.96),
    "16_12": (441, 1.04),
    "16_15": (471, 1.10),
    "16_16": (510, 1.02),
    "16_21": (312, 1.70),
    "16_31": (424, 0.97),
    "16_32": (580, 0.94),
    "16_33": (285, 0.71),
    "16_34": (347, 0.74),
    "16_58": (342, 1.30),
}


def test_every_cmu_take_loads_with_readme_frames_speeds_rigid_bones_and_feet_on_floor(cmu_dir):
    assert sorted(p.name.removesuffix(".amc.gz") for p in cmu_dir.glob("*.amc.gz")) == sorted(CMU_TABLE)
    speeds = {}
    for stem, (frames, speed) in CMU_TABLE.items():
        motion = jaxmotion.load(cmu_dir / f"{stem}.amc.gz")
        assert motion.num_frames == frames and motion.skeleton.num_joints == 31
        assert motion.frame_rate == 120.0
        pos, points = world_points(motion)
        parents = np.array(motion.skeleton.parents)
        lengths = np.linalg.norm(pos[:, 1:] - pos[:, parents[1:]], axis=-1)
        np.testing.assert_allclose(lengths, np.broadcast_to(lengths[:1], lengths.shape), atol=1e-9)
        lowest = points[..., 1].min(axis=1)
        assert -0.03 < np.percentile(lowest, 5) < 0.06, stem
        root = np.asarray(motion.root_translation)
        speeds[stem] = np.linalg.norm(np.diff(root[:, [0, 2]], axis=0), axis=1).sum() / motion.duration
        assert speeds[stem] == pytest.approx(speed, abs=0.01), stem
    print("CMU mean horizontal root speeds (m/s):", {k: round(v, 3) for k, v in speeds.items()})


def test_asf_lengths_in_metres_and_amc_rotations_against_scipy(cmu_dir):
    skeleton = jaxmotion.read_asf(cmu_dir / "16.asf.gz")
    # lfemur: direction 0.34202 -0.939693 0, length 7.03469 in units of 0.45 inch; ltibia starts at its end.
    femur = np.array([0.34202, -0.939693, 0.0])
    femur = femur / np.linalg.norm(femur) * 7.03469 / 0.45 * 0.0254
    np.testing.assert_allclose(skeleton.offsets[skeleton.index("ltibia")], femur, atol=1e-12)
    motion = jaxmotion.load(cmu_dir / "16_11.amc.gz")
    # Frame 1 of 16_11.amc: "lfemur -18.0782 -1.58962 -24.8838" with axis 0 0 20 XYZ, dof rx ry rz;
    # "lfoot -3.64037 -2.78875" with axis -90 7.62852e-016 20 XYZ, dof rx rz. scipy lower case = extrinsic.
    c = Rotation.from_euler("xyz", [0, 0, 20], degrees=True).as_matrix()
    m = Rotation.from_euler("xyz", [-18.0782, -1.58962, -24.8838], degrees=True).as_matrix()
    np.testing.assert_allclose(motion.rotations[0, skeleton.index("lfemur")], c @ m @ c.T, atol=1e-12)
    c = Rotation.from_euler("xyz", [-90, 7.62852e-016, 20], degrees=True).as_matrix()
    m = Rotation.from_euler("xz", [-3.64037, -2.78875], degrees=True).as_matrix()
    np.testing.assert_allclose(motion.rotations[0, skeleton.index("lfoot")], c @ m @ c.T, atol=1e-12)
    # root -8.91615 17.5143 -32.75 -1.4536 -6.19748 1.72036 with order TX TY TZ RX RY RZ.
    np.testing.assert_allclose(
        motion.root_translation[0], np.array([-8.91615, 17.5143, -32.75]) / 0.45 * 0.0254
    )
    r = Rotation.from_euler("xyz", [-1.4536, -6.19748, 1.72036], degrees=True).as_matrix()
    np.testing.assert_allclose(motion.rotations[0, 0], r, atol=1e-12)


def test_amc_written_as_bvh_gives_the_same_joint_positions(cmu_dir, tmp_path):
    motion = jaxmotion.trim(jaxmotion.load(cmu_dir / "16_21.amc.gz"), 0, 60)
    again = jaxmotion.read_bvh(jaxmotion.write_bvh(tmp_path / "16_21.bvh", motion), scale=0.01)
    assert again.skeleton.names == motion.skeleton.names
    np.testing.assert_allclose(world_points(again)[1], world_points(motion)[1], atol=1e-9)


def _write_pair(tmp_path, asf_text, amc_text):
    (tmp_path / "s.asf").write_text(asf_text)
    (tmp_path / "m.amc").write_text(amc_text)
    return tmp_path / "s.asf", tmp_path / "m.amc"


@pytest.mark.parametrize(
    ("target", "old", "new", "marker"),
    [
        ("amc", "lradius 25.2569", "lradus 25.2569", "lradus"),
        ("amc", "lradius 25.2569", "lradius 25.2569 3", "lradius 25.2569 3"),
        ("amc", "ltibia 24.9464", "ltibia 24.94x64", "ltibia 24.94x64"),
        ("amc", "root -8.91615", "root nan", "root nan"),
        ("amc", "\n2\n", "\n3\n", "\n3\n"),
        ("asf", "length 7.03469", "length seven", "length seven"),
        ("asf", "lfemur ltibia", "lfemur ltibiaa", "lfemur ltibiaa"),
        ("asf", "dof rx rz", "dof rx qz", "dof rx qz"),
        # Issue #16: a unit so small that metres overflow (to inf, or a body whose bones add up past it), a
        # bone without its axis, a frame number in superscript digits (`str.isdigit` accepts them).
        ("asf", "length 0.45", "length 1e-320", "length 1e-320"),
        ("asf", "length 0.45", "length 1e-308", "length 1e-308"),
        ("asf", "     axis 0 0 20  XYZ\n    dof rx ry rz", "    dof rx ry rz", "begin\n     id 2 "),
        ("amc", "\n2\n", "\n\u00b2\n", "\n\u00b2\n"),
    ],
)
def test_bad_input_names_file_and_line(cmu_dir, tmp_path, target, old, new, marker):
    asf_text = text_of(cmu_dir / "16.asf.gz")
    amc_text = "\n".join(text_of(cmu_dir / "16_11.amc.gz").split("\n")[:63])  # header and two frames
    texts = {"asf": asf_text, "amc": amc_text}
    assert old in texts[target]
    texts[target] = texts[target].replace(old, new, 1)
    asf, amc = _write_pair(tmp_path, texts["asf"], texts["amc"])
    with pytest.raises(jaxmotion.MotionFileError) as info:
        jaxmotion.read_amc(amc, asf)
    text = texts[target]
    expected_line = text[: text.index(marker) + (1 if marker.startswith("\n") else 0)].count("\n") + 1
    assert info.value.path == str(asf if target == "asf" else amc)
    assert info.value.line == expected_line, str(info.value)


def test_amc_values_that_overflow_once_scaled_name_their_frame(cmu_dir, tmp_path):
    # Metres per unit 0.0254 / 1e-3 = 25.4: a finite root translation of 1e307 units is 2.5e308 m, inf.
    lines = text_of(cmu_dir / "16_11.amc.gz").split("\n")[:63]
    second = lines.index("2")
    lines[second + 1] = lines[second + 1].replace("root ", "root 1e307 ", 1).rsplit(" ", 1)[0]
    asf_text = text_of(cmu_dir / "16.asf.gz").replace("length 0.45", "length 1e-3", 1)
    asf, amc = _write_pair(tmp_path, asf_text, "\n".join(lines))
    with pytest.raises(jaxmotion.MotionFileError) as info:
        jaxmotion.read_amc(amc, asf)
    assert info.value.path == str(amc) and info.value.line == second + 1, str(info.value)
    assert "frame 2" in str(info.value)


def test_truncated_amc_names_the_incomplete_frame(cmu_dir, tmp_path):
    lines = text_of(cmu_dir / "16_11.amc.gz").split("\n")
    asf, amc = _write_pair(tmp_path, text_of(cmu_dir / "16.asf.gz"), "\n".join(lines[:50]))
    with pytest.raises(jaxmotion.MotionFileError) as info:
        jaxmotion.read_amc(amc, asf)
    assert info.value.line == lines.index("2") + 1 and "no values for" in str(info.value)


def test_mutated_real_amc_and_asf_raise_only_motion_file_error(cmu_dir, tmp_path):
    asf = cmu_dir / "16.asf.gz"
    short = tmp_path / "short.amc"
    short.write_text("\n".join(text_of(cmu_dir / "16_11.amc.gz").split("\n")[: 3 + 30 * 8]) + "\n")
    assert jaxmotion.read_amc(short, asf).num_frames == 8
    mutation_test(lambda path: jaxmotion.load(path, skeleton=asf), short, ".amc", examples=100)
    mutation_test(
        lambda path: jaxmotion.load(short, skeleton=path), asf, ".asf", examples=100, also_named=[short]
    )

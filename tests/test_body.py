import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import jaxmotion

# Plagenhoef, Evans & Abdelnour (1983), males, percent of body mass (limbs per side).
PUBLISHED = {"head": 8.26, "thorax": 20.10, "abdomen": 13.06, "pelvis": 13.66, "upper_arm": 3.25}
PUBLISHED |= {"forearm": 1.87, "hand": 0.65, "thigh": 10.50, "shank": 4.75, "foot": 1.43}


@pytest.mark.parametrize("mass", [75.0, 61.5])
def test_masses_follow_plagenhoef_and_sum_to_the_body(cmu_dir, bandai_dir, mass):
    skeletons = [
        jaxmotion.read_asf(cmu_dir / "16.asf.gz"),
        jaxmotion.read_bvh(bandai_dir / "walk_happy_002.bvh.gz").skeleton,
        jaxmotion.load(bandai_dir / "walk_happy_002.bvh.gz").skeleton,
    ]
    total_percent = PUBLISHED["head"] + PUBLISHED["thorax"] + PUBLISHED["abdomen"] + PUBLISHED["pelvis"]
    total_percent += 2 * sum(
        v for k, v in PUBLISHED.items() if k not in ("head", "thorax", "abdomen", "pelvis")
    )
    for skeleton in skeletons:
        body = jaxmotion.body_model(skeleton, mass=mass)
        assert float(body.total_mass) == pytest.approx(mass, rel=1e-12)
        # Every bone of the skeleton is in the model, each exactly once.
        assert sorted(body.bones) == sorted(key for _, key, _ in jaxmotion.skeleton_bones(skeleton))
        for segment, m in body.segment_masses().items():
            part = segment.split("_", 1)[1] if segment.startswith(("left_", "right_")) else segment
            assert m == pytest.approx(mass * PUBLISHED[part] / total_percent, rel=1e-12), segment
        massive = np.asarray(body.mass) > 0
        assert np.all(np.asarray(body.mass) >= 0) and np.all(np.asarray(body.radius)[massive] > 0)
        assert not any(s is None and heavy for s, heavy in zip(body.segments, massive, strict=True))


def test_cylinder_inertia_against_rotated_diagonal(cmu_dir):
    body = jaxmotion.body_model(jaxmotion.read_asf(cmu_dir / "16.asf.gz"))
    inertias = np.asarray(body.inertias())
    for b in np.flatnonzero(np.asarray(body.mass) > 0):
        m, r = float(body.mass[b]), float(body.radius[b])
        axis = np.asarray(body.end[b] - body.start[b])
        h = np.linalg.norm(axis)
        diag = np.diag([m * (3 * r * r + h * h) / 12, m * (3 * r * r + h * h) / 12, m * r * r / 2])
        # A rotation taking the cylinder's own z axis onto the bone.
        align, _ = Rotation.align_vectors([axis / h], [[0.0, 0.0, 1.0]])
        rot = align.as_matrix()
        np.testing.assert_allclose(inertias[b], rot @ diag @ rot.T, atol=1e-12)
    np.testing.assert_allclose(np.asarray(body.centres()), 0.5 * np.asarray(body.end), atol=1e-15)


def test_unknown_skeleton_and_bad_mass_are_refused(bandai_dir):
    skeleton = jaxmotion.load(bandai_dir / "walk_happy_002.bvh.gz").skeleton
    with pytest.raises(ValueError, match="mass"):
        jaxmotion.body_model(skeleton, mass=-1.0)
    with pytest.raises(ValueError, match="no entry"):
        jaxmotion.body_model(skeleton, mapping="cmu")
    partial = {k: v for k, v in jaxmotion.BANDAI_SEGMENTS.items() if k != ("Neck", "Head")}
    with pytest.raises(ValueError, match="Neck"):
        jaxmotion.body_model(skeleton, mapping=partial)

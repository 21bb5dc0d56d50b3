import numpy as np
import pytest

from conftest import random_rotations
from udp_edge.placement import DEFAULT_PLACEMENT, Placement
from udp_edge.skeleton import (JOINT_NAMES, PARENTS, REST_JOINTS, Skeleton, forward_kinematics, global_to_local,
                               rest_height)

# Absolute rest joints as printed in smpl_skeleton_and_formats.md §1.2 (the table, not our code).
TABLE_ABS = np.array([
    [-0.0018, -0.2233, 0.0282], [0.0677, -0.3147, 0.0214], [-0.0695, -0.3138, 0.0239], [-0.0043, -0.1143, 0.0015],
    [0.1020, -0.6899, 0.0169], [-0.1078, -0.6964, 0.0150], [0.0012, 0.0209, 0.0026], [0.0884, -1.0879, -0.0268],
    [-0.0920, -1.0948, -0.0273], [0.0027, 0.0738, 0.0280], [0.1148, -1.1437, 0.0925], [-0.1174, -1.1429, 0.0960],
    [-0.0001, 0.2877, -0.0149], [0.0815, 0.1955, -0.0061], [-0.0791, 0.1926, -0.0106], [0.0051, 0.3527, 0.0364],
    [0.1725, 0.2260, -0.0150], [-0.1751, 0.2252, -0.0197], [0.4321, 0.2132, -0.0425], [-0.4288, 0.2119, -0.0411],
    [0.6813, 0.2222, -0.0437], [-0.6841, 0.2197, -0.0467], [0.7653, 0.2140, -0.0586], [-0.7687, 0.2136, -0.0570],
])


def test_tree():
    assert len(JOINT_NAMES) == 24 and JOINT_NAMES[15] == "head" and JOINT_NAMES[18] == "left_elbow"
    assert PARENTS.tolist() == [-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19, 20, 21]


def test_identity_fk_reproduces_rest_table():
    g, p = forward_kinematics(np.broadcast_to(np.eye(3), (24, 3, 3)), TABLE_ABS[0])
    np.testing.assert_allclose(p, TABLE_ABS, atol=1e-6)
    np.testing.assert_allclose(g, np.broadcast_to(np.eye(3), (24, 3, 3)))
    np.testing.assert_allclose(REST_JOINTS, TABLE_ABS, atol=1e-6)


def test_fk_is_batched_and_consistent(rng):
    R = random_rotations(rng, (3, 4, 24))
    root = rng.normal(size=(3, 4, 3))
    g, p = forward_kinematics(R, root)
    assert g.shape == (3, 4, 24, 3, 3) and p.shape == (3, 4, 24, 3)
    g1, p1 = forward_kinematics(R[1, 2], root[1, 2])
    np.testing.assert_allclose(p[1, 2], p1)
    np.testing.assert_allclose(p[..., 0, :], root)
    # bone lengths are preserved by any pose
    bl = np.linalg.norm(p[..., 1:, :] - p[..., PARENTS[1:], :], axis=-1)
    np.testing.assert_allclose(bl, np.broadcast_to(np.linalg.norm(REST_JOINTS[1:] - REST_JOINTS[PARENTS[1:]], axis=-1), bl.shape))
    np.testing.assert_allclose(global_to_local(g), R, atol=1e-9)


def test_fk_rotates_children_about_the_joint():
    R = np.broadcast_to(np.eye(3), (24, 3, 3)).copy()
    R[18] = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1.0]])  # left elbow 90° about z
    _, p = forward_kinematics(R)
    fore = REST_JOINTS[20] - REST_JOINTS[18]
    np.testing.assert_allclose(p[20] - p[18], R[18] @ fore, atol=1e-12)
    np.testing.assert_allclose(p[:19], REST_JOINTS[:19], atol=1e-12)


def test_scaled_skeleton():
    assert rest_height() == pytest.approx(1.4964, abs=1e-3)
    s = Skeleton.scaled(height=1.80)
    assert rest_height(s.offsets) == pytest.approx(1.80)
    assert s.scale == pytest.approx(1.80 / rest_height())
    b = Skeleton.scaled(bone_scale={"left_elbow": 1.1})
    assert np.linalg.norm(b.offsets[18]) == pytest.approx(1.1 * np.linalg.norm(REST_JOINTS[18] - REST_JOINTS[16]))
    with pytest.raises(ValueError, match="unknown joint 'elbow'"):
        Skeleton.scaled(bone_scale={"elbow": 1.1})
    with pytest.raises(ValueError, match="height: expected 0.5..2.8 m"):
        Skeleton.scaled(height=17.0)
    assert np.allclose(Skeleton.from_dict(s.to_dict()).offsets, s.offsets)


def test_placement_defaults_and_json_round_trip(tmp_path):
    pl = DEFAULT_PLACEMENT
    assert pl.joints == (18, 19, 4, 5, 15, 0)
    rest = pl.rest_positions()
    # forearm tags between elbow and wrist, head tag above the head, pelvis tag behind the pelvis
    assert REST_JOINTS[18, 0] < rest[0, 0] < REST_JOINTS[20, 0]
    assert REST_JOINTS[21, 0] < rest[1, 0] < REST_JOINTS[19, 0]
    assert rest[4, 1] > REST_JOINTS[15, 1] + 0.05
    assert rest[5, 2] < REST_JOINTS[0, 2] - 0.05
    assert REST_JOINTS[7, 1] < rest[2, 1] < REST_JOINTS[4, 1] and rest[2, 2] > REST_JOINTS[4, 2]
    f = tmp_path / "mount.json"
    custom = Placement(offsets=pl.offsets + 0.01)
    custom.save(f)
    back = Placement.load(f)
    np.testing.assert_allclose(back.offsets, custom.offsets, atol=1e-6)
    assert back.joints == custom.joints


def test_placement_errors(tmp_path):
    f = tmp_path / "bad.json"
    f.write_text('{"sensors": [{"name": "lw", "joint": 18, "offset_m": [0, 0, 0]}]}')
    with pytest.raises(ValueError, match=r"bad.json: missing sensors \['rw', 'lk', 'rk', 'head', 'root'\]"):
        Placement.load(f)
    f.write_text("{nope")
    with pytest.raises(ValueError, match="bad.json: not valid JSON"):
        Placement.load(f)
    with pytest.raises(ValueError, match=r"expected shape \(6, 3\)"):
        Placement(offsets=np.zeros((5, 3)))

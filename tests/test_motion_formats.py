"""Loaders on small files the tests write themselves (AMASS, project npz, BVH of two rigs)."""
import lzma

import numpy as np
import pytest

from udp_edge.bvh import parse_bvh, write_bvh
from udp_edge.motion import Motion, load_motion, save_motion
from udp_edge.procedural import generate
from udp_edge.rotations import angle_between_rotations, axis_angle_to_matrix, matrix_to_euler
from udp_edge.skeleton import REST_JOINTS, REST_OFFSETS

ZUP = np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]])


def _amass(rng, n=30, layout="smplh"):
    aa = rng.normal(0, 0.3, (n, 24, 3))
    trans = rng.normal(0, 0.5, (n, 3))
    if layout == "smplh":
        poses = np.zeros((n, 52, 3))
        poses[:, :22] = aa[:, :22]
        poses[:, 22] = aa[:, 22]
        poses[:, 37] = aa[:, 23]
        return dict(poses=poses.reshape(n, 156), trans=trans, betas=np.arange(16) * 0.1, gender="male",
                    mocap_framerate=120.0, dmpls=np.zeros((n, 8))), aa, trans
    poses = np.zeros((n, 55, 3))
    poses[:, :22] = aa[:, :22]
    poses[:, 25] = aa[:, 22]
    poses[:, 40] = aa[:, 23]
    return dict(poses=poses.reshape(n, 165), trans=trans, betas=np.zeros(16), gender="female",
                mocap_frame_rate=60.0, root_orient=aa[:, 0], pose_body=aa[:, 1:22].reshape(n, 63)), aa, trans


@pytest.mark.parametrize("layout", ["smplh", "smplx"])
def test_amass_npz_loads_z_up_to_y_up(tmp_path, rng, layout):
    d, aa, trans = _amass(rng, layout=layout)
    f = tmp_path / f"clip_{layout}.npz"
    np.savez(f, **d)
    m = load_motion(f, fps=None)
    assert m.fps == (120.0 if layout == "smplh" else 60.0) and len(m) == 30
    R = axis_angle_to_matrix(aa)
    np.testing.assert_allclose(m.local_rot[:, 1:], R[:, 1:], atol=1e-9)
    np.testing.assert_allclose(m.local_rot[:, 0], ZUP @ R[:, 0], atol=1e-9)
    np.testing.assert_allclose(m.root_pos, (trans + REST_JOINTS[0]) @ ZUP.T, atol=1e-9)
    if layout == "smplh":
        np.testing.assert_allclose(m.betas, np.arange(10) * 0.1)
    assert len(load_motion(f)) == (15 if layout == "smplh" else 30)  # resampled to 60 fps


def test_amass_z_up_matches_smplx_pelvis_convention(tmp_path, rng):
    """A Z-up AMASS pose and the same pose rotated into y-up give the same joints up to that rotation."""
    d, aa, trans = _amass(rng, n=4)
    np.savez(tmp_path / "a.npz", **d)
    m = load_motion(tmp_path / "a.npz", fps=None)
    _, j = m.fk()
    # Z-up world joints by the smplx convention: R_root (J - J0) + J0 + transl
    from udp_edge.skeleton import forward_kinematics
    R = axis_angle_to_matrix(aa)
    _, jz = forward_kinematics(R, trans + REST_JOINTS[0])
    np.testing.assert_allclose(j, jz @ ZUP.T, atol=1e-9)


def test_project_npz_round_trip(tmp_path):
    m = generate("walk", seconds=1.0, seed=3)
    f = tmp_path / "m.npz"
    save_motion(f, m)
    d = np.load(f)
    assert d["poses"].shape == (len(m), 156) and d["trans"].shape == (len(m), 3)  # AMASS: test_app_outputs.py
    assert float(d["mocap_framerate"]) == 60.0 and str(d["gender"]) == "neutral" and d["betas"].shape == (16,)
    back = load_motion(f)
    np.testing.assert_allclose(back.local_rot, m.local_rot, atol=1e-9)
    np.testing.assert_allclose(back.root_pos, m.root_pos, atol=1e-9)
    assert back.name == "m"  # AMASS files carry no name: the file's


def test_older_y_up_npz_still_loads(tmp_path):
    """udp-edge before 0.2 wrote poses (N, 72) in its y-up frame, marked up_axis = 'y'."""
    m = generate("walk", seconds=1.0, seed=3)
    f = tmp_path / "old.npz"
    np.savez(f, poses=m.axis_angle(), trans=m.root_pos - REST_JOINTS[0], betas=np.zeros(10), mocap_framerate=60.0,
             gender="neutral", up_axis="y", name="old_walk")
    back = load_motion(f)
    np.testing.assert_allclose(back.local_rot, m.local_rot, atol=1e-9)
    np.testing.assert_allclose(back.root_pos, m.root_pos, atol=1e-9)
    assert back.name == "old_walk"


def test_npz_errors(tmp_path):
    f = tmp_path / "bad.npz"
    np.savez(f, poses=np.zeros((3, 10)), trans=np.zeros((3, 3)), mocap_framerate=60.0)
    with pytest.raises(ValueError, match="bad.npz: 'poses' has 10 values per frame; expected 72, 156"):
        load_motion(f)
    np.savez(f, poses=np.zeros((3, 72)))
    with pytest.raises(ValueError, match=r"bad.npz: npz needs 'poses' and 'trans'"):
        load_motion(f)
    np.savez(f, poses=np.zeros((3, 72)), trans=np.zeros((3, 3)))
    with pytest.raises(ValueError, match="lacks 'mocap_framerate'"):
        load_motion(f)
    np.savez(f, poses=np.array([{}] * 3, dtype=object), trans=np.zeros((3, 3)), mocap_framerate=60.0)
    with pytest.raises(ValueError, match="pickled"):
        load_motion(f)
    with pytest.raises(FileNotFoundError, match="no such motion file"):
        load_motion(tmp_path / "missing.bvh")
    (tmp_path / "x.fbx").write_text("")
    with pytest.raises(ValueError, match="unsupported motion format '.fbx'"):
        load_motion(tmp_path / "x.fbx")


@pytest.mark.parametrize("upside_down", [False, True])
def test_smpl_bvh_write_read_round_trip(tmp_path, rng, upside_down):
    """Also for a body upside down (a handstand, or a poser's odd output): our own SMPL BVH is y-up by
    construction, so the reader must not re-guess the up axis from the data (it turned such files over)."""
    from udp_edge.rotations import axis_angle_to_matrix

    m = generate("mix", seconds=2.0, seed=5)
    rot = m.local_rot.copy()
    if upside_down:
        rot[:, 0] = axis_angle_to_matrix(np.array([np.pi, 0.0, 0.0])) @ rot[:, 0]
    f = tmp_path / "out.bvh"
    write_bvh(f, rot, m.root_pos, m.fps)
    back = load_motion(f)
    assert len(back) == len(m) and back.fps == 60.0
    assert np.degrees(angle_between_rotations(back.local_rot, rot)).max() < 0.01  # 6-dp degrees in the file
    np.testing.assert_allclose(back.root_pos, m.root_pos, atol=1e-5)


def test_motion_files_with_values_that_are_not_numbers_are_refused(tmp_path):
    """NaN or inf in a motion file (a converter's gap) would go on as NaN into every reading synthesized from it
    and every metric against it: refused with the frames, in any format."""
    m = generate("walk", seconds=0.5, seed=1)
    poses, trans = m.axis_angle(), m.root_pos - REST_JOINTS[0]
    poses[[4, 9, 11], 7] = np.nan
    f = tmp_path / "gap.npz"
    np.savez(f, poses=poses, trans=trans, mocap_framerate=60.0, up_axis="y")
    with pytest.raises(ValueError, match=r"gap\.npz: 3 of 30 frames hold values that are not finite \(NaN or inf\), "
                                         r"the first frame 4"):
        load_motion(f)
    np.savez(f, poses=m.axis_angle(), trans=np.where(np.arange(30)[:, None] == 20, np.inf, trans), mocap_framerate=60.0, up_axis="y")
    with pytest.raises(ValueError, match=r"1 of 30 frames .* the first frame 20"):
        load_motion(f)
    np.savez(f, poses=m.axis_angle(), trans=trans, mocap_framerate=0.0, up_axis="y")
    with pytest.raises(ValueError, match=r"gap\.npz: field 'mocap_framerate': expected frames per second > 0, got 0\.0"):
        load_motion(f)
    b = tmp_path / "gap.bvh"
    write_bvh(b, m.local_rot, m.root_pos)
    head, motion = b.read_text().split("Frame Time:")
    lines = motion.splitlines()
    lines[6] = " ".join(["nan"] + lines[6].split()[1:])  # frame 5's first channel (line 0 is the frame time)
    b.write_text(head + "Frame Time:" + "\n".join(lines) + "\n")
    with pytest.raises(ValueError, match=r"gap\.bvh: non-finite values in the motion data"):  # the BVH reader's own check
        load_motion(b, fps=None)
    np.savez(f, poses=m.axis_angle(), trans=trans, mocap_framerate=60.0, up_axis="y")
    assert len(load_motion(f)) == 30  # the same file with numbers loads
    np.savez(f, poses=np.zeros((0, 72)), trans=np.zeros((0, 3)), mocap_framerate=60.0, up_axis="y")
    with pytest.raises(ValueError, match=r"gap\.npz: the motion holds no frames$"):  # was numpy's zero-size errors
        load_motion(f)


def test_bvh_errors(tmp_path):
    m = generate("walk", seconds=0.5, seed=1)
    f = tmp_path / "t.bvh"
    write_bvh(f, m.local_rot, m.root_pos)
    text = f.read_text()
    cut = tmp_path / "cut.bvh"
    cut.write_text(text[: int(len(text) * 0.8)])
    with pytest.raises(ValueError, match=r"cut.bvh: header says 30 frames x 75 channels, file holds"):
        load_motion(cut)
    xz = tmp_path / "t.bvh.xz"
    xz.write_bytes(lzma.compress(text.encode())[:-40])
    with pytest.raises(ValueError, match="t.bvh.xz: corrupt or truncated xz stream"):
        load_motion(xz)
    odd = tmp_path / "odd.bvh"
    odd.write_text(text.replace("left_elbow", "LElbowX"))
    with pytest.raises(ValueError, match="odd.bvh: unknown BVH rig"):
        load_motion(odd)
    with pytest.raises(ValueError, match="no MOTION section"):
        parse_bvh("HIERARCHY ROOT a { OFFSET 0 0 0 }", "x.bvh")


# cgspeed CMU 31-joint hierarchy (smpl_skeleton_and_formats.md §2.3) built from SMPL offsets in ASF units.
_CMU31 = [  # name, parent, SMPL joint whose offset/rotation it carries (None: zero offset, identity)
    ("Hips", None, 0), ("LHipJoint", "Hips", None), ("LeftUpLeg", "LHipJoint", 1), ("LeftLeg", "LeftUpLeg", 4),
    ("LeftFoot", "LeftLeg", 7), ("LeftToeBase", "LeftFoot", 10), ("RHipJoint", "Hips", None),
    ("RightUpLeg", "RHipJoint", 2), ("RightLeg", "RightUpLeg", 5), ("RightFoot", "RightLeg", 8),
    ("RightToeBase", "RightFoot", 11), ("LowerBack", "Hips", None), ("Spine", "LowerBack", 3),
    ("Spine1", "Spine", 6), ("Neck", "Spine1", 9), ("Neck1", "Neck", 12), ("Head", "Neck1", 15),
    ("LeftShoulder", "Spine1", 13), ("LeftArm", "LeftShoulder", 16), ("LeftForeArm", "LeftArm", 18),
    ("LeftHand", "LeftForeArm", 20), ("LeftFingerBase", "LeftHand", 22), ("RightShoulder", "Spine1", 14),
    ("RightArm", "RightShoulder", 17), ("RightForeArm", "RightArm", 19), ("RightHand", "RightForeArm", 21),
    ("RightFingerBase", "RightHand", 23),
]
_UNIT = 0.0254 / 0.45


def _write_cmu31(path, m: Motion):
    """SMPL motion expressed on a CMU-31 rig: Spine1 carries spine2 (spine3 folded in as an offset)."""
    kids = {}
    for name, parent, _ in _CMU31:
        kids.setdefault(parent, []).append(name)
    info = {n: (p, j) for n, p, j in _CMU31}
    smpl_off = REST_OFFSETS.copy()

    def off(name):
        p, j = info[name]
        if j is None or p is None:
            return np.zeros(3)
        o = smpl_off[j].copy()
        if name == "Neck":  # Neck sits at spine3: spine3 offset
            o = smpl_off[9]
        if name in ("LeftShoulder", "RightShoulder"):
            o = smpl_off[9] + smpl_off[j]
        return o / _UNIT

    lines = ["HIERARCHY"]
    order = []

    def emit(name, depth):
        order.append(name)
        ind = "  " * depth
        lines.append(f"{ind}{'ROOT' if depth == 0 else 'JOINT'} {name}\n{ind}{{")
        o = off(name)
        lines.append(f"{ind}  OFFSET {o[0]:.6f} {o[1]:.6f} {o[2]:.6f}")
        lines.append(f"{ind}  CHANNELS {'6 Xposition Yposition Zposition ' if depth == 0 else '3 '}Zrotation Yrotation Xrotation")
        for c in kids.get(name, []):
            emit(c, depth + 1)
        if name not in kids:
            lines.append(f"{ind}  End Site\n{ind}  {{\n{ind}    OFFSET 0 1 0\n{ind}  }}")
        lines.append(f"{ind}}}")

    emit("Hips", 0)
    T = len(m)
    rows = [np.zeros(3 + 3 * len(order))]  # cgspeed T-pose frame
    rows[0][:3] = m.root_pos[0] / _UNIT
    eul = {}
    for name in order:
        _, j = info[name]
        R = np.broadcast_to(np.eye(3), (T, 3, 3)) if j is None or name == "Neck" else m.local_rot[:, j]
        if name == "Neck1":
            R = m.local_rot[:, 9] @ m.local_rot[:, 12]
        if name in ("LeftShoulder", "RightShoulder"):
            R = m.local_rot[:, 9] @ m.local_rot[:, 13 if name[0] == "L" else 14]
        eul[name] = np.rad2deg(matrix_to_euler(R, "ZYX"))
    data = np.concatenate([m.root_pos / _UNIT] + [eul[n] for n in order], 1)
    rows = np.concatenate([np.array(rows), data])
    body = "\n".join(" ".join(f"{v:.6f}" for v in r) for r in rows)
    path.write_text("\n".join(lines) + f"\nMOTION\nFrames: {len(rows)}\nFrame Time: 0.0083333\n" + body + "\n")


def test_cmu31_bvh_retargets_to_smpl(tmp_path):
    m = generate("walk", seconds=2.0, fps=120.0, seed=7)
    f = tmp_path / "01_01.bvh"
    _write_cmu31(f, m)
    got = load_motion(f)  # drops the T-pose frame, 120 -> 60 fps
    assert len(got) == 120
    ref = m.resample(60.0)
    _, j_ref = ref.fk()
    _, j_got = got.fk()
    for a, b in ((16, 18), (18, 20), (17, 19), (19, 21), (1, 4), (4, 7), (2, 5), (5, 8)):
        u = j_ref[:, b] - j_ref[:, a]
        v = j_got[:, b] - j_got[:, a]
        cos = np.sum(u * v, -1) / np.linalg.norm(u, axis=-1) / np.linalg.norm(v, axis=-1)
        assert np.degrees(np.arccos(np.clip(cos, -1, 1))).max() < 1.0, (a, b)
    # Forearm orientation (the wrist tag) follows the source, twist included.
    assert np.degrees(angle_between_rotations(got.fk()[0][:, 18], ref.fk()[0][:, 18])).mean() < 3.0
    # Root path: leg-length ratio is 1, so translation is preserved horizontally
    np.testing.assert_allclose(got.root_pos[:, [0, 2]] - got.root_pos[0, [0, 2]],
                               ref.root_pos[:, [0, 2]] - ref.root_pos[0, [0, 2]], atol=0.02)


def test_index_csv_errors_name_the_file_and_line(tmp_path):
    from udp_edge.motion import index_fps

    (tmp_path / "sub").mkdir()
    clip = tmp_path / "sub" / "a.npz"
    idx = tmp_path / "index.csv"
    idx.write_text("path,fps\nsub/b.npz,30\nsub/a.npz,120\n")
    assert index_fps(clip, idx) == 120.0 and index_fps(tmp_path / "sub" / "c.npz", idx) is None
    idx.write_text("path,fps\nsub/a.npz,abc\n")
    with pytest.raises(ValueError, match=r"index\.csv: line 2: fps 'abc' for sub/a\.npz: expected frames per second > 0"):
        index_fps(clip, idx)
    idx.write_text("path,fps\nsub/b.npz,30\nsub/a.npz,-5\n")
    with pytest.raises(ValueError, match=r"line 3: fps '-5'"):
        index_fps(clip, idx)
    idx.write_text("file,rate\nsub/a.npz,30\n")  # not an index: refused, not taken as listing nothing
    with pytest.raises(ValueError, match=r"index\.csv: expected the columns path and fps, got file, rate"):
        index_fps(clip, idx)
    with pytest.raises(ValueError, match=r"index\.csv: expected the columns path and fps"):
        index_fps(tmp_path / "elsewhere.npz", idx)


def test_evaluate_says_when_a_clip_is_not_in_the_index(tmp_path, capsys):
    """The header's rate is used for a clip the given index does not list, and that is said (some headers are wrong)."""
    from udp_edge.cli import build_parser, _load_motion

    m = generate("walk", seconds=0.5, seed=1)
    clip = tmp_path / "a.npz"
    save_motion(clip, m)
    (tmp_path / "index.csv").write_text("path,fps\nother.npz,30\n")
    args = build_parser().parse_args(["evaluate", str(clip), "--index-csv", str(tmp_path / "index.csv")])
    assert len(_load_motion(args, clip)) == 30
    assert capsys.readouterr().err == (f"udp-edge evaluate: {clip}: not listed in {tmp_path / 'index.csv'}; "
                                       "its own header's frame rate is used\n")
    (tmp_path / "index.csv").write_text("path,fps\na.npz,30\n")  # listed: the index's rate, nothing said
    assert len(_load_motion(args, clip)) == 59 and capsys.readouterr().err == ""  # 30 frames at 30 fps resampled to 60

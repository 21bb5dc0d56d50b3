"""Any BVH rig: the exporters' naming conventions recognised, a user's joint map, units, and BVH written
with centimetres and Mixamo names that a reader this project did not write (``bvh`` + scipy) reads right."""
import json
import re

import numpy as np
import pytest

from conftest import ROOT, cli
from test_app_outputs import bvh_world
from udp_edge.bvh import write_bvh
from udp_edge.motion import load_motion, read_source
from udp_edge.retarget import MIXAMO_NAMES, NAMING_CONVENTIONS
from udp_edge.rotations import angle_between_rotations
from udp_edge.skeleton import JOINT_NAMES

SAMPLE = ROOT / "udp_edge" / "data" / "sample_motion.npz"


@pytest.fixture(scope="module")
def walk():
    return load_motion(SAMPLE).slice(0, 240)


def _renamed(walk, tmp_path, rename, units="cm", name="x.bvh"):
    """The walk as a BVH whose joints carry other names (an exporter's), in ``units``."""
    base = tmp_path / f"base_{name}"
    write_bvh(base, walk.local_rot, walk.root_pos, walk.fps, units=units)
    text = base.read_text()
    for j, n in enumerate(JOINT_NAMES):
        text = re.sub(rf"(ROOT|JOINT) {n}\n", rf"\1 {rename(j)}\n", text)
    (tmp_path / name).write_text(text)
    return tmp_path / name


def _pose_error(a, b):
    _, ja = a.fk()
    _, jb = b.fk()
    rel = lambda j: j - j[:, :1]  # noqa: E731  (placement on the floor may differ)
    return float(np.linalg.norm(rel(ja) - rel(jb), axis=-1).max())


PREFIX = {"mixamo": "mixamorig1:", "optitrack_motive": "Skeleton1_"}


@pytest.mark.parametrize("convention", list(NAMING_CONVENTIONS))
def test_exporter_conventions_are_recognised(walk, tmp_path, convention):
    """A BVH named as each exporter names its joints (with the namespace prefix it adds, joints it lacks
    named otherwise) is detected as that rig, in centimetres, and gives the same body."""
    names = NAMING_CONVENTIONS[convention]
    f = _renamed(walk, tmp_path, lambda j: PREFIX.get(convention, "") + names.get(j, f"Extra{j}"), name=f"{convention}.bvh")
    clip, _ = read_source(f)
    assert clip.rig == convention and clip.unit_m == 0.01
    back = load_motion(f)
    # a rig without a middle spine segment (Motive) spreads the spine's bend over fewer joints: mm, not µm
    assert _pose_error(walk, back) < (1e-3 if all(j in names for j in range(22)) else 1e-2)
    limbs = [j for j in (1, 2, 4, 5, 16, 17, 18, 19) if j in names]
    assert np.degrees(angle_between_rotations(walk.local_rot[:, limbs], back.local_rot[:, limbs])).max() < 1.0


def test_a_rig_with_unknown_names_needs_a_joint_map(walk, tmp_path):
    f = _renamed(walk, tmp_path, lambda j: f"bone_{j:02d}", units="m")
    with pytest.raises(ValueError, match=r"unknown BVH rig .* give a joint map"):
        load_motion(f)
    jm = {JOINT_NAMES[j]: f"bone_{j:02d}" for j in range(24)}
    back = load_motion(f, joint_map=jm)
    assert _pose_error(walk, back) < 1e-3
    # indices work as keys too (JSON gives strings), and None marks joints the rig lacks
    back2 = load_motion(f, joint_map={str(j): (f"bone_{j:02d}" if j not in (22, 23) else None) for j in range(24)})
    assert _pose_error(walk, back2) < 0.02  # hands copy the wrists
    with pytest.raises(ValueError, match=r"joint map left_knee -> 'knee_L': the file has no joint 'knee_L'"):
        load_motion(f, joint_map={**jm, "left_knee": "knee_L"})
    with pytest.raises(ValueError, match=r"joint map key 'left_toe': not an SMPL joint"):
        load_motion(f, joint_map={**jm, "left_toe": "bone_10"})
    with pytest.raises(ValueError, match=r"joint map must name the file's joints for left_elbow"):
        load_motion(f, joint_map={k: v for k, v in jm.items() if k != "left_elbow"})


def test_units_told_from_the_legs_or_given(walk, tmp_path):
    """The same rig in metres and centimetres gives the same motion; unit_m overrides the guess."""
    rename = lambda j: NAMING_CONVENTIONS["unity_humanoid"].get(j, f"Extra{j}")  # noqa: E731
    m = load_motion(_renamed(walk, tmp_path, rename, units="m", name="m.bvh"))
    cm = load_motion(_renamed(walk, tmp_path, rename, units="cm", name="cm.bvh"))
    assert read_source(tmp_path / "m.bvh")[0].unit_m == 1.0
    np.testing.assert_allclose(m.root_pos, cm.root_pos, atol=1e-4)
    assert read_source(tmp_path / "cm.bvh", unit_m=0.01)[0].unit_m == 0.01
    with pytest.raises(ValueError, match="unit_m: expected metres per unit > 0"):
        read_source(tmp_path / "cm.bvh", unit_m=-1.0)


def test_bvh_in_centimetres_with_mixamo_names(walk, tmp_path):
    """BVH written with names='mixamo', units='cm': an independent reader sees mixamorig: joints, offsets in
    cm and the same world joints (×100) as the metre file; load_motion reads it back exactly."""
    a, b = tmp_path / "m.bvh", tmp_path / "mixamo_cm.bvh"
    write_bvh(a, walk.local_rot, walk.root_pos, walk.fps)
    write_bvh(b, walk.local_rot, walk.root_pos, walk.fps, units="cm", names="mixamo")
    pa, _ = bvh_world(a)
    pb, _ = bvh_world(b)
    assert set(pb) == set(MIXAMO_NAMES)
    for j, n in enumerate(JOINT_NAMES):
        np.testing.assert_allclose(pb[MIXAMO_NAMES[j]], 100 * pa[n], atol=1e-3)
    assert 70 < np.linalg.norm(pb["mixamorig:LeftUpLeg"][0] - pb["mixamorig:LeftFoot"][0]) < 100  # a leg, in cm
    back = load_motion(b)
    assert np.degrees(angle_between_rotations(back.local_rot, walk.local_rot)).max() < 0.05
    np.testing.assert_allclose(back.root_pos, walk.root_pos, atol=1e-5)


def test_cli_joint_map_file(walk, tmp_path):
    f = _renamed(walk, tmp_path, lambda j: f"bone_{j:02d}", units="m")
    jm = tmp_path / "map.json"
    jm.write_text(json.dumps({JOINT_NAMES[j]: f"bone_{j:02d}" for j in range(24)}))
    r = cli("render", f, "--out", tmp_path / "x.png", "--seconds", "0.5", "--joint-map", jm)
    assert r.returncode == 0, r.stderr
    r = cli("render", f, "--out", tmp_path / "y.png")
    assert r.returncode == 2 and "give a joint map" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    (tmp_path / "bad.json").write_text("{nope")
    r = cli("render", f, "--out", tmp_path / "y.png", "--joint-map", tmp_path / "bad.json")
    assert r.returncode == 2 and f"--joint-map {tmp_path / 'bad.json'}: not JSON" in r.stderr


def test_stream_writes_mixamo_centimetre_bvh(tiny_run, tmp_path):
    cap = tmp_path / "c.udpcap"
    assert cli("simulate", SAMPLE, "--to", f"file:{cap}", "--seconds", "1").returncode == 0
    out = tmp_path / "o.bvh"
    r = cli("stream", "--replay", cap, "--model", tiny_run["model_dir"], "--bvh", out, "--bvh-units", "cm",
            "--bvh-names", "mixamo", "--quiet")
    assert r.returncode == 0, r.stderr
    pos, _ = bvh_world(out)
    assert "mixamorig:Hips" in pos and 50 < np.median(pos["mixamorig:Hips"][:, 1]) < 150  # cm

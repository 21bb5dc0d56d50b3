"""World frames: ENU / NED z-up readings into the SDK's y-up frame and back, end to end through the CLI."""
import json

import numpy as np
import pytest

from conftest import ROOT, cli, random_rotations
from udp_edge import frames
from udp_edge.rotations import matrix_to_quaternion

SAMPLE = ROOT / "udp_edge" / "data" / "sample_motion.npz"
G = 9.80665


@pytest.mark.parametrize("frame,gravity,north,east", [
    ("enu", [0, 0, -G], [0, 1, 0], [1, 0, 0]),
    ("ned", [0, 0, G], [1, 0, 0], [0, 1, 0]),
    ("sdk", [0, -G, 0], [0, 0, -1], [1, 0, 0]),
])
def test_axes_land_where_the_frame_says(frame, gravity, north, east):
    """Gravity points down (−y), north is −z and east +x in the SDK frame, from any frame; all right-handed."""
    np.testing.assert_allclose(frames.vectors_to_sdk(np.array(gravity, float), frame), [0, -G, 0], atol=1e-12)
    np.testing.assert_allclose(frames.vectors_to_sdk(np.array(north, float), frame), [0, 0, -1], atol=1e-12)
    np.testing.assert_allclose(frames.vectors_to_sdk(np.array(east, float), frame), [1, 0, 0], atol=1e-12)
    assert np.linalg.det(frames.to_sdk_matrix(frame)) == pytest.approx(1.0)


def test_a_tag_lying_flat_in_enu_has_its_z_axis_up():
    """Identity in ENU is a tag with its z axis up: in the SDK frame that axis is +y."""
    R = frames.rotations_to_sdk(np.eye(3), "enu")
    np.testing.assert_allclose(R @ [0, 0, 1], [0, 1, 0], atol=1e-12)
    q = frames.quaternions_to_sdk(np.array([1.0, 0, 0, 0]), "ned")  # flat in NED: z axis down
    from udp_edge.rotations import quaternion_to_matrix

    np.testing.assert_allclose(quaternion_to_matrix(q) @ [0, 0, 1], [0, -1, 0], atol=1e-12)


@pytest.mark.parametrize("frame", ["enu", "ned"])
def test_round_trips(rng, frame):
    v = rng.normal(size=(50, 3))
    np.testing.assert_allclose(frames.vectors_from_sdk(frames.vectors_to_sdk(v, frame), frame), v, atol=1e-12)
    R = random_rotations(rng, (50,))
    np.testing.assert_allclose(frames.rotations_from_sdk(frames.rotations_to_sdk(R, frame), frame), R, atol=1e-12)
    q = matrix_to_quaternion(R)
    np.testing.assert_allclose(frames.quaternions_from_sdk(frames.quaternions_to_sdk(q, frame), frame), q, atol=1e-9)
    # a tag's reading changes only on its world side: its own axes (the mounting) stay
    Rs = frames.rotations_to_sdk(R, frame)
    np.testing.assert_allclose(Rs @ [1, 0, 0], frames.vectors_to_sdk(R @ [1, 0, 0], frame), atol=1e-12)


def test_unknown_frame():
    with pytest.raises(ValueError, match="world frame 'nwu': expected one of sdk, enu, ned"):
        frames.to_sdk_matrix("nwu")


def test_stream_reads_tags_that_report_enu(tmp_path):
    """Tags whose hub passes ENU orientations and accelerations on (simulate --tag-frame enu), read with
    stream --tag-frame enu, give the poses of tags reporting the SDK frame (to the wire's Q14 rounding);
    read as if they were y-up, the body comes out wrong."""
    caps = {}
    for frame in ("sdk", "enu"):
        caps[frame] = tmp_path / f"{frame}.udpcap"
        r = cli("simulate", SAMPLE, "--to", f"file:{caps[frame]}", "--seconds", "2", "--tag-frame", frame)
        assert r.returncode == 0, r.stderr
    out = {}
    for name, cap, extra in (("ref", caps["sdk"], []), ("enu", caps["enu"], ["--tag-frame", "enu"]),
                             ("wrong", caps["enu"], [])):
        j = tmp_path / f"{name}.jsonl"
        r = cli("stream", "--replay", cap, "--jsonl", j, "--quiet", *extra)
        assert r.returncode == 0, r.stderr
        out[name] = np.array([json.loads(x)["joints"] for x in j.read_text().splitlines()])
    rel = lambda j: j - j[:, :1]  # noqa: E731
    assert out["enu"].shape == out["ref"].shape
    assert np.abs(rel(out["enu"]) - rel(out["ref"])).max() < 0.02
    assert np.linalg.norm(rel(out["wrong"]) - rel(out["ref"]), axis=-1).mean() > 0.05


def test_converters_always_return_float64():
    """float32 fusion-chip output and integer axes come back as float64 (the SDK's dtype), values intact."""
    from udp_edge.frames import rotations_from_sdk, rotations_to_sdk, vectors_from_sdk, vectors_to_sdk

    v32 = np.array([[0.25, -1.5, 2.0]], np.float32)
    R32 = np.eye(3, dtype=np.float32)[None]
    for frame in ("enu", "ned"):
        for f, x in ((vectors_to_sdk, v32), (vectors_from_sdk, v32), (rotations_to_sdk, R32), (rotations_from_sdk, R32)):
            out = f(x, frame)
            assert out.dtype == np.float64, (f.__name__, frame)
        np.testing.assert_array_equal(vectors_from_sdk(vectors_to_sdk(np.array([[1, 0, 0]]), frame), frame), [[1.0, 0, 0]])

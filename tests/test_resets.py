"""Resets during a session (heading, mounting, full), as SlimeVR offers them: from the API, from the OSC
control port of a real ``udp-edge stream`` process; each changes what it should and nothing else, and the
result is saved as the calibration file."""
import re
import time

import numpy as np
import pytest

from conftest import start_stream
from udp_edge.calibration import Calibration, LiveCalibration, pose_rotations
from udp_edge.motion import Motion
from udp_edge.placement import DEFAULT_PLACEMENT
from udp_edge.poser import Poser, SensorFrame
from udp_edge.rotations import angle_between_rotations, axis_angle_to_matrix
from udp_edge.synthesis import clean_readings

LW, ROOT_TAG = 0, 5


def _yaw(deg):
    return axis_angle_to_matrix(np.array([0.0, np.deg2rad(deg), 0.0]))


def _tag_readings(local, world_yaw_deg, mount, bias, T=None):
    """Raw tag readings of a body ``local (T, 24, 3, 3)`` (facing +z at the origin's height) with the tags'
    world frame turned by ``world_yaw_deg``, mountings ``mount (6, 3, 3)`` and UWB biases ``bias (6,)``;
    also the true segment orientations."""
    m = Motion(local, np.broadcast_to([0.0, 0.95, 0.0], (len(local), 3)))
    pos, seg, acc = clean_readings(m)
    W = _yaw(world_yaw_deg)
    d = np.linalg.norm(pos[:, :, None] - pos[:, None], axis=-1) + bias[:, None] + bias[None, :] - 2 * np.diag(bias)
    return acc @ W.T, W @ seg @ mount, d, seg


def _feed(live, acc, ori, dist):
    return [live.apply(a, o, d) for a, o, d in zip(acc, ori, dist)]


@pytest.fixture
def rig(rng):
    mount = axis_angle_to_matrix(rng.normal(0, 0.5, (6, 3)))
    mount[ROOT_TAG] = axis_angle_to_matrix(np.array([0.25, 0.0, 0.0]))  # pelvis tag: tilted forward, x axis level (its yaw is "forward")
    return mount, rng.uniform(-0.04, 0.06, 6)


def test_each_reset_changes_what_it_should_and_nothing_else(rig, tmp_path):
    mount, bias = rig
    tpose = np.broadcast_to(pose_rotations("tpose"), (90, 24, 3, 3)).copy()
    path = tmp_path / "calib.json"
    live = LiveCalibration(None, path=path)
    assert not path.exists()
    # full: stand still in the T-pose with the tags' world 40° off -> everything estimated, file written
    _feed(live, *_tag_readings(tpose, 40.0, mount, bias)[:3])
    full = live.reset_full()
    assert np.degrees(angle_between_rotations(full.mounting, mount)).max() < 1.0
    assert np.abs(full.tag_bias_m - bias).max() < 0.005 and full.scale == pytest.approx(1.0, abs=0.01)
    assert np.degrees(angle_between_rotations(full.heading, _yaw(40.0))) < 1.0
    saved = Calibration.load(path)
    np.testing.assert_array_equal(saved.mounting, full.mounting)
    # heading: the IMUs' common yaw drifted 25° while walking; facing forward again, a heading reset undoes it
    # and leaves mountings, biases and scale exactly as they were
    walk = tpose.copy()
    walk[:, 16] = walk[:, 17] = axis_angle_to_matrix(np.array([0.0, 0.0, 1.1]))  # arms down: any pose will do
    acc, ori, dist, seg = _tag_readings(walk, 65.0, mount, bias)
    before = _feed(live, acc, ori, dist)[-1][1]
    assert np.degrees(angle_between_rotations(before, seg[-1])).min() > 20.0  # every segment 25° off
    head = live.reset_heading()
    np.testing.assert_array_equal(head.mounting, full.mounting)
    np.testing.assert_array_equal(head.tag_bias_m, full.tag_bias_m)
    assert head.scale == full.scale and live.resets == ["full", "heading"]
    after = live.apply(acc[-1], ori[-1], dist[-1])[1]
    assert np.degrees(angle_between_rotations(after, seg[-1])).max() < 1.0
    np.testing.assert_array_equal(Calibration.load(path).heading, head.heading)
    # mounting: the left forearm tag slipped 35° around the arm; back in the T-pose, a mounting reset finds
    # it, the other tags' mountings move < 0.5°, heading, biases and scale stay exactly
    slipped = mount.copy()
    slipped[LW] = mount[LW] @ axis_angle_to_matrix(np.array([np.deg2rad(35.0), 0.0, 0.0]))
    _feed(live, *_tag_readings(tpose, 65.0, slipped, bias)[:3])
    mo = live.reset_mounting()
    assert np.degrees(angle_between_rotations(mo.mounting[LW], slipped[LW])) < 1.0
    assert np.degrees(angle_between_rotations(mo.mounting, head.mounting))[1:].max() < 0.5
    np.testing.assert_array_equal(mo.heading, head.heading)
    np.testing.assert_array_equal(mo.tag_bias_m, head.tag_bias_m)
    assert mo.scale == head.scale


def test_the_poser_applies_its_calibration_and_resets_through_it(rig):
    """push with a calibration = push of the calibrated readings (same poses); reset_full on the Poser
    re-estimates the body scale it runs with."""
    mount, bias = rig
    T = 60
    acc, ori, dist, _ = _tag_readings(np.broadcast_to(pose_rotations("tpose"), (T, 24, 3, 3)).copy(), 30.0, mount, bias * 0)
    cal = Calibration(_yaw(30.0), mount, np.zeros(6), 1.0, "tpose", 0.0)
    a, b = Poser.load(calibration=cal), Poser.load()
    for i in range(T):
        pa = a.push(SensorFrame(acc[i], ori[i], dist[i], None, i / 60))
        ca, co, cd = cal.apply(acc[i], ori[i], dist[i])
        pb = b.push(SensorFrame(ca, co, cd, None, i / 60))
        np.testing.assert_allclose(pa.joints, pb.joints, atol=1e-9)
    big = Motion(np.broadcast_to(pose_rotations("tpose"), (T, 24, 3, 3)).copy(), np.broadcast_to([0.0, 1.0, 0.0], (T, 3)))
    from udp_edge.placement import Placement
    from udp_edge.skeleton import REST_OFFSETS, Skeleton

    big.skeleton = Skeleton(REST_OFFSETS * 1.1)
    pos, seg, acc2 = clean_readings(big, Placement(offsets=DEFAULT_PLACEMENT.offsets * 1.1))
    d2 = np.linalg.norm(pos[:, :, None] - pos[:, None], axis=-1)
    for i in range(T):
        a.push(SensorFrame(acc2[i] @ _yaw(30.0).T, _yaw(30.0) @ seg[i] @ mount, d2[i], None, (T + i) / 60))
    assert a.scale == pytest.approx(1.0)
    a.reset_full()
    assert a.scale == pytest.approx(1.1, abs=0.01) and a.skeleton.offsets[4, 1] == pytest.approx(1.1 * REST_OFFSETS[4, 1], rel=0.01)


def test_control_port_resets_a_running_stream_and_saves_the_file(tiny_run, tmp_path):
    """A real ``udp-edge stream`` process replaying a T-pose capture in real time, its OSC control port on
    loopback (port 0: the OS picks it, the process says which); python-osc sends a full and then a heading
    reset; the process reports both and the calibration file it writes recovers the rig's mounting."""
    from pythonosc.udp_client import SimpleUDPClient

    from udp_edge.recording import CaptureWriter
    from udp_edge.simulator import SimConfig, simulate_bytes

    rng = np.random.default_rng(8)
    mount = axis_angle_to_matrix(rng.normal(0, 0.4, (6, 3)))
    mount[ROOT_TAG] = axis_angle_to_matrix(np.array([0.2, 0.0, 0.0]))
    T = 6 * 60
    still = Motion(np.broadcast_to(pose_rotations("tpose"), (T, 24, 3, 3)).copy(), np.broadcast_to([0.0, 0.95, 0.0], (T, 3)))
    cap = tmp_path / "tpose.udpcap"
    with CaptureWriter(cap) as w:
        for t, b in simulate_bytes(still, SimConfig(mounting=mount, heading_deg=-50.0, seed=4)):
            w.write(b, int(t * 1e9))
    cal = tmp_path / "calib.json"
    proc, line = start_stream("--replay", cap, "--replay-speed", "1", "--model", tiny_run["model_dir"], "--control",
                              "127.0.0.1:0", "--calibration", cal, "--jsonl", tmp_path / "p.jsonl", until="resets on OSC")
    try:
        port = int(re.search(r"resets on OSC 127\.0\.0\.1:(\d+)", line).group(1))
        osc = SimpleUDPClient("127.0.0.1", port)
        time.sleep(2.0)  # 2 s of the T-pose in the stream's buffer
        osc.send_message("/udp_edge/reset/full", [])
        time.sleep(0.5)
        osc.send_message("/udp_edge/reset/heading", [])
        err = proc.communicate(timeout=60)[1]
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    assert "full reset: heading -50.0°" in err or re.search(r"full reset: heading -(49|50|51)\.\d°", err), err
    assert "heading reset:" in err and f"saved to {cal}" in err
    saved = Calibration.load(cal)
    assert np.degrees(angle_between_rotations(saved.mounting, mount)).max() < 2.0
    assert np.degrees(angle_between_rotations(saved.heading, _yaw(-50.0))) < 1.0


def test_a_reset_whose_file_cannot_be_written_is_applied_and_said(rig, tmp_path):
    """The calibration file's folder is gone (a USB stick pulled, a cleaned /tmp): the reset still applies, the
    stream is told, and the next reset writes the file again. It raised out of the stream's loop and ended it."""
    from udp_edge.stream import ResetQueue

    mount, bias = rig
    folder = tmp_path / "stick"
    folder.mkdir()
    live = LiveCalibration(None, path=folder / "calib.json")
    _feed(live, *_tag_readings(np.broadcast_to(pose_rotations("tpose"), (90, 24, 3, 3)).copy(), 40.0, mount, bias)[:3])

    class Stream:  # what ResetQueue drives: a Poser's resets and its calibration
        calibration = live

        def reset_heading(self):
            return live.reset_heading()

    folder.rmdir()
    q = ResetQueue(Stream())
    q.request("heading")
    (line,) = q.run()
    assert line == (f"heading reset applied, but {folder / 'calib.json'} could not be written (No such file or directory); "
                    "the next reset writes it again")
    assert q.done == ["heading"] and np.degrees(angle_between_rotations(live.calibration.heading, _yaw(40.0))) < 1.0
    folder.mkdir()
    q.request("heading")
    assert q.run()[0].startswith("heading reset: heading +") and Calibration.load(folder / "calib.json").heading.shape == (3, 3)

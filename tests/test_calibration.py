"""Calibration recovers mounting, heading, UWB biases and body scale from a simulated still pose; its files are
checked field by field when read."""
import json

import numpy as np
import pytest
from conftest import cli

from udp_edge import SAMPLE_MOTION
from udp_edge.calibration import Calibration, CalibrationError, calibrate, pose_rotations
from udp_edge.motion import Motion
from udp_edge.placement import DEFAULT_PLACEMENT, Placement
from udp_edge.rotations import angle_between_rotations, axis_angle_to_matrix
from udp_edge.skeleton import REST_OFFSETS, Skeleton
from udp_edge.synthesis import NoiseModel, apply_noise, clean_readings


def _still(pose, rng, scale=1.07, heading_deg=40.0, T=180, moving=False):
    local = np.broadcast_to(pose_rotations(pose), (T, 24, 3, 3)).copy()
    local[:, 0] = axis_angle_to_matrix(np.array([0.0, np.deg2rad(25.0), 0.0]))  # the body faces 25° off
    if moving:
        local[:, 18] = axis_angle_to_matrix(np.stack([np.zeros(T), np.linspace(0, 1.2, T), np.zeros(T)], -1))
    m = Motion(local, np.broadcast_to([0.0, 0.95, 0.0], (T, 3)), skeleton=Skeleton(REST_OFFSETS * scale))
    # a uniformly larger body: bones and tag offsets scale together (as in training's scale augmentation)
    pos, ori, acc = clean_readings(m, Placement(offsets=DEFAULT_PLACEMENT.offsets * scale))
    W = axis_angle_to_matrix(np.array([0.0, np.deg2rad(heading_deg), 0.0]))  # tags' world frame heading
    mount = axis_angle_to_matrix(rng.normal(0, 0.6, (6, 3)))
    mount[5] = axis_angle_to_matrix(np.array([0.3, 0.0, -0.2]))  # pelvis tag: tilted, no yaw
    bias = rng.uniform(-0.05, 0.08, 6)
    seq = apply_noise(pos, W @ ori @ mount, acc @ W.T, noise=NoiseModel(uwb_std=np.full((6, 6), 0.01)),
                      rng=np.random.default_rng(1))
    dist = seq.dist + bias[:, None] + bias[None, :] - 2 * np.diag(bias)
    return seq.acc, seq.ori, dist, seq.mask, mount, bias, m


@pytest.mark.parametrize("pose", ["tpose", "npose"])
def test_recovers_mounting_heading_bias_scale(pose, rng):
    acc, ori, dist, mask, mount, bias, m = _still(pose, rng)
    cal = calibrate(acc, ori, dist, mask, pose=pose)
    # mounting recovered (the body's own 25° yaw and the world's 40° are one common heading)
    assert np.degrees(angle_between_rotations(cal.mounting, mount)).max() < 2.0
    assert np.abs(cal.tag_bias_m - bias).max() < 0.01
    assert cal.scale == pytest.approx(1.07, abs=0.01)
    # applying it gives the segment orientations of the pose, heading-aligned
    a, o, d = cal.apply(acc, ori, dist)
    g, _ = m.fk()
    want = DEFAULT_PLACEMENT.sensor_orientations(g)
    yaw0 = axis_angle_to_matrix(np.array([0.0, np.deg2rad(25.0), 0.0]))
    assert np.degrees(angle_between_rotations(o[0], yaw0.T @ want[0])).max() < 2.0


def test_json_round_trip(rng, tmp_path):
    acc, ori, dist, mask, *_ = _still("tpose", rng)
    cal = calibrate(acc, ori, dist, mask)
    cal.save(tmp_path / "c.json")
    back = Calibration.load(tmp_path / "c.json")
    np.testing.assert_allclose(back.mounting, cal.mounting, atol=1e-12)
    np.testing.assert_allclose(back.heading, cal.heading, atol=1e-12)
    np.testing.assert_allclose(back.tag_bias_m, cal.tag_bias_m, atol=1e-12)
    assert np.abs(cal.tag_bias_m).max() > 0 and np.degrees(angle_between_rotations(cal.heading, np.eye(3))) > 1
    assert (back.scale, back.pose) == (cal.scale, cal.pose) and back.residual_cm == pytest.approx(cal.residual_cm)
    for x, y in zip(back.apply(acc, ori, dist), cal.apply(acc, ori, dist)):
        np.testing.assert_allclose(x, y, atol=1e-12)


def _good_file() -> dict:
    yaw = axis_angle_to_matrix(np.array([0.0, 0.3, 0.0]))
    return {"format": "udp-edge-calibration/1", "pose": "npose", "scale": 1.05, "heading": yaw.tolist(),
            "mounting": axis_angle_to_matrix(np.full((6, 3), 0.2)).tolist(), "tag_bias_m": [0.01] * 6, "residual_cm": 0.4}


@pytest.mark.parametrize("edit, says", [
    (lambda d: d.pop("heading"), "field 'heading' is missing (expected a 3×3 rotation matrix)"),
    (lambda d: d.update(mounting=d["mounting"][:5]), "field 'mounting': expected 6 rotation matrices, one per tag, got shape (5, 3, 3)"),
    (lambda d: d.update(tag_bias_m="abc"), "field 'tag_bias_m': expected 6 UWB biases in metres, one per tag, got \"abc\""),
    (lambda d: d.update(tag_bias_m=[0.0] * 5 + [None]), "field 'tag_bias_m': expected finite numbers"),
    (lambda d: d.update(heading=(2 * np.eye(3)).tolist()), "field 'heading': not a rotation matrix"),
    (lambda d: d["mounting"].__setitem__(3, np.diag([1.0, 1.0, -1.0]).tolist()), "field 'mounting': tag rk: not a rotation matrix"),
    (lambda d: d.update(tag_bias_m=[0.0, 0.0, 1.5, 0.0, 0.0, 0.0]), "field 'tag_bias_m': expected biases within ±1 m, got 1.500 m"),
    (lambda d: d.update(scale=2.0), "field 'scale': expected a body-scale factor in 0.5..1.5, got 2"),
    (lambda d: d.update(scale="tall"), "field 'scale': expected the body scale, a number, got \"tall\""),
    (lambda d: d.update(pose="sitting"), "field 'pose': expected one of tpose, npose, got 'sitting'"),
    (lambda d: d.update(format="other/1"), "field 'format': expected 'udp-edge-calibration/1', got 'other/1'"),
])
def test_load_refuses_a_bad_field_naming_file_and_field(edit, says, tmp_path):
    """A hand-edited or foreign calibration file is refused with its file and field, never half-applied (a
    heading that is no rotation would make the Poser reject every tag reading)."""
    path = tmp_path / "c.json"
    d = _good_file()
    path.write_text(json.dumps(d))
    back = Calibration.load(path)  # the unedited file loads as written
    assert (back.pose, back.scale, back.residual_cm) == ("npose", 1.05, 0.4) and back.mounting.shape == (6, 3, 3)
    edit(d)
    path.write_text(json.dumps(d))
    with pytest.raises(CalibrationError) as e:
        Calibration.load(path)
    assert str(e.value).startswith(f"{path}: ") and says in str(e.value)


def test_load_refuses_json_that_is_no_object(tmp_path):
    path = tmp_path / "c.json"
    path.write_text("[1, 2]")
    with pytest.raises(CalibrationError, match=r"c\.json: expected a JSON object \(udp-edge calibrate's output\), got a list"):
        Calibration.load(path)


def test_stream_with_a_bad_calibration_file_is_one_line(tmp_path):
    """Through the CLI (a real process): one line naming file and field, exit 2, no traceback."""
    cap, path = tmp_path / "c.udpcap", tmp_path / "c.json"
    assert cli("simulate", SAMPLE_MOTION, "--to", f"file:{cap}", "--seconds", "0.5").returncode == 0
    d = _good_file()
    del d["tag_bias_m"]
    path.write_text(json.dumps(d))
    r = cli("stream", "--replay", cap, "--calibration", path, "--jsonl", tmp_path / "o.jsonl", "--quiet")
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert r.stderr.strip().splitlines() == [f"udp-edge stream: error: {path}: field 'tag_bias_m' is missing "
                                             "(expected 6 UWB biases in metres, one per tag)"]
    assert not (tmp_path / "o.jsonl").exists()


def test_rejects_moving_and_incomplete(rng):
    acc, ori, dist, mask, *_ = _still("tpose", rng, moving=True)
    with pytest.raises(CalibrationError, match=r"moving during calibration: tag lw turned"):
        calibrate(acc, ori, dist, mask)
    acc, ori, dist, mask, *_ = _still("tpose", rng)
    acc[:100, 3] = np.nan
    with pytest.raises(CalibrationError, match=r"incomplete calibration: tags \['rk'\] were missing"):
        calibrate(acc, ori, dist, mask)
    acc, ori, dist, mask, *_ = _still("tpose", rng)
    mask[:, 0, 4] = mask[:, 4, 0] = False
    with pytest.raises(CalibrationError, match=r"no distance for pairs \['lw-head'\]"):
        calibrate(acc, ori, dist, mask)
    acc, ori, dist, mask, *_ = _still("tpose", rng)
    with pytest.raises(CalibrationError, match="expected 'tpose' or 'npose'"):
        calibrate(acc, ori, dist, mask, pose="apose")


def test_cli_calibrate_and_stream_with_calibration(tiny_run, tmp_path, rng):
    import json
    import subprocess
    import sys

    from conftest import ROOT
    from udp_edge.recording import CaptureWriter
    from udp_edge.simulator import SimConfig, simulate_bytes

    T = 4 * 60
    local = np.broadcast_to(pose_rotations("tpose"), (T, 24, 3, 3)).copy()
    still = Motion(local, np.broadcast_to([0.0, 0.95, 0.0], (T, 3)))
    mount = axis_angle_to_matrix(rng.normal(0, 0.5, (6, 3)))
    mount[5] = axis_angle_to_matrix(np.array([0.2, 0.0, 0.1]))
    bias = rng.uniform(-0.04, 0.06, 6)
    cap = tmp_path / "calib.udpcap"
    with CaptureWriter(cap) as w:
        for t, b in simulate_bytes(still, SimConfig(mounting=mount, heading_deg=-70.0, tag_bias_m=bias, seed=3)):
            w.write(b, int(t * 1e9))
    out = tmp_path / "calib.json"
    r = subprocess.run([sys.executable, "-m", "udp_edge", "calibrate", "--replay", str(cap), "--pose", "tpose",
                        "--seconds", "3", "--out", str(out)], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert r.returncode == 0, r.stderr
    cal = Calibration.load(out)
    assert np.degrees(angle_between_rotations(cal.mounting, mount)).max() < 2.0
    assert np.abs(cal.tag_bias_m - bias).max() < 0.01 and cal.scale == pytest.approx(1.0, abs=0.01)
    # The calibrated stream of the mis-mounted rig gives the poses of a perfectly mounted one (same motion,
    # seed, model); without the calibration it does not: so the stream really applies it.
    ideal = tmp_path / "ideal.udpcap"
    with CaptureWriter(ideal, origin_ns=0) as w:
        for t, b in simulate_bytes(still, SimConfig(seed=3)):
            w.write(b, int(t * 1e9))

    def joints(capture, *extra):
        j = tmp_path / f"{capture.stem}{len(extra)}.jsonl"
        r = subprocess.run([sys.executable, "-m", "udp_edge", "stream", "--replay", str(capture), *extra, "--model",
                            str(tiny_run["model_dir"]), "--jsonl", str(j), "--frames", "120", "--quiet"],
                           capture_output=True, text=True, cwd=ROOT, timeout=120)
        assert r.returncode == 0, r.stderr
        lines = [json.loads(x) for x in j.read_text().splitlines()]
        assert len(lines) == 120
        return np.array([x["joints"] for x in lines])

    want = joints(ideal)
    calibrated = np.linalg.norm(joints(cap, "--calibration", str(out)) - want, axis=-1).mean()
    raw = np.linalg.norm(joints(cap) - want, axis=-1).mean()
    assert calibrated < 0.03 and raw > 3 * calibrated, (calibrated, raw)
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"format": "x"}))
    r = subprocess.run([sys.executable, "-m", "udp_edge", "stream", "--replay", str(cap), "--calibration", str(bad)],
                       capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert r.returncode == 2 and "field 'format'" in r.stderr

import numpy as np
import pytest

from udp_edge.metrics import combine, pose_metrics, segment_orientation_deg, translation_error, uwb_residual_cm
from udp_edge.procedural import generate
from udp_edge.rotations import axis_angle_to_matrix


def test_perfect_prediction_scores_zero():
    m = generate("walk", seconds=3, seed=1)
    r = pose_metrics(m.local_rot, m.root_pos, m.local_rot, m.root_pos)
    assert r["SIP_deg"] == pytest.approx(0, abs=1e-6) and r["GAE_deg"] == pytest.approx(0, abs=1e-6)
    assert r["JPE_cm"] == pytest.approx(0, abs=1e-9) and r["TE2_m"] == pytest.approx(0, abs=1e-9)
    assert r["frames"] == len(m) and r["jitter_m_s3"] > 0


def test_known_errors():
    m = generate("walk", seconds=3, seed=1)
    R = m.local_rot.copy()
    R[:, 16] = R[:, 16] @ axis_angle_to_matrix(np.array([0, 0, np.deg2rad(10)]))  # left shoulder +10°
    r = pose_metrics(R, m.root_pos, m.local_rot, m.root_pos)
    # SIP joints: left shoulder 10° off, the others exact
    assert r["SIP_deg"] == pytest.approx(10 / 4, abs=1e-6)
    # ignored joints are identity in both, so the root orientation and wrists do not count
    R2 = m.local_rot.copy()
    R2[:, 0] = axis_angle_to_matrix(np.array([0, 1.0, 0])) @ R2[:, 0]
    assert pose_metrics(R2, m.root_pos, m.local_rot, m.root_pos)["GAE_deg"] == pytest.approx(0, abs=1e-6)
    # JPE is root aligned: a translation offset does not count, TE sees drift
    t = m.root_pos + np.linspace(0, 1, len(m))[:, None] * [0.5, 0, 0]
    r = pose_metrics(m.local_rot, t, m.local_rot, m.root_pos)
    assert r["JPE_cm"] == pytest.approx(0, abs=1e-9) and r["TE2_m"] > 0


def test_translation_error_scaling():
    gt = np.stack([np.linspace(0, 10, 1001), np.zeros(1001), np.zeros(1001)], -1)
    pred = gt * 1.1
    assert translation_error(gt, pred, 2.0) == pytest.approx(0.2, rel=1e-3)
    assert translation_error(gt, pred, 5.0) == pytest.approx(0.5, rel=1e-3)


def test_uwb_residual_and_combine():
    p = np.random.default_rng(0).normal(size=(5, 6, 3))
    d = np.linalg.norm(p[:, :, None] - p[:, None], axis=-1)
    mask = ~np.eye(6, dtype=bool)[None].repeat(5, 0)
    assert uwb_residual_cm(p, d, mask) == pytest.approx(0, abs=1e-9)
    assert uwb_residual_cm(p, d + 0.01, mask) == pytest.approx(1.0)
    out = combine({"a": {"JPE_cm": 1.0, "frames": 10}, "b": {"JPE_cm": 4.0, "frames": 30}})
    assert out == {"JPE_cm": 3.25, "frames": 40}


def test_segment_orientation_error_against_the_tags():
    """0 for the pose the clean tags came from; a 12° twist of the left forearm is 12° on one of six tags;
    a missing tag (NaN) is skipped, not counted as 0."""
    from udp_edge.synthesis import synthesize

    m = generate("walk", seconds=2, seed=3)
    s = synthesize(m, noise=None)
    assert segment_orientation_deg(m.local_rot, s.ori) == pytest.approx(0, abs=1e-6)
    R = m.local_rot.copy()
    R[:, 18] = R[:, 18] @ axis_angle_to_matrix(np.array([np.deg2rad(12), 0, 0]))
    assert segment_orientation_deg(R, s.ori) == pytest.approx(12 / 6, abs=1e-6)
    ori = s.ori.copy()
    ori[:, 1:] = np.nan  # only the left forearm's tag left
    assert segment_orientation_deg(R, ori) == pytest.approx(12, abs=1e-6)
    assert np.isnan(segment_orientation_deg(R, np.full_like(ori, np.nan)))

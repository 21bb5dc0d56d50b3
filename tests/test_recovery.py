"""Recovery from the wrong basin (udp_edge.recovery): a pose with limbs on the wrong side of the body, far off
its tags, rebuilt from the tags and chosen by how well it agrees with them; the Poser's recover_deg."""
import json

import numpy as np
import pytest

from conftest import cli, push_all
from udp_edge.map_guidance import residuals
from udp_edge.motion import load_motion
from udp_edge import SAMPLE_MOTION
from udp_edge.poser import Poser, PoseSequence, SensorFrame
from udp_edge.placement import SENSOR_JOINTS
from udp_edge.recovery import (measurement_cost, rebuild_from_tags, recover, segment_rotations, sphere_directions,
                               worst_orientation_error)
from udp_edge.rotations import angle_between_rotations, axis_angle_to_matrix
from udp_edge.skeleton import forward_kinematics
from udp_edge.synthesis import synthesize

SIGMA_D, SIGMA_O = np.full(15, 0.005), np.deg2rad(2.0)


@pytest.fixture(scope="module")
def clean():
    m = load_motion(SAMPLE_MOTION)
    idx = np.arange(0, len(m), 23)[:12]  # a dozen frames of walking and turning
    s = synthesize(m, noise=None)
    return m.local_rot[idx], m.root_pos[idx], s.ori[idx], s.dist[idx], s.mask[idx], m.fk()[1][idx]


def _wrong_basin(local_rot):
    """The left upper arm swung 150° about the vertical (behind the back) and the right thigh 110° forward
    and out, their lower segments following: limbs where no refinement near them can find the tags."""
    L = local_rot.copy()
    L[:, 16] = axis_angle_to_matrix(np.array([0.0, np.deg2rad(150), 0.0])) @ L[:, 16]
    L[:, 2] = axis_angle_to_matrix(np.deg2rad(np.array([-110.0, 0.0, 30.0]))) @ L[:, 2]
    return L


def test_sphere_directions_are_unit_and_spread():
    d = sphere_directions(256)
    np.testing.assert_allclose(np.linalg.norm(d, axis=-1), 1.0, atol=1e-12)
    cos = d @ d.T - 2 * np.eye(len(d))
    nearest = np.degrees(np.arccos(cos.max(1)))  # each direction's nearest neighbour
    assert nearest.max() < 15 and nearest.min() > 8  # even: no gaps, no clumps
    assert np.abs(d.mean(0)).max() < 0.01


def test_segment_rotations_and_the_check_equal_full_fk(clean):
    L, tr, ori, dist, mask, joints = clean
    bad = _wrong_basin(L)
    G = forward_kinematics(bad, tr)[0]
    np.testing.assert_allclose(segment_rotations(bad, SENSOR_JOINTS), G[:, list(SENSOR_JOINTS)], atol=1e-12)
    want = angle_between_rotations(G[:, list(SENSOR_JOINTS)], ori).max(-1)
    np.testing.assert_allclose(worst_orientation_error(bad, ori), want, atol=1e-7)
    missing = ori.copy()
    missing[:, 2] = np.nan  # a tag without a reading does not count
    want = np.delete(angle_between_rotations(G[:, list(SENSOR_JOINTS)], ori), 2, axis=-1).max(-1)
    np.testing.assert_allclose(worst_orientation_error(bad, missing), want, atol=1e-7)


def test_measurement_cost_is_the_residuals_weighted_squares(clean):
    L, tr, ori, dist, mask, joints = clean
    bad = _wrong_basin(L)
    ori = ori.copy()
    ori[:3, 1] = np.nan  # a missing tag
    dist = dist.copy()
    dist[2:5, 0, 3] = dist[2:5, 3, 0] = np.nan  # a missing pair
    so = np.deg2rad([2.0, 3.0, 2.0, 4.0, 2.0, 1.5])
    for pose in (L, bad):
        rd, ro, _ = residuals(pose, tr, dist, mask, ori)
        want = np.square(rd / SIGMA_D).sum(-1) + np.square(np.linalg.norm(ro, axis=-1) / so).sum(-1)
        np.testing.assert_allclose(measurement_cost(pose, tr, dist, mask, ori, SIGMA_D, so), want, rtol=1e-6, atol=1e-6)


def test_rebuild_puts_every_segment_on_its_tag_and_the_limbs_near_their_distances(clean):
    L, tr, ori, dist, mask, joints = clean
    bad = _wrong_basin(L)
    assert np.degrees(worst_orientation_error(bad, ori)).min() > 60
    rb = rebuild_from_tags(bad, ori, dist, mask)
    # the measured segments take their tags' orientations (to arccos's rounding near 0°)
    assert np.degrees(worst_orientation_error(rb, ori)).max() < 1e-3
    # and the bone above each limb tag one of the sphere's directions: the tags within a few cm of their distances
    rd, _, _ = residuals(rb, tr, dist, mask, ori)
    assert np.abs(rd).max() < 0.06
    rd_bad, _, _ = residuals(bad, tr, dist, mask, ori)
    assert np.abs(rd_bad).max() > 0.3


def test_recover_finds_the_pose_and_keeps_a_good_one(clean):
    L, tr, ori, dist, mask, joints = clean
    bad = _wrong_basin(L)
    got, replaced = recover(bad, tr, dist, mask, ori, SIGMA_D, SIGMA_O, max_step=np.deg2rad(20))
    assert replaced.all()
    j = forward_kinematics(got, tr)[1]
    err = np.linalg.norm(j - joints, axis=-1)
    # elbows and knees back where the motion has them (flipped: 48-131 cm off); what is left, up to 5 cm, is
    # the whole layout turned by the 2-3° the orientations allow at σ_o = 2°, which the distances cannot see
    assert err[:, [18, 19, 4, 5]].max() < 0.06 and np.median(err[:, [18, 19, 4, 5]]) < 0.02
    worst = np.degrees(worst_orientation_error(got, ori))  # was > 60° on every frame
    assert np.median(worst) < 0.3 and worst.max() < 5.0  # one frame still converging after RECOVER_ITERS
    assert (measurement_cost(got, tr, dist, mask, ori, SIGMA_D, SIGMA_O)
            < 1e-3 * measurement_cost(bad, tr, dist, mask, ori, SIGMA_D, SIGMA_O)).all()
    # a pose that already agrees with its tags is kept as it is, even against a worse "previous" pose
    same, replaced = recover(L, tr, dist, mask, ori, SIGMA_D, SIGMA_O, previous=bad)
    assert not replaced.any() and np.array_equal(same, L)
    # from the wrong basin, the previous frame's good pose is a start too
    got2, replaced = recover(bad, tr, dist, mask, ori, SIGMA_D, SIGMA_O, previous=L)
    assert replaced.all() and np.degrees(worst_orientation_error(got2, ori)).max() < 0.5


def test_rebuild_keeps_a_segment_whose_tag_is_missing(clean):
    L, tr, ori, dist, mask, joints = clean
    ori = ori.copy()
    ori[:, 0] = np.nan  # the left forearm tag sent no orientation
    bad = _wrong_basin(L)
    rb = rebuild_from_tags(bad, ori, dist, mask)
    assert np.all(np.isfinite(rb))
    # the other five tags' segments take their orientations; the left arm turns as a whole toward its distances
    assert np.degrees(worst_orientation_error(rb, ori)).max() < 1e-3
    rd, _, _ = residuals(rb, tr, dist, mask, ori)
    assert np.abs(rd).max() < np.abs(residuals(bad, tr, dist, mask, ori)[0]).max()


@pytest.fixture(scope="module")
def walk():
    return synthesize(load_motion(SAMPLE_MOTION), noise=None)


def test_poser_recovers_the_tiny_models_poses_and_push_equals_estimate(tiny_run, walk):
    """The tiny test model samples poorly: many of its refined poses sit far off the tags. With recovery those
    frames are replaced (flagged in the quality), the poses agree with the tags better, frames never far off
    are untouched, and a stream's push gives estimate's poses."""
    kw = dict(ori_noise=2.0, uwb_noise="clean", refine_iters=2, seed=3)
    n = 160
    off = Poser.load(tiny_run["model_dir"], recover_deg="off", **kw)
    on = Poser.load(tiny_run["model_dir"], **kw)
    assert off.recover is None and np.isclose(np.degrees(on.recover), 10.0)
    a = off.estimate(walk.acc[:n], walk.ori[:n], walk.dist[:n], walk.mask[:n])
    b = on.estimate(walk.acc[:n], walk.ori[:n], walk.dist[:n], walk.mask[:n])
    err_a = np.degrees(worst_orientation_error(a.local_rot, walk.ori[:n]))
    err_b = np.degrees(worst_orientation_error(b.local_rot, walk.ori[:n]))
    rec = b.quality.recovered
    assert not a.quality.recovered.any() and rec.sum() >= 5
    assert (err_b[rec] < err_a[rec]).mean() > 0.9 and err_b.mean() < 0.7 * err_a.mean()
    first = np.argmax(rec)
    np.testing.assert_array_equal(a.local_rot[:first], b.local_rot[:first])  # nothing changes before the first
    on.reset()
    pushed = push_all(on, walk, n)
    # push and estimate round the graphs' float32 differently (~1e-7, within 1e-4 without recovery); the
    # recovery's iterations from a rebuilt start carry that to ~2e-4 on the frames it replaces
    assert np.abs(pushed.local_rot - b.local_rot).max() <= 1e-3
    assert np.array_equal(pushed.quality.recovered, rec)
    # the numpy refinement (no fused graphs) recovers the same frames to the same poses
    loop = Poser.load(tiny_run["model_dir"], fused=False, **kw)
    c = loop.estimate(walk.acc[:n], walk.ori[:n], walk.dist[:n], walk.mask[:n])
    assert np.abs(c.joints - b.joints).max() <= 1e-3 and np.array_equal(c.quality.recovered, rec)


def test_recover_needs_the_refinement_and_bad_values_are_refused(tiny_run):
    packaged = Poser.load()
    assert np.degrees(packaged.recover) == pytest.approx(packaged.model.manifest["guidance"]["recover_deg"]) == 10.0
    assert Poser.load(tiny_run["model_dir"], ori_noise=2.0, refine_iters=0).recover is None
    assert Poser.load(tiny_run["model_dir"], ori_noise="off", refine_iters=2).recover is None
    for bad in (0, -3, "never", float("nan")):
        with pytest.raises(ValueError, match="recover_deg: expected degrees > 0 or 'off'"):
            Poser.load(tiny_run["model_dir"], ori_noise=2.0, refine_iters=2, recover_deg=bad)


def test_evaluate_reports_recovered_frames_and_takes_recover_off(tiny_run, tmp_path):
    from udp_edge.motion import save_motion

    clip = tmp_path / "walk4s.npz"  # the first 4 s of the sample motion: a quicker evaluate
    m = load_motion(SAMPLE_MOTION)
    save_motion(clip, m.__class__(m.local_rot[:240], m.root_pos[:240], m.fps, "walk4s"))
    out = {}
    for flag in ("off", "10"):
        j = tmp_path / f"r{flag}.json"
        r = cli("evaluate", clip, "--model", tiny_run["model_dir"], "--uwb-noise", "clean", "--ori-noise", "2",
                "--refine", "2", "--recover", flag, "--json", j)
        assert r.returncode == 0, r.stderr
        out[flag] = json.loads(j.read_text())
    assert out["off"]["settings"]["recover_deg"] is None and out["10"]["settings"]["recover_deg"] == 10.0
    assert out["off"]["overall"]["recovered_frac"] == 0.0 < out["10"]["overall"]["recovered_frac"]
    assert out["10"]["overall"]["segment_ori_err_deg"] < out["off"]["overall"]["segment_ori_err_deg"]
    r = cli("evaluate", SAMPLE_MOTION, "--model", tiny_run["model_dir"], "--recover", "0")
    assert r.returncode == 2 and r.stderr.strip().splitlines()[-1] == (
        "udp-edge evaluate: error: argument --recover: expected degrees > 0, got '0'"), r.stderr


def test_quality_flags_built_without_recovered_read_as_not_recovered():
    """A caller's Quality of per-frame arrays that predates ``recovered`` (its scalar default): every frame
    reads False, through at, take and stack, at the right length."""
    from udp_edge.pose import Quality

    T = 3
    q = Quality(np.ones(T, bool), np.zeros(T, bool), np.full(T, 15), np.full(T, 6), np.zeros(T, bool),
                np.zeros(T, bool), np.full(T, 0.004))
    assert q.at(1).recovered is False and q.at(1).pairs_valid == 15
    assert q.take(np.array([0, 2])).recovered is False
    both = Quality.stack([q, q.take(slice(0, 2))])
    assert both.recovered.shape == both.pairs_valid.shape == (5,) and not both.recovered.any()


def test_push_many_recovers_each_stream_as_its_own_poser(tiny_run, walk):
    """Two people through PoseModel.push_many, one of them joining 17 frames late and of another body size:
    the recovery's check, starts (each stream's own last pose) and memory are per stream, so each person's
    recovered frames and poses are those of their own Poser."""
    from udp_edge.pose_model import PoseModel

    kw = dict(ori_noise=2.0, uwb_noise="clean", refine_iters=2)
    model = PoseModel.load(tiny_run["model_dir"], **kw)
    streams = [model.create_stream(seed=1), model.create_stream(seed=2, scale=1.1)]
    alone = [Poser.load(tiny_run["model_dir"], seed=1, **kw), Poser.load(tiny_run["model_dir"], seed=2, scale=1.1, **kw)]
    n, late = 100, 17
    got, want = ([[], []] for _ in range(2))
    for i in range(n):
        f = SensorFrame(walk.acc[i], walk.ori[i], walk.dist[i], walk.mask[i], i / 60)
        frames = [f, f if i >= late else None]
        for k, (pose, fr) in enumerate(zip(model.push_many(streams, frames), frames)):
            if fr is not None:
                got[k].append(pose)
                want[k].append(alone[k].push(fr))
    for g, w in zip(got, want):
        a, b = PoseSequence.from_poses(g), PoseSequence.from_poses(w)
        assert a.quality.recovered.sum() >= 3
        assert np.array_equal(a.quality.recovered, b.quality.recovered)
        assert np.abs(a.joints - b.joints).max() <= 1e-3


def test_stream_recover_flag_reaches_the_jsonl(tiny_run, tmp_path):
    """``udp-edge stream --recover``: the default recovers some of the tiny model's frames, flagged in the JSONL's
    quality; ``--recover off`` none."""
    cap = tmp_path / "walk.udpcap"
    r = cli("simulate", SAMPLE_MOTION, "--to", f"file:{cap}", "--seconds", "3")
    assert r.returncode == 0, r.stderr
    flags = {}
    for extra in ((), ("--recover", "off")):
        j = tmp_path / f"s{len(flags)}.jsonl"
        r = cli("stream", "--replay", cap, "--model", tiny_run["model_dir"], "--ori-noise", "2", "--refine", "2",
                "--jsonl", j, "--quiet", *extra)
        assert r.returncode == 0, r.stderr
        flags[extra] = [json.loads(x)["quality"]["recovered"] for x in j.read_text().splitlines()]
    assert len(flags[()]) > 150 and sum(flags[()]) >= 3
    assert not any(flags[("--recover", "off")])

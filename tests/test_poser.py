"""Runtime (no torch at run time): Poser on the tiny exported model."""
import json
import shutil

import numpy as np
import pytest

from conftest import push_all
from udp_edge.model import ModelError, OrtModel
from udp_edge.poser import Pose, Poser, PoseSequence, SensorFrame
from udp_edge.procedural import generate
from udp_edge.synthesis import synthesize


@pytest.fixture(scope="module")
def seq():
    return synthesize(generate("mix", seconds=3.0, seed=21), noise="uip", seed=1)


@pytest.fixture(scope="module")
def model(tiny_run):
    return OrtModel.load(tiny_run["model_dir"], threads=1)


@pytest.mark.parametrize("sampler,steps", [("ddim", 5), ("ddim", 10), ("ddpm", 50)])
def test_push_equals_estimate(model, seq, sampler, steps):
    a = Poser(model, steps=steps, sampler=sampler, seed=3)
    est = a.estimate(seq.acc, seq.ori, seq.dist, seq.mask)
    a.reset()
    pushed = push_all(a, seq)
    assert np.abs(pushed.local_rot - est.local_rot).max() <= 1e-4
    assert np.abs(pushed.translation - est.translation).max() <= 1e-4
    assert len(est) == len(seq)
    # segments of 40 frames (tiny config): primed at 0, 40, 80, ...
    assert est.quality.segment_start.nonzero()[0].tolist() == list(range(0, len(seq), 40))


def test_pose_fields(model, seq):
    p = Poser(model, steps=5).push(SensorFrame(seq.acc[0], seq.ori[0], seq.dist[0]))
    assert isinstance(p, Pose)
    assert p.local_rot.shape == (24, 3, 3) and p.axis_angle.shape == (72,) and p.translation.shape == (3,)
    assert p.joints.shape == (24, 3) and p.sensors.shape == (6, 3) and p.compute_ms > 0
    np.testing.assert_allclose(np.swapaxes(p.local_rot, -1, -2) @ p.local_rot, np.broadcast_to(np.eye(3), (24, 3, 3)), atol=1e-6)
    assert p.quality.tags_valid == 6 and p.quality.pairs_valid == 15 and p.quality.segment_start


def test_seed_changes_samples_deterministically(model, seq):
    a = Poser(model, steps=5, seed=1).estimate(seq.acc[:20], seq.ori[:20], seq.dist[:20])
    b = Poser(model, steps=5, seed=1).estimate(seq.acc[:20], seq.ori[:20], seq.dist[:20])
    c = Poser(model, steps=5, seed=2).estimate(seq.acc[:20], seq.ori[:20], seq.dist[:20])
    np.testing.assert_array_equal(a.local_rot, b.local_rot)
    assert not np.allclose(a.local_rot, c.local_rot)
    # the documented default is seed 0, in the Poser and in load
    d = Poser(model, steps=5).estimate(seq.acc[:20], seq.ori[:20], seq.dist[:20])
    e = Poser(model, steps=5, seed=0).estimate(seq.acc[:20], seq.ori[:20], seq.dist[:20])
    np.testing.assert_array_equal(d.local_rot, e.local_rot)
    assert Poser.load(None).seed == 0


def test_guidance_pulls_toward_measured_distances(model):
    s = synthesize(generate("walk", seconds=2.0, seed=5))
    off = Poser(model, steps=5, guidance=0).estimate(s.acc, s.ori, s.dist)
    on = Poser(model, steps=5, guidance=0.5).estimate(s.acc, s.ori, s.dist)
    r_off, r_on = np.nanmean(off.quality.uwb_residual_m), np.nanmean(on.quality.uwb_residual_m)
    assert r_on < 0.8 * r_off, (r_on, r_off)


def test_missing_tags_pairs_and_nans_never_raise(model, seq):
    acc, ori, dist, mask = seq.acc.copy(), seq.ori.copy(), seq.dist.copy(), seq.mask.copy()
    acc[10:20, 2] = np.nan  # tag 2 IMU missing
    ori[15:30, 4] = np.nan
    dist[40:50] = np.nan  # all distances missing
    mask[60:70, 0, :] = mask[60:70, :, 0] = False
    dist[80, 1, 3] = np.inf  # one direction of a pair: the other stands in for it
    dist[81, 1, 3] = dist[81, 3, 1] = np.inf  # both: the pair is lost
    dist[90, 2, 5] = dist[90, 5, 2] = 10.0  # absurd: two tags of one person 10 m apart
    dist[91, 0, 4] = dist[91, 4, 0] = -0.2  # absurd: negative
    dist[92, 1, 2] = 7.0  # absurd in one direction only: counted, and the other direction stands in
    p = Poser(model, steps=5)
    out = p.estimate(acc, ori, dist, mask)
    assert np.all(np.isfinite(out.local_rot)) and np.all(np.isfinite(out.translation))
    q = out.quality
    assert q.tags_valid[[12, 16, 20, 35]].tolist() == [5, 4, 5, 6]
    assert q.pairs_valid[45] == 0 and q.layout_completed[45]
    assert q.pairs_valid[65] == 10
    assert q.pairs_valid[80] == 15 and q.pairs_valid[81] == 14
    assert q.pairs_valid[[90, 91, 92]].tolist() == [14, 14, 15] and q.rejected_readings[[89, 90, 91, 92]].tolist() == [0, 1, 1, 1]
    # the same through push
    p.reset()
    pushed = PoseSequence.from_poses([p.push(SensorFrame(acc[i], ori[i], dist[i], mask[i])) for i in range(len(acc))])
    assert np.abs(pushed.local_rot - out.local_rot).max() <= 1e-4


def test_gap_reprimes_without_jump(model, seq):
    p = Poser(model, steps=5, gap_s=0.2)
    t = np.arange(len(seq)) / 60.0
    t[90:] += 2.0  # the input stalls for 2 s
    t[150:] += 1.0  # and again, twice in a row
    t[151:] += 1.0
    out = p.estimate(seq.acc, seq.ori, seq.dist, seq.mask, t=t)
    assert out.quality.reprimed.nonzero()[0].tolist() == [90, 150, 151]
    assert out.quality.segment_start[[90, 150, 151]].all()
    p.reset()
    poses = [p.push(SensorFrame(seq.acc[i], seq.ori[i], seq.dist[i], seq.mask[i], t=t[i])) for i in range(len(seq))]
    pushed = PoseSequence.from_poses(poses)
    assert pushed.quality.reprimed.nonzero()[0].tolist() == [90, 150, 151]
    assert [q.frame for q in poses] == list(range(len(seq)))  # frame numbers run on across a re-prime
    assert np.abs(pushed.local_rot - out.local_rot).max() <= 1e-4
    # translation continues from where it was (x, z), no jump back to the origin
    assert np.linalg.norm((out.translation[90] - out.translation[89])[[0, 2]]) < 0.5


def test_smoothing_keeps_every_pose_across_a_gap(model, seq):
    """Issue #20: a gap re-primes the stream; the smoother's held poses are drained first, not discarded, and
    every pose keeps its stream frame number (also those flush() returns)."""
    T = 120
    t = np.arange(T) / 60.0
    t[60:] += 1.0  # a 1 s stall in the middle
    p = Poser(model, steps=5, seed=4, smoothing="gaussian")
    est = p.estimate(seq.acc[:T], seq.ori[:T], seq.dist[:T], seq.mask[:T], t=t)
    assert len(est) == T and est.frame.tolist() == list(range(T))
    np.testing.assert_allclose(est.timestamp, t)
    p.reset()
    out = [p.push(SensorFrame(seq.acc[i], seq.ori[i], seq.dist[i], seq.mask[i], t=t[i])) for i in range(T)]
    assert all(x is None for x in out[:8]) and all(x is not None for x in out[8:])  # delay stays 8 after the gap
    rest = p.flush()
    got = [x for x in out if x is not None] + rest
    assert [x.frame for x in got] == list(range(T)) and [x.frame for x in rest] == list(range(T - 8, T))
    np.testing.assert_allclose([x.timestamp for x in got], t)
    pushed = PoseSequence.from_poses(got)
    assert np.abs(pushed.local_rot - est.local_rot).max() <= 1e-4
    assert pushed.quality.reprimed.nonzero()[0].tolist() == [60]
    # each side of the gap is smoothed on its own: frame 59 is the last of the first part ('nearest' padding)
    alone = Poser(model, steps=5, seed=4, smoothing="gaussian").estimate(seq.acc[:60], seq.ori[:60], seq.dist[:60],
                                                                       seq.mask[:60])
    assert np.abs(alone.local_rot - est.local_rot[:60]).max() <= 1e-4


def test_estimate_continues_the_stream_clock(model, seq):
    """A second estimate on the same stream goes on one frame after the first one's last timestamp."""
    p = Poser(model, steps=5)
    a = p.estimate(seq.acc[:30], seq.ori[:30], seq.dist[:30], seq.mask[:30])
    b = p.estimate(seq.acc[30:50], seq.ori[30:50], seq.dist[30:50], seq.mask[30:50])
    np.testing.assert_allclose(np.concatenate([a.timestamp, b.timestamp]), np.arange(50) / 60.0, atol=1e-12)
    assert b.frame.tolist() == list(range(30, 50))


def test_empty_recording_is_a_clear_error(model, seq):
    with pytest.raises(ValueError, match=r"^estimate: the recording holds no frames \(T = 0\)$"):
        Poser(model).estimate(np.zeros((0, 6, 3)), np.zeros((0, 6, 3, 3)), np.zeros((0, 6, 6)))
    # one empty recording among others: named (it was numpy's "need at least one array to concatenate")
    good = (seq.acc[:40], seq.ori[:40], seq.dist[:40], seq.mask[:40])
    empty = (np.zeros((0, 6, 3)), np.zeros((0, 6, 3, 3)), np.zeros((0, 6, 6)))
    for workers in (1, 2):
        for k in (0, 2):  # the caller's index, also when the recordings are split over workers
            recs = [good, good, good]
            recs[k] = empty
            with pytest.raises(ValueError, match=rf"^estimate_batch: recording {k} holds no frames \(T = 0\)$"):
                Poser(model).estimate_batch(recs, workers=workers)


def test_bad_model_dirs(tiny_run, tmp_path):
    with pytest.raises(ModelError, match="model directory does not exist"):
        Poser.load(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ModelError, match="no manifest.json"):
        Poser.load(tmp_path / "empty")
    bad = tmp_path / "bad"
    shutil.copytree(tiny_run["model_dir"], bad)
    with open(bad / "denoiser.onnx", "ab") as f:
        f.write(b"tampered")
    with pytest.raises(ModelError, match=r"denoiser.onnx: sha256 mismatch"):
        Poser.load(bad)
    man = json.loads((bad / "manifest.json").read_text())
    man["format"] = "other"
    (bad / "manifest.json").write_text(json.dumps(man))
    with pytest.raises(ModelError, match="field 'format'"):
        Poser.load(bad)


@pytest.mark.parametrize("edit, says", [
    (lambda m: m.pop("schedule"), "field 'schedule': expected an object with kind, T, got nothing"),
    (lambda m: m["model"].pop("segment"), "field 'model.segment': expected a whole number > 0, got null"),
    (lambda m: m["dims"].update(denoiser_latent="256"), "field 'dims.denoiser_latent': expected a whole number > 0, got \"256\""),
    (lambda m: m["schedule"].update(T=50.5), "field 'schedule.T': expected a whole number > 0, got 50.5"),
    (lambda m: m["graphs"].pop("denoiser.onnx"), "field 'graphs': no sha256 for denoiser.onnx"),
    (lambda m: m.pop("graphs"), "field 'graphs': expected each graph's sha256, got null"),
])
def test_a_manifest_missing_what_the_runtime_reads_is_refused_naming_it(tiny_run, tmp_path, edit, says):
    """A model exported by hand or by another tool: refused on load with the manifest's field, where a missing
    section was a KeyError from inside the Poser (or a sha256 'mismatch' against None)."""
    d = tmp_path / "m"
    shutil.copytree(tiny_run["model_dir"], d)
    man = json.loads((d / "manifest.json").read_text())
    edit(man)
    (d / "manifest.json").write_text(json.dumps(man))
    with pytest.raises(ModelError) as e:
        Poser.load(d)
    assert str(e.value) == f"{d / 'manifest.json'}: {says}"
    (d / "manifest.json").write_text(json.dumps([man]))
    with pytest.raises(ModelError, match=r"manifest\.json: expected a JSON object, got a list$"):
        Poser.load(d)


def test_manifest_skeleton_and_placement_are_the_posers(tiny_run, tmp_path, seq):
    """A model exported with another body or tag placement: the Poser uses the manifest's (scaled by ``scale``),
    so its joints and sensor points are that body's."""
    from udp_edge import Placement, Skeleton

    d = tmp_path / "m"
    shutil.copytree(tiny_run["model_dir"], d)
    man = json.loads((d / "manifest.json").read_text())
    skel = Skeleton.from_dict(man["skeleton"])
    place = Placement.from_dict(man["placement"])
    man["skeleton"]["offsets"] = (skel.offsets * 1.1).tolist()
    man["placement"] = Placement(place.joints, place.offsets + [0.0, 0.02, 0.0]).to_dict()
    (d / "manifest.json").write_text(json.dumps(man))
    p = Poser.load(d, scale=1.05)
    np.testing.assert_allclose(p.skeleton.offsets, skel.offsets * 1.1 * 1.05)
    np.testing.assert_allclose(p.placement.offsets, (place.offsets + [0.0, 0.02, 0.0]) * 1.05, atol=1e-6)
    pose = p.push(SensorFrame(seq.acc[0], seq.ori[0], seq.dist[0]))
    from udp_edge.skeleton import forward_kinematics

    _, j = forward_kinematics(pose.local_rot, pose.translation, p.skeleton.offsets)
    np.testing.assert_allclose(pose.joints, j, atol=1e-9)


def test_quality_is_one_type(model, seq):
    from udp_edge import Quality

    est = Poser(model, steps=5).estimate(seq.acc[:30], seq.ori[:30], seq.dist[:30], seq.mask[:30])
    assert isinstance(est.quality, Quality) and est.quality.pairs_valid.shape == (30,)
    assert isinstance(est[3].quality, Quality) and est[3].quality.pairs_valid == est.quality.pairs_valid[3]
    assert est.take(slice(5, 9)).quality.tags_valid.tolist() == est.quality.tags_valid[5:9].tolist()


def test_argument_errors(model):
    with pytest.raises(ValueError, match="DDPM runs all 50 steps"):
        Poser(model, steps=5, sampler="ddpm")
    with pytest.raises(ValueError, match="guidance: DDIM takes a fraction of the Gauss-Newton step"):
        Poser(model, guidance=500.0)
    with pytest.raises(ValueError, match="sampler 'euler'"):
        Poser(model, sampler="euler")
    with pytest.raises(ValueError, match=r"estimate: expected acc \(T, 6, 3\)"):
        Poser(model).estimate(np.zeros((5, 6)), np.zeros((5, 6, 3, 3)), np.zeros((5, 6, 6)))


@pytest.mark.parametrize("kind", ["gaussian", "causal"])
def test_smoothing_same_in_push_and_estimate(model, seq, kind):
    from udp_edge.rotations import matrix_to_rotation_6d

    p = Poser(model, steps=5, seed=4, smoothing=kind)
    est = p.estimate(seq.acc, seq.ori, seq.dist, seq.mask)
    assert len(est) == len(seq)
    p.reset()
    poses = [p.push(SensorFrame(seq.acc[i], seq.ori[i], seq.dist[i], seq.mask[i])) for i in range(len(seq))]
    delay = 8 if kind == "gaussian" else 0
    assert p.delay_frames == delay and all(x is None for x in poses[:delay])
    got = [x for x in poses if x is not None] + p.flush()
    pushed = PoseSequence.from_poses(got)
    assert len(pushed) == len(seq) and [x.frame for x in got[:3]] == [0, 1, 2]
    assert np.abs(pushed.local_rot - est.local_rot).max() <= 1e-4
    raw = Poser(model, steps=5, seed=4).estimate(seq.acc, seq.ori, seq.dist, seq.mask)
    if kind == "gaussian":  # equals gaussian_filter1d(sigma=2, mode='nearest', truncate=4) then Gram-Schmidt
        v = _gauss_nearest(raw.translation)
        np.testing.assert_allclose(est.translation, v, atol=1e-9)
        d6 = _gauss_nearest(matrix_to_rotation_6d(raw.local_rot).reshape(len(raw), -1))
        np.testing.assert_allclose(matrix_to_rotation_6d(est.local_rot).reshape(len(raw), -1)[:, :3],
                                   d6[:, :3] / np.linalg.norm(d6[:, :3], axis=-1, keepdims=True), atol=1e-6)
    jerk = lambda s: np.abs(np.diff(s.joints, 3, axis=0)).mean()  # noqa: E731
    assert jerk(est) < jerk(raw)


def _gauss_nearest(x, sigma=2.0):
    from udp_edge.smoothing import gaussian_kernel

    k = gaussian_kernel(sigma)
    r = len(k) // 2
    pad = np.concatenate([np.repeat(x[:1], r, 0), x, np.repeat(x[-1:], r, 0)])
    return np.stack([pad[i : i + 2 * r + 1].T @ k for i in range(len(x))])


def test_fused_sampler_gives_the_step_loop_poses(model, seq):
    """Tiny model (float32 graphs): the fused graph and the per-step loop are the same arithmetic. Packaged
    model: its fused sampler has 8-bit LSTM weights and the loop's denoiser.onnx float32 ones, so they
    differ by the quantization only (measured on this clip: 1.7 mm mean, 5.4 mm at the 99th percentile, 2.2 cm at worst); the guided graph
    math itself is checked against the loop in float32 in tests/test_model_export.py. push = estimate
    holds exactly for both."""
    default = OrtModel.load(None, threads=1)
    assert default.precision == "int8" and default.samplers[0][0]["lstm_weights"] == "int8"
    for m, guidance in ((default, None), (model, 0.0)):
        fused = Poser(m, steps=5, guidance=guidance, seed=4)
        loop = Poser(m, steps=5, guidance=guidance, seed=4, fused=False)
        assert fused._fused is not None and loop._fused is None
        a = fused.estimate(seq.acc, seq.ori, seq.dist, seq.mask)
        b = loop.estimate(seq.acc, seq.ori, seq.dist, seq.mask)
        err = np.linalg.norm(a.joints - b.joints, axis=-1)
        if m is model:
            assert err.max() <= 1e-4
        else:
            assert 0 < err.mean() <= 5e-3 and np.percentile(err, 99) <= 1.5e-2, (err.mean(), np.percentile(err, 99))
        fused.reset()
        assert np.abs(push_all(fused, seq).joints - a.joints).max() <= 1e-4
    assert Poser(model, steps=10)._fused is None and Poser(model, steps=5, guidance_start=10)._fused is None


@pytest.mark.parametrize("smoothing,packaged", [(None, False), ("gaussian", False), (None, True)])
def test_estimate_batch_equals_one_recording_at_a_time(model, seq, smoothing, packaged):
    """Also for the packaged model, whose 8-bit sampler quantizes activations per row: a stream's poses do
    not depend on the other recordings of the batch."""
    if packaged:
        model = OrtModel.load(None, threads=1)
    short = synthesize(generate("walk", seconds=1.2, seed=5), noise="uip", seed=2)
    dist = seq.dist.copy()
    dist[10:14, 0, 3] = dist[10:14, 3, 0] = np.nan  # a missing pair in one recording
    recs = [(seq.acc, seq.ori, dist, seq.mask), (short.acc, short.ori, short.dist), (seq.acc[:97], seq.ori[:97], seq.dist[:97], None)]
    p = Poser(model, steps=5, seed=7, smoothing=smoothing)
    before = p.estimate(seq.acc[:5], seq.ori[:5], seq.dist[:5])
    got = p.estimate_batch(recs)
    assert [len(g) for g in got] == [len(seq), len(short), 97]
    # The packaged model's default MAP step (orientations too) solves a stiffer 33 x 33 system, which carries
    # the float32 rounding of products at batch 3 vs 1 further: after 180 frames 0.55 mm with a prior of 5° per
    # joint, 1.04 mm with the manifest's 10° (less damping; measured). A recording mixed up with another
    # would be centimetres off.
    tol = 2e-3 if packaged else 1e-4
    for g, r in zip(got, recs):
        q = Poser(model, steps=5, seed=7, smoothing=smoothing)
        ref = q.estimate(*r)
        assert np.abs(g.joints - ref.joints).max() <= tol
        assert np.abs(g.translation - ref.translation).max() <= tol
        assert np.array_equal(g.quality.segment_start, ref.quality.segment_start)
        assert np.array_equal(g.quality.pairs_valid, ref.quality.pairs_valid)
        assert np.all(g.compute_ms > 0)
    assert got[0].quality.pairs_valid[10:14].tolist() == [14] * 4
    # split over two worker threads: the same poses, in the order given
    two = p.estimate_batch(recs, workers=2)
    for g, t in zip(got, two):  # (other batches: the packaged model's MAP step again within its 1 mm)
        assert np.abs(g.joints - t.joints).max() <= (tol if packaged else 1e-6) and len(g) == len(t)
    # the Poser's own stream is untouched: it continues where it was
    assert p._st.frame == len(before)
    with pytest.raises(ValueError, match=r"recording 1: expected acc \(T, 6, 3\)"):
        p.estimate_batch([recs[0], (seq.acc[:, :5], seq.ori, seq.dist)])


def test_noise_aware_guidance_settings(model):
    from udp_edge.diffusion import guidance_damping
    from udp_edge.synthesis import UIP_UWB_STD

    assert Poser(model).uwb_noise == "uip"  # the exported manifest's assumption
    np.testing.assert_allclose(Poser(model, uwb_noise="uip", prior_std=0.1).damping, guidance_damping(UIP_UWB_STD, 0.1))
    np.testing.assert_allclose(Poser(model, uwb_noise=0.5).damping, guidance_damping(0.5 * UIP_UWB_STD, 0.05))
    np.testing.assert_allclose(Poser(model, uwb_noise="clean").damping, guidance_damping(None, 0.05))
    np.testing.assert_allclose(Poser(model, uwb_noise=np.full((6, 6), 0.02)).damping, guidance_damping(np.full((6, 6), 0.02), 0.05))
    with pytest.raises(ValueError, match=r"uwb_noise: expected a \(6, 6\) array"):
        Poser(model, uwb_noise=np.full((6, 6), -1.0))
    with pytest.raises(ValueError, match="noise preset 'loud'"):
        Poser(model, uwb_noise="loud")
    with pytest.raises(ValueError, match="prior_std: expected > 0"):
        Poser(model, prior_std=0.0)


def test_precision_choice_float32_graphs_on_the_packaged_model(seq):
    """precision='fp32' runs the float32 sequence graphs: push = estimate there too, and the poses are
    within the quantization of the 8-bit ones."""
    from udp_edge.model import ModelError

    f = OrtModel.load(None, threads=1, precision="fp32")
    assert f.precision == "fp32" and [e["graph"] for e, _ in f.samplers] == ["sampler_ddim5.onnx", "sampler_ddim5_map.onnx"]
    a = Poser(f, seed=3).estimate(seq.acc, seq.ori, seq.dist, seq.mask)
    p = Poser(f, seed=3)
    assert np.abs(push_all(p, seq).joints - a.joints).max() <= 1e-4
    q = Poser.load(None, seed=3).estimate(seq.acc, seq.ori, seq.dist, seq.mask)
    err = np.linalg.norm(a.joints - q.joints, axis=-1)
    assert 0 < err.mean() <= 5e-3
    with pytest.raises(ModelError, match=r"precision: expected one of \('int8', 'fp32'\), got 'fp16'"):
        OrtModel.load(None, precision="fp16")


@pytest.mark.parametrize("precision", ["int8", "fp32"])
def test_two_threads_run_streamed_frames_on_a_one_thread_twin_with_the_same_poses(seq, precision):
    """threads=2: one-row calls (a streamed frame) go to a one-thread twin of each session, batched and
    sequence calls to the 2-thread session; the poses are those of one thread throughout."""
    from udp_edge.model import _Session

    m = OrtModel.load(None, threads=2, precision=precision)
    assert isinstance(m.estimator, _Session) and all(isinstance(s, _Session) for _, s in m.samplers)
    calls = {"one": 0, "many": 0}

    class Counted:  # counts which twin each call lands on
        def __init__(self, sess, name):
            self.sess, self.name = sess, name

        def __getattr__(self, k):
            return getattr(self.sess, k)

        def run(self, outputs, feed):
            calls[self.name] += 1
            return self.sess.run(outputs, feed)

    for name in calls:
        setattr(m.estimator, name, Counted(getattr(m.estimator, name), name))
    p = Poser(m, seed=3)
    streamed = push_all(p, seq)
    # every frame on the twin; the one sequence call is the estimator's re-warm over the 30 history frames at
    # the second segment's start (frame 120 of 180)
    assert calls["one"] == len(seq) and calls["many"] == 1
    p.reset()
    whole = p.estimate(seq.acc, seq.ori, seq.dist, seq.mask)
    assert calls["many"] > 0
    assert np.abs(streamed.joints - whole.joints).max() <= 1e-4
    single = Poser(OrtModel.load(None, threads=1, precision=precision), seed=3).estimate(seq.acc, seq.ori, seq.dist, seq.mask)
    assert np.abs(single.joints - whole.joints).max() <= 1e-4
    assert m.estimator.one.get_session_options().intra_op_num_threads == 1
    with pytest.raises(ModelError, match=r"threads: expected >= 1, got threads=2, frame_threads=0"):
        OrtModel.load(None, threads=2, frame_threads=0)


def _spins(sess) -> tuple:
    """(intra-op threads, allow_spinning, force_spinning_stop) of a session, '' for an entry not set."""
    o = sess.get_session_options()

    def entry(key):
        try:
            return o.get_session_config_entry(key)
        except RuntimeError:  # onnxruntime raises for a key never set
            return ""

    return o.intra_op_num_threads, entry("session.intra_op.allow_spinning"), entry("session.force_spinning_stop")


def test_frame_calls_split_over_threads_that_spin_only_within_the_call(seq):
    """frame_threads=2: a streamed frame's calls run on 2 threads that spin between the call's nodes and stop
    when it returns; batched calls keep the non-spinning sessions; the poses are those of one thread."""
    m = OrtModel.load(None, threads=2, frame_threads=2)
    (_, fused), (_, fused_map) = m.samplers
    for sess in (fused, fused_map, m.estimator, m.fk_jacobian):
        assert _spins(sess.one) == (2, "1", "1") and _spins(sess.many) == (2, "0", "")
    assert _spins(OrtModel.load(None, threads=2).estimator.one) == (1, "", "")  # the default: one thread
    split = push_all(Poser(m, seed=3), seq)
    assert np.abs(split.joints - push_all(Poser(OrtModel.load(None, threads=1), seed=3), seq).joints).max() <= 1e-4


def test_prefetched_segment_starts_give_the_same_poses(model, seq):
    """A push that ends a segment starts the next one in the worker thread; the poses do not change."""
    on, off = Poser(model, steps=5, seed=4), Poser(model, steps=5, seed=4, prefetch=False)
    a, b = [], []
    for i in range(len(seq)):
        f = SensorFrame(seq.acc[i], seq.ori[i], seq.dist[i], seq.mask[i])
        a.append(on.push(f))
        b.append(off.push(f))
        ends = (i + 1) % 40 == 0  # tiny config: segments of 40 frames
        assert (on._st.pending is not None) == ends and off._st.pending is None
        if ends:
            on._st.pending.result()
            assert on._st.den_h is not None and on._st.ar  # the next segment's prefix is ready
    a, b = PoseSequence.from_poses(a), PoseSequence.from_poses(b)
    np.testing.assert_array_equal(a.local_rot, b.local_rot)
    np.testing.assert_array_equal(a.translation, b.translation)
    assert a.quality.segment_start.nonzero()[0].tolist() == list(range(0, len(seq), 40))
    # estimate continuing a pushed stream uses the prefetched start too
    on.reset(), off.reset()
    for p in (on, off):
        for i in range(40):
            p.push(SensorFrame(seq.acc[i], seq.ori[i], seq.dist[i], seq.mask[i]))
    assert on._st.pending is not None
    ea, eb = (p.estimate(seq.acc[40:100], seq.ori[40:100], seq.dist[40:100], seq.mask[40:100]) for p in (on, off))
    np.testing.assert_array_equal(ea.local_rot, eb.local_rot)
    # a start still queued when the next frame comes (back to back) is cancelled and run in place
    import threading

    gate = threading.Event()
    on.reset(), off.reset()
    for i in range(40):
        f = SensorFrame(seq.acc[i], seq.ori[i], seq.dist[i], seq.mask[i])
        if i == 39:
            on._worker.submit(gate.wait)  # keeps the worker busy
        on.push(f), off.push(f)
    queued = on._st.pending
    f = SensorFrame(seq.acc[40], seq.ori[40], seq.dist[40], seq.mask[40])
    np.testing.assert_array_equal(on.push(f).local_rot, off.push(f).local_rot)
    assert queued.cancelled() and on._st.pending is None
    gate.set()
    # a reset with a start still pending begins a fresh stream
    on.reset()
    np.testing.assert_array_equal(on.push(SensorFrame(seq.acc[0], seq.ori[0], seq.dist[0], seq.mask[0])).local_rot,
                                  a.local_rot[0])


def test_manifest_guidance_defaults_are_read(tmp_path):
    """The DDIM fraction, prior std, t_start and orientation noise come from the model's manifest when not
    given; ``ori_noise='off'`` turns the orientation guidance off."""
    import json
    import shutil

    from conftest import ROOT

    src = ROOT / "udp_edge" / "models" / "default"
    dst = tmp_path / "m"
    shutil.copytree(src, dst)
    man = json.loads((dst / "manifest.json").read_text())
    assert man["guidance"]["ori_noise"] == 3.0 and man["guidance"]["ori_prior_deg"] == 10.0  # the packaged defaults
    del man["guidance"]["ori_noise"], man["guidance"]["ori_prior_deg"]
    man["guidance"].update(ddim_fraction=0.7, prior_std=0.08, t_start=30, uwb_noise="clean")
    (dst / "manifest.json").write_text(json.dumps(man))
    p = Poser.load(dst)
    assert (p.guidance, p.prior_std, p.guidance_start, p.uwb_noise) == (0.7, 0.08, 30, "clean")
    q = Poser.load(dst, guidance=0.3, prior_std=0.02)
    assert (q.guidance, q.prior_std) == (0.3, 0.02)
    assert p.ori_noise is None  # no manifest default: distances only
    assert p.ori_prior == pytest.approx(np.radians(10.0))
    man["guidance"].update(ori_noise=[2.0, 2.0, 3.0, 3.0, 1.5, 2.5], ori_prior_deg=6.0)
    (dst / "manifest.json").write_text(json.dumps(man))
    r = Poser.load(dst)
    np.testing.assert_allclose(np.degrees(r.ori_noise), man["guidance"]["ori_noise"])
    assert r.ori_prior == pytest.approx(np.radians(6.0)) and Poser.load(dst, ori_prior_deg=4.0).ori_prior == pytest.approx(np.radians(4.0))
    with pytest.raises(ValueError, match="ori_prior_deg: expected degrees > 0, got 0"):
        Poser.load(dst, ori_prior_deg=0)
    assert r._fused is r.model.fused_sampler(r.timesteps, r.guidance_start, "map")
    np.testing.assert_allclose(np.degrees(Poser.load(dst, ori_noise=4.0).ori_noise), 4.0)
    off = Poser.load(dst, ori_noise="off")
    assert off.ori_noise is None and off._fused is off.model.fused_sampler(off.timesteps, off.guidance_start)


def test_ddpm_guidance_pulls_toward_the_distances():
    """The ancestral sampler's λ-guidance shifts each step's mean: the guided poses fit the measured distances
    better than the unguided ones (same seed, same noise; the output refinement off, which would pull both)."""
    from udp_edge import SAMPLE_MOTION, load_motion
    from udp_edge.metrics import uwb_residual_cm
    from udp_edge.synthesis import synthesize

    s = synthesize(load_motion(SAMPLE_MOTION).slice(0, 30), noise=None)
    res = {}
    for g in (None, 0.0):
        p = Poser.load(sampler="ddpm", steps=50, guidance=g, uwb_noise="clean", refine_iters=0)
        out = p.estimate(s.acc, s.ori, s.dist, s.mask)
        res[g] = uwb_residual_cm(out.sensors, s.dist, s.mask)
    assert res[None] < 0.8 * res[0.0], res


@pytest.fixture(scope="module")
def sample_walk():
    from udp_edge.demo import SAMPLE_MOTION
    from udp_edge.motion import load_motion

    return synthesize(load_motion(SAMPLE_MOTION), noise=None, seed=0)


def test_segments_continue_from_their_history_without_a_translation_jump(sample_walk):
    """The packaged model on the sample walk (10 s, segments of 120 frames): at each segment start with
    history the body moves like it did just before; on main before the seam correction it jumped 5-17 cm
    in one frame there, while no other frame moved more than 3.8 cm."""
    s = sample_walk
    p = Poser.load(None, seed=0)
    out = p.estimate(s.acc, s.ori, s.dist, s.mask)
    step = np.linalg.norm(np.diff(out.translation, axis=0), axis=1)  # step[i-1]: frame i-1 -> i
    starts = np.zeros(len(step), bool)
    starts[np.arange(p.N, len(out), p.N) - 1] = True
    assert starts.sum() == 4
    assert step[starts].max() <= 0.03
    assert step[starts].max() <= 1.5 * np.percentile(step[~starts], 99)
    # the velocity carries across: the step into a segment start equals the step before it (x, z chained)
    d = np.diff(out.translation, axis=0)
    i = np.nonzero(starts)[0]
    np.testing.assert_allclose(d[i][:, [0, 2]], d[i - 1][:, [0, 2]], atol=1e-6)
    # streaming gives the same translations
    p.reset()
    pushed = push_all(p, s)
    assert np.abs(pushed.translation - out.translation).max() <= 1e-4


def test_history_translations_are_relative_to_the_last_history_frame(sample_walk, monkeypatch):
    """As in training (export.data: origin = the last history frame's x, z): the denoiser's history prefix
    gets x, z relative to the last history frame and absolute y, whatever distance the body has walked."""
    s = sample_walk
    p = Poser.load(None, seed=0, prefetch=False)
    seen = []
    run_prefix = p.model.run_prefix

    def spy(t, history, ar):
        seen.append((np.array(history), np.array(ar)))
        return run_prefix(t, history, ar)

    monkeypatch.setattr(p.model, "run_prefix", spy)
    out = p.estimate(s.acc, s.ori, s.dist, s.mask)
    assert len(seen) == 5 and not seen[0][1].any() and all(a.all() for _, a in seen[1:])
    np.testing.assert_array_equal(seen[0][0], 0.0)  # no history: zeros
    for k, (hist, _) in enumerate(seen[1:], start=1):
        start = k * p.N
        world = out.translation[start - p.H:start]  # the outputs that are this segment's history
        np.testing.assert_allclose(hist[0, :, 144:147], (world - world[-1] * [1, 0, 1]).astype(np.float32), atol=1e-5)
        assert np.abs(hist[0, -1, [144, 146]]).max() <= 1e-6
    assert np.linalg.norm(out.translation[-1, [0, 2]]) > 1.0  # the walk goes far enough to tell


@pytest.fixture(scope="module")
def int8_estimator_model(tiny_run, tmp_path_factory):
    """The tiny model exported with the 8-bit one-frame Rotation Estimator (below the size that gets it)."""
    from export.onnx import export_model

    d = tmp_path_factory.mktemp("int8_re")
    export_model(tiny_run["model"], d, {"test": True}, estimator_int8_min_bytes=0, ori_noise=None)
    return OrtModel.load(d, threads=1)


def test_estimator_rewarm_spread_over_frames_equals_the_rewarm_at_the_segment_start(int8_estimator_model, seq,
                                                                                      monkeypatch):
    """The 8-bit one-frame estimator re-warms for the next segment over its history frames as they come
    (_advance_warm), in pushes and in chunks that cut through the history windows; done all at once at the
    segment start instead, the poses are the same."""
    import udp_edge.poser as poser_mod

    m, s = int8_estimator_model, seq
    assert m.estimator_per_frame
    spread = Poser(m, seed=0, prefetch=False)
    a = push_all(spread, s)
    spread.reset()
    chunks = PoseSequence.concat([spread.estimate(s.acc[i:i + 25], s.ori[i:i + 25], s.dist[i:i + 25], s.mask[i:i + 25])
                                  for i in range(0, len(s), 25)])
    calls = []
    monkeypatch.setattr(poser_mod, "_advance_warm", lambda *a_: calls.append(1))
    whole = Poser(m, seed=0, prefetch=False)
    b = push_all(whole, s)
    assert calls  # the spread re-warm was switched off
    assert len(a) == len(b) == len(chunks) == len(s)
    np.testing.assert_allclose(a.local_rot, b.local_rot, atol=1e-5)
    np.testing.assert_allclose(a.translation, b.translation, atol=1e-5)
    np.testing.assert_allclose(chunks.local_rot, b.local_rot, atol=1e-5)
    np.testing.assert_allclose(chunks.translation, b.translation, atol=1e-5)


def test_orientation_guidance_weighs_the_pairs_by_the_uwb_noise_it_is_told(model, seq):
    """With ori_noise the MAP step weighs each pair by the UWB error expected: the UIP table gives other
    poses than clean pairs, and clean inputs pulled with small ori_noise meet the tag orientations."""
    from udp_edge.metrics import segment_orientation_deg

    n = 60
    args = (seq.acc[:n], seq.ori[:n], seq.dist[:n], seq.mask[:n])
    clean = Poser(model, steps=5, seed=2, ori_noise=2.0, uwb_noise="clean").estimate(*args)
    uip = Poser(model, steps=5, seed=2, ori_noise=2.0, uwb_noise="uip").estimate(*args)
    loose = Poser(model, steps=5, seed=2, ori_noise=60.0, uwb_noise="uip").estimate(*args)
    assert np.abs(clean.local_rot - uip.local_rot).max() > 1e-3
    assert segment_orientation_deg(uip.local_rot, seq.ori[:n]) < segment_orientation_deg(loose.local_rot, seq.ori[:n])


def test_load_passes_its_settings_and_table_checks(tmp_path, seq):
    p = Poser.load(None, guidance_start=7, seed=0)
    assert p.guidance_start == 7 and p.fps == 60.0
    est = p.estimate(seq.acc[:10], seq.ori[:10], seq.dist[:10], seq.mask[:10])
    np.testing.assert_allclose(np.diff(est.timestamp), 1 / 60)
    table = np.full((6, 6), 0.05)
    np.fill_diagonal(table, 0.0)  # a tag's distance to itself has no error
    Poser.load(None, uwb_noise=table)
    with pytest.raises(ValueError, match=r"uwb_noise: expected a \(6, 6\) array of per-pair std >= 0 in m, got shape \(6, 5\)"):
        Poser.load(None, uwb_noise=np.full((6, 5), 0.05))
    bad = table.copy()
    bad[0, 1] = -0.1
    with pytest.raises(ValueError, match=r"uwb_noise: expected a \(6, 6\) array"):
        Poser.load(None, uwb_noise=bad)


def test_a_pair_given_in_one_direction_counts_in_both(model, seq):
    """An app that fills only the upper triangle of ``dist`` (NaN below) or masks one direction: the same
    poses as the full symmetric matrix, through push, estimate and push_many (the layout takes a pair only
    when both directions are valid, so such a matrix lost every distance)."""
    from udp_edge import PoseModel

    T = 40
    upper = seq.dist[:T].copy()
    upper[:, np.tril_indices(6, -1)[0], np.tril_indices(6, -1)[1]] = np.nan
    lower_mask = np.broadcast_to(np.tril(np.ones((6, 6), bool), -1), (T, 6, 6))
    full = Poser(model).estimate(seq.acc[:T], seq.ori[:T], seq.dist[:T])
    for dist, mask in ((upper, None), (seq.dist[:T], lower_mask)):
        est = Poser(model).estimate(seq.acc[:T], seq.ori[:T], dist, mask)
        np.testing.assert_array_equal(est.joints, full.joints)
        assert (est.quality.pairs_valid == 15).all() and not est.quality.layout_completed.any()
        p = Poser(model)
        pushed = [p.push(SensorFrame(seq.acc[i], seq.ori[i], dist[i], None if mask is None else mask[i], i / 60)) for i in range(T)]
        np.testing.assert_allclose(np.stack([x.joints for x in pushed]), full.joints, atol=1e-6)
    pm = PoseModel(Poser(model))
    a, b = pm.create_stream(seed=0), pm.create_stream(seed=0)
    for i in range(T):
        pa, pb = pm.push_many([a, b], [SensorFrame(seq.acc[i], seq.ori[i], seq.dist[i], None, i / 60),
                                       SensorFrame(seq.acc[i], seq.ori[i], upper[i], None, i / 60)])
        np.testing.assert_array_equal(pa.joints, pb.joints)

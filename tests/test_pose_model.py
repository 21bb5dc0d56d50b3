"""One model, several people: streams from PoseModel.create_stream, advanced together by push_many, give each
person the poses a Poser of their own gives."""
import dataclasses

import numpy as np
import pytest

from udp_edge import Poser, SensorFrame
from udp_edge.pose_model import PoseModel
from udp_edge.procedural import generate
from udp_edge.synthesis import synthesize


@pytest.fixture(scope="module")
def people():
    kinds = ["walk", "mix", "squat", "arms"]
    return [synthesize(generate(k, seconds=2.0, seed=i), noise="uip", seed=i) for i, k in enumerate(kinds)]


def _frame(s, i, t=None):
    return SensorFrame(s.acc[i], s.ori[i], s.dist[i], s.mask[i], t)


@pytest.mark.parametrize("smoothing", [None, "gaussian"])
def test_push_many_equals_separate_streams(tiny_run, people, smoothing):
    """4 people over 100 frames (segments of 40 in the tiny config): one gets a timestamp gap (re-primed,
    so out of step with the others), one skips ticks; every pose equals that person's own Poser's."""
    model = PoseModel.load(tiny_run["model_dir"], steps=5, smoothing=smoothing)
    streams = [model.create_stream(seed=10 + k) for k in range(4)]
    alone = [Poser.load(tiny_run["model_dir"], steps=5, smoothing=smoothing, seed=10 + k) for k in range(4)]
    T = 100
    got = [[] for _ in range(4)]
    want = [[] for _ in range(4)]
    for i in range(T):
        frames = []
        for k, s in enumerate(people):
            t = i / 60 + (1.0 if k == 1 and i >= 50 else 0.0)  # person 1: a 1 s gap at frame 50
            f = None if (k == 2 and i % 7 == 3) else _frame(s, i, t)  # person 2: no frame every 7th tick
            frames.append(f)
        poses = model.push_many(streams, frames)
        for k, f in enumerate(frames):
            if f is None:
                assert poses[k] is None
                continue
            w = alone[k].push(f)
            assert (poses[k] is None) == (w is None)
            if w is not None:
                got[k].append(poses[k])
                want[k].append(w)
    for k in range(4):
        assert len(got[k]) == len(want[k]) > 60
        for a, b in zip(got[k], want[k]):
            assert a.frame == b.frame and a.timestamp == b.timestamp
            assert np.abs(a.joints - b.joints).max() <= 1e-4 and np.abs(a.local_rot - b.local_rot).max() <= 1e-4
            assert a.quality == b.quality
    assert any(p.quality.reprimed for p in got[1])


def test_streams_share_the_model_and_keep_their_own_state(tiny_run, people):
    model = PoseModel.load(tiny_run["model_dir"])
    a, b = model.create_stream(seed=0), model.create_stream(seed=0, scale=1.1)
    assert a.model is b.model is model.ort and a._st is not b._st
    np.testing.assert_allclose(b.skeleton.offsets, a.skeleton.offsets * 1.1)
    pa = a.push(_frame(people[0], 0))
    pb = b.push(_frame(people[0], 0))
    assert pa.frame == pb.frame == 0 and not np.allclose(pa.joints, pb.joints)  # a bigger body
    # a stream pushed alone and then with others goes on where it was
    a2 = model.create_stream(seed=0)
    ref = [a2.push(_frame(people[0], i)) for i in range(4)][1:]
    mixed = [model.push_many([a, b], [_frame(people[0], i), _frame(people[0], i)])[0] for i in range(1, 4)]
    assert [p.frame for p in mixed] == [1, 2, 3]
    for x, y in zip(mixed, ref):
        assert np.abs(x.joints - y.joints).max() <= 1e-4


def test_push_many_errors(tiny_run, people):
    m1, m2 = PoseModel.load(tiny_run["model_dir"]), PoseModel.load(tiny_run["model_dir"])
    s1, s2 = m1.create_stream(), m2.create_stream()
    with pytest.raises(ValueError, match="every stream must come from this model's create_stream"):
        m1.push_many([s1, s2], [_frame(people[0], 0)] * 2)
    with pytest.raises(ValueError, match="2 streams but 1 frames"):
        m1.push_many([s1, m1.create_stream()], [_frame(people[0], 0)])


def test_push_many_with_bad_readings_and_orientation_guidance_equals_separate_streams(tiny_run, people):
    """The batched per-frame path (_inputs_frames) gates readings and hands each stream its own measured
    orientations: with a missing acceleration in one person's frames, an impossible orientation in
    another's, orientation-aware guidance and the output refinement, every pose is that person's own Poser's."""
    model = PoseModel.load(tiny_run["model_dir"], steps=5, ori_noise=3.0, refine_iters=2)
    streams = [model.create_stream(seed=k) for k in range(3)]
    alone = [Poser.load(tiny_run["model_dir"], steps=5, ori_noise=3.0, refine_iters=2, seed=k) for k in range(3)]
    assert streams[0].refine_iters == 2  # the output refinement, batched over the streams
    rejected = []
    for i in range(50):
        frames = [_frame(s, i) for s in people[:3]]
        if i % 5 == 2:
            frames[0].acc[3] = np.nan  # a missing acceleration: the tag is held
            frames[1].ori[2] = 2.0 * np.eye(3)  # no rotation: rejected and held
        poses = model.push_many(streams, frames)
        for k, f in enumerate(frames):
            w = alone[k].push(f)
            # float32 products at batch 3 vs 1 through the MAP step's solve: 1.2e-4 seen once on CI's freshly
            # trained tiny model (its weights differ by run), 1e-4 passing the run before
            assert np.abs(poses[k].local_rot - w.local_rot).max() <= 5e-4, (i, k)
            qa, qb = poses[k].quality, w.quality  # float32 products at batch 3 vs 1: residuals within 1e-5
            assert abs(qa.uwb_residual_m - qb.uwb_residual_m) <= 1e-5
            assert dataclasses.replace(qa, uwb_residual_m=0.0) == dataclasses.replace(qb, uwb_residual_m=0.0)
        rejected.append(poses[1].quality.rejected_readings)
    assert [i for i, r in enumerate(rejected) if r] == list(range(2, 50, 5))  # counted where it was bad

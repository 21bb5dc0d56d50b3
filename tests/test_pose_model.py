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



@pytest.fixture(scope="module")
def int8_estimator_dir(tiny_run, tmp_path_factory):
    """The tiny model with the 8-bit one-frame Rotation Estimator, whose re-warm is spread over the frames."""
    from export.onnx import export_model

    d = tmp_path_factory.mktemp("int8_re")
    export_model(tiny_run["model"], d, {"test": True}, estimator_int8_min_bytes=0, ori_noise=None)
    return d


@pytest.mark.parametrize("which", ["packaged", "int8_estimator"])
def test_streams_out_of_step_and_of_other_sizes_run_in_one_call_per_graph(which, monkeypatch, people, request):
    """Streams whose segments start and re-warm on different ticks (one joins late, one skips ticks, one
    re-primes after a gap) and bodies of three sizes still run in one sampler call and one estimator call
    for the frame per tick (plus one for those re-warming the 8-bit estimator), and each person's poses are
    their own Poser's. On the packaged model (MAP sampler, refinement graph) and on one whose estimator
    re-warms frame by frame (_advance_warm)."""
    import udp_edge.model as model_mod

    model_dir = None if which == "packaged" else request.getfixturevalue("int8_estimator_dir")
    model = PoseModel.load(model_dir)
    assert model.ort.estimator_per_frame == (which == "int8_estimator")
    assert which != "packaged" or (model.ort.refiner is not None and model.create_stream()._map_sampler)
    scales = [1.0, 1.1, 1.0, 0.9]
    streams = [model.create_stream(seed=k, scale=v) for k, v in enumerate(scales)]
    alone = [Poser.load(model_dir, seed=k, scale=v) for k, v in enumerate(scales)]
    N = streams[0].N
    calls = []
    real = model_mod._run_frames

    def counted(session, feed, per_frame):
        calls.append("sampler" if "x_T" in feed else "estimator" if "feat" in feed else "other")
        return real(session, feed, per_frame)

    T = len(people[0].acc)
    starts, dj, dr, mixed_warm = [], [], [], False
    for i in range(int(2.4 * N)):
        frames = []
        for k, s in enumerate(people):
            t = i / 60 + (1.0 if k == 3 and i >= N + 7 else 0.0)  # person 3: a 1 s gap (re-primed)
            late = k == 0 and i < N // 3  # person 0 joins late
            frames.append(None if late or (k == 2 and i % 9 == 4) else _frame(s, i % T, t))
        in_window = {x._st.n for x, f in zip(streams, frames) if f is not None and x._st.n >= N - x.H}
        mixed_warm |= len(in_window) > 1
        calls.clear()
        monkeypatch.setattr(model_mod, "_run_frames", counted)
        poses = model.push_many(streams, frames)
        monkeypatch.setattr(model_mod, "_run_frames", real)
        assert calls.count("sampler") == 1 and 1 <= calls.count("estimator") <= 2, (i, calls)
        for k, f in enumerate(frames):
            if f is None:
                assert poses[k] is None
                continue
            w = alone[k].push(f)
            if w.quality.segment_start:
                starts.append((k, i))
            dj.append(np.abs(poses[k].joints - w.joints).max())
            dr.append(np.abs(poses[k].local_rot - w.local_rot).max())
            assert poses[k].frame == w.frame and poses[k].quality.segment_start == w.quality.segment_start
    # the packaged sampler's 8-bit LSTM products quantize each row's activations: a float32 rounding apart at
    # batch 4 and batch 1 (kernels of other shapes) now and then lands a value on the other side of a
    # quantization step, and from then on that person's poses sit ~1 mm from their lone Poser's (1.36 mm
    # the largest seen here; the median stays at float32 rounding). The tiny model's rows are bit-equal.
    tol = 3e-3 if which == "packaged" else 1e-4
    assert max(dj) <= tol and max(dr) <= 5 * tol and np.median(dj) <= 1e-6, (max(dj), max(dr), np.median(dj))
    if which == "int8_estimator":  # streams re-warmed on the same tick from different places in their windows
        assert mixed_warm
    # out of step: the segments started on many different ticks; the bigger body stands taller
    assert len({i for _, i in starts}) >= 6 and sorted(k for k, i in starts if i == 0) == [1, 2, 3]
    assert streams[1].skeleton.offsets[15, 1] > streams[2].skeleton.offsets[15, 1]
    # the segment starts were prefetched by the model's one worker thread, not a thread per person
    assert model._worker is not None and all(s._worker is None for s in streams)


def test_numpy_refinement_of_bodies_of_two_sizes_in_one_push_many(people):
    """Without the fused graphs (``fused=False``: the per-step loop and the numpy refinement) push_many refines
    a tick's poses together, each body through its own skeleton: two sizes, each pose its own Poser's."""
    kw = dict(fused=False, ori_noise=3.0, refine_iters=1)
    model = PoseModel.load(**kw)
    scales = [1.0, 1.12, 1.0]
    streams = [model.create_stream(seed=k, scale=v) for k, v in enumerate(scales)]
    alone = [Poser.load(seed=k, scale=v, **kw) for k, v in enumerate(scales)]
    assert streams[0]._refiner is None and streams[0].refine_iters == 1
    unit = Poser.load(seed=1, **kw)  # person 1 as a body of the model's own size
    for i in range(12):
        frames = [_frame(s, i, i / 60) for s in people[:3]]
        poses = model.push_many(streams, frames)
        for k, (p, f) in enumerate(zip(poses, frames)):
            w = alone[k].push(f)
            assert np.abs(p.joints - w.joints).max() <= 1e-6 and np.abs(p.local_rot - w.local_rot).max() <= 1e-6, (i, k)
        u = unit.push(frames[1])
    assert np.abs(poses[1].joints - u.joints).max() > 0.02  # the bigger body is posed as one


def test_one_model_shared_by_threads_gives_each_stream_its_own_poses(people):
    """The documented thread safety, exercised: four threads, each pushing its own stream of one shared model at
    once (the packaged model's sessions, each stream's segment starts on its own prefetch worker), give every
    stream exactly the poses it gets pushed alone."""
    import threading

    model = PoseModel.load()
    T = len(people[0].acc)

    def run(k, out):
        s = model.create_stream(seed=20 + k)
        out[k] = np.stack([s.push(_frame(people[k], i, i / 60)).joints for i in range(T)])

    alone = [None] * 4
    for k in range(4):
        run(k, alone)
    together = [None] * 4
    threads = [threading.Thread(target=run, args=(k, together)) for k in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    assert not any(t.is_alive() for t in threads)
    for k in range(4):
        np.testing.assert_array_equal(together[k], alone[k])

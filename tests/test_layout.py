import numpy as np
import pytest

from conftest import MOCAP
from udp_edge.layout import (LayoutState, classical_mds, layout_error_up_to_rigid, normalize_layout, spatial_layout)
from udp_edge.motion import load_motion
from udp_edge.procedural import generate
from udp_edge.synthesis import pairwise_distances, synthesize


@pytest.fixture(scope="module")
def seq():
    return synthesize(generate("mix", seconds=10, seed=4))


def test_noise_free_layout_reconstructs_sensor_positions(seq):
    r = spatial_layout(seq.dist, seq.mask)
    assert layout_error_up_to_rigid(r.resolved, seq.positions).max() < 1e-6
    assert r.valid.all() and not r.completed.any()
    real = synthesize(load_motion(MOCAP / "atelier_cmu_daz/13/13_31.bvh.xz").slice(0, 600))
    assert layout_error_up_to_rigid(spatial_layout(real.dist).resolved, real.positions).max() < 1e-6


def test_canonical_frame(seq):
    X, ok = normalize_layout(classical_mds(seq.dist))
    assert ok.all()
    np.testing.assert_allclose(X[:, 5], 0.0, atol=1e-9)  # root at origin
    np.testing.assert_allclose(X[:, 4, [0, 2]], 0.0, atol=1e-9)  # head on +y
    assert np.all(X[:, 4, 1] > 0)
    np.testing.assert_allclose(X[:, 0, 2], 0.0, atol=1e-9)  # left wrist in XY plane, x > 0
    assert np.all(X[:, 0, 0] > 0)
    np.testing.assert_allclose(pairwise_distances(X), seq.dist, atol=1e-9)


def test_canonical_frame_is_a_rotation_also_with_the_head_straight_up_or_down():
    rng = np.random.default_rng(5)
    X = rng.normal(size=(300, 6, 3))
    X[:100, 4] = X[:100, 5] + [0.0, -0.7, 0.0]  # head exactly below the root
    X[100:200, 4] = X[100:200, 5] + [0.0, 0.5, 0.0]  # exactly above
    Y, ok = normalize_layout(X)
    assert ok.all()
    np.testing.assert_allclose(Y[:, 4, [0, 2]], 0.0, atol=1e-12)
    assert np.all(Y[:, 4, 1] > 0) and np.all(Y[:, 0, 0] > 0)
    np.testing.assert_allclose(Y[:, 0, 2], 0.0, atol=1e-12)
    # a proper rotation of the root-centred input: same Gram matrix, same handedness
    Xc = X - X[:, 5:6]
    np.testing.assert_allclose(Y @ np.swapaxes(Y, 1, 2), Xc @ np.swapaxes(Xc, 1, 2), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(Y[:, [0, 1, 2]]), np.linalg.det(Xc[:, [0, 1, 2]]), atol=1e-12)
    Z, bad = normalize_layout(np.zeros((1, 6, 3)))  # degenerate: flagged, finite
    assert not bad[0] and np.isfinite(Z).all()


def test_reflection_resolution_is_consistent_and_mirror_is_of_resolved(seq):
    r = spatial_layout(seq.dist)
    A = r.resolved - r.resolved.mean(-2, keepdims=True)
    B = seq.positions - seq.positions.mean(-2, keepdims=True)
    U, _, Vt = np.linalg.svd(np.swapaxes(A, -1, -2) @ B)
    det = np.linalg.det(U @ Vt)
    assert np.all(det > 0) or np.all(det < 0)  # one handedness for the whole sequence
    np.testing.assert_allclose(r.mirrored, r.resolved * [1, 1, -1])
    assert not np.allclose(r.mirrored, r.resolved)


def test_streaming_equals_batch(seq):
    full = spatial_layout(seq.dist, seq.mask)
    st = LayoutState.initial()
    out = []
    for t in range(0, len(seq), 7):
        r = spatial_layout(seq.dist[t : t + 7], seq.mask[t : t + 7], st)
        st = r.state
        out.append(r.resolved)
    np.testing.assert_allclose(np.concatenate(out), full.resolved, atol=1e-12)


def test_missing_nan_and_degenerate_distances_never_nan(seq):
    d = seq.dist.copy()
    mask = seq.mask.copy()
    d[10, 0, 1] = d[10, 1, 0] = np.nan  # NaN pair
    mask[20:25, 2, :] = mask[20:25, :, 2] = False  # a tag's pairs missing
    d[30] = 0.0  # all-zero matrix: degenerate
    d[31] = np.nan  # everything missing
    r = spatial_layout(d, mask)
    assert np.all(np.isfinite(r.resolved)) and np.all(np.isfinite(r.dist))
    assert r.completed[[10, 20, 24, 31]].all() and not r.completed[[9, 26]].any()
    assert not r.valid[30]
    np.testing.assert_allclose(r.resolved[30], r.resolved[29])  # held
    # completion with the pair's last valid value keeps the layout close to the truth
    assert layout_error_up_to_rigid(r.resolved[[10, 20]], seq.positions[[10, 20]]).max() < 0.05
    # before any valid value, pairs come from the rest-pose skeleton
    first = spatial_layout(np.full((1, 6, 6), np.nan))
    assert first.completed[0] and np.all(np.isfinite(first.resolved))


def test_noisy_distances_give_nearby_layout(seq):
    noisy = synthesize(generate("mix", seconds=10, seed=4), noise="uip", seed=2)
    r = spatial_layout(noisy.dist, noisy.mask)
    assert np.all(np.isfinite(r.resolved))
    assert np.median(layout_error_up_to_rigid(r.resolved, seq.positions)) < 0.25


def test_canonical_layouts_threads_equal_one_thread(seq):
    """Split over threads (long inputs only) gives exactly the single-thread layouts and validity."""
    from udp_edge.layout import canonical_layouts

    D = np.concatenate([seq.dist] * 4)[:2100]
    a, va = canonical_layouts(D, threads=1)
    b, vb = canonical_layouts(D, threads=2)
    c, vc = normalize_layout(classical_mds(D))
    np.testing.assert_array_equal(a, b), np.testing.assert_array_equal(va, vb)
    np.testing.assert_array_equal(a, c), np.testing.assert_array_equal(va, vc)


def test_layout_state_and_forward_fill_start_from_what_they_are_given():
    from udp_edge.layout import default_rest_distances, forward_fill

    rest = default_rest_distances() * 1.1
    st = LayoutState.initial(rest)
    np.testing.assert_array_equal(st.last_dist, rest)
    assert st.parity == 0 and st.started is False
    np.testing.assert_allclose(st.last_layout, normalize_layout(classical_mds(rest))[0])
    # a value missing at the first frame takes the initial, later ones the last valid (per column)
    v = np.array([[1.0, 2.0], [3.0, 4.0], [5.0, 6.0]])
    ok = np.array([[False, True], [True, False], [False, False]])
    np.testing.assert_array_equal(forward_fill(v, ok, np.array([9.0, 8.0])), [[9.0, 2.0], [3.0, 2.0], [3.0, 2.0]])


def test_reflections_are_tracked_causally_and_across_calls(seq):
    """Over a 10 s sequence eigh's sign makes some frames mirror images of their neighbours: every resolved
    frame is the one of itself and its mirror nearer the previous resolved frame, which the unresolved
    sequence is not; the first
    frame of a fresh stream is MDS's own (no flip); chunks of 7 frames carrying the state give exactly the
    whole sequence's result."""
    r = spatial_layout(seq.dist, seq.mask)
    norm, _ = normalize_layout(classical_mds(seq.dist))
    np.testing.assert_array_equal(r.resolved[0], norm[0])
    np.testing.assert_array_equal(r.mirrored, r.resolved * [1.0, 1.0, -1.0])
    flipped = np.abs(r.resolved - norm).max((-1, -2)) > 1e-9
    assert 0 < flipped.sum() < len(flipped)  # both parities occur
    # each frame is the one of {itself, its mirror} nearer its resolved predecessor
    M = np.array([1.0, 1.0, -1.0])
    same = np.linalg.norm(r.resolved[1:] - r.resolved[:-1], axis=-1).sum(-1)
    mirror = np.linalg.norm(r.resolved[1:] - r.resolved[:-1] * M, axis=-1).sum(-1)
    assert np.all(same <= mirror + 1e-12)
    assert np.any(np.linalg.norm(norm[1:] - norm[:-1], axis=-1).sum(-1) > np.linalg.norm(norm[1:] - norm[:-1] * M, axis=-1).sum(-1))
    st, parts = None, []
    for i in range(0, len(seq.dist), 7):
        part = spatial_layout(seq.dist[i : i + 7], seq.mask[i : i + 7], st)
        st = part.state
        parts.append(part.resolved)
    np.testing.assert_array_equal(np.concatenate(parts), r.resolved)


def test_pairs_are_symmetric_and_impossible_ones_are_missing():
    """A pair counts only when both directions are valid; the two directions are averaged; a negative
    distance is missing like NaN (the previous value holds, the frame is marked completed)."""
    from udp_edge.layout import default_rest_distances

    rest = default_rest_distances()
    d = np.repeat(rest[None], 4, 0).copy()
    d[1, 0, 1], d[1, 1, 0] = rest[0, 1] + 0.02, rest[0, 1] + 0.04  # asymmetric: the mean
    mask = np.ones((4, 6, 6), bool)
    mask[2, 0, 2] = False  # one direction masked: the pair is unusable
    d[3, 1, 3] = d[3, 3, 1] = -0.5  # impossible
    r = spatial_layout(d, mask)
    assert r.dist[1, 0, 1] == pytest.approx(rest[0, 1] + 0.03) and r.dist[1, 1, 0] == pytest.approx(rest[0, 1] + 0.03)
    assert r.dist[2, 0, 2] == pytest.approx(rest[0, 2]) and r.dist[2, 2, 0] == pytest.approx(rest[0, 2])
    assert r.dist[3, 1, 3] == pytest.approx(rest[1, 3])
    assert r.completed.tolist() == [False, False, True, True]
    # an empty chunk leaves the state as it was
    st = r.state
    empty = spatial_layout(np.zeros((0, 6, 6)), np.zeros((0, 6, 6), bool), st)
    assert empty.state is st and empty.resolved.shape == (0, 6, 3)


def test_normalize_and_rigid_error_per_frame_in_a_batch(seq):
    """One bad frame (NaN, or the head on the root) is invalid alone and comes out as zeros, not NaN;
    the rigid-motion error is per frame."""
    X = classical_mds(seq.dist[:5]).copy()
    X[2, 0] = np.nan
    X[3, 4] = X[3, 5]  # head on the root
    out, valid = normalize_layout(X)
    assert valid.tolist() == [True, True, False, False, True]
    assert np.isfinite(out).all() and np.all(out[2][~np.isfinite(X[2])] == 0)
    A = seq.positions[:5]
    B = A.copy()
    B[1, 2] += [0.0, 0.03, 0.0]
    err = layout_error_up_to_rigid(A, B)
    assert err.shape == (5,) and err[0] == pytest.approx(0, abs=1e-9) and 0.01 < err[1] < 0.03
    np.testing.assert_allclose(err, [float(layout_error_up_to_rigid(A[i], B[i])) for i in range(5)])


def test_one_frame_of_many_streams_equals_each_stream_alone(seq):
    """spatial_layout_frames (push_many's batched layout) = spatial_layout per stream, bit for bit, over
    frames with missing pairs, a fresh and carried states, and both parities."""
    from udp_edge.layout import spatial_layout_frames

    rng = np.random.default_rng(21)
    B = 5
    offs = [0, 37, 120, 250, 400]
    states = [None] * B
    for t in range(60):
        d = np.stack([seq.dist[o + t] for o in offs])
        m = np.stack([seq.mask[o + t] for o in offs])
        if t % 7 == 3:
            k = rng.integers(B)
            m[k, 1, 4] = m[k, 4, 1] = False
            d[(k + 1) % B, 0, 2] = np.nan
        many = spatial_layout_frames(d, m, states)
        for b in range(B):
            one = spatial_layout(d[b : b + 1], m[b : b + 1], states[b])
            for f in ("resolved", "mirrored", "valid", "completed", "dist"):
                np.testing.assert_array_equal(getattr(many[b], f), getattr(one, f), err_msg=f)
            np.testing.assert_array_equal(many[b].state.last_layout, one.state.last_layout)
            assert many[b].state.parity == one.state.parity and many[b].state.started
        states = [r.state for r in many]

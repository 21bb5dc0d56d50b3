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

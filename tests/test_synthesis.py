import numpy as np
import pytest

from udp_edge.placement import DEFAULT_PLACEMENT
from udp_edge.procedural import generate
from udp_edge.synthesis import UIP_UWB_STD, NoiseModel, finite_difference_acc, pairwise_distances, synthesize


@pytest.fixture(scope="module")
def motion():
    return generate("mix", seconds=8.0, seed=11)


def test_clean_synthesis_matches_fk(motion):
    s = synthesize(motion)
    T = len(motion)
    assert s.acc.shape == (T, 6, 3) and s.ori.shape == (T, 6, 3, 3) and s.dist.shape == (T, 6, 6)
    g, j = motion.fk()
    pos = DEFAULT_PLACEMENT.sensor_positions(g, j)
    expected = np.linalg.norm(pos[:, :, None] - pos[:, None], axis=-1)
    np.testing.assert_allclose(s.dist, expected, atol=1e-12)
    np.testing.assert_allclose(s.dist, np.swapaxes(s.dist, 1, 2))
    assert np.all(np.diagonal(s.dist, axis1=1, axis2=2) == 0)
    assert s.mask.sum() == T * 30 and not s.mask[:, range(6), range(6)].any()
    np.testing.assert_allclose(s.ori, g[:, [18, 19, 4, 5, 15, 0]])


def test_reference_acceleration_formula():
    T = 20
    t = np.arange(T) / 60.0
    p = np.zeros((T, 1, 3))
    p[:, 0, 0] = 0.5 * 3.0 * t**2  # constant 3 m/s²
    a = finite_difference_acc(p)
    assert np.all(a[[0, -1]] == 0)
    np.testing.assert_allclose(a[1:-1, 0, 0], 3.0, rtol=1e-9)
    # ±4-frame formula inside, ±1 near the ends (spec §2.1)
    q = np.random.default_rng(0).normal(size=(T, 3))
    a = finite_difference_acc(q)
    np.testing.assert_allclose(a[6], (q[2] + q[10] - 2 * q[6]) * 3600 / 16)
    np.testing.assert_allclose(a[2], (q[1] + q[3] - 2 * q[2]) * 3600)


def test_uip_preset_per_pair_std_matches_table(motion):
    clean = synthesize(motion)
    noisy = synthesize(motion, noise="uip", seed=3)
    err = noisy.dist - clean.dist
    iu = np.triu_indices(6, 1)
    std = err[:, iu[0], iu[1]].std(0)
    np.testing.assert_allclose(std, UIP_UWB_STD[iu], rtol=0.10)
    np.testing.assert_allclose(noisy.dist, np.swapaxes(noisy.dist, 1, 2))
    half = synthesize(motion, noise=0.5, seed=3)
    np.testing.assert_allclose((half.dist - clean.dist)[:, iu[0], iu[1]].std(0), 0.5 * UIP_UWB_STD[iu], rtol=0.10)


def test_deterministic_for_seed(motion):
    a = synthesize(motion, noise="realistic", seed=5)
    b = synthesize(motion, noise="realistic", seed=5)
    c = synthesize(motion, noise="realistic", seed=6)
    np.testing.assert_array_equal(np.nan_to_num(a.dist), np.nan_to_num(b.dist))
    np.testing.assert_array_equal(np.nan_to_num(a.acc), np.nan_to_num(b.acc))
    assert not np.array_equal(np.nan_to_num(a.dist), np.nan_to_num(c.dist))


def test_hold_dropouts_and_nlos_are_reflected_in_masks(motion):
    nm = NoiseModel(uwb_hold=3, pair_dropout=0.1, tag_dropout=0.05, nlos_prob=0.2, nlos_mean_m=0.5)
    s = synthesize(motion, noise=nm, seed=1)
    valid = s.mask
    # masked pairs are NaN, valid ones finite and never negative
    assert np.all(np.isnan(s.dist[~valid & ~np.eye(6, dtype=bool)]))
    assert np.all(np.isfinite(s.dist[valid])) and np.all(s.dist[valid] >= 0)
    assert 0.05 < 1 - valid[:, 0, 1].mean() < 0.35
    # 20 Hz sample-and-hold: frames 3k, 3k+1, 3k+2 share a value
    d = np.nan_to_num(s.dist[:, 2, 5])
    assert np.all(d[0::3][: len(d[1::3])] == d[1::3])
    # a missing tag loses its IMU sample and all its pairs
    t, k = np.argwhere(~s.tag_valid)[0]
    assert np.all(np.isnan(s.acc[t, k])) and not s.mask[t, k].any()
    # NLOS errors are positive outliers
    clean = synthesize(motion)
    e = (s.dist - clean.dist)[valid]
    assert np.percentile(e, 99) > 0.5 and np.mean(e) > 0.05


def test_orientation_noise_and_bias():
    m = generate("walk", seconds=4.0, seed=2)
    clean = synthesize(m)
    s = synthesize(m, noise=NoiseModel(ori_bias_std=0.1), seed=0)
    rel = np.swapaxes(clean.ori, -1, -2) @ s.ori  # constant bias per sensor
    np.testing.assert_allclose(rel, np.broadcast_to(rel[:1], rel.shape), atol=1e-9)
    with pytest.raises(ValueError, match="noise preset 'loud'"):
        synthesize(m, noise="loud")


def test_pairwise_distances_batched():
    p = np.random.default_rng(0).normal(size=(2, 3, 6, 3))
    d = pairwise_distances(p)
    assert d.shape == (2, 3, 6, 6)
    assert d[1, 2, 0, 4] == pytest.approx(np.linalg.norm(p[1, 2, 0] - p[1, 2, 4]))

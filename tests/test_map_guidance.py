"""The orientation-aware MAP step (udp_edge.map_guidance, numpy reference): its Jacobian against finite
differences, and a few steps bringing a perturbed pose onto the measured distances and orientations."""
import numpy as np
import pytest

from udp_edge.features import motion_to_vector, vector_to_motion
from udp_edge.map_guidance import ANCESTORS, combined_prior, inverse_right_jacobian, jacobian, map_step, refine, residuals
from udp_edge.procedural import generate
from udp_edge.rotations import angle_between_rotations, axis_angle_to_matrix, matrix_to_axis_angle
from udp_edge.synthesis import synthesize


@pytest.fixture(scope="module")
def case():
    m = generate("mix", seconds=2, seed=5)
    s = synthesize(m, noise=None)
    t = [10, 70, 100]
    return m.local_rot[t], m.root_pos[t], s.dist[t], s.mask[t], s.ori[t]


def test_inverse_right_jacobian():
    rng = np.random.default_rng(0)
    r = rng.normal(size=(20, 3)) * 0.8
    psi = rng.normal(size=(20, 3)) * 1e-6
    exact = matrix_to_axis_angle(axis_angle_to_matrix(r) @ axis_angle_to_matrix(psi))
    np.testing.assert_allclose(exact - r, np.einsum("nij,nj->ni", inverse_right_jacobian(r), psi), atol=1e-11)
    np.testing.assert_allclose(inverse_right_jacobian(np.zeros(3)), np.eye(3))


def test_jacobian_matches_finite_differences(case):
    """Every one of the 72 columns, with measurements off the pose (10° orientation errors, 3 cm distances)
    and one masked pair and one missing tag (their rows are zero)."""
    local, trans, dist, mask, ori = (x[0] for x in case)
    rng = np.random.default_rng(1)
    ori = ori @ axis_angle_to_matrix(rng.normal(0, np.deg2rad(10) / np.sqrt(3), (6, 3)))
    dist = dist + 0.03 * rng.normal(size=(6, 6))
    dist = 0.5 * (dist + dist.T)
    mask = mask.copy()
    mask[0, 3] = mask[3, 0] = False
    ori[4] = np.nan
    r, J = jacobian(local, trans, dist, mask, ori)
    eps = 1e-6
    for c in range(72):
        k, b = divmod(c, 3)
        d = np.zeros(3)
        d[b] = eps
        rows = []
        for sgn in (1, -1):
            L = local.copy()
            L[k] = L[k] @ axis_angle_to_matrix(sgn * d)
            rd, ro, _ = residuals(L, trans, dist, mask, ori)
            rows.append(np.concatenate([rd, ro.reshape(18)]))
        np.testing.assert_allclose((rows[0] - rows[1]) / (2 * eps), J[:, c], atol=2e-6, err_msg=f"column {c}")
    assert np.all(J[2] == 0) and np.all(J[15 + 12 : 15 + 15] == 0)  # pair (0, 3) is row 2; tag 4's rows


def test_steps_bring_a_perturbed_pose_onto_the_measurements(case):
    """Clean measurements, the pose perturbed by 12° per joint: three steps with σ_o = 1°, σ_d = 1 cm leave
    the six segment orientations within 2° of the tags' and the distances within 1 cm (batched over frames)."""
    local, trans, dist, mask, ori = case
    rng = np.random.default_rng(2)
    noisy = local @ axis_angle_to_matrix(rng.normal(0, np.deg2rad(12) / np.sqrt(3), local.shape[:2] + (3,)))
    x = motion_to_vector(noisy, trans)
    _, ro0, _ = residuals(noisy, trans, dist, mask, ori)
    assert np.degrees(np.linalg.norm(ro0, axis=-1)).mean() > 8
    for _ in range(3):
        x = map_step(x, dist, mask, ori, sigma_d=0.01, sigma_o=np.deg2rad(1.0), sigma_p=np.deg2rad(20))
    L, tr = vector_to_motion(x)
    np.testing.assert_array_equal(tr, trans)  # translation untouched
    rd, ro, _ = residuals(L, tr, dist, mask, ori)
    assert np.degrees(np.linalg.norm(ro, axis=-1)).max() < 2.0
    assert np.abs(rd).max() < 0.01
    # a missing tag constrains nothing: its segment keeps the perturbed orientation's error
    ori_missing = ori.copy()
    ori_missing[:, 0] = np.nan
    x2 = motion_to_vector(noisy, trans)
    for _ in range(3):
        x2 = map_step(x2, dist, mask, ori_missing, 0.01, np.deg2rad(1.0), np.deg2rad(20))
    _, ro2, _ = residuals(vector_to_motion(x2)[0], trans, dist, mask, ori)
    assert np.degrees(np.linalg.norm(ro2[:, 0], axis=-1)).max() > np.degrees(np.linalg.norm(ro[:, 0], axis=-1)).max()


def test_poser_with_orientation_guidance_agrees_with_the_tags():
    """The packaged model on the sample clip, clean tags: told to trust the orientations to 2°, the six
    segments end within a few degrees of the tags (without: ~20°), push and estimate still agree, and the
    per-step loop gives the fused graph's poses (within the 8-bit LSTM weights' quantization)."""
    from udp_edge import SAMPLE_MOTION, Poser, SensorFrame, load_motion
    from udp_edge.metrics import segment_orientation_deg

    m = load_motion(SAMPLE_MOTION).slice(0, 240)
    s = synthesize(m, noise=None)
    plain = Poser.load(uwb_noise="clean", ori_noise="off").estimate(s.acc, s.ori, s.dist, s.mask)
    p = Poser.load(uwb_noise="clean", ori_noise=2.0)
    assert p._fused is p.model.fused_sampler(p.timesteps, p.guidance_start, "map") is not None  # the fused MAP graph
    guided = p.estimate(s.acc, s.ori, s.dist, s.mask)
    e0, e1 = segment_orientation_deg(plain.local_rot, s.ori), segment_orientation_deg(guided.local_rot, s.ori)
    assert e1 < 5.0 and e1 < 0.4 * e0, (e0, e1)
    q = Poser.load(uwb_noise="clean", ori_noise=2.0)
    pushed = [q.push(SensorFrame(s.acc[i], s.ori[i], s.dist[i], s.mask[i], i / 60)) for i in range(60)]
    np.testing.assert_allclose(np.stack([x.joints for x in pushed]), guided.joints[:60], atol=1e-5)
    lp = Poser.load(uwb_noise="clean", ori_noise=2.0, fused=False)
    assert lp._fused is None  # load passes fused=False on
    loop = lp.estimate(s.acc, s.ori, s.dist, s.mask)
    err = np.linalg.norm(loop.joints - guided.joints, axis=-1)
    assert err.mean() <= 5e-3 and segment_orientation_deg(loop.local_rot, s.ori) < 5.0
    with pytest.raises(ValueError, match="ori_noise"):
        Poser.load(ori_noise=[1.0, 2.0])


def test_clean_tags_and_small_ori_noise_put_the_segments_on_the_tags():
    """The acceptance property on a validation take (CMU 12_02 walk, never trained on): clean tags, the
    Poser told to trust them to 1°: the six segments within 2° of the tags (distances only: ~15°)."""
    from conftest import MOCAP
    from udp_edge import Poser, load_motion
    from udp_edge.metrics import segment_orientation_deg
    from udp_edge.motion import index_fps

    path = MOCAP / "atelier_cmu_daz/12/12_02.bvh.xz"
    m = load_motion(path, source_fps=index_fps(path, MOCAP / "index.csv"))
    s = synthesize(m, noise=None)
    on = Poser.load(uwb_noise="clean", ori_noise=1.0).estimate(s.acc, s.ori, s.dist, s.mask)
    off = Poser.load(uwb_noise="clean", ori_noise="off").estimate(s.acc, s.ori, s.dist, s.mask)
    e_on, e_off = segment_orientation_deg(on.local_rot, s.ori), segment_orientation_deg(off.local_rot, s.ori)
    assert e_on <= 2.0 and e_off > 5 * e_on, (e_on, e_off)


def test_ddpm_guidance_uses_the_orientations_too():
    """The authors' sampler (DDPM, 50 steps) told to trust the tags' orientations to 2°: its x̂₀ gets the
    MAP step over distances and orientations (instead of λ-guidance's distance gradient), which puts the
    segments within a few degrees of clean tags (distances only: ~23°), as DDIM's does."""
    from udp_edge import SAMPLE_MOTION, Poser, load_motion
    from udp_edge.metrics import segment_orientation_deg

    m = load_motion(SAMPLE_MOTION).slice(0, 150)
    s = synthesize(m, noise=None)
    kw = dict(uwb_noise="clean", steps=50, sampler="ddpm")
    off = Poser.load(ori_noise="off", **kw).estimate(s.acc, s.ori, s.dist, s.mask)
    on = Poser.load(ori_noise=2.0, **kw).estimate(s.acc, s.ori, s.dist, s.mask)
    e_off, e_on = segment_orientation_deg(off.local_rot, s.ori), segment_orientation_deg(on.local_rot, s.ori)
    assert e_on < 8.0 and e_on < 0.4 * e_off, (e_off, e_on)


def _map_cost(L, trans, dist, mask, ori, L0, sd, so, sp):
    """The MAP objective refine minimises: weighted residuals plus the prior on the correction from L0."""
    rd, ro, _ = residuals(L, trans, dist, mask, ori)
    d = matrix_to_axis_angle(np.swapaxes(L0, -1, -2) @ L)
    return (rd**2).sum(-1) / sd**2 + (ro**2).sum((-1, -2)) / so**2 + (d**2).sum((-1, -2)) / sp**2


def test_refine_converges_to_the_map_pose_near_the_sample(case):
    """A pose 12° per joint off clean measurements: each iteration lowers the MAP objective (per frame), two
    put the segments within 0.5° of the tags on average and the distances within 1 cm, more change nothing (converged:
    the prior is on the total correction, so iterating does not walk away from the sample), joints no tag
    depends on are not moved, and 0 iterations return the input."""
    local, trans, dist, mask, ori = case
    rng = np.random.default_rng(3)
    noisy = local @ axis_angle_to_matrix(rng.normal(0, np.deg2rad(12) / np.sqrt(3), local.shape[:2] + (3,)))
    sd, so, sp = 0.005, np.deg2rad(1.0), np.deg2rad(10.0)
    costs = [_map_cost(noisy, trans, dist, mask, ori, noisy, sd, so, sp)]
    for k in (1, 2, 3):
        costs.append(_map_cost(refine(noisy, trans, dist, mask, ori, sd, so, sp, k), trans, dist, mask, ori, noisy, sd, so, sp))
    costs = np.array(costs)  # (4, frames)
    assert np.all(costs[1] < 0.1 * costs[0]) and np.all(costs[2] <= costs[1] * (1 + 1e-9)), costs
    L2 = refine(noisy, trans, dist, mask, ori, sd, so, sp, 2)
    rd, ro, _ = residuals(L2, trans, dist, mask, ori)
    deg = np.degrees(np.linalg.norm(ro, axis=-1))
    assert deg.mean() < 0.5 and deg.max() < 1.5 and np.abs(rd).max() < 0.01, deg  # the MAP pose: not exact
    L6 = refine(noisy, trans, dist, mask, ori, sd, so, sp, 6)
    assert np.degrees(np.linalg.norm(matrix_to_axis_angle(np.swapaxes(L6, -1, -2) @ refine(noisy, trans, dist, mask, ori, sd, so, sp, 8)), axis=-1)).max() < 0.02
    free = ~ANCESTORS[[18, 19, 4, 5, 15, 0]].any(0)  # toes, ankles, hands, wrists: no tag below them
    assert free.sum() >= 6
    np.testing.assert_array_equal(L6[:, free], noisy[:, free])
    np.testing.assert_array_equal(refine(noisy, trans, dist, mask, ori, sd, so, sp, 0), noisy)
    # the prior holds: with a tight one the pose barely moves
    moved = [np.degrees(np.linalg.norm(matrix_to_axis_angle(np.swapaxes(noisy, -1, -2) @ L), axis=-1)).max()
             for L in (refine(noisy, trans, dist, mask, ori, sd, so, np.deg2rad(0.1), 3), L6)]
    assert moved[0] < 0.2 * moved[1] and moved[1] > 10, moved


def test_poser_refines_its_output_and_nothing_else():
    """``refine_iters``: each emitted pose is map_guidance.refine of the pose sampled without it (the model's
    history is left as sampled, so the samples are the same), for push and estimate alike, in the model's
    graph as in numpy; the segments come 3× closer to the tags (clean, σ_o 2°: 3.4° → 1.0° on the sample
    clip). Frame by frame (``refine_temporal_deg='off'``) every pose is refined on its own; with the
    temporal prior (the default) frame after frame from the stream's previous correction."""
    from udp_edge import SAMPLE_MOTION, Poser, SensorFrame, load_motion
    from udp_edge.metrics import segment_orientation_deg

    m = load_motion(SAMPLE_MOTION).slice(0, 150)
    s = synthesize(m, noise=None)
    p0 = Poser.load(uwb_noise="clean", ori_noise=2.0, refine_iters=0)
    p2 = Poser.load(uwb_noise="clean", ori_noise=2.0, refine_iters=2, refine_temporal_deg="off")
    g = p2.model.manifest["guidance"]
    default = Poser.load(ori_noise=2.0)
    assert (default.refine_iters, np.degrees(default.refine_sigma_t), np.degrees(default.refine_prior)) == pytest.approx(
        (g["refine_iters"], g["refine_temporal_deg"], g["refine_prior_deg"])) == (1, 4.0, 15.0)  # the defaults
    assert p0.refine_iters == 0 and p2.refine_sigma_t is None and p2._refiner is not None  # the graph runs it
    assert Poser.load(ori_noise="off").refine_iters == 0  # distances only (chosen for speed): off unless asked
    a = p0.estimate(s.acc, s.ori, s.dist, s.mask)
    b = p2.estimate(s.acc, s.ori, s.dist, s.mask)
    args = (p2._pair_sigma, p2.ori_noise, p2.refine_prior)
    want = refine(a.local_rot, a.translation, s.dist, s.mask, s.ori, *args, 2, p2.skeleton.offsets, p2.placement,
                  max_step=p2.refine_max_step)
    assert _deg(want, b.local_rot).max() < 0.05
    np.testing.assert_allclose(b.translation, a.translation, atol=1e-6)
    e0, e2 = segment_orientation_deg(a.local_rot, s.ori), segment_orientation_deg(b.local_rot, s.ori)
    assert e2 < 1.5 and e2 < 0.4 * e0, (e0, e2)
    q = Poser.load(uwb_noise="clean", ori_noise=2.0, refine_iters=2, refine_temporal_deg="off")
    pushed = [q.push(SensorFrame(s.acc[i], s.ori[i], s.dist[i], s.mask[i], i / 60)) for i in range(40)]
    np.testing.assert_allclose(np.stack([x.joints for x in pushed]), b.joints[:40], atol=1e-5)
    # the temporal prior: the numpy reference frame after frame, from the previous frame's correction
    pt = Poser.load(uwb_noise="clean", ori_noise=2.0, refine_temporal_deg=4.0, refine_iters=1)
    c = pt.estimate(s.acc, s.ori, s.dist, s.mask)
    prev, seq = np.zeros(72), []
    for t in range(len(s.acc)):
        R, prev = refine(a.local_rot[t], a.translation[t], s.dist[t], s.mask[t], s.ori[t], *args, 1, pt.skeleton.offsets,
                         pt.placement, prev=prev, sigma_t=np.deg2rad(4.0), return_correction=True, max_step=pt.refine_max_step)
        seq.append(R)
    assert _deg(np.stack(seq), c.local_rot).max() < 0.05
    assert _deg(c.local_rot, b.local_rot).max() > 0.5  # not the frame-by-frame poses
    pt.reset()
    pushed = [pt.push(SensorFrame(s.acc[i], s.ori[i], s.dist[i], s.mask[i], i / 60)) for i in range(40)]
    np.testing.assert_allclose(np.stack([x.joints for x in pushed]), c.joints[:40], atol=1e-5)
    # distances-only guidance asked to refine: the tags' orientations trusted to 1 rad, in the graph as in numpy
    d1 = Poser.load(uwb_noise="clean", ori_noise="off", refine_iters=1, refine_temporal_deg="off")
    d0 = Poser.load(uwb_noise="clean", ori_noise="off", refine_iters=0)
    assert d1._refiner is not None
    u = d0.estimate(s.acc, s.ori, s.dist, s.mask)
    want = refine(u.local_rot, u.translation, s.dist, s.mask, s.ori, d1._pair_sigma, 1.0, d1.refine_prior, 1,
                  d1.skeleton.offsets, d1.placement, max_step=d1.refine_max_step)
    assert _deg(want, d1.estimate(s.acc, s.ori, s.dist, s.mask).local_rot).max() < 0.05
    for bad in (-1, 11, 1.5, True):
        with pytest.raises(ValueError, match="refine_iters"):
            Poser.load(ori_noise=2.0, refine_iters=bad)
    for bad in (-1.0, "soon", True, float("nan")):
        with pytest.raises(ValueError, match="refine_temporal_deg"):
            Poser.load(ori_noise=2.0, refine_temporal_deg=bad)
    for bad in (0.0, -5.0, "wide"):
        with pytest.raises(ValueError, match="refine_prior_deg"):
            Poser.load(ori_noise=2.0, refine_prior_deg=bad)


def _deg(A, B) -> np.ndarray:
    """Angles (degrees) between rotation matrices ``(..., 3, 3)``."""
    return np.degrees(angle_between_rotations(A, B))


def test_sampler_guidance_distance_leaves_the_orientations_to_the_refinement():
    """``sampler_guidance='distance'``: the sampler's guided steps are the distances-only ones (its samples are
    those of ``ori_noise='off'``, in the fused graph as in the per-step loop), and the refinement alone brings
    the segments onto the tags (clean, σ_o 2°)."""
    from udp_edge import SAMPLE_MOTION, Poser, SensorFrame, load_motion
    from udp_edge.metrics import segment_orientation_deg

    m = load_motion(SAMPLE_MOTION).slice(0, 150)
    s = synthesize(m, noise=None)
    off = Poser.load(uwb_noise="clean", ori_noise="off")
    bare = Poser.load(uwb_noise="clean", ori_noise=2.0, sampler_guidance="distance", refine_iters=0)
    assert (bare.sampler_guidance, off.sampler_guidance, Poser.load().sampler_guidance) == ("distance", "distance", "map")
    a, b = off.estimate(s.acc, s.ori, s.dist, s.mask), bare.estimate(s.acc, s.ori, s.dist, s.mask)
    np.testing.assert_array_equal(a.local_rot, b.local_rot)
    loop = Poser.load(uwb_noise="clean", ori_noise=2.0, sampler_guidance="distance", refine_iters=0, fused=False)
    assert loop._fused is None and _deg(loop.estimate(s.acc, s.ori, s.dist, s.mask).local_rot, a.local_rot).max() < 0.5
    p = Poser.load(uwb_noise="clean", ori_noise=2.0, sampler_guidance="distance")
    c = p.estimate(s.acc, s.ori, s.dist, s.mask)
    np.testing.assert_array_equal(c.translation, a.translation)  # the refinement moves rotations only
    e_off, e = segment_orientation_deg(a.local_rot, s.ori), segment_orientation_deg(c.local_rot, s.ori)
    assert e < 0.3 * e_off, (e_off, e)
    p.reset()
    pushed = [p.push(SensorFrame(s.acc[i], s.ori[i], s.dist[i], s.mask[i], i / 60)) for i in range(40)]
    np.testing.assert_allclose(np.stack([x.joints for x in pushed]), c.joints[:40], atol=1e-5)
    for bad in ("orientation", 1, ""):
        with pytest.raises(ValueError, match="sampler_guidance"):
            Poser.load(ori_noise=2.0, sampler_guidance=bad)


def test_refinement_trust_region_keeps_a_stream_off_a_wrong_pose():
    """A real clip (CMU 49_06, DeepMimic rig, a validation take) whose seed-0 sample starts a segment far off
    its clean tags: the refinement's full Gauss–Newton step there turned the forearms by 136° into a wrong pose
    that the stream's memory then kept for the rest of the clip (JPE 15.4 cm against 3.0 cm with the other
    seeds). With the trust region (the default, ≤ 20° per joint and iteration) the stream follows its tags."""
    from conftest import MOCAP
    from udp_edge import Poser
    from udp_edge.metrics import pose_metrics
    from udp_edge.motion import index_fps, load_motion

    path = MOCAP / "jump_cmu_deepmimic" / "cmu46-56" / "49" / "49_06.txt.xz"
    assert path.is_file(), f"{path} missing: the shared mocap data must sit at ../shared (see README)"
    m = load_motion(path, source_fps=index_fps(path, MOCAP / "index.csv"))
    s = synthesize(m, noise=None, seed=0)
    p = Poser.load(uwb_noise="clean", seed=0)
    assert np.degrees(p.refine_max_step) == pytest.approx(p.model.manifest["guidance"]["refine_max_step_deg"]) == 20.0
    out = p.estimate(s.acc, s.ori, s.dist, s.mask)
    jpe = pose_metrics(out.local_rot, out.translation, m.local_rot, m.root_pos)["JPE_cm"]
    unrefined = Poser.load(uwb_noise="clean", seed=0, refine_iters=0).estimate(s.acc, s.ori, s.dist, s.mask)
    jpe0 = pose_metrics(unrefined.local_rot, unrefined.translation, m.local_rot, m.root_pos)["JPE_cm"]
    assert jpe < 0.8 * jpe0 and jpe < 4.0, (jpe, jpe0)  # refined: better than the sample, as on every other clip
    with pytest.raises(ValueError, match="refine_max_step_deg"):
        Poser.load(refine_max_step_deg=0.0)


def test_temporal_prior_averages_noise_and_follows_a_steady_offset():
    """The refinement's prior on the previous correction (``prev``, ``sigma_t``), as one combined prior
    ``N(w · prev, σ²)`` (``combined_prior``): a constant 8° offset of the sampled poses from clean
    measurements is still removed frame after frame, while under white noise on the measured orientations
    the refined poses jitter less than refined frame by frame."""
    s2, w = combined_prior(np.deg2rad(15.0), np.deg2rad(4.0))
    assert 1 / s2 == pytest.approx(1 / np.deg2rad(15.0) ** 2 + 1 / np.deg2rad(4.0) ** 2) and w == pytest.approx(s2 / np.deg2rad(4.0) ** 2)
    assert combined_prior(0.2, None) == (pytest.approx(0.04), 0.0)
    m = generate("mix", seconds=1.5, seed=5)
    s = synthesize(m, noise=None)
    rng = np.random.default_rng(5)
    T = len(m.local_rot)
    sampled = m.local_rot @ axis_angle_to_matrix(rng.normal(0, np.deg2rad(8) / np.sqrt(3), (1, 24, 3)))  # the same error each frame
    noisy_ori = s.ori @ axis_angle_to_matrix(rng.normal(0, np.deg2rad(3), (T, 6, 3)))
    sd, so, sp, st = 0.005, np.deg2rad(2.0), np.deg2rad(15.0), np.deg2rad(4.0)
    out = {}
    for name, meas in (("clean", s.ori), ("noisy", noisy_ori)):
        for temporal in (False, True):
            prev, Rs = np.zeros(72), []
            for t in range(T):
                R, prev = refine(sampled[t], m.root_pos[t], s.dist[t], s.mask[t], meas[t], sd, so, sp, 1,
                                 prev=prev if temporal else None, sigma_t=st, return_correction=True)
                Rs.append(R)
            out[name, temporal] = np.stack(Rs)
    h = slice(T // 2, None)
    for temporal in (False, True):  # clean: the segments end up at the tags either way
        _, ro, _ = residuals(out["clean", temporal][h], m.root_pos[h], s.dist[h], s.mask[h], s.ori[h])
        assert np.degrees(np.linalg.norm(ro, axis=-1)).mean() < 1.0, temporal
    # noisy: the frame-to-frame change beyond the motion's own
    step = {k: _deg(out["noisy", k][1:], out["noisy", k][:-1]).mean() - _deg(m.local_rot[1:], m.local_rot[:-1]).mean()
            for k in (False, True)}
    assert step[True] < 0.6 * step[False], step

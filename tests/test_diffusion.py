import numpy as np
import pytest

from udp_edge.diffusion import (GN_DAMPING, Schedule, ddim_step, ddim_timesteps, ddpm_step, distance_loss_grad,
                                gauss_newton_step, guidance_damping, guidance_gradient, q_sample)
from udp_edge.placement import PAIRS
from udp_edge.synthesis import UIP_UWB_STD


def test_schedule_matches_reference_constants():
    s = Schedule.linear_alpha_bar(50)
    assert s.beta[0] == pytest.approx(0.019997, abs=1e-6)
    assert s.beta[49] == pytest.approx(0.99206, abs=1e-5)
    assert s.alpha_bar[0] == pytest.approx(0.98000, abs=1e-5)
    assert s.alpha_bar[49] == pytest.approx(1.6e-4, abs=1e-5)
    np.testing.assert_allclose(s.beta, 1.0 / (50 + 0.008 - np.arange(50)), rtol=1e-9)
    assert s.posterior_var[0] == 0.0
    np.testing.assert_allclose(s.posterior_var[[1, 10, 20]], [0.0102, 0.0227, 0.0317], atol=1e-4)
    assert s.c1[0] == pytest.approx(1.0) and s.c2[0] == pytest.approx(0.0)
    s200 = Schedule.linear_alpha_bar(200)
    assert s200.beta[0] == pytest.approx(0.0049998, abs=1e-7)
    assert Schedule.from_dict(s.to_dict()).T == 50
    bad = dict(s.to_dict(), alpha_bar=[0.5] * 50)
    with pytest.raises(ValueError, match="does not match"):
        Schedule.from_dict(bad)


def test_ddim_respacing():
    assert ddim_timesteps(50, 5).tolist() == [40, 30, 20, 10, 0]
    assert ddim_timesteps(50, 10).tolist() == list(range(45, -1, -5))
    assert ddim_timesteps(50, 25).tolist() == list(range(48, -1, -2))
    assert ddim_timesteps(50, 50).tolist() == list(range(49, -1, -1))
    with pytest.raises(ValueError, match="steps must be in 1..50"):
        ddim_timesteps(50, 0)


def test_ddim_with_perfect_x0_recovers_it(rng):
    s = Schedule.linear_alpha_bar(50)
    x0 = rng.normal(size=(4, 147))
    x = rng.normal(size=x0.shape)
    ts = ddim_timesteps(50, 5)
    for k, t in enumerate(ts):
        x = ddim_step(s, x, x0, t, ts[k + 1] if k + 1 < len(ts) else -1)
    np.testing.assert_allclose(x, x0)
    # DDIM with exact x0 keeps the noise direction: x_prev is on the q(x_prev | x0) manifold
    eps = rng.normal(size=x0.shape)
    xt = q_sample(s, x0, np.array(30), eps)
    np.testing.assert_allclose(ddim_step(s, xt, x0, 30, 20), q_sample(s, x0, np.array(20), eps), atol=1e-12)


def test_ddpm_final_step_returns_x0(rng):
    s = Schedule.linear_alpha_bar(50)
    x0, xt, z = rng.normal(size=(3, 10))
    np.testing.assert_allclose(ddpm_step(s, xt, x0, 0, z), x0)
    mu = s.c1[5] * x0 + s.c2[5] * xt
    np.testing.assert_allclose(ddpm_step(s, xt, x0, 5, z), mu + np.sqrt(s.posterior_var[5]) * z)


def test_distance_loss_grad_matches_finite_differences(rng):
    p = rng.normal(size=(6, 3))
    d = np.abs(rng.normal(1.0, 0.2, (6, 6)))
    d = (d + d.T) / 2
    mask = np.ones((6, 6), bool)
    mask[0, 3] = mask[3, 0] = False
    eps, g = distance_loss_grad(p, d, mask)
    iu = np.triu_indices(6, 1)
    dh = np.linalg.norm(p[:, None] - p[None], axis=-1)
    expected = sum((dh[i, j] - d[i, j]) ** 2 for i, j in zip(*iu) if mask[i, j])
    assert eps == pytest.approx(expected)
    h = 1e-6
    fd = np.zeros_like(p)
    for i in range(6):
        for k in range(3):
            e = np.zeros_like(p)
            e[i, k] = h
            fd[i, k] = (distance_loss_grad(p + e, d, mask)[0] - distance_loss_grad(p - e, d, mask)[0]) / (2 * h)
    np.testing.assert_allclose(g, fd, atol=1e-6)
    # masked pair and NaN distances contribute nothing
    d2 = d.copy()
    d2[0, 3] = d2[3, 0] = np.nan
    np.testing.assert_allclose(distance_loss_grad(p, d2, mask)[1], g)


def test_guidance_gradient_zeroes_root_and_translation(rng):
    jac = rng.normal(size=(2, 18, 144))
    gp = rng.normal(size=(2, 6, 3))
    g = guidance_gradient(jac, gp, 147)
    assert g.shape == (2, 147)
    assert np.all(g[:, :6] == 0) and np.all(g[:, 144:] == 0)
    np.testing.assert_allclose(g[:, 6:144], -np.einsum("bki,bk->bi", jac, gp.reshape(2, 18))[:, 6:144])


def _linear_sensor_problem(rng):
    """Sensors linear in the pose, p(θ) = p0 + Jθ, and the distances of sensors moved by ~2 cm (15
    distances of 6 points have only 12 degrees of freedom: targets must come from a real layout)."""
    p0 = rng.normal(size=(6, 3)) * 0.5
    jac = rng.normal(size=(18, 144)) * 0.1
    target = p0 + rng.normal(size=(6, 3)) * 0.02
    return p0, jac, np.linalg.norm(target[:, None] - target[None], axis=-1)

def _pair_residuals(p0, jac, d, delta):
    p = p0 + (jac @ delta[:144]).reshape(6, 3)
    dh = np.linalg.norm(p[:, None] - p[None], axis=-1)
    return np.abs(dh - d)[PAIRS[:, 0], PAIRS[:, 1]]


def test_gauss_newton_step_per_pair_damping(rng):
    p0, jac, d = _linear_sensor_problem(rng)
    mask = np.ones((6, 6), bool)
    r0 = _pair_residuals(p0, jac, d, np.zeros(147))
    full = gauss_newton_step(p0, d, mask, jac, 147)
    assert np.all(full[:6] == 0) and np.all(full[144:] == 0)  # root and translation untouched
    assert _pair_residuals(p0, jac, d, full).max() < 0.05 * r0.max()
    # With 6 of the 15 pairs (independent constraints), a pair with a huge damping (a very noisy range)
    # keeps its residual while the others are still fitted; masked pairs are ignored.
    valid = np.arange(6)  # sensor 0 to each other sensor, and sensors 1-2
    few = np.zeros((6, 6), bool)
    few[PAIRS[valid, 0], PAIRS[valid, 1]] = True
    damp = np.full(15, GN_DAMPING)
    damp[4] = 1e6
    part = _pair_residuals(p0, jac, d, gauss_newton_step(p0, d, few, jac, 147, damp))
    assert part[4] > 0.8 * r0[4]
    assert part[[0, 1, 2, 3, 5]].max() < 0.05 * r0.max()
    # a huge damping on every pair: no step at all
    assert np.abs(gauss_newton_step(p0, d, mask, jac, 147, np.full(15, 1e9))).max() < 1e-6


def test_guidance_damping_is_the_noise_variance_over_the_prior():
    np.testing.assert_allclose(guidance_damping(None, 0.05), np.full(15, GN_DAMPING))
    got = guidance_damping(UIP_UWB_STD, 0.05)
    want = GN_DAMPING + (UIP_UWB_STD[PAIRS[:, 0], PAIRS[:, 1]] / 0.05) ** 2
    np.testing.assert_allclose(got, want)
    assert got.max() == pytest.approx(GN_DAMPING + (0.09 / 0.05) ** 2)  # the wrist-wrist pair, 9 cm


def test_schedule_posterior_and_manifest_round_trip():
    """The posterior mean is exact where it must be: with x_t = √ᾱ_t x₀ (no noise) it is √ᾱ_{t−1} x₀, and
    c1, c2 are DDPM's closed forms; T defaults to the paper's 50; the manifest dict carries T, kind, shift and
    ᾱ, a non-default shift round-trips, and bad manifests are named."""
    s = Schedule.linear_alpha_bar()
    assert s.T == 50 and s.alpha_bar.dtype == np.float64 and len(s.alpha_bar) == 50
    abp = np.concatenate([[1.0], s.alpha_bar[:-1]])
    np.testing.assert_allclose(s.c1 + s.c2 * np.sqrt(s.alpha_bar), np.sqrt(abp), rtol=1e-12)
    np.testing.assert_allclose(s.c1, s.beta * np.sqrt(abp) / (1 - s.alpha_bar), rtol=1e-12)
    np.testing.assert_allclose(s.c2, (1 - abp) * np.sqrt(1 - s.beta) / (1 - s.alpha_bar), rtol=1e-12)
    d = s.to_dict()
    assert set(d) == {"T", "kind", "shift", "alpha_bar"} and d["kind"] == "linear_alpha_bar"
    np.testing.assert_array_equal(d["alpha_bar"], s.alpha_bar)
    s2 = Schedule.linear_alpha_bar(20, 0.5)
    back = Schedule.from_dict({"T": 20, "kind": "linear_alpha_bar", "shift": 0.5})
    np.testing.assert_array_equal(back.alpha_bar, s2.alpha_bar)
    with pytest.raises(ValueError, match="schedule kind 'cosine': only 'linear_alpha_bar'"):
        Schedule.from_dict({"T": 50, "kind": "cosine"})
    with pytest.raises(ValueError, match="^schedule: manifest alpha_bar does not match the formula$"):
        Schedule.from_dict(dict(d, alpha_bar=list(s.alpha_bar * 1.01)))


def test_sampling_steps_exact_values():
    """q_sample, DDIM and DDPM steps against their formulas, batched over t; one DDIM step is allowed;
    DDIM to t_prev = 0 lands on ᾱ₀ (not on x̂₀); DDPM adds the mean shift as given and noise only for t > 0."""
    s = Schedule.linear_alpha_bar(50)
    rng = np.random.default_rng(5)
    x0, n = rng.normal(size=(4, 7)), rng.normal(size=(4, 7))
    t = np.array([0, 3, 17, 49])
    ab = s.alpha_bar[t][:, None]
    np.testing.assert_allclose(q_sample(s, x0, t, n), np.sqrt(ab) * x0 + np.sqrt(1 - ab) * n, rtol=1e-12)
    np.testing.assert_allclose(q_sample(s, x0[0], 17, n[0]), np.sqrt(s.alpha_bar[17]) * x0[0]
                               + np.sqrt(1 - s.alpha_bar[17]) * n[0], rtol=1e-12)
    assert ddim_timesteps(50, 1).tolist() == [0]
    xt = q_sample(s, x0, np.full(4, 10), n)
    to0 = ddim_step(s, xt, x0, 10, 0)
    np.testing.assert_allclose(to0, np.sqrt(s.alpha_bar[0]) * x0 + np.sqrt(1 - s.alpha_bar[0]) * n, rtol=1e-9)
    assert not np.allclose(to0, x0)
    np.testing.assert_array_equal(ddim_step(s, xt, x0, 10, -1), x0)
    z = rng.normal(size=(4, 7))
    shift = rng.normal(size=(4, 7))
    mu = s.c1[10] * x0 + s.c2[10] * xt
    np.testing.assert_allclose(ddpm_step(s, xt, x0, 10, z, shift), mu + shift + np.sqrt(s.posterior_var[10]) * z, rtol=1e-12)
    mu1 = s.c1[1] * x0 + s.c2[1] * xt
    np.testing.assert_allclose(ddpm_step(s, xt, x0, 1, z), mu1 + np.sqrt(s.posterior_var[1]) * z, rtol=1e-12)
    np.testing.assert_array_equal(ddpm_step(s, xt, x0, 0, z), s.c1[0] * x0 + s.c2[0] * xt)


def _gn_reference(p, d, mask, jac, damping):
    """The damped Gauss–Newton step written out pair by pair over the valid pairs only (one batch item)."""
    J = jac.reshape(6, 3, 144).copy()
    J[..., :6] = 0.0
    rows, r, lam = [], [], []
    for k, (i, j) in enumerate(zip(*np.triu_indices(6, 1))):
        if not (mask[i, j] and np.isfinite(d[i, j])):
            continue
        u = (p[i] - p[j]) / np.linalg.norm(p[i] - p[j])
        rows.append(u @ (J[i] - J[j]))
        r.append(np.linalg.norm(p[i] - p[j]) - d[i, j])
        lam.append(np.broadcast_to(damping, (15,))[k])
    Jv, r = np.array(rows), np.array(r)
    step = -Jv.T @ np.linalg.solve(Jv @ Jv.T + np.diag(lam), r)
    return np.concatenate([step, np.zeros(3)])


def test_gauss_newton_step_equals_the_written_out_solve_batched():
    """Batched ``(2, 3, ...)`` inputs with masked and NaN pairs and per-pair damping: each item equals the
    written-out solve; root orientation (0:6) and translation (144:147) are never moved."""
    rng = np.random.default_rng(11)
    B = (2, 3)
    p = rng.normal(size=B + (6, 3))
    d = np.linalg.norm(p[..., :, None, :] - p[..., None, :, :], axis=-1) + rng.normal(0, 0.05, B + (6, 6))
    d = 0.5 * (d + np.swapaxes(d, -1, -2))
    mask = np.ones(B + (6, 6), bool)
    mask[0, 1, 0, 3] = mask[0, 1, 3, 0] = False
    d[1, 2, 2, 5] = d[1, 2, 5, 2] = np.nan
    jac = rng.normal(size=B + (18, 144))
    damping = rng.uniform(0.01, 0.2, B + (15,))
    out = gauss_newton_step(p, d, mask, jac, 147, damping)
    assert out.shape == B + (147,)
    for a in range(2):
        for b in range(3):
            ref = _gn_reference(p[a, b], d[a, b], mask[a, b], jac[a, b], damping[a, b])
            np.testing.assert_allclose(out[a, b], ref, rtol=1e-9, atol=1e-12)
    assert np.all(out[..., :6] == 0) and np.all(out[..., 144:] == 0) and np.abs(out[..., 6:144]).min() > 0


def test_distance_loss_and_guidance_gradient_batched():
    """Per-item loss over (B, S) batches equals each item alone, and the x₀ gradient keeps the batch shape."""
    rng = np.random.default_rng(12)
    p = rng.normal(size=(2, 3, 6, 3))
    d = np.abs(rng.normal(1, 0.2, (2, 3, 6, 6)))
    d = 0.5 * (d + np.swapaxes(d, -1, -2))
    mask = np.ones((2, 3, 6, 6), bool)
    eps, gp = distance_loss_grad(p, d, mask)
    assert eps.shape == (2, 3) and gp.shape == (2, 3, 6, 3)
    for a in range(2):
        for b in range(3):
            e1, g1 = distance_loss_grad(p[a, b], d[a, b], mask[a, b])
            assert eps[a, b] == pytest.approx(float(e1), rel=1e-12)
            np.testing.assert_allclose(gp[a, b], g1, rtol=1e-12)
    jac = rng.normal(size=(2, 3, 18, 144))
    g = guidance_gradient(jac, gp, 147)
    assert g.shape == (2, 3, 147)
    np.testing.assert_allclose(g[1, 2], guidance_gradient(jac[1, 2], gp[1, 2], 147), rtol=1e-12)

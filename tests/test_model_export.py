"""Model side (torch): training end to end, ONNX parity, streaming equivalence, torch/numpy math parity."""
import copy
import json
import subprocess
import sys

import numpy as np
import onnxruntime as ort
import pytest
import torch

from conftest import ROOT, random_rotations
from export import torch_math as tm
from export.fk_jacobian import FKJacobian
from udp_edge import layout as L
from udp_edge.features import COND_DIM, MOTION_DIM, RE_DIM, condition, estimator_input
from udp_edge.model import OrtModel, verify
from udp_edge.poser import SensorFrame
from udp_edge.placement import DEFAULT_PLACEMENT
from udp_edge.procedural import generate
from udp_edge.rotations import matrix_to_rotation_6d, rotation_6d_to_matrix
from udp_edge.skeleton import REST_OFFSETS, forward_kinematics
from udp_edge.synthesis import synthesize


def _free_tcp_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _sess(path):
    return ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])


def test_end_to_end_training_and_export(tiny_run):
    log = [json.loads(line) for line in (tiny_run["run"] / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in log] == [15, 30]
    assert all(np.isfinite(r["val_loss"]) for r in log)
    # 30 steps of the tiny config: train 3.90 -> 2.87, val 3.58 -> 2.88 (seeded); a broken step does not fall
    assert log[-1]["train_loss"] < 0.9 * log[0]["train_loss"] and log[-1]["val_loss"] < log[0]["val_loss"]
    man = json.loads((tiny_run["model_dir"] / "manifest.json").read_text())
    assert man["dims"]["cond"] == COND_DIM and man["dims"]["motion"] == MOTION_DIM
    assert set(verify(tiny_run["model_dir"])) == set(man["graphs"])
    m = OrtModel.load(tiny_run["model_dir"], threads=1)
    assert m.schedule.T == 50


def test_rotation_estimator_and_denoiser_onnx_match_torch(tiny_run, rng):
    model = tiny_run["model"].eval()
    est, den = model.estimator, model.denoiser
    d = tiny_run["model_dir"]
    B, S = 3, 17
    feat = rng.normal(size=(B, S, RE_DIM)).astype(np.float32)
    X = rng.normal(size=(B, S, 6, 3)).astype(np.float32)
    Xb = rng.normal(size=(B, S, 6, 3)).astype(np.float32)
    h = rng.normal(size=(est.layers, B, est.hidden)).astype(np.float32)
    got = _sess(d / "rotation_estimator.onnx").run(None, {"feat": feat, "X": X, "Xbar": Xb, "h0": h, "c0": h})
    with torch.no_grad():
        ref = est(*(torch.as_tensor(a) for a in (feat, X, Xb, h, h)))
    for g, r in zip(got, ref):
        assert np.abs(g - r.numpy()).max() <= 1e-4
    x = rng.normal(size=(B, S, MOTION_DIM)).astype(np.float32)
    c = rng.normal(size=(B, S, COND_DIM)).astype(np.float32)
    t = np.array([0, 17, 49])
    hd = rng.normal(size=(den.layers, B, den.latent)).astype(np.float32)
    got = _sess(d / "denoiser.onnx").run(None, {"x_t": x, "cond": c, "t": t, "h0": hd, "c0": hd})
    with torch.no_grad():
        ref = den.step(torch.as_tensor(x), torch.as_tensor(c), torch.as_tensor(t), torch.as_tensor(hd), torch.as_tensor(hd))
    for g, r in zip(got, ref):
        assert np.abs(g - r.numpy()).max() <= 1e-4
    hist = rng.normal(size=(B, model.cfg.history, MOTION_DIM)).astype(np.float32)
    ar = np.array([0.0, 1.0, 1.0], np.float32)
    got = _sess(d / "denoiser_prefix.onnx").run(None, {"t": t, "history": hist, "ar": ar})
    with torch.no_grad():
        ref = den.prefix_state(torch.as_tensor(t), torch.as_tensor(hist), torch.as_tensor(ar))
    for g, r in zip(got, ref):
        assert np.abs(g - r.numpy()).max() <= 1e-4


def test_denoiser_one_frame_at_a_time_equals_whole_window(tiny_run, rng):
    d = tiny_run["model_dir"]
    den = tiny_run["model"].denoiser
    s = _sess(d / "denoiser.onnx")
    pre = _sess(d / "denoiser_prefix.onnx")
    S = 25
    x = rng.normal(size=(1, S, MOTION_DIM)).astype(np.float32)
    c = rng.normal(size=(1, S, COND_DIM)).astype(np.float32)
    t = np.array([20])
    hist = rng.normal(size=(1, tiny_run["model"].cfg.history, MOTION_DIM)).astype(np.float32)
    h, cc = pre.run(None, {"t": t, "history": hist, "ar": np.ones(1, np.float32)})
    whole = s.run(None, {"x_t": x, "cond": c, "t": t, "h0": h, "c0": cc})[0]
    steps = []
    for i in range(S):
        y, h, cc = s.run(None, {"x_t": x[:, i : i + 1], "cond": c[:, i : i + 1], "t": t, "h0": h, "c0": cc})
        steps.append(y)
    assert np.abs(np.concatenate(steps, 1) - whole).max() <= 1e-5
    # and the torch whole-window forward (prefix + frames in one LSTM pass) agrees
    with torch.no_grad():
        ref = den(torch.as_tensor(x), torch.as_tensor(c), torch.as_tensor(t), torch.as_tensor(hist), torch.ones(1))
    assert np.abs(ref.numpy() - whole).max() <= 1e-4


def _np_sensors(x6, scale=1.0):
    R = rotation_6d_to_matrix(x6.reshape(-1, 24, 6))
    g, p = forward_kinematics(R, np.zeros((len(R), 3)), REST_OFFSETS * scale)
    pl = DEFAULT_PLACEMENT
    return p[:, list(pl.joints)] + np.einsum("bsij,sj->bsi", g[:, list(pl.joints)], pl.offsets * scale)


def test_fk_jacobian_onnx_matches_finite_differences_of_numpy_fk(tiny_run, rng):
    s = _sess(tiny_run["model_dir"] / "fk_jacobian.onnx")
    R = random_rotations(rng, (4, 24))
    x = matrix_to_rotation_6d(R).reshape(4, 144) * rng.uniform(0.7, 1.3, (4, 144))
    scale = np.array([[1.0], [0.9], [1.1], [1.0]])
    ps, jac = s.run(None, {"pose6d": x.astype(np.float32), "scale": scale.astype(np.float32)})
    ref = np.stack([_np_sensors(x[i : i + 1], scale[i, 0])[0] for i in range(4)])
    assert np.abs(ps - ref).max() < 1e-5
    h = 1e-5
    fd = np.zeros((4, 18, 144))
    for i in range(144):
        e = np.zeros(144)
        e[i] = h
        for b in range(4):
            fd[b, :, i] = ((_np_sensors(x[b] + e, scale[b, 0]) - _np_sensors(x[b] - e, scale[b, 0])) / (2 * h)).ravel()
    rel = np.abs(jac - fd).max() / np.abs(fd).max()
    assert rel <= 1e-4, rel
    # the same graph in float64 torch is exact to round-off
    ps64, j64 = FKJacobian().double()(torch.as_tensor(x), torch.as_tensor(scale))
    assert np.abs(j64.numpy() - fd).max() / np.abs(fd).max() < 1e-7


def test_torch_math_mirrors_numpy(rng):
    R = random_rotations(rng, (5, 24))
    d6 = matrix_to_rotation_6d(R) + rng.normal(0, 0.1, (5, 24, 6))
    np.testing.assert_allclose(tm.rotation_6d_to_matrix(torch.as_tensor(d6)).numpy(), rotation_6d_to_matrix(d6), atol=1e-12)
    root = rng.normal(size=(5, 3))
    g, p = forward_kinematics(R, root)
    gt, pt = tm.forward_kinematics(torch.as_tensor(R), torch.as_tensor(root), torch.as_tensor(REST_OFFSETS))
    np.testing.assert_allclose(pt.numpy(), p, atol=1e-12)
    np.testing.assert_allclose(tm.sensor_positions(gt, pt).numpy(), DEFAULT_PLACEMENT.sensor_positions(g, p), atol=1e-12)
    x_imu = rng.normal(size=(2, 4, 108))
    X, Xb = rng.normal(size=(2, 2, 4, 6, 3))
    sc = np.array([1.0, 0.9])
    from export.models import condition as tcond, estimator_input as tein
    np.testing.assert_allclose(tein(*(torch.as_tensor(a) for a in (x_imu, X, Xb, sc))).numpy(),
                               estimator_input(x_imu, X, Xb, sc[:, None]), atol=1e-12)
    np.testing.assert_allclose(tcond(*(torch.as_tensor(a) for a in (x_imu, X, Xb, sc))).numpy(),
                               condition(x_imu, X, Xb, sc[:, None]), atol=1e-12)


def test_numpy_layout_equals_torch_layout():
    s = synthesize(generate("mix", seconds=6, seed=9), noise="uip", seed=1)
    r = L.spatial_layout(s.dist, s.mask)
    Xt, ok = tm.normalize_layout(tm.classical_mds(torch.as_tensor(r.dist)))
    Xn, okn = L.normalize_layout(L.classical_mds(r.dist))
    # eigenvector signs may differ between LAPACK builds: compare up to the z reflection
    err = np.minimum(np.abs(Xt.numpy() - Xn).max((-1, -2)), np.abs(Xt.numpy() * [1, 1, -1] - Xn).max((-1, -2)))
    assert err.max() < 1e-9 and np.array_equal(ok.numpy(), okn)
    res = tm.resolve_reflections(torch.as_tensor(Xn)).numpy()
    np.testing.assert_allclose(res, L.spatial_layout(s.dist, s.mask).resolved, atol=1e-9)


def test_training_resume_continues_from_last_checkpoint(tiny_run, tmp_path):
    from export.models import CONFIGS
    from export.train import train

    run = tmp_path / "run"
    train(CONFIGS["tiny"], tiny_run["data"], run, steps=6, batch=4, val_every=3, progress=False)
    rec = train(CONFIGS["tiny"], tiny_run["data"], run, steps=9, batch=4, val_every=3, resume=True, progress=False)
    steps = [json.loads(x)["step"] for x in (run / "log.jsonl").read_text().splitlines()]
    assert steps == [3, 6, 9] and rec["step"] == 9


def test_bad_runs_and_checkpoints_are_one_line(tiny_run, tmp_path, capsys):
    """A cut or foreign checkpoint, a run folder without one, a dataset folder without meta.json: one line and
    exit 2 from export.onnx / export.train, not a pickle traceback. Checkpoints load as tensors and plain values
    only (weights_only), so one from elsewhere cannot run code."""
    import shutil

    import torch

    from export.models import load_checkpoint
    from export.onnx import load_run, main as export_main
    from export.train import main as train_main

    run = tmp_path / "run"
    shutil.copytree(tiny_run["run"], run)
    ck = load_checkpoint(run / "last.pt")
    assert {"model", "optim", "step", "best", "config"} <= set(ck)
    (run / "best.pt").write_bytes((run / "best.pt").read_bytes()[:4000])
    with pytest.raises(ValueError, match=r"best\.pt: not a readable training checkpoint"):
        load_run(run)
    torch.save({"weights": torch.zeros(3)}, run / "best.pt")
    with pytest.raises(ValueError, match=r"best\.pt: not a training checkpoint of export\.train \(no model, step, best, config\)"):
        load_run(run)

    class Evil:
        def __reduce__(self):
            return (print, ("ran code",))

    torch.save({"model": Evil(), "step": 1, "best": 0.0, "config": {}}, run / "best.pt")
    with pytest.raises(ValueError, match="not a readable training checkpoint"):
        load_run(run)
    assert "ran code" not in capsys.readouterr().out
    assert export_main([str(tmp_path / "none"), "--out", str(tmp_path / "m")]) == 2
    assert capsys.readouterr().err.strip() == (f"python -m export.onnx: error: {tmp_path / 'none'}: no best.pt or last.pt "
                                               "(a run folder of python -m export.train)")
    (run / "last.pt").write_bytes(b"junk")
    assert train_main(["--config", "tiny", "--data", str(tiny_run["data"]), "--out", str(run), "--steps", "1", "--resume"]) == 2
    assert capsys.readouterr().err.strip().startswith(f"python -m export.train: error: {run / 'last.pt'}: not a readable")
    with pytest.raises(SystemExit) as e:
        train_main(["--config", "tiny", "--data", str(tmp_path / "nodata"), "--out", str(run), "--steps", "1"])
    assert e.value.code == 2 and "no meta.json (write the dataset with python -m export.data" in capsys.readouterr().err


def test_ddp_two_processes_gloo(tiny_run, tmp_path):
    run = tmp_path / "ddp"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_port", str(_free_tcp_port()),
           "-m", "export.train", "--config", "tiny", "--data", str(tiny_run["data"]), "--out", str(run),
           "--steps", "4", "--batch", "4", "--val-every", "2", "--threads", "1"]
    out = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["world_size"] == 2
    assert (run / "last.pt").is_file()
    assert [json.loads(x)["step"] for x in (run / "log.jsonl").read_text().splitlines()] == [2, 4]


def test_guidance_gradient_vs_exact_autograd(tiny_run, rng):
    """x₀-space guidance (what the runtime uses) against the exact gradient through the denoiser."""
    from udp_edge.diffusion import distance_loss_grad, guidance_gradient

    model = tiny_run["model"].eval()
    den = model.denoiser
    m = generate("walk", seconds=1.0, seed=2)
    seq = synthesize(m, noise="uip", seed=0)
    S = 20
    cond = torch.as_tensor(rng.normal(size=(1, S, COND_DIM)), dtype=torch.float32)
    x_t = torch.tensor(rng.normal(size=(1, S, MOTION_DIM)), dtype=torch.float32, requires_grad=True)
    t = torch.tensor([10])
    hist = torch.zeros(1, model.cfg.history, MOTION_DIM)
    x0 = den(x_t, cond, t, hist, torch.zeros(1))
    fk = FKJacobian()
    ps, jac = fk(x0[0, :, :144], torch.ones(S, 1))
    d = torch.as_tensor(seq.dist[:S], dtype=torch.float32)
    dh = (ps[:, :, None] - ps[:, None]).norm(dim=-1)
    iu = torch.triu_indices(6, 6, 1)
    eps = ((dh - d)[:, iu[0], iu[1]] ** 2).sum()
    g_exact_xt = -torch.autograd.grad(eps, x_t, retain_graph=True)[0][0].numpy()
    g_exact_x0 = -torch.autograd.grad(eps, x0)[0][0].numpy()
    _, gp = distance_loss_grad(ps.detach().double().numpy(), seq.dist[:S], np.ones((S, 6, 6), bool))
    g_rt = guidance_gradient(jac.detach().double().numpy(), gp, MOTION_DIM)
    # the runtime's Jᵀ formula is the exact x̂₀-space gradient (non-root joints)
    np.testing.assert_allclose(g_rt[:, 6:144], g_exact_x0[:, 6:144], rtol=1e-3, atol=1e-4)
    a, b = g_rt[:, 6:144].ravel(), g_exact_xt[:, 6:144].ravel()
    cos = float(a @ b / np.linalg.norm(a) / np.linalg.norm(b))
    # Reported, not asserted: how well the x̂₀-space step follows the exact gradient through the denoiser is a
    # property of the trained weights (0.07 for this 30-step tiny model), not of the code; the code's claim
    # (the Jᵀ formula is the exact x̂₀-space gradient) is the assert_allclose above.
    print(f"cosine(x0-space guidance, exact gradient through the denoiser) = {cos:.3f}")


def test_fk_jacobian_onnx_matches_torch(tiny_run, rng):
    s = _sess(tiny_run["model_dir"] / "fk_jacobian.onnx")
    x = rng.normal(size=(5, 144)).astype(np.float32)
    sc = rng.uniform(0.9, 1.1, (5, 1)).astype(np.float32)
    got = s.run(None, {"pose6d": x, "scale": sc})
    with torch.no_grad():
        ref = FKJacobian()(torch.as_tensor(x), torch.as_tensor(sc))
    for g, r in zip(got, ref):
        assert np.abs(g - r.numpy()).max() <= 1e-4


def test_input_ablations_ignore_masked_channels(rng):
    from dataclasses import replace

    from export.models import CONFIGS, UDPModel

    for inputs, masked in (("no_spl", slice(108, 144)), ("imu_only", slice(72, 144))):
        m = UDPModel(replace(CONFIGS["tiny"], inputs=inputs)).eval()
        B, S = 2, 5
        feat = torch.as_tensor(rng.normal(size=(B, S, RE_DIM)), dtype=torch.float32)
        cond = torch.as_tensor(rng.normal(size=(B, S, COND_DIM)), dtype=torch.float32)
        feat2, cond2 = feat.clone(), cond.clone()
        feat2[..., masked] += 5.0
        cond2[..., masked] -= 3.0
        X = torch.zeros(B, S, 6, 3)
        h = torch.zeros(m.estimator.layers, B, m.estimator.hidden)
        hd = torch.zeros(m.denoiser.layers, B, m.denoiser.latent)
        x = torch.randn(B, S, MOTION_DIM)
        t = torch.tensor([1, 2])
        with torch.no_grad():
            assert torch.equal(m.estimator(feat, X, X, h, h)[2], m.estimator(feat2, X, X, h, h)[2])
            assert torch.equal(m.denoiser.step(x, cond, t, hd, hd)[0], m.denoiser.step(x, cond2, t, hd, hd)[0])
            cond3 = cond.clone()
            cond3[..., 0:18] += 1.0  # IMU channels still count
            assert not torch.equal(m.denoiser.step(x, cond, t, hd, hd)[0], m.denoiser.step(x, cond3, t, hd, hd)[0])


def test_distance_jacobian_matches_the_chain_rule_on_fk_jacobian(rng):
    """Closed-form pair-distance Jacobian = u_abᵀ (∂p_a − ∂p_b) on the dense FK-Jacobian, root columns zero."""
    from export.sampler_graph import DistanceJacobian

    x = torch.as_tensor(rng.normal(size=(6, 147)))
    dj = DistanceJacobian().double()
    dh, Jd = dj(x)
    ps, jac = FKJacobian().double()(x[:, :144], torch.ones(6, 1))
    jac = jac.reshape(6, 6, 3, 144).clone()
    jac[..., :6] = 0.0  # guidance never rotates the root
    iu = np.triu_indices(6, 1)
    diff = ps[:, iu[0]] - ps[:, iu[1]]
    u = diff / diff.norm(dim=-1, keepdim=True)
    ref = (u[..., None] * (jac[:, iu[0]] - jac[:, iu[1]])).sum(-2)  # (6, 15, 144)
    assert dh.shape == (6, 15) and Jd.shape == (6, 15, 6 * len(dj.order))
    assert torch.allclose(dh, diff.norm(dim=-1), atol=1e-12)
    full = Jd @ dj.scatter
    assert (full[..., :144] - ref).abs().max() <= 1e-9 and ref.abs().max() > 0.1
    assert full[..., :6].abs().max() == 0 and full[..., 144:].abs().max() == 0
    # only the (pair, joint) combinations with the joint on exactly one of the two chains are computed
    assert len(dj.c_joint) < 15 * (len(dj.order) - 1)


@pytest.fixture(scope="module")
def posed_models(tiny_run, tmp_path_factory):
    """The tiny model with its output layer biased to a plausible pose (identity 6D rotations), exported with
    float32 and with 8-bit LSTM weights: the untrained model's near-zero 6D outputs make the Gauss–Newton
    step too ill-conditioned to compare float32 with float64."""
    from export.onnx import export_model

    m = copy.deepcopy(tiny_run["model"])
    with torch.no_grad():
        m.denoiser.out.weight.mul_(0.05)
        m.denoiser.out.bias.copy_(torch.cat([torch.tensor([1.0, 0, 0, 0, 1, 0]).repeat(24), torch.zeros(3)]))
    root = tmp_path_factory.mktemp("posed")
    out = {}
    for w in ("fp32", "int8"):
        export_model(m, root / w, {"test": True}, lstm_weights=w)
        out[w] = OrtModel.load(root / w, threads=1)
    # with the 8-bit one-frame Rotation Estimator too (the tiny one is below the size that gets it by default)
    export_model(m, root / "int8_re", {"test": True}, estimator_int8_min_bytes=0)
    out["int8_re"] = OrtModel.load(root / "int8_re", threads=1)
    return out


def _sampler_inputs(m, rng, S, B=1):
    from udp_edge.placement import PAIRS

    L, layers, K = m.manifest["dims"]["denoiser_latent"], m.manifest["dims"]["denoiser_layers"], 5
    d = np.zeros((B, S, 6, 6))
    d[..., PAIRS[:, 0], PAIRS[:, 1]] = rng.uniform(0.3, 1.2, (B, S, 15))
    d = d + np.swapaxes(d, -1, -2)
    mask = np.ones((B, S, 6, 6), bool)
    mask[0, min(2, S - 1), 0, 3] = mask[0, min(2, S - 1), 3, 0] = False  # one missing pair
    return dict(x_T=rng.normal(size=(B, S, 147)), cond=rng.normal(size=(B, S, 145)) * 0.5,
                h0=(rng.normal(size=(K, layers, B, L)) * 0.1).astype(np.float32),
                c0=(rng.normal(size=(K, layers, B, L)) * 0.1).astype(np.float32), d=d, mask=mask,
                damp=np.linspace(1e-3, 0.5, 15))  # per-pair damping, as noise-aware guidance sets it


def _run_fused(m, inp, frac):
    from udp_edge.placement import PAIRS

    entry = m.samplers[0][0]  # the loaded precision's
    sess = m.fused_sampler(entry["timesteps"], entry["t_start"])
    pm = inp["mask"][..., PAIRS[:, 0], PAIRS[:, 1]]
    return m.run_sampler(sess, inp["x_T"], inp["cond"], inp["h0"], inp["c0"], inp["d"][..., PAIRS[:, 0], PAIRS[:, 1]], pm,
                         inp["damp"], frac, np.ones(inp["x_T"].shape[0]))


def test_fused_sampler_graph_is_listed_verified_and_matches_the_step_loop(tiny_run, posed_models, rng):
    """The fused graph = K calls of denoiser.onnx with numpy Gauss-Newton guidance in between."""
    from udp_edge.diffusion import ddim_step, gauss_newton_step

    man = json.loads((tiny_run["model_dir"] / "manifest.json").read_text())
    entry, map_entry = man["samplers"]
    assert map_entry["graph"] == "sampler_ddim5_map.onnx" and map_entry["inputs"] == "udp-edge-sampler-map/1"
    assert entry["graph"] == "sampler_ddim5.onnx" and entry["timesteps"] == [40, 30, 20, 10, 0]
    assert entry["lstm_weights"] == "fp32" and entry["frames_per_call"] is None
    assert entry["graph"] in verify(tiny_run["model_dir"])
    tiny = OrtModel.load(tiny_run["model_dir"], threads=1)
    assert tiny.fused_sampler(entry["timesteps"], entry["t_start"]) is not None
    assert tiny.fused_sampler([45, 35, 25, 15, 5], 20) is None and tiny.fused_sampler(entry["timesteps"], 10) is None
    for m, frac, tol in ((tiny, 0.0, 1e-4), (posed_models["fp32"], 0.5, 5e-4), (posed_models["fp32"], 1.0, 5e-4)):
        S, K = 6, 5
        inp = _sampler_inputs(m, rng, S)
        got, gh, gc = _run_fused(m, inp, frac)
        x, hs, cs = inp["x_T"][0], [], []
        for k, t in enumerate(entry["timesteps"]):
            x0, h, c = m.run_denoiser(x[None], inp["cond"], [t], inp["h0"][k], inp["c0"][k])
            hs.append(h)
            cs.append(c)
            x0 = x0[0].astype(np.float64)
            if t <= entry["t_start"] and frac > 0:
                ps, jac = m.run_fk_jacobian(x0[:, :144], np.ones((S, 1)))
                x0 = x0 + frac * gauss_newton_step(ps.astype(np.float64), inp["d"][0], inp["mask"][0], jac.astype(np.float64),
                                                   147, inp["damp"])
            x = ddim_step(m.schedule, x, x0, t, entry["timesteps"][k + 1] if k + 1 < K else -1)
        assert got.shape == (1, S, 147) and gh.shape == (K, m.manifest["dims"]["denoiser_layers"], 1, 32)
        assert np.abs(got[0] - x).max() <= tol, frac
        assert np.abs(gh - np.stack(hs)).max() <= 1e-4 and np.abs(gc - np.stack(cs)).max() <= 1e-4
        if frac > 0:  # the guidance did something
            assert np.abs(got - _run_fused(m, inp, 0.0)[0]).max() > 1e-2


def test_map_correction_mirrors_the_numpy_map_step(rng):
    """The fused graph's MAP step (torch) = udp_edge.map_guidance.map_step (numpy, the reference): a body
    scale, a missing pair, a missing tag, per-pair and per-tag noise, a denoiser-like non-orthonormal x̂₀."""
    from export.sampler_graph import DistanceJacobian, MapCorrection
    from udp_edge.features import motion_to_vector
    from udp_edge.map_guidance import map_step
    from udp_edge.placement import DEFAULT_PLACEMENT, PAIRS, Placement
    from udp_edge.rotations import axis_angle_to_matrix
    from udp_edge.skeleton import REST_OFFSETS, forward_kinematics

    N, scale = 12, 1.07
    x0 = motion_to_vector(axis_angle_to_matrix(rng.normal(0, 0.3, (N, 24, 3))), rng.normal(0, 0.5, (N, 3)))
    x0[:, :144] += rng.normal(0, 0.05, (N, 144))
    place = Placement(DEFAULT_PLACEMENT.joints, DEFAULT_PLACEMENT.offsets * scale)
    G, Jt = forward_kinematics(axis_angle_to_matrix(rng.normal(0, 0.3, (N, 24, 3))), np.zeros((N, 3)), REST_OFFSETS * scale)
    p = place.sensor_positions(G, Jt)
    d = np.linalg.norm(p[:, :, None] - p[:, None], axis=-1) + rng.normal(0, 0.01, (N, 6, 6))
    mask = np.ones((N, 6, 6), bool)
    mask[:, 0, 3] = mask[:, 3, 0] = False
    ori = place.sensor_orientations(G) @ axis_angle_to_matrix(rng.normal(0, 0.1, (N, 6, 3)))
    ori[2, 4] = np.nan
    sd, so, sp = rng.uniform(0.005, 0.05, 15), np.radians([2.0, 2.0, 3.0, 3.0, 2.0, 1.0]), np.radians(10.0)
    want = map_step(x0, d, mask, ori, sd, so, sp, REST_OFFSETS * scale, place, fraction=0.8)
    pm = mask[:, PAIRS[:, 0], PAIRS[:, 1]]
    ok = np.all(np.isfinite(ori), (-1, -2))
    T = lambda a: torch.as_tensor(np.array(a), dtype=torch.float32)  # noqa: E731
    got = MapCorrection(DistanceJacobian())(
        T(x0[None]), T(np.where(pm, d[:, PAIRS[:, 0], PAIRS[:, 1]], 0.0)[None]), T(pm[None]), T((sd**2 / sp**2)[None, None].repeat(N, 1)),
        T(np.where(ok[..., None, None], ori, np.eye(3))[None]), T(ok[None]), T(so**2 / sp**2), T([scale]), T([0.8]))[0].numpy()
    assert np.abs(want - x0).max() > 0.1  # a real step
    np.testing.assert_allclose(got, want, atol=5e-5)


def test_refine_graph_mirrors_the_numpy_refinement(posed_models, rng):
    """map_refine.onnx, called once per iteration = udp_edge.map_guidance.refine (numpy, the reference) for
    1 and 3 iterations: a body scale, a missing pair, a missing tag, per-pair and per-tag noise, poses ~20°
    off the measurements, with and without a trust region that binds; the export lists it, and a model
    exported before it (or with the graph of before the trust region) gets it from the CLI."""
    import shutil

    from udp_edge.features import motion_to_vector, vector_to_motion
    from udp_edge.map_guidance import combined_prior, refine
    from udp_edge.placement import PAIRS, Placement
    from udp_edge.rotations import angle_between_rotations, axis_angle_to_matrix

    m = posed_models["fp32"]
    assert m.manifest["refine"]["graph"] == "map_refine.onnx" and "map_refine.onnx" in verify(m.model_dir)
    assert m.refiner is not None
    N, scale = 10, 0.93
    truth = axis_angle_to_matrix(rng.normal(0, 0.4, (N, 24, 3)))
    sampled = truth @ axis_angle_to_matrix(rng.normal(0, 0.2, (N, 24, 3)))
    x0 = motion_to_vector(sampled, rng.normal(0, 0.5, (N, 3)))
    place = Placement(DEFAULT_PLACEMENT.joints, DEFAULT_PLACEMENT.offsets * scale)
    G, Jt = forward_kinematics(truth, np.zeros((N, 3)), REST_OFFSETS * scale)
    p = place.sensor_positions(G, Jt)
    d = np.linalg.norm(p[:, :, None] - p[:, None], axis=-1) + rng.normal(0, 0.01, (N, 6, 6))
    d = (d + np.swapaxes(d, 1, 2)) / 2
    mask = np.ones((N, 6, 6), bool)
    mask[:, 1, 4] = mask[:, 4, 1] = False
    ori = place.sensor_orientations(G) @ axis_angle_to_matrix(rng.normal(0, 0.03, (N, 6, 3)))
    ori[3, 0] = np.nan
    sd, so, sp = rng.uniform(0.005, 0.05, 15), np.radians([2.0, 2.0, 3.0, 3.0, 2.0, 1.0]), np.radians(10.0)
    pm = mask[:, PAIRS[:, 0], PAIRS[:, 1]]
    dp = np.where(pm, d[:, PAIRS[:, 0], PAIRS[:, 1]], 0.0)
    free = np.ones(72, bool)  # the joints no tag turns: their correction is 0 (numpy) or absent (the graph)
    free[m.refine_cols] = False
    prev = np.where(free, 0.0, rng.normal(0, 0.05, (N, 72)))  # a stream's previous correction (temporal prior)
    limit = np.radians(3.0)  # a trust region that binds: these poses need steps of 10-20° per joint
    for iters, st, ms in ((1, None, None), (3, None, None), (1, np.radians(4.0), None), (2, np.radians(4.0), None),
                          (1, None, limit), (3, np.radians(4.0), limit)):
        want, x = refine(sampled, x0[:, 144:], d, mask, ori, sd, so, sp, iters, REST_OFFSETS * scale, place,
                         prev=prev, sigma_t=st, return_correction=True, max_step=ms)
        s2, w = combined_prior(sp, st)
        got, corr = m.run_refine(x0, dp, pm, sd**2 / s2, ori, so**2 / s2, np.full(N, scale), iters,
                                 None if st is None else w * prev, ms)
        np.testing.assert_allclose(got[:, 144:], x0[:, 144:], atol=1e-6)  # translation as given (float32)
        moved = np.degrees(angle_between_rotations(sampled, want)).max()
        err = np.degrees(angle_between_rotations(want, vector_to_motion(got)[0]))
        assert (moved > 10.0 if ms is None else moved > 1.0) and err.max() < 0.01, (iters, st, moved, err.max())
        assert np.abs(x[:, free]).max() < 1e-12 and np.abs(corr[:, free]).max() == 0.0  # joints no tag turns
        np.testing.assert_allclose(corr, x, atol=2e-4)
        if ms is not None:  # no joint's correction moved past the trust region in any iteration
            start = w * prev if st is not None else np.zeros_like(prev)
            step = np.linalg.norm((x - start).reshape(N, 24, 3), axis=-1).max()
            assert step <= iters * ms * (1 + 1e-6), (np.degrees(step), iters)
            unlimited = refine(sampled, x0[:, 144:], d, mask, ori, sd, so, sp, iters, REST_OFFSETS * scale, place,
                               prev=prev, sigma_t=st)
            assert np.degrees(angle_between_rotations(unlimited, want)).max() > 1.0  # it did bind
    # a model exported before the graph existed: the CLI writes it and lists it, the model then loads it
    old = posed_models["fp32"].model_dir.parent / "no_refine"
    shutil.copytree(m.model_dir, old)
    man = json.loads((old / "manifest.json").read_text())
    del man["refine"], man["graphs"]["map_refine.onnx"]
    (old / "manifest.json").write_text(json.dumps(man))
    (old / "map_refine.onnx").unlink()
    assert OrtModel.load(old, threads=1).refiner is None
    r = subprocess.run([sys.executable, "-m", "export.refine_graph", str(old)], cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert "map_refine.onnx" in verify(old) and OrtModel.load(old, threads=1).refiner is not None
    # a graph of the inputs before the trust region ("udp-edge-refine/2") is not run: numpy refines instead
    man2 = json.loads((old / "manifest.json").read_text())
    man2["refine"]["inputs"] = "udp-edge-refine/2"
    (old / "manifest.json").write_text(json.dumps(man2))
    assert OrtModel.load(old, threads=1).refiner is None
    r = subprocess.run([sys.executable, "-m", "export.refine_graph", str(old / "nowhere")], cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 2 and r.stderr.strip().splitlines() == [
        f"error: {old / 'nowhere'}: no manifest.json (expected an exported model folder)"], r.stderr


def test_map_sampler_graph_matches_the_step_loop(posed_models, rng):
    """The fused 'map' graph = K calls of denoiser.onnx with numpy map_step guidance in between (float32),
    and the Poser's fused and loop paths with ori_noise give the same poses."""
    from udp_edge.diffusion import ddim_step
    from udp_edge.map_guidance import map_step
    from udp_edge.placement import PAIRS
    from udp_edge.poser import Poser
    from udp_edge.rotations import axis_angle_to_matrix

    m = posed_models["fp32"]
    entry = next(e for e, _ in m.samplers if e.get("guidance") == "map")
    sess = m.fused_sampler(entry["timesteps"], entry["t_start"], "map")
    assert sess is not None and m.fused_sampler(entry["timesteps"], entry["t_start"]) is not sess
    S, K = 6, 5
    inp = _sampler_inputs(m, rng, S)
    ori = axis_angle_to_matrix(rng.normal(0, 0.4, (1, S, 6, 3)))
    ori[0, 1, 2] = np.nan  # a missing tag
    sd, so, sp = np.full(15, 0.01), np.radians(np.full(6, 3.0)), np.radians(10.0)
    pm = inp["mask"][..., PAIRS[:, 0], PAIRS[:, 1]]
    got, gh, gc = m.run_sampler(sess, inp["x_T"], inp["cond"], inp["h0"], inp["c0"], inp["d"][..., PAIRS[:, 0], PAIRS[:, 1]] * pm,
                                pm, sd**2 / sp**2, 1.0, np.ones(1), ori, so**2 / sp**2)
    x = inp["x_T"][0]
    for k, t in enumerate(entry["timesteps"]):
        x0, h, c = m.run_denoiser(x[None], inp["cond"], [t], inp["h0"][k], inp["c0"][k])
        x0 = x0[0].astype(np.float64)
        if t <= entry["t_start"]:
            x0 = map_step(x0, inp["d"][0], inp["mask"][0], ori[0], sd, so, sp)
        x = ddim_step(m.schedule, x, x0, t, entry["timesteps"][k + 1] if k + 1 < K else -1)
    assert np.abs(got[0] - x).max() <= 5e-4
    # the Poser: fused and loop are the same arithmetic, push = estimate
    seq = synthesize(generate("mix", seconds=1.5, seed=3), noise="uip", seed=1)
    fused, loop = Poser(m, seed=2, ori_noise=3.0), Poser(m, seed=2, ori_noise=3.0, fused=False)
    assert fused._fused is sess and loop._fused is None
    a = fused.estimate(seq.acc, seq.ori, seq.dist, seq.mask)
    b = loop.estimate(seq.acc, seq.ori, seq.dist, seq.mask)
    assert np.abs(a.joints - b.joints).max() <= 1e-3
    fused.reset()
    pushed = [fused.push(SensorFrame(seq.acc[i], seq.ori[i], seq.dist[i], seq.mask[i])) for i in range(len(seq))]
    assert max(np.abs(q.joints - a.joints[i]).max() for i, q in enumerate(pushed)) <= 1e-4


def test_int8_sampler_is_per_frame_close_to_float32_and_batch_independent(posed_models, rng):
    import onnx

    q, f = posed_models["int8"], posed_models["fp32"]
    # an int8 export holds both precisions; the float32 one is what an fp32-only export writes
    assert [(e["graph"], e["lstm_weights"]) for e in q.manifest["samplers"]] == [
        ("sampler_ddim5.onnx", "fp32"), ("sampler_ddim5_int8.onnx", "int8"),
        ("sampler_ddim5_map.onnx", "fp32"), ("sampler_ddim5_map_int8.onnx", "int8")]
    assert q.precision == "int8" and f.precision == "fp32" and len(q.samplers) == 2
    assert "estimator_int8" not in q.manifest  # the tiny estimator fits L2: float32 sequence graph
    entry = q.samplers[0][0]
    assert entry["lstm_weights"] == "int8" and entry["frames_per_call"] == 1
    g = onnx.load(str(q.model_dir / entry["graph"]))
    ops = [n.op_type for n in g.graph.node]
    assert "LSTM" not in ops and ops.count("MatMulNBits") == 5 * q.manifest["dims"]["denoiser_layers"]
    inp = _sampler_inputs(q, rng, S=8, B=3)
    got, h, c = _run_fused(q, inp, 1.0)  # 8 frames: run_sampler steps the one-frame graph through them
    ref, rh, rc = _run_fused(f, inp, 1.0)
    assert got.shape == ref.shape == (3, 8, 147) and h.shape == rh.shape
    # 8-bit weights and activations: close to float32, not equal
    err = np.abs(got - ref)
    assert 0 < err.max() <= 1e-2 and err.mean() <= 5e-4, (err.max(), err.mean())  # measured 2e-3 / 4e-5
    # each stream's result is its own: the same with the other streams of the batch or without them (also
    # for the packaged model at batch 16, where onnxruntime picks its batched kernels)
    packaged = OrtModel.load(None, threads=1)
    for m, B in ((q, 3), (packaged, 16)):
        inp = _sampler_inputs(m, rng, S=1, B=B)
        got, h, c = _run_fused(m, inp, 1.0)
        for b in range(B):
            one = {k: (v[:, :, b : b + 1] if k in ("h0", "c0") else v[b : b + 1] if k != "damp" else v) for k, v in inp.items()}
            alone, ah, ac = _run_fused(m, one, 1.0)
            assert np.abs(alone[0] - got[b]).max() <= 1e-5 and np.abs(ah[:, :, 0] - h[:, :, b]).max() <= 1e-5, (B, b)


def test_int8_estimator_graph_and_its_re_warm_spread_over_the_history_frames(posed_models, rng):
    """The one-frame 8-bit Rotation Estimator: close to the float32 one; the Poser re-warms it for the next
    segment over the history frames as they arrive, to the state a re-warm at the segment start gives."""
    from udp_edge.poser import Poser, SensorFrame

    q, f = posed_models["int8_re"], posed_models["fp32"]
    assert q.estimator_per_frame and not f.estimator_per_frame
    assert q.manifest["estimator_int8"] == {"graph": "rotation_estimator_int8.onnx", "frames_per_call": 1}
    assert "rotation_estimator_int8.onnx" in verify(q.model_dir)
    md = q.manifest["dims"]
    feat, X = rng.normal(size=(2, 7, 145)) * 0.5, rng.normal(size=(2, 7, 6, 3)) * 0.3
    z = np.zeros((md["estimator_layers"], 2, md["estimator_hidden"]), np.float32)
    got, ref = q.run_estimator(feat, X, X, z, z), f.run_estimator(feat, X, X, z, z)
    assert got[0].shape == ref[0].shape == (2, 7, 6, 3) and got[2].shape == ref[2].shape
    assert 0 < np.abs(got[0] - ref[0]).max() <= 5e-2
    seq = synthesize(generate("mix", seconds=2.5, seed=4), noise="uip", seed=2)
    p = Poser(q, seed=1, prefetch=False)  # the re-warmed state is read before the next segment starts
    N, H = p.N, p.H
    for i in range(N - 1):  # up to the last frame of the first segment
        p.push(SensorFrame(seq.acc[i], seq.ori[i], seq.dist[i], seq.mask[i]))
    p.push(SensorFrame(seq.acc[N - 1], seq.ori[N - 1], seq.dist[N - 1], seq.mask[N - 1]))
    st = p._st
    hist = [np.stack([h[k] for h in st.hist_in[-H:]])[None] for k in range(3)]
    z1 = np.zeros((md["estimator_layers"], 1, md["estimator_hidden"]), np.float32)
    _, _, wh, wc = q.run_estimator(*hist, z1, z1)
    assert st.warm_h is not None and np.abs(st.warm_h - wh).max() <= 1e-6 and np.abs(st.warm_c - wc).max() <= 1e-6
    # with the next segment started in the worker after the segment's last push, that state is its estimator's
    pf = Poser(q, seed=1)
    for i in range(N):
        pf.push(SensorFrame(seq.acc[i], seq.ori[i], seq.dist[i], seq.mask[i]))
    pf._st.pending.result()
    assert pf._st.warm_h is None and np.abs(pf._st.re_h - wh).max() <= 1e-6 and np.abs(pf._st.re_c - wc).max() <= 1e-6
    # push = estimate across segment starts, and estimate_batch = one at a time
    a = Poser(q, seed=1).estimate(seq.acc, seq.ori, seq.dist, seq.mask)
    b = Poser(q, seed=1)
    pushed = np.stack([b.push(SensorFrame(seq.acc[i], seq.ori[i], seq.dist[i], seq.mask[i])).joints for i in range(len(seq))])
    assert a.quality.segment_start.sum() >= 2 and np.abs(pushed - a.joints).max() <= 1e-4
    two = Poser(q, seed=1).estimate_batch([(seq.acc, seq.ori, seq.dist, seq.mask), (seq.acc[:70], seq.ori[:70], seq.dist[:70])])
    assert np.abs(two[0].joints - a.joints).max() <= 1e-4


@pytest.mark.parametrize("K", [64, 200])  # 200: not a multiple of the block, padded
def test_pack_matmul_nbits_round_trip_and_onnxruntime_kernel(rng, K):
    """8-bit packing: each block's peak maps to -128, every weight within half a step of its value (a value
    near minus the peak clips to +127, one step), and onnxruntime's MatMulNBits on the packed operands =
    x @ (dequantized W) up to the int8 activations."""
    from onnx import TensorProto, helper, numpy_helper

    from export.sampler_graph import CELL_BLOCK, pack_matmul_nbits

    N = 48
    w = rng.normal(size=(K, N)).astype(np.float32) * 0.1
    w[:, 5] = 0.0  # an all-zero column
    B, sc = pack_matmul_nbits(w)
    nb = -(-K // CELL_BLOCK)
    assert B.shape == (N, nb, CELL_BLOCK) and B.dtype == np.uint8 and sc.shape == (N * nb,)
    deq = ((B.astype(np.float32) - 128.0) * sc.reshape(N, nb, 1)).reshape(N, -1)[:, :K].T
    step = np.repeat(np.abs(sc.reshape(N, nb)), CELL_BLOCK, 1)[:, :K].T
    err = np.abs(deq - w)
    clipped = np.abs(w) > 127.5 * step
    assert np.all(err[~clipped] <= 0.5 * step[~clipped] + 1e-7) and np.all(err <= step + 1e-7)
    assert np.all(deq[:, 5] == 0)
    assert np.all(B[np.arange(N) != 5].min(-1) == 0)  # the peak of every non-zero block is code 0 (-128)
    node = helper.make_node("MatMulNBits", ["x", "B", "s"], ["y"], domain="com.microsoft", K=K, N=N, bits=8,
                            block_size=CELL_BLOCK, accuracy_level=4)
    g = helper.make_graph([node], "g", [helper.make_tensor_value_info("x", TensorProto.FLOAT, [None, K])],
                          [helper.make_tensor_value_info("y", TensorProto.FLOAT, [None, N])],
                          [numpy_helper.from_array(B, "B"), numpy_helper.from_array(sc, "s")])
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17), helper.make_opsetid("com.microsoft", 1)])
    x = rng.normal(size=(3, K)).astype(np.float32)
    y = ort.InferenceSession(m.SerializeToString(), providers=["CPUExecutionProvider"]).run(None, {"x": x})[0]
    ref = x @ deq
    assert np.abs(y - ref).max() <= 2e-2 * np.abs(ref).max()


def test_recover_reads_the_checkpoint_back_from_the_graphs(tiny_run, posed_models, tmp_path):
    """export.recover: the weights read back from an exported model's float32 graphs are the trained ones, bit
    for bit (the tiny run's and a posed model's), and a re-export of them writes the same graphs; one-line
    errors for a folder that is no model and a model that lacks a graph."""
    import hashlib
    import shutil

    from export.onnx import export_model, load_run
    from export.recover import check, recover

    model, manifest = recover(tiny_run["model_dir"])
    want = tiny_run["model"].state_dict()
    assert set(model.state_dict()) == set(want)
    for k, v in model.state_dict().items():
        assert torch.equal(v, want[k]), k
    assert check(model, tiny_run["model_dir"]) < 1e-5
    assert check(recover(posed_models["fp32"].model_dir)[0], posed_models["fp32"].model_dir) < 1e-5
    r = subprocess.run([sys.executable, "-m", "export.recover", str(tiny_run["model_dir"]), "--out", str(tmp_path / "run")],
                       cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 0 and "recovered from" in r.stdout, r.stderr
    again, _ = load_run(tmp_path / "run")
    export_model(again, tmp_path / "model", {"test": True}, lstm_weights="fp32", ori_noise=None)
    for g in ("denoiser.onnx", "denoiser_prefix.onnx", "rotation_estimator.onnx", "sampler_ddim5.onnx"):
        a, b = ((d / g).read_bytes() for d in (tiny_run["model_dir"], tmp_path / "model"))
        assert hashlib.sha256(a).digest() == hashlib.sha256(b).digest(), g
    r = subprocess.run([sys.executable, "-m", "export.recover", str(tmp_path), "--out", str(tmp_path / "x")], cwd=ROOT,
                       capture_output=True, text=True)
    assert r.returncode == 2 and r.stderr.strip().splitlines() == [
        f"error: {tmp_path}: no manifest.json (expected an exported model folder)"], r.stderr
    broken = tmp_path / "broken"
    shutil.copytree(tiny_run["model_dir"], broken)
    (broken / "denoiser_prefix.onnx").unlink()
    r = subprocess.run([sys.executable, "-m", "export.recover", str(broken), "--out", str(tmp_path / "y")], cwd=ROOT,
                       capture_output=True, text=True)
    assert r.returncode == 2 and r.stderr.strip().splitlines() == [
        f"error: {broken / 'denoiser_prefix.onnx'}: missing (recovering needs the float32 graphs of an exported model)"]
    assert not (tmp_path / "y").exists()


def test_bench_graph_ab_times_two_exports_of_a_graph_and_names_a_missing_one(posed_models, tmp_path):
    """benchmarks/bench_graph_ab.py on the posed model's float32 and int8 exports: their refinement graphs (no
    weights, so the same graph) give equal outputs, every batch row has its timings and its ratio; a folder
    without the graph is one error line."""
    int8, fp32 = posed_models["int8"].model_dir, posed_models["fp32"].model_dir
    out = tmp_path / "ab.json"
    r = subprocess.run([sys.executable, "benchmarks/bench_graph_ab.py", str(fp32), str(int8), "--graphs", "map_refine.onnx",
                        "--batch", "1,3", "--rounds", "2", "--calls", "3", "--json", str(out)], cwd=ROOT, capture_output=True,
                       text=True)
    assert r.returncode == 0, r.stderr
    res = json.loads(out.read_text())
    rows = res["graphs"]["map_refine.onnx"]
    assert [x["batch"] for x in rows] == [1, 3]
    for x in rows:  # the refinement graph has no weights: both exports write the same one
        assert x["max_output_diff"] == 0.0
        for k in "AB":
            assert 0 < x[k]["min_ms"] <= x[k]["median_ms"] <= x[k]["max_ms"]
        assert x["B_over_A"] == pytest.approx(x["B"]["median_ms"] / x["A"]["median_ms"], abs=1e-3)
    r = subprocess.run([sys.executable, "benchmarks/bench_graph_ab.py", str(fp32), str(tmp_path), "--graphs", "map_refine.onnx"],
                       cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 2 and r.stderr.strip().splitlines() == [f"bench_graph_ab: {tmp_path / 'map_refine.onnx'}: missing"]

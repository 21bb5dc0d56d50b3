"""The authors' procedure used as the benchmarks' baseline: full-mesh skinning guidance, SMPL .npz loading."""
import json

import numpy as np
import pytest
import torch

from conftest import random_rotations
from export.fk_jacobian import FKJacobian
from export.reference import (SENSOR_VERTICES, SMPL_VERTICES, MeshSkinning, SensorPoints, guidance_gradient,
                              load_smpl_npz, reference_sample, stand_in_mesh)
from udp_edge.features import estimator_input, imu_features
from udp_edge.layout import spatial_layout
from udp_edge.placement import DEFAULT_PLACEMENT
from udp_edge.procedural import generate
from udp_edge.rotations import matrix_to_rotation_6d
from udp_edge.skeleton import REST_OFFSETS
from udp_edge.synthesis import synthesize


def _pose6d(rng, B):
    return torch.as_tensor(matrix_to_rotation_6d(random_rotations(rng, (B, 24))).reshape(B, 144), dtype=torch.float32)


def test_stand_in_mesh_has_smpl_size_and_puts_sensor_vertices_on_the_mounts():
    mesh = stand_in_mesh()
    assert mesh.v_template.shape == (SMPL_VERTICES, 3) and mesh.weights.shape == (SMPL_VERTICES, 24)
    assert mesh.J_regressor.shape == (24, SMPL_VERTICES) and mesh.shapedirs.shape == (SMPL_VERTICES, 3, 10)
    np.testing.assert_allclose(mesh.weights.sum(1), 1.0, atol=1e-6)
    rest = DEFAULT_PLACEMENT.rest_positions(REST_OFFSETS)
    np.testing.assert_allclose(mesh.v_template[list(SENSOR_VERTICES)], rest, atol=1e-6)


def test_full_mesh_skinning_gives_the_sensor_points_and_the_same_guidance_gradient(rng):
    pose = _pose6d(rng, 7)
    skin, pts = MeshSkinning(stand_in_mesh()), SensorPoints()
    a, b = skin(pose, 1.1), pts(pose, 1.1)
    ps, _ = FKJacobian()(pose, torch.full((7, 1), 1.1))
    d = lambda p: (p[:, :, None] - p[:, None]).norm(dim=-1)  # noqa: E731
    np.testing.assert_allclose(d(a).numpy(), d(b).numpy(), atol=2e-5)
    np.testing.assert_allclose(b.numpy(), ps.numpy(), atol=2e-5)
    x0 = torch.cat([pose, torch.zeros(7, 3)], 1)
    meas = d(b).detach() + torch.as_tensor(rng.normal(0, 0.03, (7, 6, 6)), dtype=torch.float32)
    ga, gb = guidance_gradient(x0, meas, skin, 1.1), guidance_gradient(x0, meas, pts, 1.1)
    assert ga.abs().max() > 1e-3  # the distances are off, so there is something to pull
    np.testing.assert_allclose(ga.numpy(), gb.numpy(), rtol=1e-3, atol=1e-4 * float(ga.abs().max()))
    assert torch.all(ga[:, :6] == 0) and torch.all(ga[:, 144:] == 0)


def _write_npz(path, V, **drop):
    rng = np.random.default_rng(0)
    arrays = {"v_template": rng.normal(size=(V, 3)), "shapedirs": rng.normal(size=(V, 3, 10)),
              "J_regressor": np.abs(rng.normal(size=(24, V))), "weights": np.full((V, 24), 1 / 24),
              "kintree_table": np.stack([np.r_[-1, np.arange(23)], np.arange(24)])}
    from udp_edge.skeleton import PARENTS

    arrays["kintree_table"][0, 1:] = PARENTS[1:]
    arrays.update(drop)
    np.savez(path, **{k: v for k, v in arrays.items() if v is not None})


def test_load_smpl_npz_reads_a_user_file_and_names_what_is_wrong(tmp_path):
    p = tmp_path / "smpl.npz"
    _write_npz(p, 40)
    mesh = load_smpl_npz(p, sensor_vertices=range(6))
    assert mesh.v_template.shape == (40, 3) and mesh.v_template.dtype == np.float32 and mesh.source == str(p)
    # the rest pose reproduces the template (up to the root joint's position)
    skin = MeshSkinning(mesh)
    eye6 = torch.as_tensor(np.tile([1.0, 0, 0, 0, 1, 0], 24)[None], dtype=torch.float32)
    j0 = mesh.J_regressor[0] @ mesh.v_template
    np.testing.assert_allclose(skin(eye6, 1.0)[0].numpy(), mesh.v_template[:6] - j0, atol=1e-4)
    with pytest.raises(ValueError, match=r"smpl\.npz: sensor vertices \[1961, .*out of range for a mesh of 40"):
        load_smpl_npz(p)
    _write_npz(tmp_path / "a.npz", 40, weights=None)
    with pytest.raises(ValueError, match=r"a\.npz: SMPL \.npz lacks weights"):
        load_smpl_npz(tmp_path / "a.npz", sensor_vertices=range(6))
    _write_npz(tmp_path / "b.npz", 40, J_regressor=np.zeros((23, 40)))
    with pytest.raises(ValueError, match=r"b\.npz: J_regressor: expected shape \(24, V\) with V = 40 vertices, got \(23, 40\)"):
        load_smpl_npz(tmp_path / "b.npz", sensor_vertices=range(6))
    _write_npz(tmp_path / "s.npz", 40, shapedirs=np.zeros((40, 3)))
    with pytest.raises(ValueError, match=r"s\.npz: shapedirs: expected shape \(V, 3, S\) with V = 40 vertices, got \(40, 3\)"):
        load_smpl_npz(tmp_path / "s.npz", sensor_vertices=range(6))
    _write_npz(tmp_path / "c.npz", 40, kintree_table=np.zeros((2, 24), int))
    with pytest.raises(ValueError, match=r"c\.npz: kintree_table: expected the SMPL-24 tree"):
        load_smpl_npz(tmp_path / "c.npz", sensor_vertices=range(6))
    np.save(tmp_path / "e.npy", np.zeros(3))
    with pytest.raises(ValueError, match=r"e\.npy: not a readable SMPL \.npz \(one array"):
        load_smpl_npz(tmp_path / "e.npy")
    (tmp_path / "d.npz").write_bytes(b"not a zip")
    with pytest.raises(ValueError, match=r"d\.npz: not a readable SMPL \.npz"):
        load_smpl_npz(tmp_path / "d.npz")


def test_reference_sample_runs_chunks_with_history_and_both_guidance_modes(tiny_run):
    seq = synthesize(generate("walk", seconds=2.0, seed=4), noise="clean", seed=0)
    lay = spatial_layout(seq.dist, seq.mask)
    x_imu = imu_features(seq.acc, seq.ori, lay.dist)
    assert estimator_input(x_imu, lay.resolved, lay.mirrored, np.float64(1.0)).shape[0] == len(seq)
    model = tiny_run["model"]
    kw = dict(chunk=40, T=8, t_start=3, chunks=2, seed=1)
    a = reference_sample(model, x_imu, lay.resolved, lay.mirrored, lay.dist, guidance="mesh", **kw)
    b = reference_sample(model, x_imu, lay.resolved, lay.mirrored, lay.dist, guidance="sensors", **kw)
    c = reference_sample(model, x_imu, lay.resolved, lay.mirrored, lay.dist, guided=False, **kw)
    assert a["x"].shape == (80, 147) and a["chunk_s"].shape == a["chunk_cpu_s"].shape == (2,) and np.all(np.isfinite(a["x"]))
    assert np.all(a["chunk_cpu_s"] > 0)
    # same gradient up to float32 round-off, which the chain amplifies at a few frames: compare typical values
    assert np.median(np.abs(a["x"] - b["x"])) < 1e-3
    assert np.median(np.abs(a["x"] - c["x"])) > 0.05  # guidance does act
    with pytest.raises(ValueError, match="guidance: expected 'mesh' or 'sensors', got 'smpl'"):
        reference_sample(model, x_imu, lay.resolved, lay.mirrored, lay.dist, guidance="smpl", **kw)


def test_bench_targets_only_reports_both_baselines_and_ratios_from_its_own_rows(tiny_run, tmp_path, capsys):
    from udp_edge.cli import main

    # one 170-frame chunk of the reference per row (2 by default): each is ~10 s of full-mesh guidance
    assert main(["bench", "--model", str(tiny_run["model_dir"]), "--run", str(tiny_run["run"]), "--targets-only",
                 "--frames", "30", "--reference-chunks", "1", "--json", str(tmp_path / "b.json")]) == 0
    r = json.loads((tmp_path / "b.json").read_text())["edge"]
    assert r["reference_style_ddpm50_torch_b1"]["chunks"] == r["reference_style_ddpm50_torch_b1_1thread"]["chunks"] == 1
    assert set(r) == {"ddim5_guided", "ddim5_guided_1thread", "ddim5_guided_2thread_frames", "ddim5_guided_1thread_fp32",
                      "ddim5_guided_unrefined", "ddim5_guided_frame_by_frame", "ddim5_guided_distances", "ddim5_guided_map_loop", "ddim5_guided_batch16_2workers_fp32",
                      "ddim5_guided_distance_sampler", "ddim5_guided_no_trust_region",
                      "reference_style_ddpm50_torch_b1", "ratios_vs_reference",
                      "reference_style_ddpm50_torch_b1_sensors", "ratios_vs_reference_sensors",
                      "reference_style_ddpm50_torch_b1_1thread", "ratios_vs_reference_1thread",
                      "speed_probe_start", "speed_probe_end"}
    probe = r["speed_probe_start"]
    assert 0 < probe["min"] <= probe["sampler_call_ms_median"] <= probe["max"]
    ref, s1 = r["reference_style_ddpm50_torch_b1"], r["ddim5_guided_1thread"]["streaming"]
    assert ref["guidance"] == "mesh" and r["reference_style_ddpm50_torch_b1_sensors"]["guidance"] == "sensors"
    assert ref["per_frame_compute_ms"] == pytest.approx(ref["chunk_compute_s_median"] / 170 * 1e3)
    assert r["ratios_vs_reference"]["compute_per_frame_x_1thread"] == pytest.approx(ref["per_frame_compute_ms"] / s1["mean_ms"])
    assert r["reference_style_ddpm50_torch_b1_1thread"]["torch_threads"] == 1 and ref["torch_threads"] == 2
    # CPU time: all threads of the process, so a one-thread reference's is about its wall time
    assert 0 < ref["per_frame_cpu_ms"] and 0 < s1["cpu_mean_ms"]
    assert r["ratios_vs_reference"]["cpu_per_frame_x_1thread"] == pytest.approx(ref["per_frame_cpu_ms"] / s1["cpu_mean_ms"])
    s2f = r["ddim5_guided_2thread_frames"]["streaming"]
    assert r["ratios_vs_reference"]["compute_per_frame_x_2thread_frames"] == pytest.approx(ref["per_frame_compute_ms"] / s2f["mean_ms"])
    assert s1["passes"] == 5 and s1["min_ms"] <= s1["p50_ms"] <= s1["p99_ms"] <= s1["max_ms"]
    assert "reference_sensors {" in capsys.readouterr().out


def test_bench_paced_only_pushes_at_the_frame_rate_for_each_live_setting(tiny_run, tmp_path):
    from udp_edge.cli import main

    # the tiny model's segments are 40 frames: 44 frames hold one segment start after the 5 warm-up frames
    assert main(["bench", "--model", str(tiny_run["model_dir"]), "--paced-only", "--frames", "44",
                 "--json", str(tmp_path / "p.json")]) == 0
    r = json.loads((tmp_path / "p.json").read_text())["edge"]
    rows = {"ddim5_guided_paced", "ddim5_guided_paced_no_prefetch", "ddim5_guided_paced_2thread_frames"}
    assert set(r) == rows | {"speed_probe_start", "speed_probe_end"}  # no reference without --run
    for k in rows:
        st = r[k]["streaming"]
        assert st["fps"] == 60.0 and st["passes"] == 3 and st["frames"] == 3 * (44 - 5)
        assert st["min_ms"] <= st["segment_start_ms_median"] <= st["max_ms"]
        assert 0 <= st["frames_over_period"] <= st["frames"] and st["min_ms"] <= st["p50_ms"] <= st["max_ms"]
        assert st["cpu_mean_ms"] > 0

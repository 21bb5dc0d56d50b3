"""Poser speed on 2 cores (onnxruntime intra-op threads = 2), side by side with a reference-style run.

    taskset -c 0,1 python benchmarks/bench_poser.py --model udp_edge/models/default [--paper] [--json out.json]

Measures, on the same synthesized clip and the same weights:
* streaming ``push``: per-frame compute p50 / p99 / max (ms), for DDIM 5/10/25 and DDPM 50, guided and not;
* offline ``estimate``: frames/s, and ``estimate_batch`` over 16 independent 12 s recordings;
* DDIM-5 guided with the fused per-frame graph (default) and with the per-step loop, 1 and 2 ORT threads;
* the same DDIM-5 guided streaming and offline runs with the model's float32 sequence graphs
  (``precision='fp32'``) against its default 8-bit per-frame ones;
* reference-style procedure (spec §3.3/§10): 170-frame chunks, DDPM 50, torch eager, batch 1, x̂₀ guidance
  by autograd for t ≤ 20; its latency is the chunk length plus the chunk's compute.
``--paper`` adds the ``paper`` config (512 × 2 denoiser, 512 × 3 estimator) with untrained weights.
"""
from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from udp_edge.poser import Poser, SensorFrame
from udp_edge.procedural import generate
from udp_edge.synthesis import synthesize

ROOT = Path(__file__).resolve().parents[1]


def streaming(model_dir, seq, steps, sampler, guided, frames, threads=2, fused=True, precision="int8", passes=3):
    """``passes`` runs over the clip from a fresh stream (this VM's speed drifts by 10-40 %): p50 / p99 are
    the medians over the passes, with the passes' lowest and highest p50; min / max over all frames."""
    p = Poser.load(model_dir, steps=steps, sampler=sampler, guidance=None if guided else 0.0, threads=threads,
                   fused=fused, precision=precision)
    runs = []
    for _ in range(passes):
        p.reset()
        ms = []
        for i in range(frames):
            t = time.perf_counter()
            p.push(SensorFrame(seq.acc[i], seq.ori[i], seq.dist[i], seq.mask[i]))
            ms.append((time.perf_counter() - t) * 1e3)
        runs.append(np.array(ms[5:]))
    p50 = [float(np.percentile(r, 50)) for r in runs]
    return {"p50_ms": float(np.median(p50)), "p99_ms": float(np.median([np.percentile(r, 99) for r in runs])),
            "p50_ms_passes_min": min(p50), "p50_ms_passes_max": max(p50), "passes": passes,
            "max_ms": float(max(r.max() for r in runs)), "min_ms": float(min(r.min() for r in runs))}


def offline(model_dir, seq, steps, sampler, guided, repeats=3, fused=True, precision="int8"):
    p = Poser.load(model_dir, steps=steps, sampler=sampler, guidance=None if guided else 0.0, threads=2, fused=fused,
                   precision=precision)
    r = []
    for _ in range(repeats):
        p.reset()
        t = time.perf_counter()
        p.estimate(seq.acc, seq.ori, seq.dist, seq.mask)
        r.append(len(seq) / (time.perf_counter() - t))
    return {"frames_per_s_median": float(np.median(r)), "min": float(min(r)), "max": float(max(r))}


def offline_batch(model_dir, seqs, guided, repeats=3, workers=1, precision="int8"):
    """``estimate_batch`` over independent recordings (what ``udp-edge evaluate`` does): ORT threads = 2 in
    one worker, or one ORT thread in each of ``workers`` threads."""
    p = Poser.load(model_dir, steps=5, guidance=None if guided else 0.0, threads=2 if workers == 1 else 1, precision=precision)
    recs = [(s.acc, s.ori, s.dist, s.mask) for s in seqs]
    n = sum(len(s) for s in seqs)
    r = []
    for _ in range(repeats):
        t = time.perf_counter()
        p.estimate_batch(recs, workers=workers)
        r.append(n / (time.perf_counter() - t))
    return {"recordings": len(seqs), "frames": n, "workers": workers, "frames_per_s_median": float(np.median(r)), "min": float(min(r)),
            "max": float(max(r))}


def reference_style(run_or_model, seq, chunk=170, T=50, guided=True, chunks=2):
    """Torch eager, batch 1, DDPM over 170-frame chunks with the full-window denoiser (prefix recomputed)."""
    import torch

    from export.fk_jacobian import FKJacobian
    from udp_edge.diffusion import Schedule
    from udp_edge.features import estimator_input, imu_features
    from udp_edge.layout import spatial_layout

    torch.set_num_threads(2)
    model = run_or_model.eval()
    sch = Schedule.linear_alpha_bar(T)
    lay = spatial_layout(seq.dist, seq.mask)
    x_imu = imu_features(seq.acc, seq.ori, lay.dist)
    feat = estimator_input(x_imu, lay.resolved, lay.mirrored, np.float64(1.0))
    fk = FKJacobian()
    H = model.cfg.history
    times = []
    gen = torch.Generator().manual_seed(0)
    for c in range(chunks):
        sl = slice(c * chunk, (c + 1) * chunk)
        t0 = time.perf_counter()
        with torch.no_grad():
            f = torch.as_tensor(feat[sl][None], dtype=torch.float32)
            X = torch.as_tensor(lay.resolved[sl][None], dtype=torch.float32)
            Xb = torch.as_tensor(lay.mirrored[sl][None], dtype=torch.float32)
            h0 = torch.zeros(model.estimator.layers, 1, model.estimator.hidden)
            P, Pb, _, _ = model.estimator(f, X, Xb, h0, h0)
            from export.models import condition as tcond
            cond = tcond(torch.as_tensor(x_imu[sl][None], dtype=torch.float32), P, Pb, torch.ones(1))
        hist = torch.zeros(1, H, 147)
        ar = torch.tensor([float(c > 0)])
        x = torch.randn(1, chunk, 147, generator=gen)
        d = torch.as_tensor(np.nan_to_num(lay.dist[sl]), dtype=torch.float32)
        for t in range(T - 1, -1, -1):
            tt = torch.tensor([t])
            with torch.no_grad():
                x0 = model.denoiser(x, cond, tt, hist, ar)
            mu = sch.c1[t] * x0 + sch.c2[t] * x
            if guided and 0 < t <= 20:
                leaf = x0.detach().requires_grad_(True)
                ps, _ = fk(leaf[0, :, :144], torch.ones(chunk, 1))
                dh = (ps[:, :, None] - ps[:, None]).norm(dim=-1)
                loss = ((dh - d) ** 2).sum()
                g = -torch.autograd.grad(loss, leaf)[0]
                g[..., :6] = 0
                g[..., 144:] = 0
                mu = mu + 800.0 * sch.posterior_var[t] * g
            x = mu + (float(np.sqrt(sch.posterior_var[t])) * torch.randn(x.shape, generator=gen) if t > 0 else 0.0)
        times.append(time.perf_counter() - t0)
    per_frame_ms = np.array(times) / chunk * 1e3
    return {"chunk_compute_s_median": float(np.median(times)), "per_frame_compute_ms": float(np.median(per_frame_ms)),
            "latency_worst_s": float(chunk / 60.0 + max(times)), "latency_mean_s": float(chunk / 2 / 60.0 + np.median(times))}


def export_untrained(cfg_name):
    from export.models import CONFIGS, UDPModel
    from export.onnx import export_model

    import torch

    torch.manual_seed(0)
    m = UDPModel(CONFIGS[cfg_name]).eval()
    d = Path(tempfile.mkdtemp()) / cfg_name
    export_model(m, d, {"untrained": True})
    return m, d


def load_torch(model_dir):
    """Torch weights matching an exported model: from the run named in its manifest, else None."""
    man = json.loads((Path(model_dir) / "manifest.json").read_text())
    run = man.get("training", {}).get("run_dir")
    if run and (Path(run) / "best.pt").is_file():
        from export.onnx import load_run

        return load_run(Path(run))[0]
    return None


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--model", default=str(ROOT / "udp_edge" / "models" / "default"))
    ap.add_argument("--run", default=None, help="training run dir of --model (for the torch reference-style run)")
    ap.add_argument("--paper", action="store_true")
    ap.add_argument("--frames", type=int, default=400)
    ap.add_argument("--json", default=None)
    a = ap.parse_args(argv)
    seq = synthesize(generate("mix", seconds=12, seed=3), noise="uip", seed=1)
    models = {"edge": (a.model, None)}
    if a.run:
        from export.onnx import load_run

        models["edge"] = (a.model, load_run(Path(a.run))[0])
    if a.paper:
        tm, d = export_untrained("paper")
        models["paper"] = (d, tm)
    out = {"cpu_affinity": sorted(os.sched_getaffinity(0)), "ort_threads": 2, "clip_frames": len(seq)}
    for name, (mdir, tmodel) in models.items():
        res = {}
        for sampler, steps in (("ddim", 5), ("ddim", 10), ("ddim", 25), ("ddpm", 50)):
            for guided in (True, False):
                key = f"{sampler}{steps}_{'guided' if guided else 'unguided'}"
                n = a.frames if steps <= 10 else a.frames // 4
                res[key] = {"streaming": streaming(mdir, seq, steps, sampler, guided, n, passes=3 if steps <= 10 else 1),
                            "offline": offline(mdir, seq, steps, sampler, guided, repeats=3 if steps <= 10 else 1)}
                print(name, key, json.dumps(res[key]), flush=True)
        # the fused per-frame graph against the per-step loop, and 1 vs 2 onnxruntime threads
        res["ddim5_guided_loop"] = {"streaming": streaming(mdir, seq, 5, "ddim", True, a.frames, fused=False),
                                    "offline": offline(mdir, seq, 5, "ddim", True, fused=False)}
        res["ddim5_guided_1thread"] = {"streaming": streaming(mdir, seq, 5, "ddim", True, a.frames, threads=1)}
        res["ddim5_unguided_1thread"] = {"streaming": streaming(mdir, seq, 5, "ddim", False, a.frames, threads=1)}
        batch = [synthesize(generate(k, seconds=12, seed=10 + i), noise="uip", seed=i)
                 for i, k in enumerate(["walk", "mix", "arms", "squat", "turn", "mix", "walk", "arms"] * 2)]
        res["ddim5_guided_batch16"] = {"offline": offline_batch(mdir, batch, True)}
        res["ddim5_unguided_batch16"] = {"offline": offline_batch(mdir, batch, False)}
        res["ddim5_guided_batch16_2workers"] = {"offline": offline_batch(mdir, batch, True, workers=2)}
        res["ddim5_guided_loop_1thread"] = {"streaming": streaming(mdir, seq, 5, "ddim", True, a.frames, threads=1,
                                                                   fused=False)}
        extra = ["ddim5_guided_loop", "ddim5_guided_1thread", "ddim5_unguided_1thread", "ddim5_guided_batch16",
                 "ddim5_unguided_batch16", "ddim5_guided_batch16_2workers", "ddim5_guided_loop_1thread"]
        # the same weights through the float32 sequence graphs (precision='fp32'), side by side
        res["ddim5_guided_1thread_fp32"] = {"streaming": streaming(mdir, seq, 5, "ddim", True, a.frames, threads=1, precision="fp32"),
                                            "offline": offline(mdir, seq, 5, "ddim", True, precision="fp32")}
        res["ddim5_guided_batch16_fp32"] = {"offline": offline_batch(mdir, batch, True, precision="fp32")}
        res["ddim5_guided_batch16_2workers_fp32"] = {"offline": offline_batch(mdir, batch, True, workers=2, precision="fp32")}
        extra += ["ddim5_guided_1thread_fp32", "ddim5_guided_batch16_fp32", "ddim5_guided_batch16_2workers_fp32"]
        for k in extra:
            print(name, k, json.dumps(res[k]), flush=True)
        if tmodel is not None:
            ref = reference_style(tmodel, seq)
            res["reference_style_ddpm50_torch_b1"] = ref
            s5 = res["ddim5_guided"]["streaming"]
            s1 = res["ddim5_guided_1thread"]["streaming"]
            res["ratios_vs_reference"] = {
                "latency_x": ref["latency_mean_s"] * 1e3 / s5["p50_ms"],
                "compute_per_frame_x": ref["per_frame_compute_ms"] / s5["p50_ms"],
                "compute_per_frame_x_1thread": ref["per_frame_compute_ms"] / s1["p50_ms"],
                "compute_per_frame_x_offline_batch": ref["per_frame_compute_ms"]
                / (1e3 / res["ddim5_guided_batch16"]["offline"]["frames_per_s_median"]),
                "compute_per_frame_x_offline_batch_2workers": ref["per_frame_compute_ms"]
                / (1e3 / res["ddim5_guided_batch16_2workers"]["offline"]["frames_per_s_median"]),
                "compute_per_frame_x_offline_batch_2workers_fp32": ref["per_frame_compute_ms"]
                / (1e3 / res["ddim5_guided_batch16_2workers_fp32"]["offline"]["frames_per_s_median"]),
                "compute_per_frame_x_same_sampler_ddpm50": ref["per_frame_compute_ms"] / res["ddpm50_guided"]["streaming"]["p50_ms"],
                "int8_vs_fp32_streaming_p50_x": res["ddim5_guided_1thread_fp32"]["streaming"]["p50_ms"] / s1["p50_ms"],
            }
            print(name, "reference", json.dumps(ref), json.dumps(res["ratios_vs_reference"]), flush=True)
        out[name] = res
    if a.json:
        Path(a.json).write_text(json.dumps(out, indent=1))
    return out


if __name__ == "__main__":
    main()

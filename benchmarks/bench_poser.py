"""Poser speed on 2 cores (onnxruntime intra-op threads = 2), side by side with a reference-style run.

    taskset -c 0,1 python benchmarks/bench_poser.py --model udp_edge/models/default --run runs/edge \
        [--paper] [--targets-only | --paced-only] [--smpl SMPL_NEUTRAL.npz] [--json out.json]

Measures, on the same synthesized clip and the same weights:
* streaming ``push``: per-frame compute p50 / p99 / max (ms), for DDIM 5/10/25 and DDPM 50, guided and not;
* the same DDIM-5 guided ``push`` fed at 60 Hz, as a live stream, with and without the next segment's start
  computed in the idle time after a segment (``Poser.prefetch``), and with the frame calls on 2 threads
  (``--paced-only``: only these rows);
* a speed probe at the start and the end of each config (one sampler call replayed back to back), to tell
  the shared VM's slow phases apart;
* offline ``estimate``: frames/s, and ``estimate_batch`` over 16 independent 12 s recordings;
* DDIM-5 guided with the fused per-frame graph (default) and with the per-step loop, 1 and 2 ORT threads
  (with 2, a streamed frame's calls run on one-thread twins of the sessions, the default; ``_2thread_frames``
  runs them on 2 threads that spin within each call);
* the same DDIM-5 guided streaming and offline runs with the model's float32 sequence graphs
  (``precision='fp32'``) against its default 8-bit per-frame ones;
* reference-style procedure (``export.reference``, spec §3.3/§7.3/§10; needs the torch weights, ``--run``):
  170-frame chunks, DDPM 50, torch eager, batch 1, x̂₀ guidance by autograd for t ≤ 20 through full-mesh
  skinning as the authors' code (SMPL's size: a stand-in mesh, or ``--smpl``) and, side by side, through the
  6 sensor points only; its latency is the chunk length plus the chunk's compute.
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

from udp_edge.cli import _positive_int
from udp_edge.poser import Poser, SensorFrame, _sampler_args
from udp_edge.procedural import generate
from udp_edge.synthesis import synthesize

ROOT = Path(__file__).resolve().parents[1]
WARMUP = 5  # first frames of each streaming pass left out of its statistics


def _stream_poser(model_dir, steps=5, sampler="ddim", guided=True, threads=2, fused=True, precision="int8",
                  frame_threads=1, prefetch=True, ori_noise=None, **settings):
    """A streaming Poser; ``settings``: Poser.load's other guidance settings (refine_*, sampler_guidance)."""
    return Poser.load(model_dir, steps=steps, sampler=sampler, guidance=None if guided else 0.0, threads=threads,
                      fused=fused, precision=precision, frame_threads=min(frame_threads, threads), prefetch=prefetch,
                      ori_noise=ori_noise, **settings)


class Pass(np.ndarray):
    """One streaming pass: per-frame ``push`` wall ms, with ``cpu_ms``: the process's CPU time per frame over
    the same frames (all threads: onnxruntime's, the prefetch worker's)."""

    cpu_ms: float = float("nan")


def _stream_pass(p, seq, frames, fps=None) -> Pass:
    """One pass over the clip from a fresh stream: per-frame ``push`` ms, the first :data:`WARMUP` dropped.
    Frames go in back to back, or with ``fps`` at that rate (sleeping until each is due, as a live stream)."""
    p.reset()
    ms = []
    due = time.perf_counter()
    for i in range(frames):
        if fps:
            due += 1.0 / fps
            time.sleep(max(0.0, due - time.perf_counter()))
        if i == WARMUP:
            cpu0 = time.process_time()
        t = time.perf_counter()
        p.push(SensorFrame(seq.acc[i], seq.ori[i], seq.dist[i], seq.mask[i]))
        ms.append((time.perf_counter() - t) * 1e3)
    out = np.array(ms[WARMUP:]).view(Pass)
    out.cpu_ms = (time.process_time() - cpu0) * 1e3 / len(out)
    return out


def sampler_replay(p, seq, frame: int = 10) -> tuple:
    """The arguments of ``p``'s fused sampler call for ``frame`` of the clip (after pushing the frames before
    it), to replay the same call: ``p.model.run_sampler(*args)``."""
    p.reset()
    for i in range(frame):
        p.push(SensorFrame(seq.acc[i], seq.ori[i], seq.dist[i], seq.mask[i]))
    sl = slice(frame, frame + 1)
    c = p._prepare(seq.acc[sl], seq.ori[sl], seq.dist[sl], seq.mask[sl], np.array([frame / 60.0]))
    return _sampler_args([p], [c])


def speed_probe(model_dir, seq, calls: int = 300) -> dict:
    """This machine's speed right now: one frame's fused sampler call replayed back to back on one thread
    (same inputs, same work every time), median / min / max ms. Recorded at the start and the end of each
    config's rows, so that runs made in the VM's slow phases can be told apart. Always the distance-guided
    graph, whatever the manifest's default, so that probes of different days compare."""
    p = _stream_poser(model_dir, threads=1, ori_noise="off")
    args = sampler_replay(p, seq)
    ms = []
    for _ in range(calls):
        t = time.perf_counter()
        p.model.run_sampler(*args)
        ms.append((time.perf_counter() - t) * 1e3)
    ms = np.array(ms[10:])
    return {"sampler_call_ms_median": float(np.median(ms)), "min": float(ms.min()), "max": float(ms.max())}


def _stream_stats(runs: list) -> dict:
    """p50 / p99 / mean: medians over the passes (with the passes' lowest and highest p50); min / max over all
    frames. The mean includes the segment starts: it is the compute per frame of a long stream; ``cpu_mean_ms``
    is the process's CPU time per frame (median over the passes; with a live pace it includes the idle
    prefetch work between frames)."""
    p50 = [float(np.percentile(r, 50)) for r in runs]
    return {"p50_ms": float(np.median(p50)), "p99_ms": float(np.median([np.percentile(r, 99) for r in runs])),
            "mean_ms": float(np.median([r.mean() for r in runs])), "cpu_mean_ms": float(np.median([r.cpu_ms for r in runs])),
            "p50_ms_passes_min": min(p50), "p50_ms_passes_max": max(p50), "passes": len(runs),
            "max_ms": float(max(r.max() for r in runs)), "min_ms": float(min(r.min() for r in runs))}


def streaming(model_dir, seq, steps, sampler, guided, frames, passes=3, **kw):
    """``passes`` runs over the clip (this VM's speed drifts by 10-40 %), see :func:`_stream_stats`."""
    p = _stream_poser(model_dir, steps, sampler, guided, **kw)
    return _stream_stats([_stream_pass(p, seq, frames) for _ in range(passes)])


def _interleaved_passes(posers: dict, seq, frames, passes, fps=None) -> dict:
    """``passes`` streaming passes of each Poser ``{key: poser}``, one pass of each in turn, so that the VM's
    drift falls on all of them alike -> ``{key: [per-frame ms of each pass]}``."""
    runs = {k: [] for k in posers}
    for _ in range(passes):
        for k, p in posers.items():
            runs[k].append(_stream_pass(p, seq, frames, fps))
    return runs


def streaming_side_by_side(model_dir, seq, frames, configs: dict, passes=5) -> dict:
    """DDIM-5 guided streaming for several Poser settings ``{key: kwargs}``, passes interleaved -> ``{key: stats}``."""
    posers = {k: _stream_poser(model_dir, **kw) for k, kw in configs.items()}
    return {k: _stream_stats(r) for k, r in _interleaved_passes(posers, seq, frames, passes).items()}


# the DDIM-5 guided settings pushed at a live pace, side by side: the default (next segment's start prefetched
# in the idle time), without the prefetch, and with every frame call split over 2 threads (frame_threads=2)
PACED = {"ddim5_guided_paced": {}, "ddim5_guided_paced_no_prefetch": {"prefetch": False},
         "ddim5_guided_paced_2thread_frames": {"frame_threads": 2}}


def paced_side_by_side(model_dir, seq, frames, fps=60.0, passes=2) -> dict:
    """DDIM-5 guided ``push`` at a live frame rate for the Poser settings :data:`PACED`, passes interleaved.
    Besides the percentiles: the segment-start frames' own times and the frames over the frame period."""
    posers = {k: _stream_poser(model_dir, **kw) for k, kw in PACED.items()}
    out = {}
    for k, r in _interleaved_passes(posers, seq, frames, passes, fps).items():
        start = (np.arange(WARMUP, frames) % posers[k].N) == 0
        st_ms = np.concatenate([x[start] for x in r])
        out[k] = {**_stream_stats(r), "fps": fps, "segment_start_ms_median": float(np.median(st_ms)) if len(st_ms) else None,
                  "frames_over_period": int(sum((x > 1e3 / fps).sum() for x in r)), "frames": int(sum(len(x) for x in r))}
    return out


# the DDIM-5 guided streaming settings measured side by side: ORT threads = 2 (a streamed frame on one-thread
# twins, the default), one thread, 2 threads for the frame calls too, and the float32 graphs
SIDE_BY_SIDE = {"ddim5_guided": {}, "ddim5_guided_1thread": {"threads": 1},
                "ddim5_guided_2thread_frames": {"frame_threads": 2},
                "ddim5_guided_1thread_fp32": {"threads": 1, "precision": "fp32"},
                # the manifest's guidance is the first row (the packaged model: the MAP step over distances and
                # orientations, fused 'map' graph, and the output's refinement); without the refinement, the
                # refinement of the afternoon (2 iterations frame by frame), distances only, and the MAP step in
                # the per-step loop
                "ddim5_guided_unrefined": {"refine_iters": 0},
                "ddim5_guided_frame_by_frame": {"refine_iters": 2, "refine_temporal_deg": "off", "refine_prior_deg": 10.0},
                "ddim5_guided_distances": {"ori_noise": "off"}, "ddim5_guided_map_loop": {"ori_noise": 3.0, "fused": False},
                # the orientations through the refinement alone (the distances-only sampler graph), and the
                # refinement without its trust region
                "ddim5_guided_distance_sampler": {"sampler_guidance": "distance"},
                "ddim5_guided_no_trust_region": {"refine_max_step_deg": "off"}}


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


def reference_style(run_or_model, seq, chunk=170, T=50, guided=True, chunks=2, guidance="mesh", mesh=None, threads=2):
    """The authors' procedure (``export.reference``): torch eager (``threads`` intra-op threads), batch 1, DDPM
    over 170-frame chunks with the whole-window denoiser, guidance by autograd through full-mesh skinning
    (``guidance='mesh'``) or the 6 sensor points only (``'sensors'``). Whole-sequence preprocessing (layout,
    x_imu) is done before and not timed. Wall and CPU time (all threads) per chunk."""
    import torch

    from export.reference import reference_sample
    from udp_edge.features import imu_features
    from udp_edge.layout import spatial_layout

    lay = spatial_layout(seq.dist, seq.mask)
    x_imu = imu_features(seq.acc, seq.ori, lay.dist)
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        r = reference_sample(run_or_model, x_imu, lay.resolved, lay.mirrored, lay.dist, chunk=chunk, T=T,
                             guided=guided, guidance=guidance, mesh=mesh, chunks=chunks)
    finally:
        torch.set_num_threads(before)
    times, cpu = r["chunk_s"], r["chunk_cpu_s"]
    return {"guidance": guidance if guided else "none", "torch_threads": threads, "chunks": int(len(times)),
            "per_frame_cpu_ms": float(np.median(cpu) / chunk * 1e3),
            "chunk_compute_s_median": float(np.median(times)), "chunk_compute_s_min": float(times.min()),
            "chunk_compute_s_max": float(times.max()), "per_frame_compute_ms": float(np.median(times) / chunk * 1e3),
            "latency_worst_s": float(chunk / 60.0 + max(times)), "latency_mean_s": float(chunk / 2 / 60.0 + np.median(times))}


def _batch_recordings():
    """16 independent 12 s recordings for the batched offline rows."""
    return [synthesize(generate(k, seconds=12, seed=10 + i), noise="uip", seed=i)
            for i, k in enumerate(["walk", "mix", "arms", "squat", "turn", "mix", "walk", "arms"] * 2)]


def _put(res: dict, key: str, row: dict) -> None:
    res[key] = row
    print(key, json.dumps(row), flush=True)


def _put_streaming(res: dict, stats: dict) -> None:
    """``{key: streaming stats}`` -> one ``{"streaming": ...}`` row each."""
    for k, st in stats.items():
        _put(res, k, {"streaming": st})


def target_rows(res, mdir, seq, frames):
    """Only the rows the runtime targets are stated on (``--targets-only``)."""
    _put_streaming(res, streaming_side_by_side(mdir, seq, frames, SIDE_BY_SIDE))
    _put(res, "ddim5_guided_batch16_2workers_fp32",
         {"offline": offline_batch(mdir, _batch_recordings(), True, workers=2, precision="fp32")})


def sweep_rows(res, mdir, seq, frames):
    """DDIM 5/10/25 and DDPM 50, guided and not, streaming and offline."""
    for sampler, steps in (("ddim", 5), ("ddim", 10), ("ddim", 25), ("ddpm", 50)):
        for guided in (True, False):
            n = frames if steps <= 10 else frames // 4
            reps = 3 if steps <= 10 else 1
            _put(res, f"{sampler}{steps}_{'guided' if guided else 'unguided'}",
                 {"streaming": streaming(mdir, seq, steps, sampler, guided, n, passes=reps),
                  "offline": offline(mdir, seq, steps, sampler, guided, repeats=reps)})


def full_rows(res, mdir, seq, frames):
    """Besides the sweep: DDIM-5 guided streaming side by side (:data:`SIDE_BY_SIDE`, 5 interleaved passes; it
    replaces the sweep's own ``ddim5_guided`` streaming numbers, kept as ``streaming_in_sweep``), the per-step
    loop, batched offline, and the same weights through the float32 sequence graphs (``precision='fp32'``)."""
    batch = _batch_recordings()
    sbs = streaming_side_by_side(mdir, seq, frames, SIDE_BY_SIDE)
    res["ddim5_guided"]["streaming_in_sweep"] = res["ddim5_guided"]["streaming"]
    res["ddim5_guided"]["streaming"] = sbs.pop("ddim5_guided")
    print("ddim5_guided", json.dumps(res["ddim5_guided"]), flush=True)
    fp32 = sbs.pop("ddim5_guided_1thread_fp32")
    _put_streaming(res, sbs)
    _put(res, "ddim5_guided_loop", {"streaming": streaming(mdir, seq, 5, "ddim", True, frames, fused=False),
                                    "offline": offline(mdir, seq, 5, "ddim", True, fused=False)})
    _put(res, "ddim5_unguided_1thread", {"streaming": streaming(mdir, seq, 5, "ddim", False, frames, threads=1)})
    _put(res, "ddim5_guided_batch16", {"offline": offline_batch(mdir, batch, True)})
    _put(res, "ddim5_unguided_batch16", {"offline": offline_batch(mdir, batch, False)})
    _put(res, "ddim5_guided_batch16_2workers", {"offline": offline_batch(mdir, batch, True, workers=2)})
    _put(res, "ddim5_guided_loop_1thread", {"streaming": streaming(mdir, seq, 5, "ddim", True, frames, threads=1,
                                                                   fused=False)})
    _put(res, "ddim5_guided_1thread_fp32", {"streaming": fp32,
                                            "offline": offline(mdir, seq, 5, "ddim", True, precision="fp32")})
    _put(res, "ddim5_guided_batch16_fp32", {"offline": offline_batch(mdir, batch, True, precision="fp32")})
    _put(res, "ddim5_guided_batch16_2workers_fp32",
         {"offline": offline_batch(mdir, batch, True, workers=2, precision="fp32")})
    _put_streaming(res, paced_side_by_side(mdir, seq, frames))


def ratios(ref: dict, res: dict) -> dict:
    """Reference-style compute and latency over this run's rows (all measured in the same process)."""
    per_frame = lambda row: 1e3 / res[row]["offline"]["frames_per_s_median"]  # noqa: E731
    s5, s1 = res["ddim5_guided"]["streaming"], res["ddim5_guided_1thread"]["streaming"]
    out = {"latency_x": ref["latency_mean_s"] * 1e3 / s5["p50_ms"],
           # the reference's compute per frame is a chunk's total / 170: compare it with the streaming mean
           "compute_per_frame_x": ref["per_frame_compute_ms"] / s5["mean_ms"],
           "compute_per_frame_x_1thread": ref["per_frame_compute_ms"] / s1["mean_ms"],
           "compute_per_frame_x_1thread_p50": ref["per_frame_compute_ms"] / s1["p50_ms"],
           "compute_per_frame_x_1thread_p99": ref["per_frame_compute_ms"] / s1["p99_ms"],
           # CPU time per frame, all threads of the process (torch's and onnxruntime's)
           "cpu_per_frame_x": ref["per_frame_cpu_ms"] / s5["cpu_mean_ms"],
           "cpu_per_frame_x_1thread": ref["per_frame_cpu_ms"] / s1["cpu_mean_ms"]}
    if "ddim5_guided_2thread_frames" in res:  # every frame call split over both cores
        out["compute_per_frame_x_2thread_frames"] = ref["per_frame_compute_ms"] / res["ddim5_guided_2thread_frames"]["streaming"]["mean_ms"]
    for row in ("ddim5_guided_batch16", "ddim5_guided_batch16_2workers", "ddim5_guided_batch16_2workers_fp32"):
        if row in res:
            out["compute_per_frame_x_offline_" + row.removeprefix("ddim5_guided_")] = ref["per_frame_compute_ms"] / per_frame(row)
    if "ddpm50_guided" in res:
        out["compute_per_frame_x_same_sampler_ddpm50"] = ref["per_frame_compute_ms"] / res["ddpm50_guided"]["streaming"]["mean_ms"]
    if "ddim5_guided_1thread_fp32" in res:
        out["int8_vs_fp32_streaming_p50_x"] = res["ddim5_guided_1thread_fp32"]["streaming"]["p50_ms"] / s1["p50_ms"]
    return out


def export_untrained(cfg_name):
    from export.models import CONFIGS, UDPModel
    from export.onnx import export_model

    import torch

    torch.manual_seed(0)
    m = UDPModel(CONFIGS[cfg_name]).eval()
    d = Path(tempfile.mkdtemp()) / cfg_name
    export_model(m, d, {"untrained": True})
    return m, d


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--model", default=str(ROOT / "udp_edge" / "models" / "default"))
    ap.add_argument("--run", default=None, help="training run dir of --model (for the torch reference-style run)")
    ap.add_argument("--paper", action="store_true", help="also the paper-size config, untrained (speed only)")
    ap.add_argument("--paper-only", action="store_true", help="only the paper-size config")
    ap.add_argument("--frames", type=int, default=400)
    ap.add_argument("--json", default=None)
    ap.add_argument("--smpl", default=None, help="SMPL model .npz (smplx layout) for the reference's full-mesh guidance "
                    "(default: a stand-in mesh of SMPL's size, export.reference.stand_in_mesh)")
    ap.add_argument("--reference-chunks", type=_positive_int, default=2, metavar="N",
                    help="170-frame chunks the reference-style procedure is timed over (default 2; each takes "
                         "~10 s of full-mesh guidance on 2 cores)")
    only = ap.add_mutually_exclusive_group()
    only.add_argument("--targets-only", action="store_true",
                      help="only the rows the runtime targets are stated on (DDIM-5 guided) and the reference")
    only.add_argument("--paced-only", action="store_true", help="only the live-pace rows (PACED), 3 passes each")
    a = ap.parse_args(argv)
    mesh = None
    if a.smpl:
        from export.reference import load_smpl_npz

        mesh = load_smpl_npz(a.smpl)
    seq = synthesize(generate("mix", seconds=12, seed=3), noise="uip", seed=1)
    models = {} if a.paper_only else {"edge": (a.model, None)}
    if a.run and not a.paper_only:
        from export.onnx import load_run

        models["edge"] = (a.model, load_run(Path(a.run))[0])
    if a.paper or a.paper_only:
        tm, d = export_untrained("paper")
        models["paper"] = (d, tm)
    out = {"cpu_affinity": sorted(os.sched_getaffinity(0)), "ort_threads": 2, "clip_frames": len(seq)}
    for name, (mdir, tmodel) in models.items():
        res = {}
        print(f"== {name}", flush=True)
        _put(res, "speed_probe_start", speed_probe(mdir, seq))
        if a.paced_only:
            _put_streaming(res, paced_side_by_side(mdir, seq, a.frames, passes=3))
        elif a.targets_only:
            target_rows(res, mdir, seq, a.frames)
        else:
            sweep_rows(res, mdir, seq, a.frames)
            full_rows(res, mdir, seq, a.frames)
        _put(res, "speed_probe_end", speed_probe(mdir, seq))
        if tmodel is not None and not a.paced_only:
            # the authors' full-mesh guidance, the same procedure guiding only the 6 sensor points, and the
            # full-mesh one on one torch thread (both sides on one thread: wall time is CPU time)
            for suffix, guidance, threads in (("", "mesh", 2), ("_sensors", "sensors", 2), ("_1thread", "mesh", 1)):
                ref = reference_style(tmodel, seq, guidance=guidance, mesh=mesh, threads=threads, chunks=a.reference_chunks)
                res["reference_style_ddpm50_torch_b1" + suffix] = ref
                res["ratios_vs_reference" + suffix] = ratios(ref, res)
                print("reference" + suffix, json.dumps(ref), json.dumps(res["ratios_vs_reference" + suffix]), flush=True)
        out[name] = res
    if a.json:
        Path(a.json).write_text(json.dumps(out, indent=1))
    return out


if __name__ == "__main__":
    main()

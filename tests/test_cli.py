"""Command-line paths: demo, evaluate, simulate, info; one-line errors with non-zero exits."""
import json
import subprocess
import sys
import time

import numpy as np
import pytest

from conftest import MOCAP, ROOT, cli
from udp_edge.ingest import Ingest, ReplaySource, SerialSource
from udp_edge.assembler import FrameAssembler


def test_demo_writes_all_outputs(tmp_path):
    out = tmp_path / "demo"
    r = cli("demo", "--out", str(out), timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    for f in ("poses.npz", "poses.bvh", "preview.gif", "capture.udpcap", "summary.json"):
        assert (out / f).stat().st_size > 100, f
    s = json.loads((out / "summary.json").read_text())
    assert s["frames"] >= 590 and s["latency_ms"]["p50"] > 0
    acc = s["accuracy_vs_truth"]
    # the demo measures JPE ≈ 5.9 cm, UWB residual ≈ 1.6 cm on the packaged model (README, MODEL_CARD.md)
    assert 3.0 < acc["JPE_cm"] < 8.0 and 0.3 < acc["uwb_residual_cm"] < 4.0, acc
    d = np.load(out / "poses.npz")
    assert d["poses"].shape == (s["frames"], 156) and float(d["mocap_framerate"]) == 60.0


def test_evaluate_prints_table_and_writes_json(tiny_run, tmp_path):
    j = tmp_path / "eval.json"
    clip = MOCAP / "atelier_cmu_daz/08/08_01.bvh.xz"
    r = cli("evaluate", str(clip), "--model", str(tiny_run["model_dir"]), "--uwb-noise", "uip", "--json", str(j),
            "--index-csv", str(MOCAP / "index.csv"))  # its true 120 fps (the header rounds it: 138 frames)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "OVERALL" in r.stdout and "JPE_cm" in r.stdout
    res = json.loads(j.read_text())
    keys = {"SIP_deg", "GAE_deg", "JPE_cm", "jitter_km_s3", "TE2_m", "TE5_m", "uwb_residual_cm", "segment_ori_err_deg", "frames"}
    assert keys <= set(res["overall"]) and "08_01.bvh.xz" in res["clips"]
    assert res["overall"]["frames"] == 139
    assert res["settings"]["guidance_noise"] == "uip" and res["settings"]["prior_std"] == 0.05
    assert res["settings"]["precision"] == "fp32"  # the tiny model is a float32-only export
    # the packaged model in both precisions: equal to the quantization (a few mm)
    out = {}
    for prec in ("int8", "fp32"):
        r = cli("evaluate", str(clip), "--precision", prec, "--json", str(j))
        assert r.returncode == 0, r.stderr[-2000:]
        out[prec] = json.loads(j.read_text())
        assert out[prec]["settings"]["precision"] == prec
    assert abs(out["int8"]["overall"]["JPE_cm"] - out["fp32"]["overall"]["JPE_cm"]) <= 0.1


def test_evaluate_realistic_sensor_noise(tmp_path):
    """``--uwb-noise realistic`` (the training preset: IMU noise and bias, NLOS, 20 Hz hold, dropouts) on the
    packaged model: every metric finite despite dropped tags; the distances can no longer all be met."""
    clip = str(ROOT / "udp_edge/data/sample_motion.npz")
    res = {}
    for noise in ("clean", "realistic"):
        j = tmp_path / f"{noise}.json"
        r = cli("evaluate", clip, "--uwb-noise", noise, "--json", str(j))
        assert r.returncode == 0, r.stderr[-2000:]
        res[noise] = json.loads(j.read_text())
        assert res[noise]["settings"]["uwb_noise"] == noise
    o = res["realistic"]["overall"]
    assert all(np.isfinite(o[k]) for k in ("SIP_deg", "JPE_cm", "uwb_residual_cm", "segment_ori_err_deg"))
    assert o["uwb_residual_cm"] > 2 * res["clean"]["overall"]["uwb_residual_cm"]  # noisy pairs cannot all be met
    for bad in ("-3", "loud", "1,2", "3,3,3,3,0,3"):
        r = cli("evaluate", clip, "--ori-noise", bad)
        assert r.returncode == 2 and r.stderr.strip().splitlines()[-1].endswith(
            f"argument --ori-noise: expected degrees > 0 (one, or six in tag order lw,rw,lk,rk,head,root) or 'off', "
            f"got '{bad}'"), r.stderr
    j = tmp_path / "per_tag.json"
    r = cli("evaluate", clip, "--ori-noise", "3,3,3,3,1,2", "--json", str(j))  # one per tag, as Poser.load takes
    assert r.returncode == 0, r.stderr[-2000:]
    per_tag = json.loads(j.read_text())
    assert per_tag["settings"]["ori_noise"] == [3.0, 3.0, 3.0, 3.0, 1.0, 2.0]
    # the packaged model's output refinement: one iteration, its priors on the previous one and the sample
    assert (per_tag["settings"]["refine_iters"], per_tag["settings"]["refine_temporal_deg"],
            per_tag["settings"]["refine_prior_deg"]) == (1, 4.0, 15.0)
    j0 = tmp_path / "no_refine.json"
    r = cli("evaluate", clip, "--ori-noise", "3,3,3,3,1,2", "--refine", "0", "--json", str(j0))
    assert r.returncode == 0, r.stderr[-2000:]
    unrefined = json.loads(j0.read_text())
    assert unrefined["settings"]["refine_iters"] == 0
    assert per_tag["overall"]["segment_ori_err_deg"] < 0.7 * unrefined["overall"]["segment_ori_err_deg"]
    for bad in ("-1", "11", "2.5"):
        r = cli("evaluate", clip, "--refine", bad)
        assert r.returncode == 2 and r.stderr.strip().splitlines()[-1].endswith(
            f"argument --refine: expected a whole number of iterations 0..10, got '{bad}'"), r.stderr
    for opt, bad, want in (("--refine-temporal", "-2", "expected degrees >= 0 or 'off'"),
                           ("--refine-temporal", "soon", "expected degrees >= 0 or 'off'"),
                           ("--refine-prior", "0", "expected degrees > 0"),
                           ("--refine-max-step", "-5", "expected degrees > 0")):
        r = cli("evaluate", clip, opt, bad)
        assert r.returncode == 2 and r.stderr.strip().splitlines()[-1].endswith(
            f"argument {opt}: {want}, got '{bad}'"), r.stderr
    jt = tmp_path / "frame_by_frame.json"
    r = cli("evaluate", clip, "--ori-noise", "3,3,3,3,1,2", "--refine-temporal", "off", "--refine-prior", "10", "--json", str(jt))
    assert r.returncode == 0, r.stderr[-2000:]
    assert [json.loads(jt.read_text())["settings"][k] for k in ("refine_temporal_deg", "refine_prior_deg")] == [None, 10.0]
    # the trust region and where the orientations enter: the manifest's by default, the flags' when given
    assert (per_tag["settings"]["refine_max_step_deg"], per_tag["settings"]["sampler_guidance"]) == (20.0, "map")
    jm = tmp_path / "distance_sampler.json"
    r = cli("evaluate", clip, "--refine-max-step", "off", "--sampler-guidance", "distance", "--json", str(jm))
    assert r.returncode == 0, r.stderr[-2000:]
    other = json.loads(jm.read_text())
    assert (other["settings"]["refine_max_step_deg"], other["settings"]["sampler_guidance"]) == (None, "distance")
    assert other["overall"]["JPE_cm"] != per_tag["overall"]["JPE_cm"]
    r = cli("evaluate", clip, "--sampler-guidance", "both")
    assert r.returncode == 2 and "argument --sampler-guidance: invalid choice: 'both'" in r.stderr.strip().splitlines()[-1]


def test_evaluate_keeps_clips_that_share_a_file_name(tiny_run, tmp_path):
    clips = [str(MOCAP / "papagina_cmu/indian/06.bvh.xz"), str(MOCAP / "papagina_cmu/martial/06.bvh.xz"),
             str(MOCAP / "atelier_cmu_daz/08/08_01.bvh.xz")]
    j = tmp_path / "e.json"
    r = cli("evaluate", *clips, "--model", str(tiny_run["model_dir"]), "--json", str(j))
    assert r.returncode == 0, r.stderr[-2000:]
    res = json.loads(j.read_text())
    assert sorted(res["clips"]) == sorted([clips[0], clips[1], "08_01.bvh.xz"])
    assert res["overall"]["frames"] == sum(c["frames"] for c in res["clips"].values())


def test_evaluate_batched_clips_equal_one_at_a_time(tiny_run, tmp_path):
    clips = [str(MOCAP / "atelier_cmu_daz/08/08_01.bvh.xz"), str(ROOT / "udp_edge/data/sample_motion.npz")]
    res = {}
    for b in ("1", "2"):
        j = tmp_path / f"b{b}.json"
        r = cli("evaluate", *clips, "--model", str(tiny_run["model_dir"]), "--batch", b, "--guidance-noise", "0.5",
                 "--json", str(j))
        assert r.returncode == 0, r.stderr[-2000:]
        res[b] = json.loads(j.read_text())
    assert res["1"]["settings"]["guidance_noise"] == "0.5"
    for name in ("08_01.bvh.xz", "sample_motion.npz"):
        for k in ("JPE_cm", "SIP_deg", "jitter_km_s3", "uwb_residual_cm"):
            assert abs(res["1"]["clips"][name][k] - res["2"]["clips"][name][k]) <= 1e-3 * max(1.0, abs(res["1"]["clips"][name][k]))
    r = cli("evaluate", clips[1], "--batch", "0")
    assert r.returncode == 2 and r.stderr.strip().endswith("--batch: expected a positive number of clips, got 0")


def test_simulate_to_file_and_pty(tiny_run, tmp_path):
    cap = tmp_path / "sim.udpcap"
    motion = ROOT / "udp_edge" / "data" / "sample_motion.npz"
    r = cli("simulate", str(motion), "--to", f"file:{cap}", "--seconds", "2", "--loss", "0.05")
    assert r.returncode == 0, r.stderr
    ing = Ingest(ReplaySource(cap), FrameAssembler(t0=0.0))
    frames = list(ing.frames())
    assert 118 <= len(frames) <= 122 and ing.decoder.stats.lost() > 0  # 2 s at 60 Hz
    p = subprocess.Popen([sys.executable, "-m", "udp_edge", "simulate", str(motion), "--to", "pty", "--seconds", "1.5",
                          "--start-delay", "0.5"], stdout=subprocess.PIPE, text=True, cwd=ROOT)
    line = p.stdout.readline().strip()
    assert line.startswith("pty: /dev/")
    src = SerialSource(line[5:])
    ing = Ingest(src)
    got, end = [], time.monotonic() + 3.0
    while time.monotonic() < end:
        got += ing.poll()
    p.wait(timeout=10)
    ing.close()
    assert len(got) > 60 and sum(f.tag_valid.all() for f in got) > 50


def test_cli_errors(tmp_path):
    r = cli("info", "--model", str(tmp_path / "nope"))
    assert r.returncode == 2 and r.stderr.strip().endswith("model directory does not exist")
    assert len(r.stderr.strip().splitlines()) == 1
    r = cli("simulate", str(ROOT / "udp_edge/data/sample_motion.npz"), "--to", "tcp://x")
    assert r.returncode == 2 and "expected pty, udp://HOST:PORT or file:PATH" in r.stderr
    r = cli("info", "--json")
    assert r.returncode == 0, r.stderr
    info = json.loads(r.stdout)
    assert info["model"]["precisions"] == ["fp32", "int8"] and "sampler_ddim5_int8.onnx" in info["model"]["sha256_ok"]


@pytest.mark.parametrize("given, needs", [
    (["--overwrite"], "--record"), (["--append"], "--record"), (["--bvh-units", "cm"], "--bvh"),
    (["--bvh-names", "mixamo"], "--bvh"), (["--npz-checkpoint-s", "2"], "--npz"),
    (["--hmd-offset", "0,0.1,0"], "--hmd-vmc"), (["--reset-pose", "npose"], "--web or --control"),
])
def test_stream_refuses_an_option_whose_output_is_not_given(given, needs, capsys):
    """An option that only shapes another one's work would do nothing alone: refused in one line, not dropped."""
    from udp_edge.cli import main

    assert main(["stream", "--replay", "x.udpcap", "--jsonl", "-", *given]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    verb = "which is not given" if " or " not in needs else "neither is given"
    assert err == [f"udp-edge stream: error: {given[0]} applies to {needs}, {verb}: add it, or leave {given[0]} out"]


def test_stream_options_with_what_they_need_reach_the_config():
    from udp_edge.cli import build_parser, stream_configs

    args = build_parser().parse_args(["stream", "--replay", "x.udpcap", "--bvh", "o.bvh", "--bvh-units", "cm",
                                      "--hmd-vmc", "127.0.0.1:0", "--hmd-offset", "0,0.1,0", "--control"])
    (c,) = stream_configs(args)
    assert (c.bvh_units, c.bvh_names, c.hmd_offset, c.reset_pose, c.npz_checkpoint_s) == ("cm", "smpl", "0,0.1,0", "tpose", 10.0)


def test_hmd_offset_must_be_three_numbers(capsys):
    from udp_edge.cli import main

    with pytest.raises(SystemExit) as e:
        main(["stream", "--replay", "x.udpcap", "--hmd-vmc", "127.0.0.1:0", "--hmd-offset", "0,0.1"])
    assert e.value.code == 2
    assert "argument --hmd-offset: expected X,Y,Z in metres (three numbers), got '0,0.1'" in capsys.readouterr().err


def test_simulate_refuses_overwrite_without_a_file(capsys):
    from udp_edge.cli import main

    assert main(["simulate", str(ROOT / "udp_edge/data/sample_motion.npz"), "--to", "udp://127.0.0.1:9", "--append"]) == 2
    assert capsys.readouterr().err.strip() == ("udp-edge simulate: error: --append applies to --to file:PATH, not "
                                               "'udp://127.0.0.1:9': leave it out")


def test_simulate_refuses_to_write_over_its_own_motion(tmp_path, capsys):
    import shutil

    from udp_edge.cli import main

    m = tmp_path / "m.npz"
    shutil.copy(ROOT / "udp_edge/data/sample_motion.npz", m)
    before = m.read_bytes()
    assert main(["simulate", str(m), "--to", f"file:{m}", "--overwrite"]) == 2
    assert capsys.readouterr().err.strip() == (f"udp-edge simulate: error: --to file:{m} is the motion being simulated: "
                                               "the capture would destroy it; give it its own file")
    assert m.read_bytes() == before


def test_outputs_that_are_devices_are_refused_and_jsonl_may_go_to_a_fifo(tmp_path):
    """As root, --npz /dev/full replaced the device node with the npz (written beside it, moved into place)."""
    import os

    from udp_edge.recording import check_new_output

    for flag in ("--npz", "--bvh", "--record", "--out", "--to file:"):
        with pytest.raises(ValueError, match=rf"^{flag} /dev/null: not a regular file \(a device, pipe or socket\)"):
            check_new_output("/dev/null", flag, overwrite=True)
    fifo = tmp_path / "poses.fifo"
    os.mkfifo(fifo)
    assert check_new_output(fifo, "--jsonl", overwrite=True, stream_ok=True) == fifo
    from udp_edge.outputs import NpzWriter

    with pytest.raises(ValueError, match="not a regular file; an npz is written to a file and moved into place"):
        NpzWriter("/dev/null")
    assert os.path.exists("/dev/null") and not os.path.isfile("/dev/null")


def test_a_streamed_bvh_named_xz_is_refused(capsys):
    """It was written as plain text under a .xz name, which load_motion (and evaluate) then read as xz and refused."""
    from udp_edge.cli import main

    assert main(["stream", "--replay", "x.udpcap", "--bvh", "take.bvh.xz"]) == 2
    assert capsys.readouterr().err.strip() == ("udp-edge stream: error: --bvh take.bvh.xz: a streamed BVH is written "
                                               "uncompressed, and a file named .xz is read as xz-compressed; name it .bvh "
                                               "(and compress it afterwards if you like)")

"""Training data (export.data): the splits of ../shared/data/mocap and the playback-speed augmentation."""
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest

from conftest import MOCAP, ROOT
from export.data import (UNSEEN_CATEGORIES, UNSEEN_SOURCES, WindowSampler, in_subset, is_validation,
                         motion_category, read_index, take_key, time_warped)
from udp_edge.rotations import rotation_6d_to_matrix


@pytest.mark.parametrize("description,category", [
    ("CMU 90_05: jump kick; retargeted to DeepMimic humanoid (Loop=none)", "fighting"),
    ("CMU 10_05: soccer - kick ball; frame 0 = cgspeed T-pose", "sports"),
    ("CMU 13_34: climb ladder; frame 0 = cgspeed T-pose", "climbing"),
    ("CMU 14_37: drink soda; frame 0 = cgspeed T-pose", "household"),
    ("CMU 05_03: dance - sideways arabesque, turn step, folding arms; re-exported at 60 fps", "dance"),
    ("CMU 127_22: Run Jump Stop Run; retargeted to DeepMimic humanoid", "locomotion"),
    ("CMU 13_39: jump; frame 0 = cgspeed T-pose", "jumping"),
    ('CMU motion-prediction benchmark (train) action "basketball_signal"; row 0 = zero pose', "sports"),
    ('CMU motion-prediction benchmark (test) action "walking_extra"; CMU subject/trial not given', "locomotion"),
    ("something nobody filed", "other"),
])
def test_motion_category(description, category):
    assert motion_category(description) == category


def test_splits_of_the_shared_mocap():
    """val is the project's fixed hash split (docs/validation_clips.txt, unchanged); unseen holds every other
    take of a held-out category or of the held-out rig; train holds neither; a take in several conversions
    lands in one split; the clip lists in docs/ are what ``--list`` prints."""
    rows = read_index(MOCAP)
    assert len(rows) == 314 and {r["category"] for r in rows} - {"other"} >= set(UNSEEN_CATEGORIES)
    by_take = defaultdict(set)
    for r in rows:
        by_take[take_key(r)].add(r["split"])
        if is_validation(take_key(r)):
            assert r["split"] == "val"
        elif r["category"] in UNSEEN_CATEGORIES or r["source"] in UNSEEN_SOURCES:
            assert r["split"] == "unseen", r["path"]
        if r["split"] == "train":
            assert r["category"] not in UNSEEN_CATEGORIES and r["source"] not in UNSEEN_SOURCES
    assert all(len(s) == 1 for s in by_take.values())
    # the same take in the held-out rig and in DeepMimic: both unseen, though DeepMimic is not held out
    dm = [r for r in rows if r["path"].endswith("02/02_04.txt.xz")]
    assert len(dm) == 1 and dm[0]["source"] == "jump_cmu_deepmimic" and dm[0]["split"] == "unseen"
    seconds = defaultdict(float)
    for r in rows:
        seconds[r["split"]] += float(r["seconds"])
    assert 0.3 < seconds["unseen"] / sum(seconds.values()) < 0.45  # enough to judge, enough left to train
    for split, listed in (("val", "validation_clips.txt"), ("unseen", "unseen_clips.txt")):
        r = subprocess.run([sys.executable, "-m", "export.data", "--mocap", str(MOCAP), "--list", split], cwd=ROOT,
                           capture_output=True, text=True, timeout=120)
        assert r.returncode == 0, r.stderr
        want = [str(MOCAP / p.split("mocap/", 1)[1]) for p in (ROOT / "docs" / listed).read_text().split()]
        assert r.stdout.split() == sorted(want)


def _clip(T=200, seed=0):
    rng = np.random.default_rng(seed)
    t = np.arange(T)[:, None]
    ang = 0.02 * t * rng.normal(size=(1, 24 * 3))
    from udp_edge.rotations import axis_angle_to_matrix, matrix_to_rotation_6d

    rot = axis_angle_to_matrix(ang.reshape(T, 24, 3))
    ori = axis_angle_to_matrix(0.03 * t[:, :, None] * rng.normal(size=(1, 6, 3)))
    return {"pose6d": matrix_to_rotation_6d(rot).reshape(T, 144), "root": 0.01 * t * [1.0, 0.1, 0.5],
            "pos": rng.normal(size=(1, 6, 3)) + 0.01 * t[:, :, None], "ori": ori,
            "acc": np.sin(0.1 * t)[:, :, None] * np.ones((1, 6, 3))}


def test_time_warp_plays_the_window_back_faster_or_slower():
    c = _clip()
    same = time_warped(c, 10, 50, 1.0)
    for got, k in zip(same, ("pose6d", "root", "pos", "ori", "acc")):
        np.testing.assert_allclose(got, c[k][10:60], atol=1e-9)
    fast = time_warped(c, 10, 50, 2.0)  # every other frame, accelerations x4
    np.testing.assert_allclose(fast[1], c["root"][10:110:2], atol=1e-12)
    np.testing.assert_allclose(fast[4], 4 * c["acc"][10:110:2], atol=1e-12)
    slow = time_warped(c, 10, 50, 0.5)  # half-way frames interpolated
    np.testing.assert_allclose(slow[1][1::2], (c["root"][10:35] + c["root"][11:36]) / 2, atol=1e-12)
    np.testing.assert_allclose(slow[4][::2], 0.25 * c["acc"][10:35], atol=1e-12)  # accelerations x1/4
    R = rotation_6d_to_matrix(slow[0].reshape(50, 24, 6))
    np.testing.assert_allclose(R @ np.swapaxes(R, -1, -2), np.broadcast_to(np.eye(3), R.shape), atol=1e-9)
    np.testing.assert_allclose(slow[3] @ np.swapaxes(slow[3], -1, -2), np.broadcast_to(np.eye(3), slow[3].shape),
                               atol=1e-9)
    # near the clip's end the window starts earlier; a clip too short for the speed plays as fast as it can
    end = time_warped(c, 190, 50, 1.4)
    np.testing.assert_allclose(end[1][-1], c["root"][-1], atol=1e-12)
    capped = time_warped(c, 0, 50, 10.0)
    np.testing.assert_allclose(capped[1][[0, -1]], c["root"][[0, -1]], atol=1e-12)


def test_window_sampler_over_several_splits_with_time_warp(tiny_run):
    data = tiny_run["data"]
    one = WindowSampler(data, "train", 10, 30, seed=1)
    both = WindowSampler(data, ("train", "val"), 10, 30, seed=1, time_warp=(0.7, 1.4))
    assert len(both.clips) > len(one.clips)
    b = both.sample(4)
    assert b.target.shape == (4, 30, 147) and b.history.shape == (4, 10, 147) and np.isfinite(b.x_imu).all()
    with pytest.raises(ValueError, match=r"time_warp: expected 0 < lo <= hi, got \(1.4, 0.7\)"):
        WindowSampler(data, "train", 10, 30, time_warp=(1.4, 0.7))
    with pytest.raises(ValueError, match="no unseen clips longer than 40 frames"):
        WindowSampler(data, "unseen", 10, 30)


def test_train_cli_rejects_bad_split_and_warp_arguments(tmp_path):
    for args, msg in ((["--train-splits", "train,test"], "--train-splits: expected names from train,unseen,val, got 'train,test'"),
                      (["--time-warp", "1.4"], "--time-warp: expected LO,HI (two numbers), got '1.4'"),
                      (["--time-warp", "1.4,0.7"], "--time-warp: expected 0 < LO <= HI, got '1.4,0.7'"),
                      (["--train-fraction", "1.5"], "--train-fraction: expected a share in (0, 1], got 1.5")):
        r = subprocess.run([sys.executable, "-m", "export.train", "--data", str(tmp_path), "--out", str(tmp_path / "r"),
                            *args], cwd=ROOT, capture_output=True, text=True, timeout=120)
        assert r.returncode == 2 and r.stderr.strip().splitlines()[-1].endswith(msg), r.stderr


def test_report_groups_evaluate_results_by_category_and_source(tmp_path):
    import json

    files = {"03.bvh.xz": str(MOCAP / "papagina_cmu/martial/03.bvh.xz"),
             "13_34.bvh.xz": str(MOCAP / "atelier_cmu_daz/13/13_34.bvh.xz"),
             "14_35.bvh.xz": str(MOCAP / "atelier_cmu_daz/14/14_35.bvh.xz")}
    clip = lambda jpe, frames: {"JPE_cm": jpe, "SIP_deg": 2 * jpe, "segment_ori_err_deg": 3 * jpe, "frames": frames}  # noqa: E731
    res = {"overall": {"JPE_cm": 3.0}, "settings": {"files": files},
           "clips": {"03.bvh.xz": clip(9.0, 100), "13_34.bvh.xz": clip(2.0, 100), "14_35.bvh.xz": clip(4.0, 300)}}
    j = tmp_path / "a.json"
    j.write_text(json.dumps(res))
    run = lambda *a: subprocess.run([sys.executable, "-m", "export.report", "--mocap", str(MOCAP), *a], cwd=ROOT,  # noqa: E731
                                    capture_output=True, text=True, timeout=120)
    r = run(str(j), "--labels", "m")
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    assert "| climbing | 2 | 400 | 3.50 | 7.00 | 10.50 |" in lines  # frame-weighted: (2·100 + 4·300) / 400
    assert "| fighting | 1 | 100 | 9.00 | 18.00 | 27.00 |" in lines
    assert lines[-1] == "m: clips above 2.5x the mean JPE (3.00 cm): papagina_cmu/martial/03.bvh.xz (fighting) 9.0 cm"
    r = run(str(j), "--by", "source")
    assert "| atelier_cmu_daz | 2 | 400 | 3.50 | 7.00 | 10.50 |" in r.stdout.splitlines()
    res["settings"]["files"]["03.bvh.xz"] = str(tmp_path / "03.bvh.xz")
    j.write_text(json.dumps(res))
    r = run(str(j))
    assert r.returncode == 2 and r.stderr.strip().splitlines()[-1].endswith(f"clip {tmp_path / '03.bvh.xz'}: not a clip of {MOCAP}/index.csv")


def test_learning_curve_subsets_are_nested_shares_of_the_takes():
    keys = sorted({take_key(r) for r in read_index(MOCAP) if r["split"] == "train"})
    sub = {f: {k for k in keys if in_subset(k, f)} for f in (0.25, 0.5, 1.0)}
    assert sub[0.25] < sub[0.5] < sub[1.0] == set(keys)
    for f in (0.25, 0.5):
        assert abs(len(sub[f]) / len(keys) - f) < 0.08, (f, len(sub[f]) / len(keys))
    # not the validation hash: a subset is no slice of the hash the validation split was cut by
    assert {is_validation(k, 0.3) for k in sub[0.25]} == {False, True}


def test_window_sampler_fraction(tiny_run):
    data = tiny_run["data"]
    with pytest.raises(ValueError, match=r"fraction: expected a share of the takes in \(0, 1\], got 0"):
        WindowSampler(data, "train", 10, 30, fraction=0)
    assert WindowSampler(data, "train", 10, 30, fraction=1.0).frames >= WindowSampler(data, "train", 10, 30, fraction=0.999).frames


def test_window_sampler_leaves_whole_sources_out(tiny_run, tmp_path):
    """``exclude_sources`` (``export.train --exclude-sources``) drops every clip of those sources and only
    them; a source the data does not have is an error, not a silent no-op."""
    import json
    import shutil

    data = tmp_path / "data"
    shutil.copytree(tiny_run["data"], data)
    meta = json.loads((data / "meta.json").read_text())
    train = [c for c in meta["clips"] if c["split"] == "train" and c["frames"] > 40]
    assert len(train) >= 2
    train[0]["source"] = "hinge_rig"  # one clip from another rig
    meta["sources"] = sorted({c["source"] for c in meta["clips"]})
    (data / "meta.json").write_text(json.dumps(meta))
    every = WindowSampler(data, "train", 10, 30)
    kept = WindowSampler(data, "train", 10, 30, exclude_sources=("hinge_rig",))
    assert len(kept.clips) == len(every.clips) - 1 and every.frames - kept.frames == train[0]["frames"]
    with pytest.raises(ValueError, match=r"exclude_sources: \['no_such_rig'\] not among"):
        WindowSampler(data, "train", 10, 30, exclude_sources=("no_such_rig",))


def test_unexpressed_joints_are_left_out_of_the_rotation_losses(tiny_run, tmp_path):
    """``--mask-unexpressed``: a DeepMimic clip's invented joints (RIG_UNEXPRESSED) get weight 0, other rigs'
    none; in the loss an error on a weight-0 joint changes nothing, on a weighted one it does, and all-ones
    weights give the plain means (so runs without the option are unchanged)."""
    import json
    import shutil

    import torch

    from export.data import RIG_UNEXPRESSED
    from export.models import CONFIGS, UDPModel
    from export.train import losses, to_tensors
    from udp_edge.diffusion import Schedule

    data = tmp_path / "data"
    shutil.copytree(tiny_run["data"], data)
    meta = json.loads((data / "meta.json").read_text())
    assert all(c["skeleton"] == "smpl" for c in meta["clips"])  # build_dataset records each clip's rig
    train = [c for c in meta["clips"] if c["split"] == "train" and c["frames"] > 40]
    train[0]["skeleton"] = "deepmimic_humanoid3d"
    (data / "meta.json").write_text(json.dumps(meta))
    s = WindowSampler(data, "train", 10, 30, mask_unexpressed=True)
    weights = {tuple(np.nonzero(c["joint_weight"] == 0)[0]) for c in s.clips}
    assert weights == {(), RIG_UNEXPRESSED["deepmimic_humanoid3d"]}
    assert np.all(WindowSampler(data, "train", 10, 30).sample(3).joint_weight == 1)
    old = json.loads((data / "meta.json").read_text())
    for c in old["clips"]:
        del c["skeleton"]
    (data / "meta.json").write_text(json.dumps(old))
    with pytest.raises(ValueError, match="mask_unexpressed needs each clip's skeleton: rebuild the data"):
        WindowSampler(data, "train", 10, 30, mask_unexpressed=True)

    cfg = CONFIGS["tiny"]
    torch.manual_seed(0)
    model = UDPModel(cfg).eval()
    b = WindowSampler(tiny_run["data"], "train", cfg.history, cfg.segment, seed=2).sample(2)
    ab = torch.as_tensor(Schedule.linear_alpha_bar(cfg.diffusion_steps).alpha_bar, dtype=torch.float32)

    def loss(batch, weight=None, net=model):
        t = to_tensors(batch, "cpu")
        if weight is not None:
            t["joint_weight"] = torch.as_tensor(weight, dtype=torch.float32)
        with torch.no_grad():
            total, parts = losses(net, cfg, t, ab, 0.3, torch.Generator().manual_seed(1))
        return total.item(), parts

    base, parts = loss(b)
    with torch.no_grad():  # the plain means, recomputed here the way they were before the weights
        t = to_tensors(b, "cpu")
        g = torch.Generator().manual_seed(1)
        steps = torch.randint(0, cfg.diffusion_steps, (2,), generator=g)
        noise = torch.randn(t["target"].shape, generator=g)
        a = ab[steps][:, None, None]
        x0h = model(t["x_imu"], t["layout"], t["mirrored"], t["scale"], t["history"], t["ar"],
                    a.sqrt() * t["target"] + (1 - a).sqrt() * noise, steps)
        assert parts["simple"] == pytest.approx(((x0h - t["target"]) ** 2).mean().item(), rel=1e-5)
        assert parts["6d"] == pytest.approx((x0h[..., :144] - t["target"][..., :144]).abs().mean().item(), rel=1e-5)

    def wrong_head(*args):  # the model, its head rotation off by 5 in every 6D component
        out = model(*args).clone()
        out[..., 15 * 6:16 * 6] += 5.0
        return out

    w = np.ones((2, 24), np.float32)
    w[:, 15] = 0.0
    masked = loss(b, w)[0]
    assert loss(b, w, wrong_head)[0] == pytest.approx(masked, rel=1e-6)  # ignored where masked
    assert loss(b, None, wrong_head)[0] > base + 1e-2  # counted where not


def test_an_amass_folder_with_unreadable_files_is_built_without_them_and_lists_them(tmp_path):
    """A user's AMASS tree: two good takes, a cut download, a take with NaN frames and the shape.npz files
    AMASS ships beside the takes. The build goes on past the bad ones and lists them with their reasons
    (``--strict`` stops at the first); the shape files are not takes and are left out."""
    import json

    import numpy as np

    from export.data import build_dataset, main
    from udp_edge.motion import save_motion
    from udp_edge.procedural import generate

    root = tmp_path / "amass" / "CMU" / "01"
    root.mkdir(parents=True)
    save_motion(root / "01_01_poses.npz", generate("walk", seconds=2.0, seed=1))
    save_motion(root / "01_02_poses.npz", generate("squat", seconds=2.0, seed=2))
    (root / "01_03_poses.npz").write_bytes((root / "01_01_poses.npz").read_bytes()[:5000])  # a cut download
    d = dict(np.load(root / "01_02_poses.npz"))
    d["poses"][10:14] = np.nan
    np.savez(root / "01_04_poses.npz", **d)
    np.savez(root / "shape.npz", betas=np.zeros(16), gender="neutral")
    meta = build_dataset(None, tmp_path / "data", amass=tmp_path / "amass", progress=False)
    assert sorted({c["take"] for c in meta["clips"]}) == ["CMU/01/01_01_poses.npz", "CMU/01/01_02_poses.npz"]
    assert [Path(x["path"]).name for x in meta["skipped"]] == ["01_03_poses.npz", "01_04_poses.npz"]
    assert "not a readable npz" in meta["skipped"][0]["reason"]
    assert "4 of 120 frames hold values that are not finite" in meta["skipped"][1]["reason"]
    assert json.loads((tmp_path / "data" / "meta.json").read_text())["skipped"] == meta["skipped"]
    with pytest.raises(ValueError, match="01_03_poses.npz: not a readable npz"):
        build_dataset(None, tmp_path / "strict", amass=tmp_path / "amass", progress=False, strict=True)
    assert main(["--amass", str(tmp_path / "amass"), "--out", str(tmp_path / "cli"), "--strict"]) == 2

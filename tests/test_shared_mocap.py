"""Every clip of ../shared/data/mocap loads as plausible SMPL-24 motion (issue: foundation acceptance)."""
import csv
import math

import numpy as np
import pytest

from conftest import MOCAP
from udp_edge.motion import FOOT_JOINT_HEIGHT, load_motion, read_source, source_world

LIMBS = ((16, 18), (18, 20), (17, 19), (19, 21), (1, 4), (4, 7), (2, 5), (5, 8))


def _rows() -> list[dict]:
    """The index rows, or [] when ../shared is missing: then the fixture below fails these tests (collection
    of the rest of the suite must not)."""
    idx = MOCAP / "index.csv"
    if not idx.is_file():
        return []
    with open(idx, newline="") as f:
        return list(csv.DictReader(f))


ROWS = _rows()


@pytest.fixture(scope="module", autouse=True)
def _shared_present():
    idx = MOCAP / "index.csv"
    assert idx.is_file(), f"{idx} missing: the shared mocap data must sit at ../shared (see README)"


def _expected_frames(row) -> int:
    n = int(row["frames"])
    # SOURCES.md: every daz_hip43 file starts with the cgspeed T-pose, every exp-map file with a zero row.
    if row["skeleton"] in ("daz_hip43", "cmu_asf_expmap38"):
        n -= 1
    return math.floor((n - 1) * 60.0 / float(row["fps"]) + 1e-9) + 1


WALKS = ["atelier_cmu_daz/08/08_01.bvh.xz", "iclone_cmu/subjects/007/007_01.bvh.xz", "iclone_cmu/subjects/002/002_01.bvh.xz",
         "jump_cmu_deepmimic/cmu01-09/02/02_01.txt.xz", "chaneyddtt_cmu_expmap/test/walking_extra/walking_10.txt.xz"]
SALSA = "papagina_cmu/salsa/01.bvh.xz"


def _load_clip(rel: str, fps: float, keep: bool) -> dict:
    """One index row loaded as the runtime loads it, and what the tests below check of it: the frame count at
    60 fps, finiteness, how often the head is above the feet, the largest mean angle between a limb of the
    source skeleton and the same limb after conversion; the motion and its joints where ``keep``."""
    path = MOCAP / rel
    m = load_motion(path, source_fps=fps, fps=None)  # index.csv has the true rates
    clip, _ = read_source(path)
    _, P, _ = source_world(clip)
    jm = {j: clip.names.index(n) for j, n in clip.smpl_map.items() if n is not None}
    _, joints = m.fk()
    ang = []
    for a, b in LIMBS:
        u = P[:, jm[b]] - P[:, jm[a]]
        v = joints[:, b] - joints[:, a]
        c = np.sum(u * v, -1) / np.linalg.norm(u, axis=-1) / np.linalg.norm(v, axis=-1)
        ang.append(np.degrees(np.arccos(np.clip(c, -1, 1))).mean())
    up = joints[:, 15, 1] > joints[:, [7, 8], 1].max(1)
    out = dict(limb_deg=max(ang), n60=len(m.resample(60.0)), finite=bool(np.all(np.isfinite(joints)) and
               np.all(np.isfinite(m.local_rot))), up=int(up.sum()), frames=len(up))
    if keep:
        out.update(motion=m, joints=joints)
    return out


@pytest.fixture(scope="module")
def loaded():
    """Every clip, loaded by two worker processes (CI has 2 cores; parsing ~300 files is the bulk of this
    module's time)."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    keep = set(WALKS) | {SALSA}
    with ProcessPoolExecutor(2, mp_context=multiprocessing.get_context("spawn")) as ex:
        futs = {r["path"]: ex.submit(_load_clip, r["path"], float(r["fps"]), r["path"] in keep) for r in ROWS}
        return {p: f.result() for p, f in futs.items()}


@pytest.mark.slow
def test_every_clip_loads_at_60fps_with_index_frame_count(loaded):
    assert len(loaded) == len(ROWS) > 300
    bad = [(p, r["frames"], loaded[p]["n60"], _expected_frames(r)) for p, r in ((r["path"], r) for r in ROWS)
           if loaded[p]["n60"] != _expected_frames(r)]
    assert not bad, f"frame counts differ (path, index frames, got, expected): {bad[:5]}"


@pytest.mark.slow
def test_every_clip_is_finite_y_up_and_matches_source_limbs(loaded):
    total_up, total = 0, 0
    for path, d in loaded.items():
        assert d["finite"], path
        # handstands and cartwheels exist in the data (85_05 has the head down ~half the time)
        assert d["up"] / d["frames"] >= 0.4, (path, d["up"] / d["frames"])
        total_up += d["up"]
        total += d["frames"]
        assert d["limb_deg"] <= 10.0, (path, d["limb_deg"])
    assert total_up / total > 0.95


@pytest.mark.slow
@pytest.mark.parametrize("path", WALKS)
def test_walking_feet_reach_floor_and_root_travels(loaded, path):
    d = loaded[path]
    j = d["joints"]
    lowest = j[:, [7, 8, 10, 11], 1].min(1)
    on_floor = lowest <= FOOT_JOINT_HEIGHT + 0.05
    assert on_floor.mean() >= 0.3, on_floor.mean()
    m = d["motion"]
    travel = np.linalg.norm(m.root_pos[-1, [0, 2]] - m.root_pos[0, [0, 2]])
    assert travel > 1.0, travel
    # pelvis height of a walking adult SMPL body
    assert 0.8 < np.median(m.root_pos[:, 1]) < 1.1


@pytest.mark.slow
def test_salsa_frame_time_fixed_from_index(loaded, tmp_path):
    from udp_edge.motion import index_fps

    path = MOCAP / "papagina_cmu/salsa/01.bvh.xz"
    assert index_fps(path, MOCAP / "index.csv") == 60.0  # the header says 1/120 s
    (tmp_path / "index.csv").write_text("path,fps\n01.bvh.xz,30\n")
    assert index_fps(path, tmp_path / "index.csv") is None  # not under that index's folder
    with pytest.raises(FileNotFoundError, match="no such index file"):
        index_fps(path, path.parent / "index.csv")
    m = loaded[SALSA]["motion"]
    assert m.fps == 60.0
    header = load_motion(path)  # nothing implicit: the file's own (wrong) header plays it twice as fast
    assert len(header) == pytest.approx(len(m.resample(60.0)) / 2, abs=2)


@pytest.mark.slow
def test_render_one_clip_of_each_rig(tmp_path):
    from PIL import Image

    from udp_edge.render import render_motion

    out_dir = tmp_path  # never into the source tree
    for rig, path in {"daz_hip43": "atelier_cmu_daz/08/08_01.bvh.xz", "cc3": "iclone_cmu/subjects/005/005_01.bvh.xz",
                      "cc3_rlroot": "iclone_cmu/subjects/002/002_01.bvh.xz",
                      "deepmimic": "jump_cmu_deepmimic/cmu01-09/02/02_01.txt.xz",
                      "expmap": "chaneyddtt_cmu_expmap/test/walking_extra/walking_10.txt.xz"}.items():
        m = load_motion(MOCAP / path).slice(0, 120)
        gif = render_motion(m, out_dir / f"{rig}.gif", max_frames=20)
        with Image.open(gif) as im:
            assert im.n_frames == 20 and im.size[0] >= 200

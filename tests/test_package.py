"""Packaging invariants: the runtime never imports torch, the CLI lists its subcommands, the wheel holds what a plain
install needs (and no training code), outputs are strict JSON."""
import ast
import json
import re
import subprocess
import sys

import numpy as np

from conftest import MOCAP, ROOT, cli


def test_runtime_never_imports_torch():
    offenders = []
    for f in (ROOT / "udp_edge").rglob("*.py"):
        for node in ast.walk(ast.parse(f.read_text())):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else (
                [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
            if any(n == "torch" or n.startswith("torch.") for n in names):
                offenders.append(str(f))
    assert not offenders
    code = "import sys, udp_edge, udp_edge.motion, udp_edge.synthesis, udp_edge.cli; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=120)
    assert out.stdout.strip() == "False"


def test_no_pickles_in_runtime():
    for f in (ROOT / "udp_edge").rglob("*.py"):
        text = f.read_text()
        assert "allow_pickle=True" not in text and "torch.load(" not in text, f


SUBCOMMANDS = ("info", "demo", "evaluate", "stream", "calibrate", "bench", "render", "simulate")


def test_cli_help_lists_subcommands():
    out = cli("--help")
    assert out.returncode == 0
    listed = set(re.findall(r"^    (\w+)\s", out.stdout, re.M))
    assert listed == set(SUBCOMMANDS), listed
    for sub in SUBCOMMANDS:
        h = cli(sub, "--help")
        assert h.returncode == 0 and h.stdout.startswith(f"usage: udp-edge {sub}"), (sub, h.stderr)


def test_cli_info_json():
    import json

    out = cli("info", "--json")
    assert out.returncode == 0
    info = json.loads(out.stdout)
    assert info["udp_edge"] and info["numpy"] and "onnxruntime" in info


def test_cli_render_and_errors(tmp_path):
    gif = tmp_path / "walk.gif"
    out = cli("render", str(MOCAP / "atelier_cmu_daz/08/08_01.bvh.xz"), "--seconds", "1", "--max-frames", "5", "--out", str(gif))
    assert out.returncode == 0, out.stderr
    assert gif.stat().st_size > 1000
    out = cli("render", str(tmp_path / "nope.bvh"), "--out", str(gif))
    assert out.returncode == 2
    assert out.stderr.strip().splitlines() == [f"udp-edge render: error: {tmp_path / 'nope.bvh'}: no such motion file"]


def _strict_json(text: str):
    def no_nan(c):
        raise ValueError(f"{c} is not JSON")

    return json.loads(text, parse_constant=no_nan)


def test_wheel_ships_runtime_and_protocol_files_not_training(tmp_path):
    """The wheel a user installs: runtime, packaged model, the protocol's spec, C sources and vectors; no
    training code (export/ stays in the checkout); tqdm a core dependency, torch only in the train extra."""
    import shutil
    import zipfile

    src = tmp_path / "src"  # pip builds in-tree: build from a copy, never inside the checkout
    for name in ("udp_edge", "firmware_protocol", "export"):
        shutil.copytree(ROOT / name, src / name, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    for name in ("pyproject.toml", "README.md", "LICENSE"):
        shutil.copy(ROOT / name, src / name)
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w",
                        str(tmp_path / "dist"), str(src)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    (whl,) = (tmp_path / "dist").glob("udp_edge-*.whl")
    with zipfile.ZipFile(whl) as z:
        names = set(z.namelist())
        meta = z.read(next(n for n in names if n.endswith(".dist-info/METADATA"))).decode()
    for f in ("firmware_protocol/PROTOCOL.md", "firmware_protocol/c/udpe_proto.c", "firmware_protocol/c/udpe_proto.h",
              "firmware_protocol/c/proto_check.c", "firmware_protocol/vectors/v1.txt",
              "firmware_protocol/vectors/v1_rejected.txt", "udp_edge/models/default/manifest.json",
              "udp_edge/data/sample_motion.npz", "udp_edge/cli.py"):
        assert f in names, f
    assert not [n for n in names if n.startswith("export/")]
    req = [ln.split(":", 1)[1].strip() for ln in meta.splitlines() if ln.startswith("Requires-Dist:")]
    assert any(x.startswith("tqdm") and "extra" not in x for x in req), req
    assert all("extra ==" in x for x in req if x.startswith(("torch", "onnx>", "onnx ", "matplotlib"))), req
    import udp_edge

    assert f"Version: {udp_edge.__version__}" in meta.splitlines()  # the one version, from udp_edge/__init__.py
    import firmware_protocol

    assert (firmware_protocol.c_sources() / "udpe_proto.h").is_file() and firmware_protocol.spec().is_file()
    assert (firmware_protocol.vectors_dir() / "v1.txt").is_file()


def test_readme_api_lists_exactly_what_udp_edge_exports():
    """README "API" names every public name, and only those; every one of them is importable and documented."""
    import inspect

    import udp_edge

    text = (ROOT / "README.md").read_text()
    table = text.split("### API", 1)[1].split("\n\n", 2)[2].split("\n\n", 1)[0]
    listed = {n for row in table.splitlines()[2:] for n in re.findall(r"`([A-Za-z_][A-Za-z_0-9]*)`", row.split("|")[1])}
    assert listed == set(udp_edge.__all__), (listed ^ set(udp_edge.__all__))
    for name in udp_edge.__all__:
        obj = getattr(udp_edge, name)
        if inspect.isclass(obj) or inspect.isfunction(obj) or inspect.ismodule(obj):
            assert (obj.__doc__ or "").strip(), f"{name} has no docstring"
    assert "**kwargs" not in str(inspect.signature(udp_edge.Poser.load))  # every parameter spelt out
    import tomllib

    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    assert "version" not in project and "version" in project["dynamic"]  # defined once: udp_edge.__version__


def test_demo_runs_without_matplotlib_and_writes_strict_json(tmp_path):
    """A plain install has no matplotlib: the demo skips its GIF with one line and writes everything else;
    summary.json parses with a strict reader (no NaN)."""
    code = ("import sys; sys.modules['matplotlib'] = None; from udp_edge.cli import main; "
            f"sys.exit(main(['demo', '--out', {str(tmp_path / 'd')!r}]))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "preview.gif skipped: rendering needs matplotlib" in r.stdout
    assert not (tmp_path / "d" / "preview.gif").exists() and (tmp_path / "d" / "poses.bvh").is_file()
    s = _strict_json((tmp_path / "d" / "summary.json").read_text())
    assert "preview.gif" not in s["outputs"] and s["frames"] >= 590
    assert "\r" not in r.stderr  # no progress bar redrawn into a log (stderr is not a terminal here)


def test_jsonl_writes_null_for_nan(tmp_path):
    from udp_edge.outputs import JsonlWriter
    from udp_edge.pose import Pose, Quality

    q = Quality(False, False, 0, 0, False, False, float("nan"))  # no valid pair: no residual
    pose = Pose(np.broadcast_to(np.eye(3), (24, 3, 3)), np.zeros(3), np.zeros((24, 3)), np.zeros((6, 3)), 0.0, 1.0, 0, q)
    w = JsonlWriter(tmp_path / "p.jsonl")
    w.write(pose)
    w.close()
    rec = _strict_json((tmp_path / "p.jsonl").read_text())
    assert rec["quality"]["uwb_residual_m"] is None and rec["quality"]["tags_valid"] == 0


def test_every_option_explains_itself_and_every_subcommand_has_examples():
    import argparse

    from udp_edge.cli import build_parser

    subs = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    assert set(subs.choices) == set(SUBCOMMANDS)
    for name, sp in subs.choices.items():
        missing = [a.dest for a in sp._actions if a.option_strings and a.dest != "help" and not a.help]
        assert not missing, (name, missing)
        assert sp.epilog and sp.epilog.startswith("examples:") and f"udp-edge {name}" in sp.epilog, name
        text = sp.format_help()
        assert "(default: None)" not in text and "(default: False)" not in text, name
    flat = " ".join(subs.choices["simulate"].format_help().split())
    assert "--rate-imu RATE_IMU IMU packets per second per tag (default: 100.0)" in flat


def test_render_checks_its_output_before_working(tmp_path):
    r = cli("render", MOCAP / "atelier_cmu_daz/08/08_01.bvh.xz", "--out", tmp_path / "walk.mp4", timeout=60)
    assert r.returncode == 2 and r.stderr.strip() == f"udp-edge render: error: --out {tmp_path / 'walk.mp4'}: expected a .gif or .png file name"

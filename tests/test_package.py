"""Packaging invariants: the runtime never imports torch, the CLI lists its subcommands."""
import ast
import re
import subprocess
import sys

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

"""The live web view (``udp-edge stream --web``) in a real browser: headless Chromium (Debian's package;
``.ci/run`` installs it) loads the page during a real-time replay, its screenshot shows the skeleton, the
figures the page shows equal ``/status.json`` for the snapshot it drew, and a reset sent the way the page's
buttons send it reaches the stream."""
import html
import json
import re
import shutil
import signal
import subprocess
import sys
import time
import urllib.request

import numpy as np
import pytest

from conftest import ROOT, start_stream

SAMPLE = ROOT / "udp_edge" / "data" / "sample_motion.npz"
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync"]


@pytest.fixture(scope="module")
def live(tmp_path_factory):
    """A ``stream --web 127.0.0.1:0`` process replaying 12 s in real time; yields (base URL, process, folder)."""
    tmp = tmp_path_factory.mktemp("web")
    cap = tmp / "s.udpcap"
    r = subprocess.run([sys.executable, "-m", "udp_edge", "simulate", str(SAMPLE), "--to", f"file:{cap}",
                        "--seconds", "12"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    proc, line = start_stream("--replay", cap, "--replay-speed", "1", "--web", "127.0.0.1:0", "--jsonl", tmp / "p.jsonl",
                              until="live view on")
    try:
        url = re.search(r"(http://127\.0\.0\.1:\d+/)", line).group(1)
        _wait_frames(url, proc)
        yield url, proc, tmp
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)


def _chromium(*args, timeout=60):
    assert CHROMIUM, "headless Chromium is needed for the web view tests (Debian: apt-get install chromium)"
    r = subprocess.run([CHROMIUM, *FLAGS, *args], capture_output=True, text=True, timeout=timeout)
    assert r.returncode == 0, r.stderr[-2000:]
    return r.stdout


def _wait_frames(url, proc, suit=1, frames=60, timeout=60.0):
    """Until the suit's figures count more than ``frames`` poses (a second of them). A fixed wait was the
    machine's speed, not the page's: two suits at 1x on a busy 2-core CI VM had 46 after 2 s."""
    deadline = time.monotonic() + timeout
    while json.loads(_get(f"{url}status.json?suit={suit}")[2]).get("frames", 0) <= frames:  # "status": null before a pose
        assert time.monotonic() < deadline and proc.poll() is None, f"suit {suit} never reached {frames} frames"
        time.sleep(0.2)


def _get(url):
    with urllib.request.urlopen(url, timeout=10) as f:
        return f.status, f.headers.get("Content-Type"), f.read()


def _fmt(v, d):
    """The page's ``Number(v).toFixed(d)``: the double's exact value rounded half up (Python's format rounds an
    exact tie such as 135.25 to even, 135.2, where the page shows 135.3)."""
    from decimal import ROUND_HALF_UP, Decimal

    return "-" if v is None else str(Decimal(v).quantize(Decimal(1).scaleb(-d), rounding=ROUND_HALF_UP))


def test_page_in_chromium_shows_the_figures_of_status_json(live, tmp_path):
    url, proc, _ = live
    dom = _chromium(f"--user-data-dir={tmp_path / 'ud'}", "--virtual-time-budget=3000", "--dump-dom", url)
    seq = int(re.search(r'<body data-seq="(\d+)"', dom).group(1))
    code, ctype, body = _get(f"{url}status.json?seq={seq}")
    assert code == 200 and ctype == "application/json"
    st = json.loads(body)
    # A 60 Hz replay in real time: not much faster than that (catching up); how far slower is the machine's (a 2-core VM busy
    # with Chromium managed 36 Hz), which a benchmark measures, not this test.
    assert st["seq"] == seq and st["frames"] > 60 and 0 < st["pose_rate_hz"] < 80

    def cell(id_):
        return html.unescape(re.search(rf'id="{id_}">([^<]*)<', dom).group(1))

    assert cell("frames") == str(st["frames"])
    assert cell("recovered_poses") == str(st["recovered_poses"])
    assert cell("pose_rate_hz") == _fmt(st["pose_rate_hz"], 1)
    assert cell("compute_ms_p50") == _fmt(st["compute_ms_p50"], 2)
    assert cell("latency_ms") == _fmt(st["latency_ms"], 1)
    rows = re.findall(r'<tr data-tag="(\w+)">(.*?)</tr>', dom)
    assert [r[0] for r in rows] == ["lw", "rw", "lk", "rk", "head", "root"]
    for (name, cells), t in zip(rows, st["tags"]):
        got = re.findall(r"<td[^>]*>([^<]*)</td>", cells)
        want = [t["tag"], str(t["packets"]), _fmt(t["rate_hz"], 1), _fmt(t["loss_pct"], 1), _fmt(t["last_seen_s"], 2),
                "-" if t["battery_pct"] is None else str(t["battery_pct"])]
        assert got == want, (name, got, want)
        assert t["packets"] > 0 and t["rate_hz"] > 10 and t["battery_pct"] is not None
    pairs = dict(re.findall(r'data-pair="(\w+-\w+)">([^<]*)<', dom))
    assert len(pairs) == 30
    for p in st["pairs"]:
        assert pairs[f"{p['a']}-{p['b']}"] == pairs[f"{p['b']}-{p['a']}"] == _fmt(p["valid_pct"], 0)
    # the latest snapshot is there too, newer or the same; an unknown one is a 404
    assert json.loads(_get(f"{url}status.json")[2])["seq"] >= seq
    with pytest.raises(urllib.error.HTTPError) as e:
        _get(f"{url}status.json?seq=999999")
    assert e.value.code == 404


def test_screenshot_shows_the_skeleton(live, tmp_path):
    """Bones are drawn in two colours (left orange, right cyan): both appear in the canvas, in a body-sized
    region, and not outside it."""
    import matplotlib.image as mpimg

    url, _, _ = live
    shot = tmp_path / "shot.png"
    _chromium(f"--user-data-dir={tmp_path / 'ud'}", "--window-size=1100,700", "--virtual-time-budget=3000",
              f"--screenshot={shot}", url)
    img = (mpimg.imread(shot)[..., :3] * 255).astype(int)
    left = np.all(np.abs(img - [255, 154, 46]) < 40, -1)
    right = np.all(np.abs(img - [0, 200, 255]) < 40, -1)
    assert left.sum() > 300 and right.sum() > 300, (left.sum(), right.sum())
    ys, xs = np.nonzero(left | right)
    assert xs.max() < 600 and 150 < ys.max() - ys.min() < 560  # in the canvas, a body's height of bones


def test_reset_from_the_page_reaches_the_stream_and_sigterm_ends_it(live):
    """The page's buttons send {"reset": kind} over its WebSocket: the stream runs it and says so; the
    figures list it; SIGTERM then ends the process cleanly (143) with its JSONL complete."""
    import asyncio

    import websockets

    url, proc, tmp = live

    async def press(kind):
        async with websockets.connect(url.replace("http", "ws") + "ws") as ws:
            first = json.loads(await asyncio.wait_for(ws.recv(), 5))
            assert len(first["suits"]) == 1 and len(first["suits"][0]["joints"]) == 24 and first["seq"] > 0
            await ws.send(json.dumps({"reset": kind, "suit": 1}))
            await asyncio.sleep(0.5)

    asyncio.run(press("heading"))
    deadline = time.monotonic() + 5
    while "heading" not in json.loads(_get(f"{url}status.json")[2])["resets"]:
        assert time.monotonic() < deadline, "the heading reset never showed in the figures"
        time.sleep(0.1)
    proc.send_signal(signal.SIGTERM)
    err = proc.communicate(timeout=30)[1]
    assert proc.returncode == 143, err
    assert "heading reset:" in err
    lines = (tmp / "p.jsonl").read_text().splitlines()
    assert len(lines) > 100 and all(json.loads(x)["frame"] >= 0 for x in lines)


def test_two_suits_share_the_page_and_the_control_port(tmp_path):
    """``stream --replay a --replay b --web --control``: the page opened on ``?suit=2`` shows suit 2's
    figures (= ``/status.json?suit=2`` of the snapshot it drew, not suit 1's), a reset from the page goes to
    the suit it names and only there, an OSC reset with a suit number to that suit, one without to both, and
    a suit out of range is refused with one line."""
    import asyncio

    import websockets
    from pythonosc.udp_client import SimpleUDPClient

    caps = []
    # suit 2's radio loses 5 % of its packets: the two suits' packet counts differ from the first second on
    # (lossless, two replays at the same speed count the same packets at the same moment)
    for k, (secs, loss) in enumerate((("12", "0"), ("10", "0.05"))):
        cap = tmp_path / f"s{k}.udpcap"
        r = subprocess.run([sys.executable, "-m", "udp_edge", "simulate", str(SAMPLE), "--to", f"file:{cap}",
                            "--seconds", secs, "--seed", str(k + 3), "--loss", loss], cwd=ROOT, capture_output=True,
                           text=True, timeout=120)
        assert r.returncode == 0, r.stderr
        caps.append(cap)
    proc, line = start_stream("--replay", caps[0], "--replay", caps[1], "--replay-speed", "1", "--web", "127.0.0.1:0",
                              "--control", "127.0.0.1:0", until="live view on")
    try:
        url = re.search(r"(http://127\.0\.0\.1:\d+/)", line).group(1)
        assert "/status.json?suit=1..2" in line
        line = proc.stderr.readline()
        ctl = int(re.search(r"resets on OSC 127\.0\.0\.1:(\d+)", line).group(1))
        assert "an int argument 1..2 picks the suit" in line
        _wait_frames(url, proc, suit=2)
        dom = _chromium(f"--user-data-dir={tmp_path / 'ud'}", "--virtual-time-budget=3000", "--dump-dom", f"{url}?suit=2")
        assert re.search(r'<body data-seq="\d+" data-suit="2"', dom), dom[:300]
        seq = int(re.search(r'data-seq="(\d+)"', dom).group(1))
        st2 = json.loads(_get(f"{url}status.json?seq={seq}&suit=2")[2])
        st1 = json.loads(_get(f"{url}status.json?seq={seq}&suit=1")[2])
        assert (st2["suit"], st2["suits"], st1["suit"]) == (2, 2, 1)
        shown = html.unescape(re.search(r'id="frames">([^<]*)<', dom).group(1))
        assert shown == str(st2["frames"]) and st2["frames"] > 60
        rows = re.findall(r'<tr data-tag="(\w+)">(.*?)</tr>', dom)
        packets = [re.findall(r"<td[^>]*>([^<]*)</td>", c)[1] for _, c in rows]
        assert packets == [str(t["packets"]) for t in st2["tags"]]
        assert packets != [str(t["packets"]) for t in st1["tags"]]  # another capture: the page shows suit 2's
        assert '<select id="suit"' in dom and "suit 2</option>" in dom
        with pytest.raises(urllib.error.HTTPError) as e:
            _get(f"{url}status.json?suit=3")
        assert e.value.code == 404

        async def press():
            async with websockets.connect(url.replace("http", "ws") + "ws") as ws:
                first = json.loads(await asyncio.wait_for(ws.recv(), 5))
                assert len(first["suits"]) == 2 and [s["name"] for s in first["suits"]] == ["suit 1", "suit 2"]
                await ws.send(json.dumps({"reset": "heading", "suit": 2}))
                await asyncio.sleep(0.5)

        asyncio.run(press())

        def resets(k):
            return json.loads(_get(f"{url}status.json?suit={k}")[2])["resets"]

        deadline = time.monotonic() + 5
        while "heading" not in resets(2):
            assert time.monotonic() < deadline, "the page's heading reset never reached suit 2"
            time.sleep(0.1)
        assert resets(1) == []
        osc = SimpleUDPClient("127.0.0.1", ctl)

        def wait_for(want):  # heading resets work in any pose (mounting and full need the calibration pose)
            deadline = time.monotonic() + 5
            while [resets(1), resets(2)] != want:
                assert time.monotonic() < deadline, ([resets(1), resets(2)], want)
                time.sleep(0.1)

        osc.send_message("/udp_edge/reset/heading", 1)
        wait_for([["heading"], ["heading"]])
        osc.send_message("/udp_edge/reset/heading", 7)  # no suit 7
        osc.send_message("/udp_edge/reset/heading", [])  # every suit
        wait_for([["heading", "heading"], ["heading", "heading"]])
        proc.send_signal(signal.SIGTERM)
        err = proc.communicate(timeout=30)[1]
        assert proc.returncode == 143, err
        assert err.count("suit 1: heading reset:") == 2 and err.count("suit 2: heading reset:") == 2, err
        assert err.count("--control: /udp_edge/reset/heading 7: expected no argument (every suit) or a suit 1..2; ignored") == 1
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)

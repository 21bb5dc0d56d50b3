"""The live web view of ``udp-edge stream --web``: a local page with the skeleton, each tag's figures and the
reset buttons; ``GET /status.json`` gives the same figures.

One server thread (``websockets``, asyncio) on loopback by default. The stream's thread hands it snapshots
(:meth:`WebView.publish`: the newest pose's joints and the status figures) and never waits for it; the page
gets them over a WebSocket (``/ws``) at up to 30 Hz and sends reset requests back, which the stream runs
between frames (:class:`udp_edge.stream.ResetQueue`). The page draws with its own canvas code (no
third-party bundle). Snapshots are numbered (``seq``); the last ones stay available as
``/status.json?seq=N``, so what a page shows can be checked against the figures it was drawn from.

Several suits in one process (``udp-edge stream --replay a --replay b --web``) share one page: each snapshot
holds every suit's newest pose and figures, the page draws all skeletons and shows one suit's figures (a
selector; ``/?suit=K`` opens on suit K), and its reset buttons act on that suit. ``/status.json?suit=K`` gives
suit K's figures (1-based; default 1) in the same flat form as for one suit, with ``suit`` and ``suits``.
"""
from __future__ import annotations

import asyncio
import json
import threading
from collections import OrderedDict
from http import HTTPStatus
from pathlib import Path
from urllib.parse import parse_qs, urlsplit

from .jsonio import dumps_json
from .skeleton import PARENTS

PAGE = Path(__file__).parent / "data" / "live_view.html"
MAX_RATE_HZ = 30.0  # what the page needs to look live; more only loads the browser
KEEP_SNAPSHOTS = 256


class WebView:
    """Serve the live page on ``host:port`` (port 0: the OS picks one, see :attr:`address`) for the suits
    named ``suits`` (one by default). ``on_reset(kind, suit)`` is called from the server thread with
    ``"heading"`` / ``"mounting"`` / ``"full"`` and the suit's 1-based number."""

    def __init__(self, host: str = "127.0.0.1", port: int = 8765, on_reset=None, suits: tuple[str, ...] = ("suit 1",)):
        try:
            import websockets  # noqa: F401
        except ImportError as e:  # a plain install: the web view is an extra
            raise RuntimeError("--web needs websockets: pip install 'udp-edge[web]'") from e
        if not suits:
            raise ValueError("suits: expected at least one name")
        self.on_reset = on_reset
        self.suits = tuple(suits)
        self._page = PAGE.read_text().replace("__PARENTS__", json.dumps([int(p) for p in PARENTS]))
        self._people: list[dict | None] = [None] * len(self.suits)  # each suit's newest joints and figures
        self._snap: OrderedDict[int, dict] = OrderedDict()
        self._latest: dict | None = None
        self._seq = 0
        self._lock = threading.Lock()
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self.address: tuple[str, int] | None = None
        self._thread = threading.Thread(target=self._run, args=(host, port), daemon=True, name="udp-edge-web")
        self._thread.start()
        self._ready.wait(10)
        if self._error is not None:
            raise OSError(f"--web {host}:{port}: cannot listen ({self._error})") from self._error

    # ---------------------------------------------------------------- called by the stream's thread
    def publish(self, joints, figures: dict, suit: int = 1) -> int:
        """A new snapshot with suit ``suit``'s (1-based) newest ``joints (24, 3)`` (m, y-up) and status
        figures, the other suits' as last published; returns its ``seq``."""
        if not 1 <= suit <= len(self.suits):
            raise ValueError(f"suit {suit}: expected 1..{len(self.suits)}")
        with self._lock:
            self._seq += 1
            self._people[suit - 1] = {"name": self.suits[suit - 1], "joints": [[round(float(v), 4) for v in j] for j in joints],
                                      "status": figures}
            snap = {"seq": self._seq, "suits": list(self._people)}  # a new list: older snapshots keep theirs
            self._snap[self._seq] = snap
            while len(self._snap) > KEEP_SNAPSHOTS:
                self._snap.popitem(last=False)
            self._latest = snap
            return self._seq

    def close(self) -> None:
        if self._loop is not None and self._stop is not None:
            self._loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(5)

    # ---------------------------------------------------------------- server thread
    def _run(self, host: str, port: int) -> None:
        try:
            asyncio.run(self._main(host, port))
        except BaseException as e:  # noqa: BLE001  (reported to the constructor)
            self._error = e
            self._ready.set()

    async def _main(self, host: str, port: int) -> None:
        from websockets.asyncio.server import serve

        self._loop, self._stop = asyncio.get_running_loop(), asyncio.Event()
        async with serve(self._socket, host, port, process_request=self._http) as server:
            self.address = server.sockets[0].getsockname()[:2]
            self._ready.set()
            await self._stop.wait()

    def _response(self, status: HTTPStatus, body: bytes, ctype: str):
        from websockets.datastructures import Headers
        from websockets.http11 import Response

        headers = Headers([("Content-Type", ctype), ("Content-Length", str(len(body))), ("Cache-Control", "no-store")])
        return Response(status.value, status.phrase, headers, body)

    def _http(self, connection, request):
        url = urlsplit(request.path)
        if url.path == "/ws":
            return None  # the WebSocket handshake
        if url.path in ("/", "/index.html"):
            return self._response(HTTPStatus.OK, self._page.encode(), "text/html; charset=utf-8")
        if url.path == "/status.json":
            q = parse_qs(url.query)
            try:
                suit = int(q.get("suit", ["1"])[0])
                seq = int(q["seq"][0]) if "seq" in q else None
            except ValueError:
                return self._response(HTTPStatus.BAD_REQUEST, b'{"error": "suit and seq are numbers"}\n', "application/json")
            if not 1 <= suit <= len(self.suits):
                return self._response(HTTPStatus.NOT_FOUND, dumps_json({"error": f"no suit {suit} (1..{len(self.suits)})"}).encode()
                                      + b"\n", "application/json")
            with self._lock:
                snap = self._latest if seq is None else self._snap.get(seq)
            if snap is None and seq is not None:
                return self._response(HTTPStatus.NOT_FOUND, b'{"error": "no such snapshot"}\n', "application/json")
            person = None if snap is None else snap["suits"][suit - 1]
            head = {"seq": 0 if snap is None else snap["seq"], "suit": suit, "suits": len(self.suits)}
            body = dumps_json({**head, "status": None} if person is None else {**head, **person["status"]})
            return self._response(HTTPStatus.OK, (body + "\n").encode(), "application/json")
        return self._response(HTTPStatus.NOT_FOUND, b"not found\n", "text/plain")

    async def _socket(self, ws) -> None:
        async def send():
            sent = 0
            while True:
                with self._lock:
                    snap = self._latest
                if snap is not None and snap["seq"] != sent:
                    await ws.send(dumps_json(snap))
                    sent = snap["seq"]
                await asyncio.sleep(1.0 / MAX_RATE_HZ)

        async def receive():
            async for msg in ws:
                try:
                    req = json.loads(msg)
                    kind, suit = req.get("reset"), int(req.get("suit", 1))
                except (ValueError, AttributeError, TypeError):
                    continue
                if kind and self.on_reset is not None and 1 <= suit <= len(self.suits):
                    try:
                        self.on_reset(kind, suit)
                    except ValueError:
                        pass  # an unknown reset: nothing to do

        tasks = [asyncio.ensure_future(send()), asyncio.ensure_future(receive())]
        try:
            await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
        finally:
            for t in tasks:
                t.cancel()


__all__ = ["WebView"]

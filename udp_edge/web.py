"""The live web view of ``udp-edge stream --web``: a local page with the skeleton, each tag's figures and the
reset buttons; ``GET /status.json`` gives the same figures.

One server thread (``websockets``, asyncio) on loopback by default. The stream's thread hands it snapshots
(:meth:`WebView.publish`: the newest pose's joints and the status figures) and never waits for it; the page
gets them over a WebSocket (``/ws``) at up to 30 Hz and sends reset requests back, which the stream runs
between frames (:class:`udp_edge.stream.ResetQueue`). The page draws with its own canvas code (no
third-party bundle). Snapshots are numbered (``seq``); the last ones stay available as
``/status.json?seq=N``, so what a page shows can be checked against the figures it was drawn from.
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
    """Serve the live page on ``host:port`` (port 0: the OS picks one, see :attr:`address`)."""

    def __init__(self, host: str = "127.0.0.1", port: int = 8765, on_reset=None):
        try:
            import websockets  # noqa: F401
        except ImportError as e:  # a plain install: the web view is an extra
            raise RuntimeError("--web needs websockets: pip install 'udp-edge[web]'") from e
        self.on_reset = on_reset  # called with "heading" / "mounting" / "full" from the server thread
        self._page = PAGE.read_text().replace("__PARENTS__", json.dumps([int(p) for p in PARENTS]))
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
    def publish(self, joints, figures: dict) -> int:
        """A new snapshot: ``joints (24, 3)`` (m, y-up) and the status figures; returns its ``seq``."""
        with self._lock:
            self._seq += 1
            snap = {"seq": self._seq, "joints": [[round(float(v), 4) for v in j] for j in joints], "status": figures}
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
            with self._lock:
                if "seq" in q:
                    try:
                        snap = self._snap.get(int(q["seq"][0]))
                    except ValueError:
                        snap = None
                    if snap is None:
                        return self._response(HTTPStatus.NOT_FOUND, b'{"error": "no such snapshot"}\n', "application/json")
                else:
                    snap = self._latest
            body = dumps_json({"seq": 0, "status": None} if snap is None else {"seq": snap["seq"], **snap["status"]})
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
                    kind = json.loads(msg).get("reset")
                except (ValueError, AttributeError):
                    continue
                if kind and self.on_reset is not None:
                    try:
                        self.on_reset(kind)
                    except ValueError:
                        pass  # an unknown reset: nothing to do

        tasks = [asyncio.ensure_future(send()), asyncio.ensure_future(receive())]
        try:
            await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
        finally:
            for t in tasks:
                t.cancel()


__all__ = ["WebView"]

"""The live viewer: a page and a websocket on one port (``--view``, ``view://HOST:PORT``).

``GET /`` serves a self-contained page (three.js from ``facemocap_jax/_vendor`` as data: modules,
as the offline viewer does; ``_viewer/live.js``); the page opens ``ws://HOST:PORT/ws`` and
receives the face once (a JSON header, then one binary message: the neutral (V, 3) float32,
the triangles (F, 3) uint32 and the K shape deltas (K, V, 3) float32) and then one binary
message per solved frame: float32 ``[frame, w_1 .. w_K]``. The page shows the databank face
driven by the shape weights (three.js morph targets), i.e. what Live Link's curves drive.

Who may connect (docs/live.md, "Under abuse"): the page and the websocket require the session's
token (``secrets.token_urlsafe``, in the URL the command prints, :attr:`ViewSink.url`); a
request whose ``Host`` is not the bound address, ``localhost``, ``127.0.0.1`` or ``[::1]`` with
the port (DNS rebinding) is refused with 403, and so is a websocket whose ``Origin`` is not one
of those (another web page the user has open); a client without ``Origin`` (not a browser) needs
the token only. At most :data:`MAX_CLIENTS` pages are served at once (503 beyond), at most
:data:`MAX_CONNECTIONS` sockets are open (more are closed at once), a connection that has not
finished its request in :data:`OPEN_TIMEOUT` seconds is closed, and a page that has not taken a
message for :data:`STUCK_TIMEOUT` seconds (it stopped reading) is disconnected. Each page is
sent from its own thread, newest frame first: a slow page never blocks the live loop.
"""

from __future__ import annotations

import hmac
import html
import ipaddress
import json
import secrets
import socket
import struct
import threading
import time
from http import HTTPStatus
from importlib import resources
from urllib.parse import parse_qs, urlsplit

import numpy as np

from .sinks import Sink
from .sources import netloc, parse_host_port

#: Pages served at once; more get HTTP 503.
MAX_CLIENTS = 8
#: Sockets open at once (pages loading, handshakes, viewers); more are closed on accept.
MAX_CONNECTIONS = 32
#: Seconds a connection may take to send its request / finish the websocket handshake.
OPEN_TIMEOUT = 5.0
#: Seconds a page may hold a message unsent (it stopped reading) before it is disconnected.
STUCK_TIMEOUT = 10.0

__all__ = ["ViewSink"]


def _mouth_points(solver) -> list:
    """The neutral feature points of the markers around the mouth (the page's ``mouthBox``)."""
    fp = solver.calibration.features
    pts = np.asarray(fp.neutral, np.float64)
    out = [pts[i].tolist() for i, n in enumerate(fp.names)
           if "mouth" in n.lower() or "lip" in n.lower() or n.split(".")[0] in ("2", "8")]
    return out


def _page(ws_source: str, ws_url: str) -> str:
    from ..viewer import _import_map, _script_json, _script_text

    js = resources.files("facemocap_jax").joinpath("_viewer", "live.js").read_text("utf-8")
    csp = ("default-src 'none'; script-src 'unsafe-inline' data:; style-src 'unsafe-inline'; "
           f"connect-src {ws_source}; base-uri 'none'; form-action 'none'")
    return f"""<!doctype html>
<html><head><meta charset="utf-8">
<meta http-equiv="Content-Security-Policy" content="{html.escape(csp, quote=True)}">
<title>facemocap live</title>
<style>html,body{{margin:0;height:100%;background:#202124;color:#ddd;font:13px sans-serif}}
#hud{{position:absolute;left:8px;top:6px}}</style>
<script type="importmap">{_import_map()}</script>
<script type="application/json" id="facemocap-live">{_script_json({"ws": ws_url})}</script>
</head><body><div id="hud">connecting</div>
<script type="module">{_script_text(js)}</script>
</body></html>"""


class _Client:
    """One page: the newest frame not yet sent (the live loop writes it, the page's thread
    sends it) and since when a send has been under way."""

    def __init__(self, conn):
        self.conn = conn
        self.cond = threading.Condition()
        self.msg: bytes | None = None
        self.busy: float | None = time.monotonic()  # the face is sent first


class ViewSink(Sink):
    """Serve the live viewer and push each frame's shape weights to every open page.

    Parameters
    ----------
    solver : LiveSolver
    host, port : str, int
        Where to listen (port 0: any free port; :attr:`port` says which). An IPv6 address
        (``::1``) is written in brackets in :attr:`url`.
    max_clients : int
        Pages served at once (HTTP 503 beyond).
    open_timeout, stuck_timeout : float
        Seconds (module constants :data:`OPEN_TIMEOUT`, :data:`STUCK_TIMEOUT`).

    Attributes
    ----------
    url : str
        The page, with the session's token (``http://HOST:PORT/?token=...``).
    token : str
    """

    def __init__(self, solver, host: str = "127.0.0.1", port: int = 8765, *,
                 max_clients: int = MAX_CLIENTS, open_timeout: float = OPEN_TIMEOUT,
                 stuck_timeout: float = STUCK_TIMEOUT):
        from websockets.sync.server import serve

        cal = solver.calibration
        k = cal.n_shapes
        neutral = np.asarray(cal.neutral, np.float32)
        faces = np.asarray(cal.faces, np.uint32)
        deltas = np.asarray(cal.basis[:k], np.float32)
        self._header = json.dumps({"n_vertices": int(neutral.shape[0]),
                                   "n_faces": int(faces.shape[0]), "n_shapes": k,
                                   "names": list(cal.basis_names[:k]),
                                   "mouth": _mouth_points(solver)})
        self._mesh = neutral.tobytes() + faces.tobytes() + deltas.tobytes()
        self._clients: dict = {}
        self._lock = threading.Lock()
        self._k = k
        self.max_clients = int(max_clients)
        self.stuck_timeout = float(stuck_timeout)
        self.token = secrets.token_urlsafe(24)
        self._closed = False
        self._open_timeout = float(open_timeout)
        self._pending: list[float] = []  # handshakes admitted, not yet pages (their times)
        self._server = serve(self._handler, host, port, process_request=self._request,
                             compression=None, max_size=1 << 16, open_timeout=open_timeout,
                             ping_interval=10, ping_timeout=10, close_timeout=1)
        self.host, self.port = self._server.socket.getsockname()[:2]
        self._names = {str(self.host).lower(), host.strip("[]").lower(), "localhost",
                       "127.0.0.1", "::1"}
        self._any = ipaddress.ip_address(self.host).is_unspecified  # 0.0.0.0 / ::
        where = netloc(self.host, self.port)
        self.url = f"http://{where}/?token={self.token}"
        self._page = _page(f"ws://{where}/ws", f"ws://{where}/ws?token={self.token}")
        self.address = f"view {self.url}"
        self._limit_connections()
        self._thread = threading.Thread(target=self._server.serve_forever, daemon=True,
                                        name="facemocap-live-view")
        self._thread.start()

    @classmethod
    def from_url(cls, url: str, solver) -> ViewSink:
        host, port = parse_host_port(urlsplit(url).netloc, "view sink")
        return cls(solver, host, port)

    # -- who may connect ---------------------------------------------------------------------

    def _limit_connections(self) -> None:
        """Close sockets beyond :data:`MAX_CONNECTIONS` as they are accepted (each one would
        hold a thread of the server until its open timeout)."""
        server = self._server
        inner = getattr(server, "handler", None)
        if inner is None or not hasattr(server, "handler_threads"):  # another websockets
            return

        def handler(sock, addr):
            with server.lock:
                n = len(server.handler_threads)
            if n > MAX_CONNECTIONS:
                sock.close()
                with server.lock:
                    server.handler_threads.discard(threading.current_thread())
                return
            inner(sock, addr)

        server.handler = handler

    def _host_ok(self, value: str | None) -> bool:
        """``HOST:PORT`` names this server: the bound address, localhost, 127.0.0.1 or [::1]
        (any IP address when bound to all interfaces), with the port."""
        if not value:
            return False
        try:
            u = urlsplit("//" + value)
            name, port = u.hostname, u.port
        except ValueError:
            return False
        if name is None or port != self.port:
            return False
        if name in self._names:
            return True
        if self._any:
            try:
                ipaddress.ip_address(name)
                return True
            except ValueError:
                return False
        return False

    def _request(self, conn, req):
        def refuse(status, text):
            return conn.respond(status, text + "\n")

        u = urlsplit(req.path)
        if u.path not in ("/", "/index.html", "/ws"):
            return refuse(HTTPStatus.NOT_FOUND, "not found")
        if not self._host_ok(req.headers.get("Host")):
            return refuse(HTTPStatus.FORBIDDEN, f"Host must be this server "
                          f"({netloc(self.host, self.port)}, localhost, 127.0.0.1 or [::1] with "
                          f"port {self.port})")
        given = parse_qs(u.query).get("token", [""])[-1]
        if not hmac.compare_digest(given.encode(), self.token.encode()):
            return refuse(HTTPStatus.FORBIDDEN, "open the URL facemocap live printed (it carries "
                          "this session's token)")
        if u.path != "/ws":
            body = self._page.encode("utf-8")
            from websockets.datastructures import Headers
            from websockets.http11 import Response

            return Response(200, "OK", Headers([("Content-Type", "text/html; charset=utf-8"),
                                                ("Content-Length", str(len(body))),
                                                ("Cache-Control", "no-store")]), body)
        origin = req.headers.get("Origin")
        if origin is not None and not (origin.startswith("http://")
                                       and self._host_ok(origin[len("http://"):])):
            return refuse(HTTPStatus.FORBIDDEN, f"Origin {origin[:80]!r} is not this viewer's "
                          f"page")
        self._cut_stuck()
        t = time.monotonic()
        with self._lock:  # a slot is reserved until the page starts (or the open timeout)
            self._pending = [p for p in self._pending if t - p < self._open_timeout]
            full = len(self._clients) + len(self._pending) >= self.max_clients
            if not full:
                self._pending.append(t)
        if full:
            return refuse(HTTPStatus.SERVICE_UNAVAILABLE, f"too many viewers (at most "
                          f"{self.max_clients}); close one and reload")
        return None  # the websocket handshake

    # -- the pages ---------------------------------------------------------------------------

    def _handler(self, conn) -> None:
        from websockets.protocol import State

        client = _Client(conn)
        with self._lock:
            if self._pending:
                self._pending.pop(0)
            full = len(self._clients) >= self.max_clients
            if not full:
                self._clients[id(client)] = client
        if full:  # handshakes that raced past the check in _request
            conn.close(1013, "too many viewers")
            return
        try:
            conn.send(self._header)
            conn.send(self._mesh)
            while True:
                with client.cond:
                    client.busy = None
                    while client.msg is None:
                        if conn.protocol.state is not State.OPEN or self._closed:
                            return
                        client.cond.wait(0.5)
                    msg, client.msg = client.msg, None
                    client.busy = time.monotonic()
                conn.send(msg)
        except Exception:
            pass
        finally:
            with self._lock:
                self._clients.pop(id(client), None)

    def _cut_stuck(self) -> None:
        """Disconnect pages whose send has been under way for ``stuck_timeout`` seconds (the
        shutdown ends the blocked send in their thread)."""
        t = time.monotonic()
        with self._lock:
            stuck = [c for c in self._clients.values()
                     if c.busy is not None and t - c.busy > self.stuck_timeout]
        for c in stuck:
            try:
                c.conn.socket.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass

    @property
    def clients(self) -> int:
        """Pages connected now."""
        with self._lock:
            return len(self._clients)

    def send(self, frame) -> None:
        with self._lock:
            clients = list(self._clients.values())
        if not clients:  # no page open: nothing to pack (the live loop's every frame)
            return
        msg = struct.pack(f"<{self._k + 1}f", float(frame.frame), *frame.weights.tolist())
        for c in clients:  # newest wins: an unsent older frame is replaced
            with c.cond:
                c.msg = msg
                c.cond.notify()
        self._cut_stuck()

    def close(self) -> None:
        self._closed = True
        with self._lock:
            clients = list(self._clients.values())
        for c in clients:  # a page that stopped reading would hold shutdown()'s close
            if c.busy is not None:
                try:
                    c.conn.socket.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass
        self._server.shutdown()
        self._thread.join(timeout=2)

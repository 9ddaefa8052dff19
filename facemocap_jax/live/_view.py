"""The live viewer: a page and a websocket on one port (``--view``, ``view://HOST:PORT``).

``GET /`` serves a self-contained page (three.js from ``facemocap_jax/_vendor`` as data: modules,
as the offline viewer does; ``_viewer/live.js``); the page opens ``ws://HOST:PORT/ws`` and
receives the face once (a JSON header, then one binary message: the neutral (V, 3) float32,
the triangles (F, 3) uint32 and the K shape deltas (K, V, 3) float32) and then one binary
message per solved frame: float32 ``[frame, w_1 .. w_K]``. The page shows the databank face
driven by the shape weights (three.js morph targets), i.e. what Live Link's curves drive.
"""

from __future__ import annotations

import html
import json
import struct
import threading
from http import HTTPStatus
from importlib import resources
from urllib.parse import urlsplit

import numpy as np

from .sinks import Sink
from .sources import parse_host_port

__all__ = ["ViewSink"]


def _mouth_points(solver) -> list:
    """The neutral feature points of the markers around the mouth (the page's ``mouthBox``)."""
    fp = solver.calibration.features
    pts = np.asarray(fp.neutral, np.float64)
    out = [pts[i].tolist() for i, n in enumerate(fp.names)
           if "mouth" in n.lower() or "lip" in n.lower() or n.split(".")[0] in ("2", "8")]
    return out


def _page(ws_url: str) -> str:
    from ..viewer import _import_map, _script_json, _script_text

    js = resources.files("facemocap_jax").joinpath("_viewer", "live.js").read_text("utf-8")
    csp = ("default-src 'none'; script-src 'unsafe-inline' data:; style-src 'unsafe-inline'; "
           f"connect-src {ws_url}; base-uri 'none'; form-action 'none'")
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


class ViewSink(Sink):
    """Serve the live viewer and push each frame's shape weights to every open page.

    Parameters
    ----------
    solver : LiveSolver
    host, port : str, int
        Where to listen (port 0: any free port; :attr:`port` says which).
    """

    def __init__(self, solver, host: str = "127.0.0.1", port: int = 8765):
        from websockets.datastructures import Headers
        from websockets.http11 import Response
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
        self._clients: set = set()
        self._lock = threading.Lock()
        self._k = k

        def request(conn, req):
            path = urlsplit(req.path).path
            if path == "/ws":
                return None  # the websocket handshake
            if path in ("/", "/index.html"):
                body = self._page.encode("utf-8")
                return Response(200, "OK", Headers([("Content-Type", "text/html; charset=utf-8"),
                                                    ("Content-Length", str(len(body))),
                                                    ("Cache-Control", "no-store")]), body)
            return conn.respond(HTTPStatus.NOT_FOUND, "not found\n")

        self._server = serve(self._handler, host, port, process_request=request,
                             compression=None, max_size=1 << 16)
        self.host, self.port = self._server.socket.getsockname()[:2]
        self.url = f"http://{self.host}:{self.port}/"
        self._page = _page(f"ws://{self.host}:{self.port}/ws")
        self.address = f"view {self.url}"
        self._thread = threading.Thread(target=self._server.serve_forever, daemon=True,
                                        name="facemocap-live-view")
        self._thread.start()

    @classmethod
    def from_url(cls, url: str, solver) -> ViewSink:
        host, port = parse_host_port(urlsplit(url).netloc, "view sink")
        return cls(solver, host, port)

    def _handler(self, conn) -> None:
        try:
            conn.send(self._header)
            conn.send(self._mesh)
        except Exception:
            return
        with self._lock:
            self._clients.add(conn)
        try:
            for _ in conn:  # the page sends nothing; wait for it to close
                pass
        except Exception:
            pass
        finally:
            with self._lock:
                self._clients.discard(conn)

    @property
    def clients(self) -> int:
        """Pages connected now."""
        with self._lock:
            return len(self._clients)

    def send(self, frame) -> None:
        msg = struct.pack(f"<{self._k + 1}f", float(frame.frame), *frame.weights.tolist())
        with self._lock:
            clients = list(self._clients)
        for c in clients:
            try:
                c.send(msg)
            except Exception:
                with self._lock:
                    self._clients.discard(c)

    def close(self) -> None:
        self._server.shutdown()
        self._thread.join(timeout=2)

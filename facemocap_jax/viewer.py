"""A self-contained browser viewer for the GLB files facemocap_jax writes.

``viewer_html(glb)`` returns one HTML page that needs no network: three.js (vendored from its npm
package into ``facemocap_jax/_vendor/three`` with its licence, see ``tools/vendor_js.py``) is
inlined as ``data:`` URLs behind an import map, the viewer's own module is inlined, and the GLB is
inlined as base64. The page works from a ``file://`` URL and inside a Jupyter output cell
(``show`` wraps it in an ``<iframe srcdoc=...>``)::

    fm.save_viewer("take.glb", "take.html")    # open take.html in any browser
    fm.show("take.glb")                         # inline in Jupyter

What the page does: orbit camera (drag, wheel, right-drag); play/pause (space), scrub bar with the
frame number and time (arrow keys step); the GLB's morph-target weights animation, played by a
three.js ``AnimationMixer`` at the take's rate (``{"facemocap": {"rate", "n_frames"}}`` in
``asset.extras`` or the scene's ``extras``, else from the weights track); nodes named
``marker:...`` (captured markers, orange) and ``solved:...`` (solved surface points, cyan) drawn
as small spheres, with a toggle; per-vertex colour by displacement magnitude from the neutral,
or by a per-vertex error from the report (``report["vertex_error_mm"]``: ``V`` values, or ``T``
rows of ``V``). ``window.facemocap`` lets a script drive it: ``setFrame(i)``, ``play()``,
``pause()``, ``setMarkers(bool)``, ``setColourMode("none" | "displacement" | "error")``,
``ready``, ``nFrames``, ``rate``, ``frame``, ``markerCount``, ``influences()``, ``errors``.

``screenshot`` renders a page in headless Chromium (the system browser, driven over the DevTools
protocol) and writes a PNG, e.g. for docs.
"""

from __future__ import annotations

import base64
import functools
import html
import json
import os
import webbrowser
from importlib import resources
from pathlib import Path
from typing import Any

from ._files import _atomic_write_bytes
from .io import to_glb_bytes
from .report import _json_ready
from .types import Animation

__all__ = ["viewer_html", "save_viewer", "show"]  # view_main, screenshot: fm.viewer.*

_GLB_MAGIC = b"glTF"


@functools.cache
def _asset(*parts: str) -> bytes:
    return resources.files("facemocap_jax").joinpath(*parts).read_bytes()


@functools.cache
def _import_map() -> str:
    def data_url(*parts: str) -> str:
        return "data:text/javascript;base64," + base64.b64encode(_asset(*parts)).decode("ascii")

    imports = {
        "three": data_url("_vendor", "three", "three.module.min.js"),
        "facemocap/addons": data_url("_vendor", "three", "addons.min.js"),
    }
    return _script_json({"imports": imports})


def _script_text(text: str) -> str:
    """JavaScript source safe inside a <script> element (no ``</script``, no ``<!--``)."""
    return text.replace("</", "<\\/").replace("<!--", "<\\!--")


def _script_json(value: Any) -> str:
    """``value`` as strict JSON safe inside a <script> element: ``<``, ``>`` and ``&`` are
    written as ``\\u003c``, ``\\u003e``, ``\\u0026`` (still valid JSON, and no ``</script``
    or ``<!--`` can appear), non-finite numbers as ``null`` (numpy values become lists)."""
    text = json.dumps(_json_ready(value), allow_nan=False)
    return text.replace("<", "\\u003c").replace(">", "\\u003e").replace("&", "\\u0026")


# The page loads nothing from the network: only inline scripts and the import map's data:
# modules run, images and fetches (GLTFLoader's) may only read data: and blob: URLs.
_CSP = ("default-src 'none'; script-src 'unsafe-inline' data:; style-src 'unsafe-inline'; "
        "img-src data: blob:; connect-src data: blob:; base-uri 'none'; form-action 'none'")


def _external_uris(glb_bytes: bytes) -> list[str]:
    """Every ``uri`` in the GLB's JSON chunk (buffers, images, extensions) that is not a
    ``data:`` URL. A GLB whose JSON chunk cannot be read raises ``ValueError``."""
    import struct

    try:
        length, kind = struct.unpack_from("<II", glb_bytes, 12)
        if kind != 0x4E4F534A:  # "JSON"
            raise ValueError("the first chunk is not JSON")
        doc = json.loads(glb_bytes[20:20 + length].decode("utf-8"))
    except (struct.error, UnicodeDecodeError, ValueError) as err:
        raise ValueError(f"viewer_html could not read the GLB's JSON chunk: {err}") from err
    found: list[str] = []

    def walk(node: Any) -> None:
        if isinstance(node, dict):
            for k, v in node.items():
                if k == "uri" and isinstance(v, str) and not v.strip().lower().startswith("data:"):
                    found.append(v)
                else:
                    walk(v)
        elif isinstance(node, list):
            for v in node:
                walk(v)

    walk(doc)
    return found


_PAGE = """<!doctype html>
<html lang="en">
<head>
<meta charset="utf-8">
<meta http-equiv="Content-Security-Policy" content="{csp}">
<meta name="viewport" content="width=device-width, initial-scale=1">
<title>{title}</title>
<style>
html, body {{ margin: 0; height: 100%; background: #1e2226; color: #dde3e8;
  font: 13px/1.3 system-ui, -apple-system, "Segoe UI", sans-serif; overflow: hidden; }}
#fm-root {{ display: flex; flex-direction: column; height: 100%; }}
#fm-view {{ flex: 1 1 auto; min-height: 0; position: relative; }}
#fm-view canvas {{ display: block; width: 100%; height: 100%; }}
#fm-bar {{ flex: 0 0 auto; display: flex; align-items: center; gap: 10px; padding: 6px 10px;
  background: #2a2f35; flex-wrap: wrap; }}
#fm-bar button {{ width: 38px; }}
#fm-scrub {{ flex: 1 1 200px; min-width: 120px; }}
#fm-label {{ white-space: pre; font-variant-numeric: tabular-nums; min-width: 17ch; }}
#fm-title {{ position: absolute; left: 10px; top: 8px; opacity: .8; pointer-events: none; }}
#fm-legend {{ display: none; padding: 1px 8px; border-radius: 3px; color: #fff;
  background: linear-gradient(90deg, #440154, #3b528b, #21918c, #5ec962, #fde725); }}
#fm-error {{ display: none; position: absolute; left: 10px; right: 10px; bottom: 10px;
  padding: 8px; background: #7a1f1f; white-space: pre-wrap; }}
#fm-report-box {{ position: absolute; right: 10px; top: 8px; max-width: 45%; max-height: 80%;
  overflow: auto; background: rgba(42,47,53,.9); padding: 2px 8px; }}
#fm-report-text {{ font-size: 11px; }}
.fm-cap {{ color: #ff8c00; }} .fm-sol {{ color: #00c8ff; }}
</style>
<script>
window.facemocap = {{ ready: false, errors: [] }};
window.addEventListener("error", function (e) {{
  window.facemocap.errors.push(String(e.message || e.error || e));
}});
window.addEventListener("unhandledrejection", function (e) {{
  window.facemocap.errors.push("unhandled rejection: " + String(e.reason && (e.reason.stack || e.reason)));
}});
</script>
<script type="importmap">{import_map}</script>
</head>
<body>
<div id="fm-root">
  <div id="fm-view">
    <div id="fm-title">{title}</div>
    <details id="fm-report-box"><summary>report</summary><pre id="fm-report-text"></pre></details>
    <div id="fm-error"></div>
  </div>
  <div id="fm-bar">
    <button id="fm-play" title="play / pause (space)">&#9654;</button>
    <input id="fm-scrub" type="range" min="0" max="0" step="1" value="0"
      title="frame (arrow keys step)">
    <span id="fm-label">frame 0 / 0  0.000 s</span>
    <label id="fm-markers-label"><input id="fm-markers" type="checkbox" checked> markers</label>
    <span id="fm-marker-count"></span>
    <label>colour <select id="fm-colour">
      <option value="none">shaded</option>
      <option value="displacement">displacement</option>
    </select></label>
    <span id="fm-legend"></span>
  </div>
</div>
<script type="application/json" id="fm-report">{report}</script>
<script type="application/octet-stream" id="fm-glb">{glb}</script>
<script type="module">
{viewer_js}
</script>
</body>
</html>
"""


def viewer_html(glb_bytes: bytes, *, title: str = "facemocap",
                report: dict[str, Any] | None = None) -> str:
    """One self-contained HTML page that plays a binary glTF in the browser.

    Parameters
    ----------
    glb_bytes : bytes
        A GLB (``glTF`` magic), e.g. from ``save_animation(anim, "take.glb")``: a mesh with morph
        targets, its weights animation, optional ``marker:``/``solved:`` nodes.
    title : str
        Shown in the page's title and top-left corner.
    report : dict, optional
        Embedded as JSON (numpy values become lists, NaN and infinity ``null``; ``<``, ``>``
        and ``&`` escaped as ``\\u003c`` ...) and shown in a collapsible panel. Its
        ``vertex_error_mm`` (``V`` values, or ``T`` rows of ``V``, millimetres; the scale is
        ``vertex_error_max_mm`` or the largest value) adds an "error" colour mode.

    Returns
    -------
    page : str
        The HTML, about 1 MB plus 4/3 of the GLB; it loads nothing from the network.

    Raises
    ------
    ValueError
        When the bytes are not a GLB, or the GLB refers to anything outside itself (a buffer
        or image ``uri`` that is not a ``data:`` URL): the page loads nothing from the network
        (its Content-Security-Policy and GLTF loader refuse it too).
    """
    glb_bytes = bytes(glb_bytes)
    if glb_bytes[:4] != _GLB_MAGIC:
        raise ValueError("viewer_html needs a binary glTF (.glb): the bytes do not start with "
                         f"'glTF' (got {glb_bytes[:4]!r})")
    external = _external_uris(glb_bytes)
    if external:
        raise ValueError("viewer_html embeds self-contained GLBs only; this one refers to "
                         f"external URIs (the page loads nothing from the network): "
                         f"{', '.join(repr(u) for u in external[:5])}")
    report_json = "" if report is None else _script_json(report)
    return _PAGE.format(
        csp=html.escape(_CSP, quote=True),
        title=html.escape(str(title)),
        import_map=_import_map(),
        report=report_json,
        glb=base64.b64encode(glb_bytes).decode("ascii"),
        viewer_js=_script_text(_asset("_viewer", "viewer.js").decode("utf-8")),
    )


def _glb_and_name(source: Any) -> tuple[bytes, str]:
    """GLB bytes and a display name from a path, bytes, an :class:`~facemocap_jax.Animation`
    (:func:`facemocap_jax.io.to_glb_bytes`) or an object with ``to_glb_bytes()``."""
    if isinstance(source, bytes | bytearray | memoryview):
        return bytes(source), "facemocap"
    if isinstance(source, Animation):
        return to_glb_bytes(source), "facemocap"
    if isinstance(source, str | os.PathLike):
        path = Path(source)
        if path.suffix.lower() != ".glb":
            raise ValueError(f"the viewer reads .glb files, got {path.name!r}")
        return path.read_bytes(), path.stem
    to_glb = getattr(source, "to_glb_bytes", None)
    if callable(to_glb):
        return bytes(to_glb()), "facemocap"
    raise TypeError("expected GLB bytes, a path to a .glb file, an Animation, or an object with a "
                    f".to_glb_bytes() method; got {type(source).__name__}")


def save_viewer(glb_path_or_bytes: Any, html_path: str | os.PathLike, *,
                title: str | None = None, report: dict[str, Any] | None = None) -> Path:
    """Write the viewer page for a GLB to ``html_path`` (a temporary file, then ``os.replace``).

    Parameters
    ----------
    glb_path_or_bytes : str, os.PathLike, bytes, Animation or object with ``to_glb_bytes()``
        The take: a ``.glb`` path, GLB bytes, or an animation that writes itself as GLB.
    html_path : str or os.PathLike
        The page to write; its folder must exist.
    title : str, optional
        Default: the GLB's file stem (``"facemocap"`` for bytes).
    report : dict, optional
        As for :func:`viewer_html`.

    Returns
    -------
    path : pathlib.Path
        ``html_path``.
    """
    glb, name = _glb_and_name(glb_path_or_bytes)
    html_path = Path(html_path)
    page = viewer_html(glb, title=name if title is None else title, report=report)
    _atomic_write_bytes(html_path, page.encode("utf-8"))
    return html_path


def show(glb_path_or_bytes_or_anim: Any, *, height: int = 480,
         report: dict[str, Any] | None = None, title: str | None = None) -> Any:
    """The viewer inline in Jupyter: an ``IPython.display.HTML`` holding an ``<iframe srcdoc>``.

    Parameters
    ----------
    glb_path_or_bytes_or_anim : str, os.PathLike, bytes, Animation or object with ``to_glb_bytes()``
        A ``.glb`` path, GLB bytes, or an animation that writes itself as GLB.
    height : int
        Height of the frame in pixels (its width follows the output cell).
    report : dict, optional
        As for :func:`viewer_html`.
    title : str, optional
        Default: the GLB's file stem (``"facemocap"`` otherwise).

    Returns
    -------
    html : IPython.display.HTML
        Display it (or leave it last in a cell). The page is self-contained (about 1 MB plus
        the GLB), so the notebook keeps it with the output.

    Raises
    ------
    ImportError
        When IPython is not installed.
    """
    try:
        from IPython.display import HTML
    except ImportError as err:  # pragma: no cover - depends on the environment
        raise ImportError("fm.show needs IPython (pip install ipython, or run it in Jupyter); "
                          "fm.save_viewer(glb, 'page.html') writes the same page without it"
                          ) from err
    glb, name = _glb_and_name(glb_path_or_bytes_or_anim)
    page = viewer_html(glb, title=name if title is None else title, report=report)
    # in a <div>: IPython warns about bare <iframe> HTML (IFrame needs a URL; this has none)
    return HTML(f'<div class="facemocap-viewer"><iframe srcdoc="{html.escape(page, quote=True)}" '
                f'style="width: 100%; height: {int(height)}px; border: 0;" '
                'allow="fullscreen"></iframe></div>')


def view_main(path: str | os.PathLike, *, out: str | os.PathLike | None = None,
              open_browser: bool = True) -> Path:
    """Write the viewer page of a ``.glb`` next to it and open it in the default browser.

    Parameters
    ----------
    path : str or os.PathLike
        The ``.glb`` take.
    out : str or os.PathLike, optional
        The page to write; default ``<stem>.html`` next to ``path``.
    open_browser : bool
        Open the page with :mod:`webbrowser`.

    Returns
    -------
    html_path : pathlib.Path
        The page written.
    """
    path = Path(path)
    if path.suffix.lower() != ".glb":
        raise ValueError(f"facemocap view reads .glb files, got {path.name!r}")
    if not path.is_file():
        raise FileNotFoundError(f"no such file: {path}")
    html_path = Path(out) if out is not None else path.with_suffix(".html")
    save_viewer(path, html_path)
    if open_browser:
        webbrowser.open(html_path.resolve().as_uri())
    return html_path


def screenshot(glb_path_or_bytes: Any, png_path: str | os.PathLike, *, frame: int = 0,
               size: tuple[int, int] = (800, 600), colour: str = "none", markers: bool = True,
               chromium: str | None = None, timeout: float = 60.0) -> Path:
    """Render the viewer at one frame in headless Chromium and write a PNG (atomically).

    Parameters
    ----------
    glb_path_or_bytes : str, os.PathLike, bytes, Animation or object with ``to_glb_bytes()``
        The take, as for :func:`save_viewer`.
    png_path : str or os.PathLike
        The image to write.
    frame : int
        Frame index (clamped to the take).
    size : (int, int)
        Page width and height in pixels (the control bar takes the bottom ~60).
    colour : {"none", "displacement", "error"}
        Vertex colour mode.
    markers : bool
        Draw the marker spheres.
    chromium : str, optional
        The browser binary; default ``$FACEMOCAP_CHROMIUM``, else ``chromium`` /
        ``google-chrome`` on PATH. WebGL runs on SwiftShader, so no GPU or display is needed.
    timeout : float
        Seconds to wait for the browser and the page.

    Returns
    -------
    path : pathlib.Path
        ``png_path``.

    Raises
    ------
    RuntimeError
        (``BrowserError``) when no browser is found, or the page reports errors.
    """
    from ._chromium import Chromium

    glb, name = _glb_and_name(glb_path_or_bytes)
    page = viewer_html(glb, title=name)
    with Chromium(chromium, timeout=timeout) as browser:
        tab = browser.open_html(page, size=size)
        tab.wait_ready()
        tab.evaluate(f"window.facemocap.setMarkers({json.dumps(bool(markers))});"
                     f"window.facemocap.setColourMode({json.dumps(colour)});"
                     f"window.facemocap.setFrame({int(frame)})")
        png = tab.screenshot()
        tab.raise_errors()
    png_path = Path(png_path)
    _atomic_write_bytes(png_path, png)
    return png_path

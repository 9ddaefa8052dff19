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

The weights played are the GLB's, which :func:`~facemocap_jax.save_animation` writes in client
range (every weight in [0, 1]; a signed element, such as the hybrid's ``corrective:*`` fields,
as ``<name>_pos`` / ``<name>_neg`` targets): three.js does not clamp ``morphTargetInfluences``,
Blender clamps shape keys to [0, 1], and both show the solved face. ``influences()`` are those
targets' weights.

When the shape names have an ARKit mapping (:func:`facemocap_jax.arkit.find_arkit_map`), the
page also shows the 52 ARKit curves of the current frame as bars in a column on the right
(grouped eyes, jaw, mouth, brows, cheeks, nose, tongue; the ``c`` key or the "ARKit" button
hides it). The curves are computed here in Python (:func:`facemocap_jax.arkit.to_arkit`) and
embedded as one byte per value (``round(255 * value)``): the page only looks up the row of the
frame it shows. ``window.facemocap.curveNames``, ``curveValues()``, ``setCurves(bool)`` and
``curvesShown`` drive it from a script.

``screenshot`` renders a page in headless Chromium (the system browser, driven over the DevTools
protocol) and writes a PNG, e.g. for docs.
"""

from __future__ import annotations

import base64
import functools
import html
import json
import math
import os
import struct
import webbrowser
from importlib import resources
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from ._files import _atomic_write_bytes
from .io import to_glb_bytes
from .io._gltf import _accessor, _Bad, _merged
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


def _glb_chunks(glb_bytes: bytes) -> tuple[Any, bytes]:
    """The GLB's JSON chunk (parsed) and its BIN chunk (``b""`` when it has none). A GLB whose
    JSON chunk cannot be read raises ``ValueError``."""
    try:
        length, kind = struct.unpack_from("<II", glb_bytes, 12)
        if kind != 0x4E4F534A:  # "JSON"
            raise ValueError("the first chunk is not JSON")
        doc = json.loads(glb_bytes[20:20 + length].decode("utf-8"))
    except (struct.error, UnicodeDecodeError, ValueError) as err:
        raise ValueError(f"viewer_html could not read the GLB's JSON chunk: {err}") from err
    at, data = 20 + length, b""
    if len(glb_bytes) >= at + 8:
        n, kind = struct.unpack_from("<II", glb_bytes, at)
        if kind == 0x004E4942:  # "BIN\0"
            data = glb_bytes[at + 8:at + 8 + n]
    return doc, data


def _external_uris(doc: Any) -> list[str]:
    """Every ``uri`` in the GLB's JSON (buffers, images, extensions) that is not a ``data:``
    URL."""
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


# ---------------------------------------------------------------- the ARKit curves panel
# The curves are computed here (arkit.to_arkit) and embedded as one byte per value, frame-major,
# in the panel's display order; the page only looks up the row of the frame it shows.
_CURVE_SCALE = 255  # value = byte / 255
_CURVE_GROUPS = (("eye", "eyes"), ("jaw", "jaw"), ("mouth", "mouth"), ("brow", "brows"),
                 ("cheek", "cheeks"), ("nose", "nose"), ("tongue", "tongue"))
_CURVES_TOOLTIP = ("ARKit blendshape curves of the frame shown, computed by "
                   "facemocap_jax.arkit.to_arkit from the take's shape weights and stored as one "
                   "byte per value: value = round(255 x curve) / 255 (step 0.0039). "
                   "Key c or the ARKit button hides them.")


class _Take(NamedTuple):
    """A GLB's weights track as the animation :func:`facemocap_jax.arkit.to_arkit` reads."""

    basis_names: tuple[str, ...]
    coefficients: np.ndarray
    rate: float
    valid: np.ndarray


def _number(x: Any) -> float:
    """``Number(x)`` of the page's script for the numbers it reads (NaN when not a number)."""
    if isinstance(x, bool) or not isinstance(x, int | float | str):
        return math.nan
    try:
        return float(x)
    except ValueError:
        return math.nan


def _weights_channel(doc: dict) -> tuple[dict, dict, list[str]] | None:
    """The first ``weights`` channel (the track the page times its take by), its animation and
    its mesh's ``extras.targetNames`` (None when there is no such channel or no names)."""
    for anim in doc.get("animations") or []:
        for ch in anim.get("channels") or []:
            if ch["target"].get("path") == "weights":
                mesh = doc["meshes"][doc["nodes"][ch["target"]["node"]]["mesh"]]
                names = (mesh.get("extras") or {}).get("targetNames")
                ok = isinstance(names, list) and names and all(isinstance(x, str) for x in names)
                return (ch, anim, names) if ok else None
    return None


def _facemocap_info(doc: dict) -> dict:
    """The take's ``extras.facemocap`` (of the asset, else of the scene; ``{}`` when none)."""
    scenes = doc.get("scenes") if isinstance(doc.get("scenes"), list) else []
    scene = doc.get("scene") or 0
    for extras in ((doc.get("asset") or {}).get("extras"),
                   (scenes[scene] if isinstance(scene, int) and 0 <= scene < len(scenes)
                    else {}).get("extras")):
        if isinstance(extras, dict) and isinstance(extras.get("facemocap"), dict):
            return extras["facemocap"]
    return {}


def _shape_names(doc: dict, targets: list[str]) -> list[str]:
    """The solved shapes' names: the ``targetNames``, or, for client-range targets
    (``extras.facemocap.client_range``), the names of the elements they were made from."""
    merged = _merged(_facemocap_info(doc), np.zeros((1, len(targets)), np.float32), None)
    return targets if merged is None else merged[2]


def _glb_timing(doc: dict, data: bytes) -> tuple[dict | None, float, float, int, dict]:
    """What the page plays, worked out as viewer.js's ``onLoad`` does: the first ``weights``
    channel (or None), the first key time ``t0``, the ``rate``, the frame count and the take's
    ``extras.facemocap``. Frame ``i`` is shown at ``t0 + i / rate``."""
    info = _facemocap_info(doc)
    t0, t1, weights, weight_times = math.inf, -math.inf, None, None
    for anim in doc.get("animations") or []:
        for ch in anim.get("channels") or []:
            times = _accessor(doc, data, anim["samplers"][ch["sampler"]]["input"])
            t0, t1 = min(t0, float(times[0])), max(t1, float(times[-1]))
            if weights is None and ch["target"].get("path") == "weights":
                weights, weight_times = {"channel": ch, "animation": anim}, times
    if not math.isfinite(t0):
        t0 = t1 = 0.0
    rate = _number(info.get("rate"))
    if not rate > 0:
        wt = weight_times
        rate = ((len(wt) - 1) / float(wt[-1] - wt[0]) if wt is not None and len(wt) > 1
                else 30.0)
    if not (math.isfinite(rate) and rate > 0):
        raise _Bad(f"its weights track's key times give a frame rate of {rate}")
    n_frames = _number(info.get("n_frames"))
    n_frames = round(n_frames) if math.isfinite(n_frames) else 0
    if not n_frames >= 1:
        n_frames = round((t1 - t0) * rate) + 1
    return weights, t0, rate, int(n_frames), info


def _glb_take(doc: dict, data: bytes, names: list[str], timing: tuple) -> _Take:
    """The weights of the first weights channel (whose mesh's ``targetNames`` are ``names``) at
    every frame the page shows (``timing``: :func:`_glb_timing`)."""
    weights, t0, rate, n, info = timing
    ch, anim = weights["channel"], weights["animation"]
    sampler = anim["samplers"][ch["sampler"]]
    times = _accessor(doc, data, sampler["input"]).astype(np.float64)
    acc = doc["accessors"][sampler["output"]]
    w = _accessor(doc, data, sampler["output"]).astype(np.float64)
    if acc.get("normalized") and acc.get("componentType") in (5121, 5123):
        w /= 255.0 if acc["componentType"] == 5121 else 65535.0
    mode, j = sampler.get("interpolation", "LINEAR"), len(names)
    keys = w.reshape(len(times), 3, j)[:, 1] if mode == "CUBICSPLINE" else w.reshape(-1, j)
    if keys.shape[0] != len(times):
        raise _Bad(f"the weights output holds {w.size} values, not {len(times)} keys x {j} "
                   "targetNames")
    frame_t = t0 + np.arange(n) / rate
    if len(times) == n and np.allclose(times, frame_t, rtol=0, atol=1e-3 / rate):
        coeff = keys  # one key per frame (what facemocap_jax writes)
    elif mode == "STEP":
        coeff = keys[np.clip(np.searchsorted(times, frame_t, "right") - 1, 0, None)]
    else:  # LINEAR (CUBICSPLINE: linear between its key values)
        coeff = np.stack([np.interp(frame_t, times, keys[:, k]) for k in range(j)], -1)
    valid = np.ones(n, bool)
    for run in info.get("invalid") or []:
        if isinstance(run, list) and len(run) == 2 and all(isinstance(x, int) for x in run):
            valid[run[0]:run[1]] = False
    return _Take(tuple(names), coeff, rate, valid)


def _curves_arrays(glb_bytes: bytes, doc: Any, data: bytes, curves: Any
                   ) -> tuple[tuple[str, ...], np.ndarray] | None:
    """The ARKit names and ``(T, 52)`` values in ``[0, 1]`` the page shows (None: no panel)."""
    from . import arkit

    given = hasattr(curves, "names") and hasattr(curves, "values")
    if not given and not isinstance(curves, bool | np.bool_):
        raise ValueError("curves must be True, False or an fm.Curves of the 52 ARKit curves, "
                         f"got {type(curves).__name__}")
    if not given and not curves:
        return None
    try:
        found = _weights_channel(doc) if isinstance(doc, dict) else None
        if not given and (found is None or
                          arkit.find_arkit_map(_shape_names(doc, found[2])) is None):
            return None  # nothing ARKit-named to show: no panel
        timing = _glb_timing(doc, data) if isinstance(doc, dict) else (None, 0.0, 30.0, 1, {})
        n_frames = timing[3]
        # one byte per frame and curve: a GLB holds at least 8 bytes (time, weight) a frame
        if n_frames * len(arkit.NAMES) > 8 * len(glb_bytes) + 2**20:
            raise _Bad(f"it says {n_frames} frames, more than its {len(glb_bytes)} bytes can "
                       "animate")
        if not given:
            take = _glb_take(doc, data, found[2], timing)
            if not np.isfinite(take.coefficients).all():
                raise _Bad("its weights are not all finite")
            merged = _merged(timing[4], take.coefficients, None)
            if merged is not None:  # client-range targets: the curves of the solved shapes
                take = take._replace(basis_names=tuple(merged[2]), coefficients=merged[0])
    except (_Bad, KeyError, IndexError, TypeError, AttributeError, ValueError) as err:
        raise ValueError(f"viewer_html could not read the GLB's animation for the ARKit curves "
                         f"({type(err).__name__}: {err}); pass curves=False to leave the "
                         "curves panel out") from None
    return _checked_curves(arkit.to_arkit(take) if not given else curves, n_frames)


def _checked_curves(curves: Any, n_frames: int) -> tuple[tuple[str, ...], np.ndarray]:
    """``curves`` (names, values) as the 52 ARKit names and ``(n_frames, 52)`` values in
    NAMES order, after checking them (``ValueError`` naming what is wrong)."""
    from . import arkit

    names = tuple(str(n) for n in curves.names)
    try:
        cols = arkit.curve_columns(names)
    except ValueError as err:
        raise ValueError(f"curves.names must name each of the {len(arkit.NAMES)} ARKit curves "
                         f"once: {err}") from None
    other = [n for j, n in enumerate(names) if j not in cols.values()]
    if other:
        raise ValueError(f"curves.names must be ARKit curve names (fm.arkit.NAMES, in any "
                         f"of its spellings), got {other[0]!r}")
    missing = [x for c, x in enumerate(arkit.NAMES) if c not in cols]
    if missing:
        raise ValueError(f"curves.names must name each of the {len(arkit.NAMES)} ARKit curves "
                         f"once; missing {missing}, given {len(names)} names")
    values = np.asarray(curves.values, dtype=np.float64)
    if values.shape != (n_frames, len(names)):
        raise ValueError(f"curves.values must have shape ({n_frames}, {len(names)}) (one row per "
                         f"frame of the GLB's take), got {values.shape}")
    if not (np.isfinite(values) & (values >= 0) & (values <= 1)).all():
        raise ValueError("curves.values must be finite and in [0, 1] (what arkit.to_arkit "
                         f"gives), got values from {np.nanmin(values)} to {np.nanmax(values)}"
                         f"{' and NaN or infinity' if not np.isfinite(values).all() else ''}")
    return tuple(arkit.NAMES), values[:, [cols[c] for c in range(len(arkit.NAMES))]]


def _curves_block(names: tuple[str, ...], values: np.ndarray) -> tuple[str, str]:
    """The page's curves: the JSON of the rows (names and groups, in display order) and the
    base64 of the values, one byte each (``round(255 * value)``), frame-major."""
    groups = [next((g for p, g in _CURVE_GROUPS if x.startswith(p)), "other") for x in names]
    rank = [g for _, g in _CURVE_GROUPS] + ["other"]
    order = sorted(range(len(names)), key=lambda i: rank.index(groups[i]))  # stable
    q = np.rint(values[:, order] * _CURVE_SCALE).astype(np.uint8)
    info = {"names": [names[i] for i in order], "groups": [groups[i] for i in order],
            "frames": int(values.shape[0]), "scale": _CURVE_SCALE}
    return _script_json(info), base64.b64encode(q.tobytes()).decode("ascii")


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
#fm-main {{ flex: 1 1 auto; min-height: 0; display: flex; }}
#fm-view {{ flex: 1 1 auto; min-width: 0; position: relative; }}
#fm-curves {{ display: none; flex: 0 0 232px; overflow-y: auto; padding: 4px 8px 8px;
  background: #2a2f35; font-size: 11px; font-variant-numeric: tabular-nums; }}
#fm-curves h3 {{ margin: 6px 0 2px; font-size: 11px; font-weight: 600; opacity: .7;
  text-transform: uppercase; letter-spacing: .05em; }}
.fm-curve {{ display: grid; grid-template-columns: 15ch 1fr 3.5ch; gap: 5px;
  align-items: center; height: 15px; }}
.fm-curve-name {{ overflow: hidden; text-overflow: ellipsis; white-space: nowrap; }}
.fm-curve-track {{ height: 8px; background: #1e2226; border-radius: 2px; overflow: hidden; }}
.fm-curve-fill {{ display: block; height: 100%; width: 0; background: #6fb1e0; }}
.fm-curve-value {{ text-align: right; }}
#fm-bar #fm-curves-toggle {{ display: none; width: auto; }}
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
  <div id="fm-main">
    <div id="fm-view">
      <div id="fm-title">{title}</div>
      <details id="fm-report-box"><summary>report</summary><pre id="fm-report-text"></pre></details>
      <div id="fm-error"></div>
    </div>
    <aside id="fm-curves" title="{curves_tooltip}"></aside>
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
    <button id="fm-curves-toggle" title="show / hide the ARKit curves (c)">ARKit</button>
  </div>
</div>
<script type="application/json" id="fm-report">{report}</script>
<script type="application/json" id="fm-curves-info">{curves_info}</script>
<script type="application/octet-stream" id="fm-curves-data">{curves_data}</script>
<script type="application/octet-stream" id="fm-glb">{glb}</script>
<script type="module">
{viewer_js}
</script>
</body>
</html>
"""


def viewer_html(glb_bytes: bytes, *, title: str = "facemocap",
                report: dict[str, Any] | None = None, curves: Any = True) -> str:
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
    curves : bool or Curves, default True
        The ARKit curves panel. ``True``: when the mesh's ``extras.targetNames`` have an ARKit
        mapping (:func:`facemocap_jax.arkit.find_arkit_map`; ``corrective:`` shapes are ignored),
        the 52 curves :func:`facemocap_jax.arkit.to_arkit` gives for the GLB's weights at every
        frame the page shows; otherwise no panel. ``False``: no panel. A
        :class:`~facemocap_jax.Curves` (its ``names`` the 52 ARKit curves in any spelling and
        order, ``values`` ``(T, 52)`` in ``[0, 1]``, one row per frame of the take): shown as
        given. Embedded as one byte per value, ``round(255 * value)`` (2 decimals shown).

    Returns
    -------
    page : str
        The HTML, about 1 MB plus 4/3 of the GLB (and 70 bytes a frame with curves); it loads
        nothing from the network.

    Raises
    ------
    ValueError
        When the bytes are not a GLB, or the GLB refers to anything outside itself (a buffer
        or image ``uri`` that is not a ``data:`` URL): the page loads nothing from the network
        (its Content-Security-Policy and GLTF loader refuse it too). When ``curves`` is not a
        bool or 52 ARKit curves of the take's length, or an ARKit-named GLB's weights
        animation cannot be read.
    """
    glb_bytes = bytes(glb_bytes)
    if glb_bytes[:4] != _GLB_MAGIC:
        raise ValueError("viewer_html needs a binary glTF (.glb): the bytes do not start with "
                         f"'glTF' (got {glb_bytes[:4]!r})")
    doc, data = _glb_chunks(glb_bytes)
    external = _external_uris(doc)
    if external:
        raise ValueError("viewer_html embeds self-contained GLBs only; this one refers to "
                         f"external URIs (the page loads nothing from the network): "
                         f"{', '.join(repr(u) for u in external[:5])}")
    report_json = "" if report is None else _script_json(report)
    shown = _curves_arrays(glb_bytes, doc, data, curves)
    curves_info, curves_data = ("", "") if shown is None else _curves_block(*shown)
    return _PAGE.format(
        csp=html.escape(_CSP, quote=True),
        title=html.escape(str(title)),
        import_map=_import_map(),
        report=report_json,
        curves_tooltip=html.escape(_CURVES_TOOLTIP, quote=True),
        curves_info=curves_info,
        curves_data=curves_data,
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


def _source_curves(source: Any, curves: Any) -> Any:
    """``curves`` for :func:`viewer_html`: an :class:`~facemocap_jax.Animation`'s own curves
    (``arkit.to_arkit(anim)``, the same numbers its GLB's weights give) when it maps."""
    if isinstance(curves, bool | np.bool_) and curves and isinstance(source, Animation):
        from . import arkit

        return (arkit.to_arkit(source) if arkit.find_arkit_map(source.basis_names) is not None
                else False)
    return curves


def save_viewer(glb_path_or_bytes: Any, html_path: str | os.PathLike, *,
                title: str | None = None, report: dict[str, Any] | None = None,
                curves: Any = True) -> Path:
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
    curves : bool or Curves, default True
        As for :func:`viewer_html` (an Animation's curves are ``arkit.to_arkit(anim)``).

    Returns
    -------
    path : pathlib.Path
        ``html_path``.
    """
    glb, name = _glb_and_name(glb_path_or_bytes)
    html_path = Path(html_path)
    page = viewer_html(glb, title=name if title is None else title, report=report,
                       curves=_source_curves(glb_path_or_bytes, curves))
    _atomic_write_bytes(html_path, page.encode("utf-8"))
    return html_path


def show(glb_path_or_bytes_or_anim: Any, *, height: int = 480,
         report: dict[str, Any] | None = None, title: str | None = None,
         curves: Any = True) -> Any:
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
    curves : bool or Curves, default True
        As for :func:`save_viewer`: the ARKit curves panel when the shape names map.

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
    page = viewer_html(glb, title=name if title is None else title, report=report,
                       curves=_source_curves(glb_path_or_bytes_or_anim, curves))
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
               chromium: str | None = None, timeout: float = 60.0, curves: Any = True) -> Path:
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
    curves : bool or Curves, default True
        As for :func:`save_viewer`: the ARKit curves column (on the right) when the names map.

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
    page = viewer_html(glb, title=name, curves=_source_curves(glb_path_or_bytes, curves))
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

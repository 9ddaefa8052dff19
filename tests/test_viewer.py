"""The browser viewer: page structure without a browser, and the real page in headless Chromium.

The Chromium tests build a small GLB here with pygltflib (a grid "face" with a "mouth" and a
"brow" morph target, a LINEAR weights animation of 60 frames at 30 Hz, two animated ``marker:``
nodes and one ``solved:`` node), load the viewer page from a file:// URL in the system Chromium
(driven over the DevTools pipe by ``facemocap_jax._chromium``; WebGL on SwiftShader), and compare
screenshots with numpy. They skip only when no Chromium is installed.
"""

from __future__ import annotations

import html
import importlib.util
import io
import json
import re

import numpy as np
import pytest
from conftest import need_tool

from facemocap_jax import arkit, viewer
from facemocap_jax._chromium import Chromium

RATE, N_FRAMES = 30.0, 60
MOUTH = np.array([0.0, -0.055, 0.03])  # centre of the mouth target (metres)
BROW = np.array([0.0, 0.07, 0.03])
# name: (position at weight 0, the target it rides on)
MARKERS = {"marker:mouth": (MOUTH + [0.012, 0, 0.002], 0),
           "marker:brow": (BROW + [0.03, 0, 0.0], 1),
           "solved:mouth": (MOUTH + [-0.012, 0, -0.001], 0)}
CAPTURED_RGB, SOLVED_RGB = (255, 140, 0), (0, 200, 255)
SIZE = (640, 480)


def _grid_face(n: int = 25):
    xs, ys = np.linspace(-0.08, 0.08, n), np.linspace(-0.1, 0.1, n)
    X, Y = np.meshgrid(xs, ys)
    Z = 0.03 * (1 - (X / 0.1) ** 2 - (Y / 0.12) ** 2)
    pos = np.stack([X, Y, Z], -1).reshape(-1, 3).astype(np.float32)
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, :-1], idx[1:, 1:]
    faces = np.concatenate([np.stack([a, b, d], -1).reshape(-1, 3),
                            np.stack([a, d, c], -1).reshape(-1, 3)]).astype(np.uint16)
    fn = np.cross(pos[faces[:, 1]] - pos[faces[:, 0]], pos[faces[:, 2]] - pos[faces[:, 0]])
    nrm = np.zeros_like(pos)
    for k in range(3):
        np.add.at(nrm, faces[:, k], fn)
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)

    def bump(centre, rx, ry):
        return np.exp(-(((pos[:, 0] - centre[0]) / rx) ** 2 + ((pos[:, 1] - centre[1]) / ry) ** 2))

    g_mouth, g_brow = bump(MOUTH, 0.025, 0.015), bump(BROW, 0.05, 0.015)
    mouth = (g_mouth[:, None] * [0.0, -0.02, 0.02]).astype(np.float32)
    brow = (g_brow[:, None] * [0.0, 0.01, 0.004]).astype(np.float32)
    return pos, nrm.astype(np.float32), faces, [mouth, brow]


def _weights() -> np.ndarray:
    """(60, 2): mouth 0 -> 1 (frame 30) -> 0; brow 0 at frames 0 and 30, 1 at frame 15."""
    i = np.arange(N_FRAMES)
    mouth = np.interp(i, [0, 30, N_FRAMES - 1], [0.0, 1.0, 0.0])
    brow = 0.5 * (1 - np.cos(2 * np.pi * i / 30))
    return np.stack([mouth, brow], -1).astype(np.float32)


def build_test_glb() -> bytes:
    import pygltflib as g

    pos, nrm, faces, targets = _grid_face()
    weights = _weights()
    times = (np.arange(N_FRAMES) / RATE).astype(np.float32)
    blob, views, accessors = bytearray(), [], []

    def accessor(arr, type_, ctype, target=None, minmax=False):
        arr = np.ascontiguousarray(arr)
        views.append(g.BufferView(buffer=0, byteOffset=len(blob), byteLength=arr.nbytes,
                                  target=target))
        blob.extend(arr.tobytes() + b"\0" * (-arr.nbytes % 4))
        acc = g.Accessor(bufferView=len(views) - 1, componentType=ctype, count=len(arr),
                         type=type_)
        if minmax:
            flat = arr.reshape(len(arr), -1)
            acc.min, acc.max = flat.min(0).tolist(), flat.max(0).tolist()
        accessors.append(acc)
        return len(accessors) - 1

    vec3 = dict(type_=g.VEC3, ctype=g.FLOAT)
    a_pos = accessor(pos, **vec3, target=g.ARRAY_BUFFER, minmax=True)
    a_nrm = accessor(nrm, **vec3, target=g.ARRAY_BUFFER)
    a_idx = accessor(faces.reshape(-1), g.SCALAR, g.UNSIGNED_SHORT, g.ELEMENT_ARRAY_BUFFER)
    a_targets = [accessor(t, **vec3, target=g.ARRAY_BUFFER, minmax=True) for t in targets]
    a_time = accessor(times, g.SCALAR, g.FLOAT, minmax=True)
    a_w = accessor(weights.reshape(-1), g.SCALAR, g.FLOAT)

    nodes = [g.Node(name="face", mesh=0)]
    samplers = [g.AnimationSampler(input=a_time, output=a_w, interpolation="LINEAR")]
    channels = [g.AnimationChannel(sampler=0, target=g.AnimationChannelTarget(node=0,
                                                                              path="weights"))]
    # markers ride on their target's displacement at the target's centre
    peak = [targets[k][np.argmax(np.linalg.norm(targets[k], axis=1))] for k in range(2)]
    for name, (p0, k) in MARKERS.items():
        track = (p0[None] + weights[:, k:k + 1] * peak[k][None]).astype(np.float32)
        nodes.append(g.Node(name=name, translation=p0.tolist()))
        samplers.append(g.AnimationSampler(input=a_time, output=accessor(track, **vec3),
                                           interpolation="LINEAR"))
        channels.append(g.AnimationChannel(
            sampler=len(samplers) - 1,
            target=g.AnimationChannelTarget(node=len(nodes) - 1, path="translation")))

    gltf = g.GLTF2(
        asset=g.Asset(version="2.0", generator="facemocap_jax tests",
                      extras={"facemocap": {"rate": RATE, "n_frames": N_FRAMES}}),
        scene=0, scenes=[g.Scene(nodes=list(range(len(nodes))))], nodes=nodes,
        meshes=[g.Mesh(primitives=[g.Primitive(
            attributes=g.Attributes(POSITION=a_pos, NORMAL=a_nrm), indices=a_idx, material=0,
            targets=[{"POSITION": a} for a in a_targets])],
            weights=[0.0, 0.0], extras={"targetNames": ["mouth", "brow"]})],
        materials=[g.Material(pbrMetallicRoughness=g.PbrMetallicRoughness(
            baseColorFactor=[0.85, 0.7, 0.62, 1.0], metallicFactor=0.0, roughnessFactor=0.7))],
        accessors=accessors, bufferViews=views, buffers=[g.Buffer(byteLength=len(blob))],
        animations=[g.Animation(name="take", samplers=samplers, channels=channels)],
    )
    gltf.set_binary_blob(bytes(blob))
    return b"".join(gltf.save_to_bytes())


@pytest.fixture(scope="module")
def glb() -> bytes:
    return build_test_glb()


# ---------------------------------------------------------------- without a browser


def test_page_is_self_contained(glb):
    page = viewer.viewer_html(glb, title="a <take>", report={"rms_mm": np.float32(1.5)})
    assert "<title>a &lt;take&gt;</title>" in page
    # nothing is fetched at run time: no element refers to anything but a data: URL
    assert not re.search(r"""\b(src|href)\s*=\s*["']?(?!data:)""", page)
    assert "<link" not in page and "<img" not in page
    imports = json.loads(re.search(r'<script type="importmap">(.*?)</script>', page, re.S)[1])
    assert set(imports["imports"]) == {"three", "facemocap/addons"}
    assert all(u.startswith("data:text/javascript;base64,") for u in imports["imports"].values())
    assert '{"rms_mm": 1.5}' in page
    # every <script> element closes where it should: the inlined code holds no "</script"
    assert page.count("<script") == page.count("</script>")


def _with_json(glb: bytes, edit) -> bytes:
    """``glb`` with its JSON chunk passed through ``edit(doc)`` (the BIN chunk kept)."""
    import struct

    n = struct.unpack_from("<I", glb, 12)[0]
    doc = json.loads(glb[20:20 + n])
    edit(doc)
    text = json.dumps(doc).encode()
    text += b" " * (-len(text) % 4)
    rest = glb[20 + n:]
    body = struct.pack("<II", len(text), 0x4E4F534A) + text + rest
    return b"glTF" + struct.pack("<II", 2, 12 + len(body)) + body


def test_page_has_a_content_security_policy(glb):
    page = viewer.viewer_html(glb)
    metas = re.findall(r'<meta http-equiv="Content-Security-Policy" content="([^"]*)">', page)
    assert len(metas) == 1
    # before any script, so it governs all of them
    assert page.index("Content-Security-Policy") < page.index("<script")
    csp = {d.split()[0]: d.split()[1:] for d in metas[0].replace("&#x27;", "'").split(";")}
    assert csp["default-src"] == ["'none'"]
    assert set(csp["script-src"]) == {"'unsafe-inline'", "data:"}  # inline + import map
    assert set(csp["img-src"]) == set(csp["connect-src"]) == {"data:", "blob:"}
    assert csp["style-src"] == ["'unsafe-inline'"]
    assert not any("http" in s or "*" in s for v in csp.values() for s in v)
    # the GLTF loader refuses anything but data: and blob: URLs before requesting it
    js = viewer._asset("_viewer", "viewer.js").decode()
    assert "setURLModifier" in js and "new GLTFLoader(manager)" in js


@pytest.mark.parametrize("where", ["images", "buffers", "extension"])
def test_viewer_refuses_a_glb_with_external_uris(glb, tmp_path, where):
    url = "https://evil.example/track.png?id=1"

    def edit(doc):
        if where == "images":
            doc["images"] = [{"uri": url}]
        elif where == "buffers":
            doc["buffers"].append({"uri": url, "byteLength": 4})
        else:
            doc.setdefault("extensions", {})["EXT_x"] = {"things": [{"uri": url}]}

    hostile = _with_json(glb, edit)
    with pytest.raises(ValueError, match=re.escape(url)):
        viewer.viewer_html(hostile)
    (tmp_path / "h.glb").write_bytes(hostile)
    with pytest.raises(ValueError, match="external URI"):
        viewer.save_viewer(tmp_path / "h.glb", tmp_path / "h.html")
    assert not (tmp_path / "h.html").exists()


def test_viewer_keeps_a_glb_with_data_uris(glb):
    png = "data:image/png;base64,iVBORw0KGgo="
    ok = _with_json(glb, lambda doc: doc.update(images=[{"uri": png}]))
    assert png in __import__("base64").b64decode(
        re.search(r'id="fm-glb">(.*?)</script>', viewer.viewer_html(ok), re.S)[1]).decode(
        "latin-1")
    with pytest.raises(ValueError, match="JSON chunk"):
        viewer.viewer_html(b"glTF\x02\0\0\0" + b"\0" * 4)


def test_viewer_rejects_non_glb(tmp_path):
    with pytest.raises(ValueError, match="glTF"):
        viewer.viewer_html(b'{"asset": {}}')
    with pytest.raises(ValueError, match=".glb"):
        viewer.save_viewer(tmp_path / "take.npz", tmp_path / "x.html")
    with pytest.raises(TypeError, match="to_glb_bytes"):
        viewer.show(3.0)


def test_save_viewer_and_view_main(glb, tmp_path, monkeypatch):
    path = tmp_path / "take.glb"
    path.write_bytes(glb)
    opened = []
    monkeypatch.setattr(viewer.webbrowser, "open", opened.append)
    out = viewer.view_main(path)
    assert out == tmp_path / "take.html" and opened == [out.resolve().as_uri()]
    assert "<title>take</title>" in out.read_text()
    custom = viewer.view_main(path, out=tmp_path / "sub.html", open_browser=False)
    assert custom.is_file() and len(opened) == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["sub.html", "take.glb", "take.html"]

    class Anim:  # anything with .to_glb_bytes()
        def to_glb_bytes(self):
            return glb

    viewer.save_viewer(Anim(), tmp_path / "anim.html")
    assert (tmp_path / "anim.html").read_text() == viewer.viewer_html(glb)


def test_an_animation_is_shown_through_io_to_glb_bytes(tmp_path):
    """fm.io.to_glb_bytes gives the bytes save_animation writes to .glb; the viewer takes an
    Animation itself (types.Animation has no GLB method: types does not import io)."""
    import facemocap_jax as fm

    anim = fm.Animation(np.eye(3), [[0, 1, 2]], np.ones((1, 3, 3)), np.zeros((4, 1)), 30.0)
    data = fm.io.to_glb_bytes(anim)
    fm.save_animation(anim, tmp_path / "a.glb")
    assert data[:4] == b"glTF" and data == (tmp_path / "a.glb").read_bytes()
    assert fm.io.to_glb_bytes(anim, markers=False)[:4] == b"glTF"
    viewer.save_viewer(anim, tmp_path / "a.html")
    assert (tmp_path / "a.html").read_text() == viewer.viewer_html(data)
    with pytest.raises(ValueError, match="anim must be a facemocap_jax.Animation"):
        fm.io.to_glb_bytes(data)


def test_show_returns_an_iframe(glb):
    pytest.importorskip("IPython")
    shown = viewer.show(glb, height=300)
    text = shown.data
    assert '<iframe srcdoc="' in text and "height: 300px" in text
    assert "<script" not in text  # all of the page is escaped into the attribute


# ---------------------------------------------------------------- in headless Chromium

@pytest.fixture
def chromium_needed():
    """Skip (with the install command) without Chromium; fail in CI (conftest.need_tool)."""
    need_tool("chromium")


requires_chromium = pytest.mark.usefixtures("chromium_needed")


def _png(data: bytes) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(data)).convert("RGB")).astype(np.int16)


def _near(img: np.ndarray, rgb, tol: int = 40) -> np.ndarray:
    return (np.abs(img - np.array(rgb)) <= tol).all(-1)


def _box(centre, half: int, shape) -> tuple[slice, slice]:
    x, y = (int(round(c)) for c in centre)
    return (slice(max(y - half, 0), min(y + half, shape[0])),
            slice(max(x - half, 0), min(x + half, shape[1])))


@pytest.fixture(scope="module")
def browser():
    with Chromium(timeout=60) as browser:
        yield browser


@pytest.fixture(scope="module")
def tab(browser, glb):
    tab = browser.open_html(viewer.viewer_html(glb, title="test take"), size=SIZE)
    tab.wait_ready()
    return tab


@pytest.mark.slow
@requires_chromium
def test_chromium_loads_the_glb_cleanly(tab):
    fm = tab.evaluate("({n: facemocap.nFrames, rate: facemocap.rate,"
                      " markers: facemocap.markerCount, ready: facemocap.ready})")
    assert fm == {"n": N_FRAMES, "rate": RATE, "ready": True,
                  "markers": {"captured": 2, "solved": 1}}
    assert tab.errors() == []
    # setFrame drives the AnimationMixer: the morph weights are the file's keys at that frame
    w = _weights()
    for frame in (0, 15, 30, 59):
        assert tab.evaluate(f"facemocap.setFrame({frame})") == frame
        np.testing.assert_allclose(tab.evaluate("facemocap.influences()")[0], w[frame],
                                   atol=1e-5)
    assert tab.evaluate("facemocap.setFrame(1000)") == N_FRAMES - 1  # clamped
    tab.evaluate("facemocap.setFrame(12)")
    assert tab.evaluate("document.getElementById('fm-label').textContent") == \
        "frame 12 / 60  0.400 s"
    tab.evaluate("facemocap.play()")
    # wait for the first animation frames (up to 10 s: a loaded machine throttles rendering)
    tab.evaluate("new Promise(r => { const s = performance.now(); (function poll() { "
                 "if (facemocap.frame !== 12 || performance.now() - s > 10000) r(); "
                 "else setTimeout(poll, 20); })(); })")
    assert tab.evaluate("facemocap.playing") and tab.evaluate("facemocap.frame") != 12
    tab.evaluate("facemocap.pause()")
    assert not tab.evaluate("facemocap.playing")
    assert tab.errors() == []


@requires_chromium
@pytest.mark.parametrize("colour", ["none", "displacement"])
def test_chromium_frames_differ_around_the_mouth_only(tab, colour):
    tab.evaluate(f"facemocap.pause(); facemocap.setMarkers(false);"
                 f" facemocap.setColourMode('{colour}')")
    tab.evaluate("facemocap.setFrame(0)")
    a = _png(tab.screenshot())
    tab.evaluate("facemocap.setFrame(30)")
    b = _png(tab.screenshot())
    assert a.shape == b.shape == (SIZE[1], SIZE[0], 3)
    # the 3D view only: the control bar below it shows the frame number and the slider
    canvas = tab.evaluate("document.querySelector('#fm-view canvas').getBoundingClientRect()"
                          ".bottom")
    changed = (np.abs(a - b).max(-1) > 6)[: int(canvas)]
    mouth = _box(tab.evaluate(f"facemocap.project({MOUTH[0]}, {MOUTH[1]}, {MOUTH[2]})"),
                 90, changed.shape)
    assert changed[mouth].mean() > 0.03, changed[mouth].mean()
    far = changed.copy()
    far[mouth] = False
    assert far.mean() < 1e-3, far.mean()  # the rest of the face is unchanged
    brow = _box(tab.evaluate(f"facemocap.project({BROW[0]}, {BROW[1]}, {BROW[2]})"), 40,
                changed.shape)
    assert not changed[brow].any()
    assert tab.errors() == []


@requires_chromium
def test_chromium_draws_markers(tab):
    tab.evaluate("facemocap.setColourMode('none'); facemocap.setFrame(30);"
                 " facemocap.setMarkers(true)")
    on = _png(tab.screenshot())
    tab.evaluate("facemocap.setMarkers(false)")
    off = _png(tab.screenshot())
    bar = SIZE[1] - 80  # the control bar shows coloured legend dots: look above it
    for rgb, name in ((CAPTURED_RGB, "marker:mouth"), (SOLVED_RGB, "solved:mouth")):
        assert _near(on[:bar], rgb).sum() > 10, name
        assert _near(off[:bar], rgb).sum() == 0, name
    # the captured mouth marker is drawn where its node is at frame 30 (weight 1)
    mouth = _grid_face()[3][0]
    at = MARKERS["marker:mouth"][0] + mouth[np.argmax(np.linalg.norm(mouth, axis=1))]
    box = _box(tab.evaluate(f"facemocap.project({at[0]}, {at[1]}, {at[2]})"), 8, on.shape)
    assert _near(on[box], CAPTURED_RGB).sum() > 10
    assert tab.errors() == []


@requires_chromium
def test_chromium_colours_by_the_reports_vertex_error(browser, glb):
    pos = _grid_face()[0]
    error_mm = np.exp(-np.sum(((pos[:, :2] - BROW[:2]) / 0.03) ** 2, axis=1))  # (V,)
    error_mm *= 10 / error_mm.max()
    page = viewer.viewer_html(glb, report={"vertex_error_mm": error_mm, "rms_mm": 1.0})
    tab = browser.open_html(page, size=SIZE, name="report.html")
    tab.wait_ready()
    assert tab.evaluate("[...document.querySelectorAll('#fm-colour option')].map(o => o.value)"
                        ) == ["none", "displacement", "error"]
    tab.evaluate("facemocap.setMarkers(false); facemocap.setFrame(0)")
    plain = _png(tab.screenshot())
    tab.evaluate("facemocap.setColourMode('error')")
    assert tab.evaluate("document.getElementById('fm-legend').textContent") == "0 \u2013 10.0 mm"
    coloured = _png(tab.screenshot())
    changed = np.abs(plain - coloured).max(-1) > 6
    brow = _box(tab.evaluate(f"facemocap.project({BROW[0]}, {BROW[1]}, {BROW[2]})"), 20,
                changed.shape)
    assert changed[brow].mean() > 0.5
    assert tab.errors() == []


@pytest.mark.slow
@requires_chromium
def test_chromium_runs_the_notebook_iframe(glb, tmp_path):
    pytest.importorskip("IPython")
    outer = "<!doctype html><html><body>" + viewer.show(glb, height=400).data + "</body></html>"
    with Chromium(timeout=60) as browser:
        tab = browser.open_html(outer, size=SIZE)
        inner = "document.querySelector('iframe').contentWindow.facemocap"
        for _ in range(400):
            if tab.evaluate(f"!!({inner} && {inner}.ready)"):
                break
            tab.evaluate("new Promise(r => setTimeout(r, 50))")
        assert tab.evaluate(f"{inner}.ready")
        assert tab.evaluate(f"{inner}.setFrame(30)") == 30
        assert tab.evaluate(f"{inner}.errors") == []
        assert tab.console_errors() == []


@pytest.mark.slow
@requires_chromium
def test_screenshot_writes_a_png(glb, tmp_path):
    png = viewer.screenshot(glb, tmp_path / "shot.png", frame=30, size=(320, 240),
                            colour="displacement")
    img = _png(png.read_bytes())
    assert img.shape == (240, 320, 3) and img.std() > 5


# ---------------------------------------------------------------- the ARKit curves panel

CURVE_T = 12
# 40 ARKit-named shapes (arkit.MIN_CURVES = 26 must map) in two spellings, and a corrective
# element the map ignores; tongueOut, mouthPress_R... (the last 12 curves) have no shape
ARKIT_SHAPES = [n if i % 2 else arkit.API_NAMES[i] for i, n in enumerate(arkit.NAMES[:40])]
ARKIT_SHAPES.append("corrective:00")


def _shape(curve: str) -> int:
    """The column of ARKIT_SHAPES that is ``curve`` (NAMES spelling)."""
    return ARKIT_SHAPES.index(arkit.API_NAMES[arkit.NAMES.index(curve)]
                              if arkit.API_NAMES[arkit.NAMES.index(curve)] in ARKIT_SHAPES
                              else curve)


def _arkit_weights() -> np.ndarray:
    """(12, 41): jawOpen ramps 0 -> 1, eyeBlink_L 1 -> 0, mouthSmile_R is 0.3 then 0.7 from
    frame 6, the rest seeded uniform in [0, 1]; the corrective column is large (ignored)."""
    w = np.random.default_rng(7).uniform(0, 1, (CURVE_T, len(ARKIT_SHAPES)))
    i = np.arange(CURVE_T)
    w[:, _shape("jawOpen")] = i / (CURVE_T - 1)
    w[:, _shape("eyeBlink_L")] = 1 - i / (CURVE_T - 1)
    w[:, _shape("mouthSmile_R")] = np.where(i < 6, 0.3, 0.7)
    w[:, -1] = 5.0
    return w.astype(np.float32)


@pytest.fixture(scope="module")
def arkit_anim():
    import facemocap_jax as fm

    pos, _, faces, _ = _grid_face(9)
    basis = np.random.default_rng(3).normal(0, 0.2, (len(ARKIT_SHAPES), len(pos), 3))
    return fm.Animation(100 * pos, faces.astype(np.int32), basis.astype(np.float32),
                        _arkit_weights(), RATE, basis_names=ARKIT_SHAPES)


def _embedded_curves(page: str):
    """(info, (T, 52) uint8) of the page's curves panel, or None."""
    info = re.search(r'id="fm-curves-info">(.*?)</script>', page, re.S)[1]
    data = re.search(r'id="fm-curves-data">(.*?)</script>', page, re.S)[1]
    if not info:
        assert not data
        return None
    info = json.loads(info)
    q = np.frombuffer(__import__("base64").b64decode(data), np.uint8)
    return info, q.reshape(info["frames"], len(info["names"]))


def test_curves_are_embedded_for_arkit_names(arkit_anim, tmp_path):
    import facemocap_jax as fm

    glb = fm.io.to_glb_bytes(arkit_anim)
    info, q = _embedded_curves(viewer.viewer_html(glb))  # the GLB's own weights track
    # from the Animation itself (arkit.to_arkit(anim)): the same bytes
    page = viewer.save_viewer(arkit_anim, tmp_path / "a.html").read_text()
    assert _embedded_curves(page)[0] == info
    np.testing.assert_array_equal(_embedded_curves(page)[1], q)
    assert info["scale"] == 255 and info["frames"] == CURVE_T
    assert sorted(info["names"]) == sorted(arkit.NAMES)
    # grouped: eyes, jaw, mouth, brows, cheeks, nose, tongue, each in NAMES order
    order = ["eyes", "jaw", "mouth", "brows", "cheeks", "nose", "tongue"]
    assert [g for i, g in enumerate(info["groups"]) if i == 0 or g != info["groups"][i - 1]
            ] == order
    assert info["names"] == list(arkit.NAMES)  # Apple's order is grouped already
    w = _arkit_weights()
    col = {n: info["names"].index(arkit.arkit_name(n)) for n in ARKIT_SHAPES[:-1]}
    for name, c in col.items():  # one byte per value: within half a step of the weight
        np.testing.assert_allclose(q[:, c] / 255, w[:, ARKIT_SHAPES.index(name)],
                                   atol=0.5 / 255 + 1e-6)
    unmapped = [info["names"].index(n) for n in arkit.NAMES[40:]]
    assert (q[:, unmapped] == 0).all()
    assert q[:, col["jawOpen"]].tolist() == np.rint(255 * np.arange(12) / 11).tolist()
    assert _embedded_curves(viewer.viewer_html(glb, curves=False)) is None
    assert _embedded_curves(viewer.save_viewer(arkit_anim, tmp_path / "b.html",
                                               curves=False).read_text()) is None
    if importlib.util.find_spec("IPython"):  # fm.show embeds the same page in its iframe
        assert html.escape(page, quote=True) in viewer.show(arkit_anim).data
        assert "fm-curves-info&quot;&gt;&lt;" in viewer.show(arkit_anim, curves=False).data


def test_no_curves_for_unmapped_names(glb):
    import facemocap_jax as fm

    anim = fm.Animation(np.eye(3), [[0, 1, 2]], np.ones((30, 3, 3)), np.zeros((4, 30)), 30.0)
    assert anim.basis_names[0] == "shape_00"
    assert _embedded_curves(viewer.viewer_html(fm.io.to_glb_bytes(anim))) is None
    assert _embedded_curves(viewer.viewer_html(glb)) is None  # "mouth", "brow"
    # 25 ARKit names are one short of arkit.MIN_CURVES: no map, no panel, no error
    few = fm.Animation(np.eye(3), [[0, 1, 2]], np.ones((25, 3, 3)), np.zeros((4, 25)), 30.0,
                       basis_names=arkit.NAMES[:25])
    assert _embedded_curves(viewer.viewer_html(fm.io.to_glb_bytes(few))) is None


def test_curves_at_frames_between_keys(arkit_anim):
    """A GLB whose take has more frames than weight keys (here 2T - 1 frames at twice the
    rate): the curves are the weights at each frame's time, linear between keys (as the page's
    AnimationMixer plays them); invalid frames hold 0."""
    import facemocap_jax as fm

    def edit(doc):
        doc["scenes"][0]["extras"]["facemocap"].update(
            rate=2 * RATE, n_frames=2 * CURVE_T - 1, invalid=[[4, 6]])

    info, q = _embedded_curves(viewer.viewer_html(_with_json(fm.io.to_glb_bytes(arkit_anim),
                                                             edit)))
    jaw = q[:, info["names"].index("jawOpen")] / 255
    want = np.interp(np.arange(2 * CURVE_T - 1) / 2, np.arange(CURVE_T),
                     np.arange(CURVE_T) / (CURVE_T - 1))
    want[4:6] = 0
    np.testing.assert_allclose(jaw, want, atol=0.5 / 255 + 1e-6)


def test_curves_argument_is_checked(arkit_anim):
    import facemocap_jax as fm

    glb = fm.io.to_glb_bytes(arkit_anim)
    curves = arkit.to_arkit(arkit_anim)
    # a Curves in Live Link spelling and another order is shown as given, in NAMES order
    perm = np.random.default_rng(1).permutation(52)
    mine = arkit.Curves(tuple(arkit.LIVELINK_NAMES[i] for i in perm), curves.values[:, perm],
                        RATE)
    a, b = _embedded_curves(viewer.viewer_html(glb)), \
        _embedded_curves(viewer.viewer_html(glb, curves=mine))
    assert a[0] == b[0]
    np.testing.assert_array_equal(a[1], b[1])
    with pytest.raises(ValueError, match="curves must be True, False or an fm.Curves"):
        viewer.viewer_html(glb, curves="yes")
    with pytest.raises(ValueError, match=r"curves.values must have shape \(12, 52\)"):
        viewer.viewer_html(glb, curves=curves._replace(values=curves.values[:5]))
    with pytest.raises(ValueError, match="missing \\['tongueOut'\\]"):
        viewer.viewer_html(glb, curves=curves._replace(names=curves.names[:51],
                                                       values=curves.values[:, :51]))
    with pytest.raises(ValueError, match="must be ARKit curve names.*'shape_00'"):
        viewer.viewer_html(glb, curves=curves._replace(names=("shape_00",) + curves.names[1:]))
    with pytest.raises(ValueError, match=r"finite and in \[0, 1\].*1.5"):
        viewer.viewer_html(glb, curves=curves._replace(values=curves.values * 0 + 1.5))
    nan = curves.values.copy()
    nan[3, 3] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        viewer.viewer_html(glb, curves=curves._replace(values=nan))

    def hostile(doc):  # a take claiming far more frames than its bytes hold
        doc["scenes"][0]["extras"]["facemocap"]["n_frames"] = 10**12

    with pytest.raises(ValueError, match="curves=False"):
        viewer.viewer_html(_with_json(glb, hostile))
    assert _embedded_curves(viewer.viewer_html(_with_json(glb, hostile), curves=False)) is None


@pytest.mark.real_data
def test_curves_of_the_ict_shapes53_bank(data_dir):
    """The real ICT shapes53 bank: browInnerUp is the mean of ICT's _L and _R halves, tongueOut
    (no ICT shape) 0, jawOpen its shape's weight."""
    import facemocap_jax as fm

    bank = fm.databank_from_ict(data_dir / "ict" / "ict_facekit_face.npz", bank="shapes53")
    names = list(bank.example_names)
    w = np.zeros((4, len(names)), np.float32)
    w[:, names.index("jawOpen")] = [0.0, 0.25, 0.5, 1.0]
    w[:, names.index("browInnerUp_L")], w[:, names.index("browInnerUp_R")] = 0.8, 0.2
    anim = fm.Animation(bank.neutral, bank.faces, bank.examples - bank.neutral[None], w, RATE,
                        basis_names=names)
    info, q = _embedded_curves(viewer.viewer_html(fm.io.to_glb_bytes(anim)))
    at = {n: q[:, info["names"].index(n)] / 255 for n in ("jawOpen", "browInnerUp",
                                                           "tongueOut")}
    np.testing.assert_allclose(at["jawOpen"], [0, 0.25, 0.5, 1], atol=0.5 / 255)
    np.testing.assert_allclose(at["browInnerUp"], 0.5, atol=0.5 / 255)
    assert (at["tongueOut"] == 0).all()


def _curve_text(tab, name: str) -> str:
    return tab.evaluate(f"document.querySelector('#fm-curves [data-curve=\"{name}\"]"
                        " .fm-curve-value').textContent")


def _close(shown: str, value: float) -> bool:
    """A shown value (2 decimals of round(255 v) / 255) is v to the step and the rounding."""
    return abs(float(shown) - value) <= 0.5 / 255 + 0.005 + 1e-9


@pytest.fixture(scope="module")
def arkit_tab(browser, arkit_anim, tmp_path_factory):
    page = viewer.save_viewer(arkit_anim, tmp_path_factory.mktemp("arkit") / "a.html")
    tab = browser.open_html(page.read_text(), size=SIZE, name="arkit.html")
    tab.wait_ready()
    return tab


@pytest.mark.slow
@requires_chromium
def test_chromium_shows_the_arkit_curves_of_the_frame(arkit_tab):
    tab, w = arkit_tab, _arkit_weights()
    jaw, blink, smile = (_shape(n) for n in ("jawOpen", "eyeBlink_L", "mouthSmile_R"))
    assert tab.evaluate("facemocap.curvesShown") is True
    assert tab.evaluate("facemocap.curveNames") == list(arkit.NAMES)
    assert tab.evaluate("document.querySelectorAll('#fm-curves .fm-curve').length") == 52
    assert tab.evaluate("[...document.querySelectorAll('#fm-curves h3')].map(h => h.textContent)"
                        ) == ["eyes", "jaw", "mouth", "brows", "cheeks", "nose", "tongue"]
    # the tooltip states the quantisation
    assert "round(255 x curve) / 255" in tab.evaluate("document.getElementById('fm-curves')"
                                                      ".title")
    for frame in (0, 4, 7, CURVE_T - 1):  # setFrame, as scrubbing does
        tab.evaluate(f"facemocap.setFrame({frame})")
        for name, k in (("jawOpen", jaw), ("eyeBlink_L", blink), ("mouthSmile_R", smile)):
            assert _close(_curve_text(tab, name), w[frame, k]), (frame, name)
        np.testing.assert_allclose(tab.evaluate("facemocap.curveValues()")[17], w[frame, jaw],
                                   atol=0.5 / 255 + 1e-6)
        width = tab.evaluate("document.querySelector('[data-curve=\"jawOpen\"] .fm-curve-fill')"
                             ".style.width")
        assert abs(float(width.rstrip("%")) - 100 * w[frame, jaw]) < 0.5
    assert _curve_text(tab, "tongueOut") == "0.00"  # no shape
    # the scrub bar (an input event) moves the bars
    tab.evaluate("const s = document.getElementById('fm-scrub'); s.value = '2';"
                 " s.dispatchEvent(new Event('input'))")
    assert tab.evaluate("facemocap.frame") == 2 and _close(_curve_text(tab, "jawOpen"),
                                                           w[2, jaw])
    # playback: the shown values follow the frame played
    tab.evaluate("facemocap.setFrame(0); facemocap.play()")
    tab.evaluate("new Promise(r => { const s = performance.now(); (function poll() { "
                 "if (facemocap.frame >= 2 || performance.now() - s > 10000) r(); "
                 "else setTimeout(poll, 20); })(); })")
    tab.evaluate("facemocap.pause()")
    frame = tab.evaluate("facemocap.frame")
    assert frame >= 2 and _close(_curve_text(tab, "jawOpen"), w[frame, jaw])
    assert tab.errors() == [] and tab.console_errors() == []


@requires_chromium
def test_chromium_curves_panel_beside_the_face_and_its_toggle(arkit_tab):
    tab = arkit_tab
    rect = ("(id => { const r = document.querySelector(id).getBoundingClientRect();"
            " return [r.left, r.top, r.right, r.bottom]; })")
    canvas, panel = tab.evaluate(f"{rect}('#fm-view canvas')"), tab.evaluate(f"{rect}('#fm-curves')")
    assert panel[0] >= canvas[2] - 0.5 and panel[2] <= SIZE[0] + 0.5  # a column on the right
    assert canvas[2] - canvas[0] >= 0.55 * SIZE[0]
    # the face (the grid's corners) is inside the 3D view, left of the panel
    for x, y in ((-800, -1000), (800, 1000), (-800, 1000), (800, -1000)):
        px, py = tab.evaluate(f"facemocap.project({x / 1e4}, {y / 1e4}, 0)")
        assert canvas[0] <= px <= canvas[2] and canvas[1] <= py <= canvas[3]
    assert tab.evaluate("getComputedStyle(document.getElementById('fm-curves')).overflowY"
                        ) == "auto"
    # key c hides it (the 3D view takes the width back); the button shows it again
    tab.evaluate("window.dispatchEvent(new KeyboardEvent('keydown', {key: 'c'}))")
    assert tab.evaluate("facemocap.curvesShown") is False
    assert tab.evaluate("getComputedStyle(document.getElementById('fm-curves')).display"
                        ) == "none"
    assert tab.evaluate(f"{rect}('#fm-view canvas')")[2] == pytest.approx(SIZE[0], abs=1)
    tab.evaluate("facemocap.setFrame(9)")  # hidden: not updated, shown again: current
    tab.evaluate("document.getElementById('fm-curves-toggle').click()")
    assert tab.evaluate("facemocap.curvesShown") is True
    assert _close(_curve_text(tab, "jawOpen"), 9 / 11)
    assert tab.evaluate(f"{rect}('#fm-view canvas')") == canvas
    tab.evaluate("window.dispatchEvent(new KeyboardEvent('keydown', {key: 'c', ctrlKey: true}))")
    assert tab.evaluate("facemocap.curvesShown") is True  # Ctrl+C is left alone
    assert tab.errors() == [] and tab.console_errors() == []


@requires_chromium
def test_chromium_no_curves_panel_for_unmapped_names(tab):
    assert tab.evaluate("facemocap.curveNames") == []
    assert tab.evaluate("getComputedStyle(document.getElementById('fm-curves')).display"
                        ) == "none"
    assert tab.evaluate("getComputedStyle(document.getElementById('fm-curves-toggle')).display"
                        ) == "none"
    assert tab.evaluate("facemocap.setCurves(true)") is False
    tab.evaluate("window.dispatchEvent(new KeyboardEvent('keydown', {key: 'c'}))")
    assert tab.evaluate("facemocap.curvesShown") is False
    assert tab.evaluate("document.querySelector('#fm-view canvas').getBoundingClientRect()"
                        ".width") == SIZE[0]
    assert tab.errors() == [] and tab.console_errors() == []


@pytest.mark.slow
@requires_chromium
@pytest.mark.real_data
def test_chromium_curves_of_a_real_ict_take(browser, data_dir):
    import facemocap_jax as fm

    bank = fm.databank_from_ict(data_dir / "ict" / "ict_facekit_face.npz", bank="shapes53")
    names = list(bank.example_names)
    w = np.zeros((3, len(names)), np.float32)
    w[:, names.index("jawOpen")] = [0.1, 0.6, 0.9]
    w[:, names.index("cheekPuff_L")] = [0.0, 0.4, 1.0]
    anim = fm.Animation(bank.neutral, bank.faces, bank.examples - bank.neutral[None], w, RATE,
                        basis_names=names)
    tab = browser.open_html(viewer.viewer_html(fm.io.to_glb_bytes(anim)), size=SIZE,
                            name="ict.html")
    tab.wait_ready()
    for frame in range(3):
        tab.evaluate(f"facemocap.setFrame({frame})")
        assert _close(_curve_text(tab, "jawOpen"), w[frame, names.index("jawOpen")])
        assert _close(_curve_text(tab, "cheekPuff"), w[frame, names.index("cheekPuff_L")] / 2)
    assert tab.errors() == [] and tab.console_errors() == []

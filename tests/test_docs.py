"""The documentation site: docs/build builds it, its API reference covers ``fm.__all__``, every
guide and notebook is a page with its figures, and no page loads anything from the network.

The site is built once per session into a temporary folder with the notebooks unexecuted
(``FACEMOCAP_DOCS_EXECUTE=0``: tests/test_notebook.py runs them), unless ``FACEMOCAP_DOCS_HTML``
names a site that ``docs/build`` made in the same run (``.ci/run`` does that, so CI builds once).
Without Sphinx (the ``docs`` extra) the tests skip, except under ``FACEMOCAP_REQUIRE_TOOLS=1``.
"""

from __future__ import annotations

import importlib.util
import json
import os
import re
import subprocess
from pathlib import Path

import pytest
from conftest import need_tool

import facemocap_jax as fm

REPO = Path(__file__).resolve().parents[1]
DOCS = REPO / "docs"


def _api_groups():
    spec = importlib.util.spec_from_file_location("api_groups", DOCS / "api_groups.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="session")
def site(tmp_path_factory) -> Path:
    built = os.environ.get("FACEMOCAP_DOCS_HTML")
    if built and (Path(built) / "index.html").is_file():
        return Path(built)
    need_tool("sphinx")
    out = tmp_path_factory.mktemp("site")
    env = dict(os.environ, FACEMOCAP_DOCS_EXECUTE="0")
    proc = subprocess.run([str(DOCS / "build"), str(out)], env=env, capture_output=True,
                          text=True, timeout=900)
    assert proc.returncode == 0, f"docs/build failed:\n{proc.stdout[-4000:]}\n{proc.stderr[-8000:]}"
    return out


def _documented(site: Path) -> set[str]:
    """The top-level ``facemocap_jax.X`` names that the API pages describe."""
    names = set()
    for page in (site / "api").glob("*.html"):
        text = page.read_text(encoding="utf-8")
        names |= set(re.findall(r'<dt class="sig sig-object py" id="facemocap_jax\.(\w+)"', text))
        names |= set(re.findall(r'id="module-facemocap_jax\.(\w+)"', text))
    return names


def test_build_script():
    build = DOCS / "build"
    assert os.access(build, os.X_OK)
    text = build.read_text()
    assert "-W --keep-going" in text and "_build/html" in text


@pytest.mark.slow
def test_api_reference_covers_all(site):
    documented = _documented(site)
    public = set(fm.__all__)
    assert public - documented == set(), "public names missing from the API reference"
    assert documented - public == set(), "API reference entries that are not public"
    # one page per group with names, and the grouping is the table's
    groups = _api_groups().GROUPS
    pages = {p.stem for p in (site / "api").glob("*.html")} - {"index"}
    assert pages == {slug for slug, _, _, sections in groups if any(n for _, n in sections)}
    for slug, _, _, sections in groups:
        if slug not in pages:
            continue
        text = (site / "api" / f"{slug}.html").read_text(encoding="utf-8")
        for _, names in sections:
            for n in names:
                assert (f'id="facemocap_jax.{n}"' in text or f'id="module-facemocap_jax.{n}"'
                        in text), (slug, n)


@pytest.mark.slow
def test_api_entries_have_their_docstrings(site):
    text = (site / "api" / "pipeline.html").read_text(encoding="utf-8")
    # numpydoc rendered the sections of fm.calibrate (not raw underlines)
    block = text[text.index('id="facemocap_jax.calibrate"'):][:20000]
    assert "Parameters" in block and "Returns" in block and "----------" not in block
    assert "marker_map" in block
    const = (site / "api" / "parameterization.html").read_text(encoding="utf-8")
    assert 'id="facemocap_jax.RBF_KERNELS"' in const and "thin_plate_spline" in const


def test_grouping_table_fails_on_a_new_or_stale_name():
    groups = _api_groups()
    groups.check(fm.__all__)
    with pytest.raises(ValueError, match="no API group.*'brand_new_name'"):
        groups.check([*fm.__all__, "brand_new_name"])
    with pytest.raises(ValueError, match="not in facemocap_jax.__all__.*'reconstruct'"):
        groups.check([n for n in fm.__all__ if n != "reconstruct"])


def test_every_guide_and_notebook_is_a_page(site):
    index = (site / "index.html").read_text(encoding="utf-8")
    sources = sorted(p.stem for p in DOCS.glob("*.md")) + sorted(
        p.stem for p in DOCS.glob("*.ipynb"))
    assert {"quickstart", "take_to_blender_unreal", "is_the_face_right",
            "own_databank"} <= set(sources)
    for stem in sources:
        assert (site / f"{stem}.html").is_file(), stem
        if stem != "index":
            assert f'href="{stem}.html"' in index, f"{stem} not in the navigation"
    assert 'href="api/index.html"' in index


def test_guide_figures_are_in_the_site(site):
    for md in DOCS.glob("*.md"):
        for fig in re.findall(r"!\[[^\]]*\]\(([\w.-]+\.png)\)", md.read_text(encoding="utf-8")):
            assert (DOCS / fig).is_file(), (md.name, fig)
            page = (site / f"{md.stem}.html").read_text(encoding="utf-8")
            assert re.search(rf'<img [^>]*src="_images/{re.escape(fig)}"', page), (md.name, fig)
            assert (site / "_images" / fig).is_file()


# src= / href= of whatever a browser loads by itself: scripts, stylesheets, fonts, icons,
# images, frames, media (plain <a href> links are not loaded)
_REMOTE_TAG = re.compile(
    r"<(?:script|img|iframe|source|video|audio|embed|track|input)\b[^>]*\b(?:src|srcset)=[\"']?\s*"
    r"(?:https?:)?//"
    r"|<link\b[^>]*\bhref=[\"']?\s*(?:https?:)?//"
    r"|<object\b[^>]*\bdata=[\"']?\s*(?:https?:)?//", re.IGNORECASE)
_REMOTE_CSS = re.compile(r"@import\s+(?:url\()?\s*[\"']?(?:https?:)?//"
                         r"|url\(\s*[\"']?(?:https?:)?//", re.IGNORECASE)
_REMOTE_JS = re.compile(r"""(?:importScripts\(|\bimport\s*\(|\bfrom\s+|\.src\s*=\s*|fetch\()\s*["'`]https?://""")


def remote_loads(text: str, kind: str) -> list[str]:
    """The places in ``text`` (an html, css or js file) that load from the network."""
    pats = {"html": [_REMOTE_TAG, _REMOTE_CSS], "css": [_REMOTE_CSS], "js": [_REMOTE_JS]}[kind]
    return [text[max(m.start() - 40, 0):m.end() + 60] for p in pats for m in p.finditer(text)]


def test_remote_load_detector():
    assert remote_loads('<script src="https://cdn.example/x.js"></script>', "html")
    assert remote_loads("<link rel='stylesheet' href='//fonts.example/css'>", "html")
    assert remote_loads('<img alt="" src="http://example/a.png">', "html")
    assert remote_loads("@font-face{src:url(https://fonts.example/a.woff2)}", "css")
    assert remote_loads('@import "https://fonts.example/css";', "css")
    assert remote_loads('s.src = "https://cdn.example/mathjax.js"', "js")
    assert not remote_loads('<a href="https://github.com/ICT-VGL/ICT-FaceKit">ICT</a>', "html")
    assert not remote_loads('<img src="_images/viewer.png">', "html")
    assert not remote_loads("url('data:image/svg+xml;utf8,<svg xmlns=\"http://www.w3.org/2000/svg\"/>')", "css")


def test_no_page_loads_from_the_network(site):
    found = {}
    for path in site.rglob("*"):
        kind = {".html": "html", ".css": "css", ".js": "js"}.get(path.suffix)
        if kind is None or path.name.endswith(".map"):
            continue
        hits = remote_loads(path.read_text(encoding="utf-8", errors="replace"), kind)
        if hits:
            found[str(path.relative_to(site))] = hits[:3]
    assert found == {}, json.dumps(found, indent=1)[:4000]
    # no MathJax, no widget JavaScript, no web fonts
    assert not list(site.rglob("*mathjax*")) and not list(site.rglob("*.woff*"))

"""Sphinx configuration of the facemocap_jax documentation (built by ``docs/build``).

Markdown guides (MyST), executed notebooks (myst-nb), the API reference from the numpydoc
docstrings (autodoc + numpydoc), the furo theme; nothing is fetched from the network (no CDN
MathJax, no widget JavaScript, no web fonts). ``docs/build`` runs ``sphinx-build -W --keep-going``.

Environment:

* ``FACEMOCAP_DOCS_EXECUTE=0``: render the notebooks without running them (``tests/test_docs.py``
  builds this way; ``tests/test_notebook.py`` runs them).
* ``FACEMOCAP_DATA``: the public data folder. Without it the notebooks that walk real sessions
  are rendered unexecuted, unless ``FACEMOCAP_REQUIRE_DATA=1`` (CI), where that is an error.
"""

from __future__ import annotations

import os
import re
import sys
import warnings
from pathlib import Path

DOCS = Path(__file__).resolve().parent
REPO = DOCS.parent
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(DOCS))

import api_groups  # noqa: E402

import facemocap_jax as fm  # noqa: E402

project = "facemocap_jax"
author = "facemocap_jax developers"
copyright = "facemocap_jax developers"
release = version = fm.__version__

extensions = ["sphinx.ext.autodoc", "numpydoc", "myst_nb"]
root_doc = "index"
exclude_patterns = ["_build", "**.ipynb_checkpoints", "api/README.md"]
source_suffix = {".md": "myst-nb", ".ipynb": "myst-nb", ".rst": "restructuredtext"}

# --- the guides: the pages in docs/, in reading order; pages not named here come after them in
# name order (a guide another helper adds appears without an edit here, and a missing one drops
# out without a broken link).
GUIDES = ["parameterization", "normalization", "blending", "retargeting", "io", "animation",
          "arkit", "usd", "viewer", "scaling", "evaluation", "calibration", "extending",
          "reliability"]
NOTEBOOKS = ["quickstart", "take_to_blender_unreal", "is_the_face_right", "own_databank"]
# notebooks that read ../shared/data (the quick start finds it by itself and skips without it)
REAL_DATA_NOTEBOOKS = NOTEBOOKS[1:]

# --- MyST
myst_enable_extensions = ["colon_fence"]
myst_heading_anchors = 3
suppress_warnings = ["myst.header"]   # guides start at "#" and some skip a level in tables/notes

# --- autodoc + numpydoc: our docstrings are numpydoc (Parameters/Returns/Raises/Attributes/
# Examples/Notes, ``name : type`` lines)
autodoc_default_options = {"member-order": "bysource", "no-value": True}
autodoc_typehints = "none"            # the types are in the docstrings' ``name : type`` lines
autodoc_class_signature = "separated"
autodoc_inherit_docstrings = False
numpydoc_show_class_members = False
numpydoc_class_members_toctree = False
numpydoc_xref_param_type = False
numpydoc_attributes_as_param_list = True

# --- myst-nb: run the notebooks (cached in _build/.jupyter_cache, keyed on their code: remove
# it to re-run them after a library change), fail on any cell error
_execute = os.environ.get("FACEMOCAP_DOCS_EXECUTE", "1") != "0"
nb_execution_mode = "cache" if _execute else "off"
nb_execution_cache_path = str(DOCS / "_build" / ".jupyter_cache")
nb_execution_timeout = 900
nb_execution_raise_on_error = True
nb_execution_show_tb = True
nb_execution_excludepatterns: list[str] = []
nb_ipywidgets_js: dict = {}           # no require.js / widget JavaScript from a CDN
nb_merge_streams = True


# the kernels import this checkout's package (installed or not)
os.environ["PYTHONPATH"] = os.pathsep.join(
    [str(REPO)] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p])


# what the notebooks write (tempfile.mkdtemp) goes under the build folder, removed at the end
NOTEBOOK_TMP = DOCS / "_build" / ".notebook_tmp"
if _execute:
    NOTEBOOK_TMP.mkdir(parents=True, exist_ok=True)
    os.environ["TMPDIR"] = str(NOTEBOOK_TMP)


def _data_present() -> bool:
    root = os.environ.get("FACEMOCAP_DATA", str(REPO.parent / "shared" / "data"))
    return (Path(root) / "ict" / "ict_facekit_face.npz").is_file()


if _execute and not _data_present():
    if os.environ.get("FACEMOCAP_REQUIRE_DATA"):
        raise RuntimeError("the notebooks need the public data folder (FACEMOCAP_DATA or "
                           "../shared/data) and FACEMOCAP_REQUIRE_DATA=1 is set")
    nb_execution_excludepatterns = [f"{n}.ipynb" for n in REAL_DATA_NOTEBOOKS]

# --- HTML: furo, its assets local; no MathJax at all (no page has math; a CDN script otherwise)
html_theme = "furo"
html_title = f"facemocap_jax {release}"
html_static_path: list[str] = []
html_math_renderer = "plain"   # registered in setup(): the LaTeX as text, no script
html_show_sourcelink = False
html_copy_source = False


# --- the API pages, from docs/api_groups.py ----------------------------------------------------


def _defining_module(value, name: str) -> str | None:
    """The submodule of facemocap_jax whose namespace holds ``name`` as this very object."""
    for modname, mod in sorted(sys.modules.items()):
        if (modname.startswith("facemocap_jax.") and getattr(mod, name, None) is value
                and modname.count(".") >= 1):
            src = getattr(mod, "__file__", "") or ""
            text = Path(src).read_text(encoding="utf-8") if src.endswith(".py") else ""
            if f"\n{name}" in text and (f"\n{name} =" in text or f"\n{name}:" in text):
                return modname
    return None


def _attr_doc(value, name: str) -> list[str]:
    """The ``#:`` comment or string after a constant's assignment in its defining module."""
    from sphinx.pycode import ModuleAnalyzer

    modname = _defining_module(value, name)
    if modname is None:
        return []
    docs = ModuleAnalyzer.for_module(modname).find_attr_docs()
    return [line for line in docs.get(("", name), []) if line is not None]


def _short_repr(value) -> str | None:
    r = repr(value)
    return r if len(r) <= 160 else None


def _entry(name: str) -> list[str]:
    import inspect
    import types

    value = getattr(fm, name)
    if isinstance(value, types.ModuleType):
        # members also exported at the top level are documented there (once)
        top = sorted(n for n in getattr(value, "__all__", ())
                     if n in fm.__all__ and getattr(fm, n) is getattr(value, n, None))
        lines = [f".. automodule:: facemocap_jax.{name}", "   :members:", "   :imported-members:"]
        if top:
            lines.append(f"   :exclude-members: {', '.join(top)}")
            lines += ["", "   Also here: " + ", ".join(f":obj:`facemocap_jax.{n}`" for n in top)
                      + " (documented with the top-level names)."]
        return lines + ["", ".. currentmodule:: facemocap_jax", ""]
    if inspect.isclass(value):
        return [f".. autoclass:: {name}", "   :members:", ""]
    if callable(value):
        return [f".. autofunction:: {name}", ""]
    lines = [f".. py:data:: {name}", f"   :type: {type(value).__name__}"]
    r = _short_repr(value)
    if r is not None:
        lines.append(f"   :value: {r}")
    lines.append("")
    doc = _attr_doc(value, name)
    if not doc:
        raise ValueError(f"facemocap_jax.{name}: a public constant with no '#:' comment (or "
                         f"docstring) at its definition; the API reference needs one")
    lines += ["   " + line if line else "" for line in doc] + [""]
    return lines


_GUIDE_REF = re.compile(r"(,\s*)?:doc:`\.\./([\w-]+)`")


def _present_guides(intro: str) -> str:
    """Drop the intro's links to guides that are not in docs/ (yet)."""
    text = _GUIDE_REF.sub(lambda m: m.group(0) if (DOCS / f"{m.group(2)}.md").is_file() else "",
                          intro)
    return re.sub(r"Guides?:\s*,?\s*\.", "", text).replace(": ,", ":").strip()


def write_api_pages(out: Path = DOCS / "api") -> list[str]:
    """Write ``docs/api/<slug>.rst`` for every group with names; return the page names."""
    api_groups.check(fm.__all__)
    out.mkdir(exist_ok=True)
    pages = []
    for slug, title, intro, sections in api_groups.GROUPS:
        if not any(names for _, names in sections):
            continue
        lines = [title, "=" * len(title), "", _present_guides(intro), "",
                 ".. currentmodule:: facemocap_jax", ""]
        for heading, names in sections:
            if heading:
                lines += [heading, "-" * len(heading), ""]
            for n in names:
                lines += _entry(n)
        text = "\n".join(lines).rstrip() + "\n"
        path = out / f"{slug}.rst"
        if not path.is_file() or path.read_text(encoding="utf-8") != text:
            path.write_text(text, encoding="utf-8")
        pages.append(slug)
    index = ["API reference", "=============", "",
             "Every public name of ``facemocap_jax`` (``import facemocap_jax as fm``), by stage.",
             "", ".. toctree::", "   :maxdepth: 2", ""] + [f"   {p}" for p in pages]
    text = "\n".join(index) + "\n"
    path = out / "index.rst"
    if not path.is_file() or path.read_text(encoding="utf-8") != text:
        path.write_text(text, encoding="utf-8")
    for stale in out.glob("*.rst"):
        if stale.stem not in pages and stale.stem != "index":
            stale.unlink()
    return pages


write_api_pages()


def _pages_here() -> tuple[list[str], list[str]]:
    md = {p.stem for p in DOCS.glob("*.md")} - {"index"}
    guides = [g for g in GUIDES if g in md] + sorted(md - set(GUIDES))
    notebooks = [n for n in NOTEBOOKS if (DOCS / f"{n}.ipynb").is_file()]
    notebooks += sorted({p.stem for p in DOCS.glob("*.ipynb")} - set(notebooks))
    return guides, notebooks


def _toctrees(app, docname, source):
    """Append the navigation (notebooks, guides, API) to the front page as it is read."""
    if docname != root_doc:
        return
    guides, notebooks = _pages_here()
    block = ["", "```{toctree}", ":caption: Notebooks", ":maxdepth: 1", "", *notebooks, "```",
             "", "```{toctree}", ":caption: Guides", ":maxdepth: 1", "", *guides, "```", "",
             "```{toctree}", ":caption: API reference", ":maxdepth: 2", "", "api/index", "```",
             ""]
    source[0] += "\n".join(block)


def _math_inline(self, node):
    self.body.append(self.starttag(node, "span", "", CLASS="math notranslate"))
    self.body.append(self.encode(node.astext()) + "</span>")
    from docutils import nodes

    raise nodes.SkipNode


def _math_block(self, node):
    self.body.append(self.starttag(node, "div", CLASS="math notranslate"))
    self.body.append(self.encode(node.astext()) + "</div>\n")
    from docutils import nodes

    raise nodes.SkipNode


_TYPE_LINE = re.compile(r"^(\s*[*\w][\w, *]* : )(.*)$")
_QUOTED = re.compile(r'(?<![`\w])("[^"`]*"|\'[\w.:+-]*\')(?![`\w])')


def _quote_defaults(app, what, name, obj, options, lines):
    """Our ``name : type`` lines write string defaults in quotes (``default "frame_"``): keep
    them literal (reST would read ``frame_"`` as a link target)."""
    for i, line in enumerate(lines):
        m = _TYPE_LINE.match(line)
        if m:
            lines[i] = m.group(1) + _QUOTED.sub(r"``\1``", m.group(2))


def _route_python_warnings():
    """numpydoc reports some docstring problems (an unknown section) as Python warnings: make
    them Sphinx warnings, so ``-W`` fails the build on them too."""
    from sphinx.util import logging as sphinx_logging

    log = sphinx_logging.getLogger("facemocap_docs")
    previous = warnings.showwarning

    def show(message, category, filename, lineno, file=None, line=None):
        if "numpydoc" in filename or "docscrape" in filename:
            log.warning("%s", message)
        else:
            previous(message, category, filename, lineno, file, line)

    warnings.showwarning = show
    warnings.filterwarnings("always", category=UserWarning, module="numpydoc")


def _remove_notebook_tmp(app, exception):
    import shutil

    if _execute:
        shutil.rmtree(NOTEBOOK_TMP, ignore_errors=True)


def setup(app):
    _route_python_warnings()
    app.connect("build-finished", _remove_notebook_tmp)
    app.connect("autodoc-process-docstring", _quote_defaults, priority=100)
    app.add_html_math_renderer("plain", (_math_inline, None), (_math_block, None))
    app.connect("source-read", _toctrees)
    app.add_config_value("facemocap_guides", GUIDES, "env")

"""Mesh, animation and marker I/O.

Units
-----
The library's unit for marker positions is the **centimetre** (ICT-FaceKit and AnimFace are in
cm). Every marker loader converts the file's units (C3D ``POINT:UNITS``, TRC ``Units``) to cm,
unless ``units=`` asks for ``"mm"`` or ``"m"``. The writers store centimetres by default
(``units="cm"``), so that a float32 take reads back bit for bit; pass ``units="mm"`` for tools that
expect millimetres. Meshes are stored in whatever units their vertices are in (no scaling).

dtypes
------
Loaders return float32 positions unless the user enabled x64 (then float64; a C3D file only
holds float32 values, a text file as many digits as were written). Faces are int32.
Writers never modify their inputs, and every file write is atomic: the data go to a temporary
file in the destination folder, which is flushed, checked (its size; a C3D file's header and
parameters, an npz archive's arrays) and then replaces the destination with ``os.replace``. On
error, KeyboardInterrupt or SIGTERM nothing is left behind and an existing file is unchanged. The destination folder must
exist.

Formats
-------
Meshes: OBJ, OFF, PLY and STL (own readers, so the vertex count and order are exactly the
file's; polygons are fan-triangulated ``(0, 1, 2), (0, 2, 3), ...``; STL stores no shared
vertices: bit-identical corner positions are merged in order of first appearance), GLB/glTF
through trimesh with ``process=False``. Faces that repeat a vertex are refused (STL: dropped).

Markers: C3D (own reader and writer, tested against ezc3d; Intel, DEC and MIPS files, takes
longer than 65,535 frames), TRC (OpenSim / Motion Analysis), CSV (layout in :func:`load_marker_csv`)
and AnimFace-style ``.npz`` (``markers``, ``marker_names``, ``frame_rate``, cm).

Animations (:class:`~facemocap_jax.Animation`): ``.glb``/``.gltf`` (glTF 2.0 morph targets and a
weights animation, ``_gltf.py``), ``.npz`` (linear, or dense ``vertices`` streamed in chunks),
``.csv`` (named coefficients per frame), ``.c3d`` (virtual markers) and OBJ folders, chosen by
suffix in :func:`save_animation`; ``format="livelink"`` writes a Live Link Face CSV of the
ARKit curves instead.

ARKit curves (:class:`~facemocap_jax.Curves`): Live Link Face CSV files (``_livelink.py``),
:func:`load_livelink` and :func:`save_livelink`; curves are not an Animation
(:func:`facemocap_jax.animation_from_curves` drives a databank with them).

Every suffix is one entry of ``_registry.py``: ``ANIMATION_WRITERS``, ``ANIMATION_READERS``,
``MARKER_READERS`` and ``MARKER_WRITERS`` map it to its writer or reader, and
:func:`animation_formats` / :func:`marker_formats` (or the built-in tuples
``ANIMATION_FORMATS``, ``MARKER_FORMATS``, ``MARKER_WRITE_FORMATS``) list them; adding a format is
one writer and one line there (or ``register_animation_writer(suffix, fn)`` at run time).

Files
-----
One format per file, like trimesh's ``exchange/``: ``_mesh.py`` (OBJ, OFF, PLY, GLB, STL),
``_c3d.py``, ``_text.py`` (TRC and CSV), ``_animation.py`` (the animation formats), ``_gltf.py``,
``_markers.py`` (npz takes), ``_registry.py`` (suffix -> reader / writer, and the functions that
choose by suffix) and ``_common.py`` (errors, suffix checks, units, the one npz reader); paths and
atomic writes are in ``facemocap_jax/_files.py``. This module only re-exports.
"""

from __future__ import annotations

from .._files import atomic_write_bytes as atomic_write_bytes
from ._animation import save_obj_sequence as save_obj_sequence
from ._c3d import load_c3d as load_c3d
from ._c3d import save_c3d as save_c3d
from ._common import C3DFormatError as C3DFormatError
from ._common import MarkerFormatError as MarkerFormatError
from ._common import MeshFormatError as MeshFormatError
from ._gltf import to_glb_bytes as to_glb_bytes
from ._livelink import LiveLinkFormatError as LiveLinkFormatError
from ._livelink import load_livelink as load_livelink
from ._livelink import save_livelink as save_livelink
from ._mesh import load_mesh as load_mesh
from ._mesh import save_mesh as save_mesh
from ._registry import ANIMATION_FORMATS as ANIMATION_FORMATS
from ._registry import MARKER_FORMATS as MARKER_FORMATS
from ._registry import MARKER_WRITE_FORMATS as MARKER_WRITE_FORMATS
from ._registry import animation_formats as animation_formats
from ._registry import load_animation as load_animation
from ._registry import load_markers as load_markers
from ._registry import marker_formats as marker_formats
from ._registry import named_animation_formats as named_animation_formats
from ._registry import register_animation_reader as register_animation_reader
from ._registry import register_animation_writer as register_animation_writer
from ._registry import register_marker_reader as register_marker_reader
from ._registry import register_marker_writer as register_marker_writer
from ._registry import save_animation as save_animation
from ._registry import save_markers as save_markers
from ._text import load_marker_csv as load_marker_csv
from ._text import load_trc as load_trc
from ._text import save_marker_csv as save_marker_csv
from ._text import save_trc as save_trc
from ._usd import load_usd as load_usd
from ._usd import save_usd as save_usd

__all__ = [
    "MeshFormatError",
    "MarkerFormatError",
    "C3DFormatError",
    "load_mesh",
    "save_mesh",
    "save_animation",
    "load_animation",
    "save_obj_sequence",
    "load_c3d",
    "save_c3d",
    "load_trc",
    "save_trc",
    "load_marker_csv",
    "save_marker_csv",
    "load_markers",
    "save_markers",
    "save_usd",
    "load_usd",
    "load_livelink",
    "save_livelink",
]
# Also public as fm.io.* (not in __all__ until facemocap_jax/__init__.py re-exports them, which
# tests/test_api.py requires of every name in __all__): to_glb_bytes, ANIMATION_FORMATS,
# MARKER_FORMATS, MARKER_WRITE_FORMATS, animation_formats, marker_formats and the
# register_animation_writer / register_animation_reader / register_marker_reader /
# register_marker_writer functions of ``_registry``, named_animation_formats, and
# LiveLinkFormatError (the ValueError of load_livelink).

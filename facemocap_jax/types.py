"""Core data types: pytrees with array leaves (see docs/ and ../shared/STYLE.md).

``Mesh`` and ``MarkerTake`` validate their arguments when built from concrete values. Under
``jax.jit``/``vmap`` equinox rebuilds them from leaves without calling ``__init__``, so the checks
cost nothing inside traced code.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import equinox as eqx
import jax
import numpy as np
from jaxtyping import Array, Float, Int

from ._checks import check_positive, float_array, index_array

__all__ = ["Mesh", "MarkerTake", "Databank"]


class Mesh(eqx.Module):
    """A triangle mesh.

    Parameters
    ----------
    vertices : (V, 3) float
        Vertex positions (float32 unless x64 is enabled and the input is float64).
    faces : (F, 3) int
        Triangle vertex indices, int32, each in ``[0, V)``. Winding is kept as given.

    Examples
    --------
    >>> import facemocap_jax as fm
    >>> m = fm.Mesh([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 2]])
    >>> m.n_vertices, m.n_faces
    (3, 1)
    """

    vertices: Float[Array, "V 3"]
    faces: Int[Array, "F 3"]

    def __init__(self, vertices, faces):
        if hasattr(faces, "shape") and len(np.shape(faces)) == 2 and np.shape(faces)[1] != 3:
            raise ValueError(
                f"faces must have shape (F, 3) (triangles only), got {tuple(np.shape(faces))}; "
                "triangulate polygons first (e.g. trimesh.Trimesh(..., process=False).faces)")
        v = float_array(vertices, "vertices", (None, 3), what="(V, 3)", finite=True,
                        allow_nan=False)
        if v.shape[0] == 0:
            raise ValueError("vertices must hold at least one vertex, got shape (0, 3)")
        f = index_array(faces, "faces", (None, 3), upper=v.shape[0], what="(F, 3)")
        if f.shape[0] == 0:
            raise ValueError("faces must hold at least one triangle, got shape (0, 3)")
        self.vertices = v
        self.faces = f

    @property
    def n_vertices(self) -> int:
        return int(self.vertices.shape[-2])

    @property
    def n_faces(self) -> int:
        return int(self.faces.shape[-2])

    def with_vertices(self, vertices) -> Mesh:
        """The same topology with new vertex positions (no copy of ``faces``)."""
        return eqx.tree_at(lambda m: m.vertices, self,
                           float_array(vertices, "vertices", self.vertices.shape))

    def to_trimesh(self):
        """A ``trimesh.Trimesh`` with the same vertex order (``process=False``)."""
        import trimesh

        return trimesh.Trimesh(np.asarray(self.vertices, dtype=np.float64),
                               np.asarray(self.faces, dtype=np.int64), process=False)


class MarkerTake(eqx.Module):
    """A motion-capture take: marker positions over time.

    Parameters
    ----------
    positions : (T, M, 3) float
        Marker positions; NaN where a marker is missing in a frame. Units are whatever the
        source used; the I/O functions convert to centimetres (the library's documented unit).
    names : tuple of str, length M
        Unique marker labels, in the order of axis 1.
    rate : float
        Frames per second, > 0.
    """

    positions: Float[Array, "T M 3"]
    names: tuple[str, ...] = eqx.field(static=True)
    rate: float = eqx.field(static=True)

    def __init__(self, positions, names: Sequence[str], rate: float):
        p = float_array(positions, "positions", (None, None, 3), what="(T, M, 3)", finite=True,
                        allow_nan=True)
        if isinstance(names, str):
            raise ValueError(f"names must be a sequence of marker names, got the string {names!r}")
        if not isinstance(names, Iterable):
            raise ValueError(f"names must be a sequence of marker names, got "
                             f"{type(names).__name__}")
        names = tuple(str(n) for n in names)
        if len(names) != p.shape[1]:
            raise ValueError(f"names must have one entry per marker (M={p.shape[1]}), "
                             f"got {len(names)}")
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ValueError(f"names must be unique, got duplicates {dup}")
        self.positions = p
        self.names = names
        self.rate = check_positive(rate, "rate")

    @property
    def n_frames(self) -> int:
        return int(self.positions.shape[0])

    @property
    def n_markers(self) -> int:
        return int(self.positions.shape[1])

    @property
    def valid(self) -> Array:
        """(T, M) bool: True where the marker has a position in that frame."""
        return ~jax.numpy.isnan(self.positions).any(axis=-1)

    def index(self, name: str | Sequence[str]):
        """Column index of one marker name, or a list of indices for several."""
        if not isinstance(name, str):
            return [self.index(n) for n in name]
        try:
            return self.names.index(name)
        except ValueError:
            raise ValueError(f"marker {name!r} is not in this take; it has {list(self.names)}") \
                from None

    def select(self, names: Sequence[str]) -> MarkerTake:
        """A take with only the named markers, in the given order."""
        idx = self.index(list(names))
        return MarkerTake(self.positions[:, np.asarray(idx, dtype=np.int64)], tuple(names),
                          self.rate)

    def frames(self, start: int = 0, stop: int | None = None) -> MarkerTake:
        """A take with frames ``[start, stop)``."""
        return MarkerTake(self.positions[start:stop], self.names, self.rate)



class Databank(eqx.Module):
    """An example databank for surface blending: one neutral face, K examples, M feature points.

    Every example is stored as a *full* shape (same topology as ``neutral``). A blend with weights
    ``w`` (K,) is always evaluated with one formula (see ``facemocap_jax.blend``)::

        blend(w) = neutral + sum_k w_k (examples[k] - neutral)

    which serves both weight conventions: for the paper's whole-face examples the weights are an
    affine/convex combination (``sum w = 1``), and then the formula equals ``sum_k w_k examples[k]``;
    for a bank of delta shapes (ICT's 53 FACS-like shapes) each ``w_k`` lies in ``[0, 1]`` with no
    sum constraint (``constraint="box"``) and ``w = 0`` is the neutral face.

    Parameters
    ----------
    neutral : (V, 3) float
        Neutral face.
    examples : (K, V, 3) float
        Example faces (full shapes, not deltas), K >= 1, same dtype as ``neutral``.
    faces : (F, 3) int
        Triangles shared by the neutral face and every example.
    feature_idx : (M,) int
        Vertex id of each feature point (marker) on the faces, each in ``[0, V)``.
    feature_names : tuple of str, length M
        Marker name of each feature point (e.g. MPEG-4 names ``"2.1"``).
    example_names : tuple of str, length K
        Name of each example.
    """

    neutral: Float[Array, "V 3"]
    examples: Float[Array, "K V 3"]
    faces: Int[Array, "F 3"]
    feature_idx: Int[Array, " M"]
    feature_names: tuple[str, ...] = eqx.field(static=True)
    example_names: tuple[str, ...] = eqx.field(static=True)

    def __init__(self, neutral, examples, faces, feature_idx, feature_names: Sequence[str],
                 example_names: Sequence[str]):
        n = float_array(neutral, "neutral", (None, 3), what="(V, 3)", finite=True,
                        allow_nan=False)
        if n.shape[0] == 0:
            raise ValueError("neutral must hold at least one vertex, got shape (0, 3)")
        if np.ndim(examples) == 3 and np.shape(examples)[0] == 0:
            raise ValueError("examples must hold at least one example (K >= 1), got K = 0")
        e = float_array(examples, "examples", (None, n.shape[0], 3),
                        what=f"(K, V={n.shape[0]}, 3) (the neutral's vertex count)", finite=True,
                        allow_nan=False)
        if e.dtype != n.dtype:
            raise ValueError(f"examples must have the neutral's dtype {n.dtype}, got {e.dtype}")
        f = index_array(faces, "faces", (None, 3), upper=n.shape[0], what="(F, 3)")
        if f.shape[0] == 0:
            raise ValueError("faces must hold at least one triangle, got shape (0, 3)")
        idx = index_array(feature_idx, "feature_idx", (None,), upper=n.shape[0], what="(M,)")
        if idx.shape[0] == 0:
            raise ValueError("feature_idx must hold at least one feature point, got M = 0")
        for label, names, count in (("feature_names", feature_names, idx.shape[0]),
                                    ("example_names", example_names, e.shape[0])):
            if isinstance(names, str):
                raise ValueError(f"{label} must be a sequence of names, got the string {names!r}")
            if not isinstance(names, Iterable):
                raise ValueError(f"{label} must be a sequence of names, got "
                                 f"{type(names).__name__}")
            if len(tuple(names)) != count:
                raise ValueError(f"{label} must have {count} entries, got {len(tuple(names))}")
        self.neutral = n
        self.examples = e
        self.faces = f
        self.feature_idx = idx
        self.feature_names = tuple(str(x) for x in feature_names)
        self.example_names = tuple(str(x) for x in example_names)

    @property
    def n_examples(self) -> int:
        return int(self.examples.shape[-3])

    @property
    def n_vertices(self) -> int:
        return int(self.neutral.shape[-2])

    @property
    def n_features(self) -> int:
        return int(self.feature_idx.shape[-1])

    def example_mesh(self, k: int) -> Mesh:
        """Example ``k`` as a ``Mesh``."""
        return Mesh(self.examples[k], self.faces)

    def neutral_mesh(self) -> Mesh:
        """The neutral face as a ``Mesh``."""
        return Mesh(self.neutral, self.faces)

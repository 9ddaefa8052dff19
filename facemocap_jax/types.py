"""Core data types: pytrees with array leaves (see docs/ and ../shared/STYLE.md).

``Mesh`` and ``MarkerTake`` validate their arguments when built from concrete values. Under
``jax.jit``/``vmap`` equinox rebuilds them from leaves without calling ``__init__``, so the checks
cost nothing inside traced code.

``Animation`` is the one linear result type: ``frames(t) = neutral + coefficients[t] @ basis``.
Every reconstruction the library makes is linear in a small basis (blend deltas ``ex_k -
neutral``; expression cloning is linear in the source displacement at every vertex, so a
performer's motion is the same coefficients on the cloned deltas). A take of any length costs
``T * J`` coefficients, not ``T * V * 3`` vertices; dense frames are made on demand, in fixed-size
chunks (one compilation for every length). A dense animation read from a file has ``J = 0`` and
keeps its frames as per-frame ``offsets`` from the neutral.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Sequence
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from ._batching import DENSE_CHUNK, frame_mesh, iter_chunks
from ._names import names_hint
from ._status import Status
from ._validate import check_positive, float_array, index_array, is_concrete

__all__ = ["Mesh", "MarkerTake", "Databank", "Animation", "Status", "Reconstruction", "CORRECTIVE"]

#: Name prefix of a solver's corrective basis elements (the rest are the databank shapes).
CORRECTIVE = "corrective:"


def _names(names, n: int, label: str, what: str = "names") -> tuple[str, ...]:
    """``n`` unique names as a tuple of str, or a ValueError naming ``label``."""
    if isinstance(names, str):
        raise ValueError(f"{label} must be a sequence of {what}, got the string {names!r}")
    if not isinstance(names, Iterable):
        raise ValueError(f"{label} must be a sequence of {what}, got {type(names).__name__}")
    out = tuple(str(x) for x in names)
    if len(out) != n:
        raise ValueError(f"{label} must have {n} entries, got {len(out)}")
    dup = sorted({x for x in out if out.count(x) > 1})
    if dup:
        raise ValueError(f"{label} must be unique, got duplicates {dup}")
    return out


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
        if p.shape[0] == 0 or p.shape[1] == 0:
            raise ValueError(f"positions must hold at least one frame and one marker, got shape "
                             f"{tuple(p.shape)}")
        names = _names(names, p.shape[1], "names", "marker names")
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
            raise ValueError(f"marker {name!r} is not in this take: "
                             f"{names_hint([name], self.names, what='it')}") \
                from None

    def select(self, names: Sequence[str]) -> MarkerTake:
        """A take with only the named markers, in the given order."""
        idx = np.asarray(self.index(list(names)), dtype=np.int64)
        if is_concrete(self.positions):  # on the host: no gather program per take length
            return MarkerTake(jax.device_put(np.asarray(self.positions)[:, idx]), tuple(names),
                              self.rate)
        return MarkerTake(self.positions[:, idx], tuple(names), self.rate)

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
        feature_names = _names(feature_names, idx.shape[0], "feature_names")
        example_names = _names(example_names, e.shape[0], "example_names")
        if is_concrete(idx):
            ii = np.asarray(idx)
            dup = sorted({int(x) for x in ii if (ii == x).sum() > 1})
            if dup:
                raise ValueError(f"feature_idx must name distinct vertices, got vertices {dup} "
                                 "more than once")
        self.neutral = n
        self.examples = e
        self.faces = f
        self.feature_idx = idx
        self.feature_names = feature_names
        self.example_names = example_names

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


#: Frames per chunk of :meth:`Animation.frames` / :meth:`Animation.iter_frames`: every chunk is
#: padded to this length, so dense output compiles once whatever the take's length.
DEFAULT_CHUNK = DENSE_CHUNK


@jax.jit
def _dense_chunk(offset, neutral, basis, coefficients):
    """(n, J) coefficients -> (n, V, 3) vertices; one GEMM over the flattened basis."""
    del offset  # frames are independent (the _batching kernel contract)
    v = neutral.shape[0]
    j = basis.shape[0]
    if j == 0:
        return jnp.broadcast_to(neutral, (coefficients.shape[0], v, 3))
    flat = coefficients.astype(basis.dtype) @ basis.reshape(j, 3 * v)
    return flat.reshape(-1, v, 3) + neutral[None]


class Animation(eqx.Module):
    """A facial animation ``frames(t) = neutral + coefficients[t] @ basis (+ offsets[t])``.

    Parameters
    ----------
    neutral : (V, 3) float
        Rest shape.
    faces : (F, 3) int
        Triangles.
    basis : (J, V, 3) float
        Displacement basis (blend deltas ``ex_k - neutral``, or their clones on a performer).
    coefficients : (T, J) float
        Per-frame coefficients (blending weights).
    rate : float
        Frames per second.
    basis_names : sequence of str, length J, optional
        Channel names (``"shape_00"``... when omitted).
    valid : (T,) bool, optional
        Frames that were solved (all True when omitted). Invalid frames hold zero coefficients.
    markers : (T, M, 3) float, optional
        The captured marker targets in this animation's space (NaN where missing).
    solved_markers : (T, M, 3) float, optional
        The reconstructed surface at the marker points.
    marker_names : sequence of str, length M, optional
    fitness : (T,) float, optional
        Per-frame RMS marker distance of the solve (units of the animation).
    status : (T,) int32, optional
        Per-frame :class:`Status` code (``Status.ok`` = 0).
    offsets : (T, V, 3) float, optional
        Per-frame dense offsets added to the linear part (dense animations read from files).
    head_rotation : (T, 3, 3) float, optional
        The head's rotation at each frame relative to the calibration's reference (neutral)
        pose, in this animation's axes (the databank's: for ICT x = the performer's left, y up,
        z out of the face): a point ``p`` of the rigid head, relative to the head's centre, at the
        reference pose is at ``head_rotation[t] @ p``. The frames themselves are stabilized
        (head motion removed); this is what was removed. The identity for invalid frames.
    units : str
        Length unit of the positions (``"cm"``, the library's unit).
    """

    neutral: Float[Array, "V 3"]
    faces: Int[Array, "F 3"]
    basis: Float[Array, "J V 3"]
    coefficients: Float[Array, "T J"]
    valid: Bool[Array, " T"]
    markers: Float[Array, "T M 3"] | None
    solved_markers: Float[Array, "T M 3"] | None
    fitness: Float[Array, " T"] | None
    status: Int[Array, " T"] | None
    offsets: Float[Array, "T V 3"] | None
    head_rotation: Float[Array, "T 3 3"] | None
    rate: float = eqx.field(static=True)
    basis_names: tuple[str, ...] = eqx.field(static=True)
    marker_names: tuple[str, ...] = eqx.field(static=True)
    units: str = eqx.field(static=True)

    def __init__(self, neutral, faces, basis, coefficients, rate, *, basis_names=None,
                 valid=None, markers=None, solved_markers=None, marker_names=None,
                 fitness=None, status=None, offsets=None, head_rotation=None,
                 units: str = "cm"):
        n = float_array(neutral, "neutral", (None, 3), what="(V, 3)", finite=True,
                        allow_nan=False)
        v = n.shape[0]
        if v == 0:
            raise ValueError("neutral must hold at least one vertex, got shape (0, 3)")
        f = index_array(faces, "faces", (None, 3), upper=v, what="(F, 3)")
        b = float_array(basis, "basis", (None, v, 3), what=f"(J, {v}, 3)", finite=True,
                        allow_nan=False)
        j = b.shape[0]
        c = float_array(coefficients, "coefficients", (None, j), what=f"(T, {j})",
                        finite=True, allow_nan=False)
        t = c.shape[0]
        if t == 0:
            raise ValueError("coefficients must hold at least one frame, got shape (0, J)")
        self.neutral = n
        self.faces = f
        self.basis = b.astype(n.dtype)
        self.coefficients = c
        self.rate = check_positive(rate, "rate")
        self.basis_names = (tuple(f"shape_{i:02d}" for i in range(j)) if basis_names is None
                            else _names(basis_names, j, "basis_names"))
        if valid is None:
            self.valid = jnp.ones((t,), bool)
        else:
            ok = jnp.asarray(valid)
            if ok.shape != (t,) or ok.dtype != bool:
                raise ValueError(f"valid must be a bool array of shape ({t},), got {ok.dtype} "
                                 f"{tuple(ok.shape)}")
            self.valid = ok
        mk = None if markers is None else float_array(markers, "markers", (t, None, 3),
                                                       what=f"({t}, M, 3)")
        sm = None if solved_markers is None else float_array(
            solved_markers, "solved_markers", (t, None, 3), what=f"({t}, M, 3)")
        m = next((x.shape[1] for x in (mk, sm) if x is not None), 0)
        for x, name in ((mk, "markers"), (sm, "solved_markers")):
            if x is not None and x.shape[1] != m:
                raise ValueError(f"{name} must have shape ({t}, {m}, 3), got {tuple(x.shape)}")
        self.markers, self.solved_markers = mk, sm
        if marker_names is None:
            self.marker_names = tuple(f"m{i:02d}" for i in range(m))
        else:
            self.marker_names = _names(marker_names, m, "marker_names")
        self.fitness = None if fitness is None else float_array(fitness, "fitness", (t,))
        if status is None:
            self.status = None
        else:
            s = np.asarray(status)
            if s.shape != (t,) or not np.issubdtype(s.dtype, np.integer):
                raise ValueError(f"status must be an int array of shape ({t},), got "
                                 f"{s.dtype} {s.shape}")
            self.status = jnp.asarray(s, jnp.int32)
        self.offsets = None if offsets is None else float_array(
            offsets, "offsets", (t, v, 3), what=f"({t}, {v}, 3)", finite=True, allow_nan=False)
        self.head_rotation = None if head_rotation is None else float_array(
            head_rotation, "head_rotation", (t, 3, 3), what=f"({t}, 3, 3)", finite=True,
            allow_nan=False)
        if not isinstance(units, str) or units not in ("mm", "cm", "m"):
            raise ValueError(f"units must be one of 'mm', 'cm', 'm', got {units!r}")
        self.units = units

    # -- sizes ------------------------------------------------------------------------------

    @property
    def n_frames(self) -> int:
        return int(self.coefficients.shape[0])

    @property
    def n_vertices(self) -> int:
        return int(self.neutral.shape[0])

    @property
    def n_basis(self) -> int:
        return int(self.basis.shape[0])

    @property
    def duration(self) -> float:
        """Seconds from the first to the last frame."""
        return (self.n_frames - 1) / self.rate

    # -- dense frames on demand ---------------------------------------------------------------

    def _range(self, start, stop) -> tuple[int, int]:
        t = self.n_frames
        start = 0 if start is None else int(start)
        stop = t if stop is None else int(stop)
        if start < 0:
            start += t
        if stop < 0:
            stop += t
        if not 0 <= start <= stop <= t:
            raise ValueError(f"frame range must satisfy 0 <= start <= stop <= {t}, got "
                             f"start={start}, stop={stop}")
        return start, stop

    def iter_frames(self, start=None, stop=None, *, chunk_size: int = DEFAULT_CHUNK, devices=None,
                    mesh=None) -> Iterator[tuple[int, np.ndarray]]:
        """Dense vertices in chunks: yields ``(first_frame, (n, V, 3) numpy array)``.

        Every chunk is computed at the fixed length ``chunk_size`` (the last one padded), so one
        compilation serves any take; memory is bounded by one chunk. ``devices`` (a count of
        local devices or a sequence of devices) or ``mesh`` (a 1-D ``jax.sharding.Mesh``) shard
        the frames of each step over several devices (``chunk_size`` frames per device), the
        basis replicated; see docs/scaling.md.
        """
        chunk = check_positive(chunk_size, "chunk_size", integer=True)
        start, stop = self._range(start, stop)
        m = frame_mesh(devices, mesh)
        if m is None and self._on_cpu():
            yield from self._host_chunks(start, stop, chunk)
            return
        coeff = np.asarray(self.coefficients)[start:stop]
        for a, b, out in iter_chunks(_dense_chunk, (self.neutral, self.basis), (coeff,), fill=0,
                                     chunk=chunk, fixed=True, mesh=m):
            if self.offsets is not None:
                out = out + np.asarray(self.offsets)[start + a: start + b]
            yield start + a, out

    def frames(self, start=None, stop=None, *, chunk_size: int = DEFAULT_CHUNK, devices=None,
               mesh=None) -> np.ndarray:
        """Dense vertices of frames ``[start, stop)``, (n, V, 3), computed chunk by chunk
        (``devices`` / ``mesh`` as in :meth:`iter_frames`)."""
        start, stop = self._range(start, stop)
        out = np.empty((stop - start, self.n_vertices, 3), np.dtype(self.neutral.dtype))
        if frame_mesh(devices, mesh) is None and self._on_cpu():  # straight into the output
            chunk = check_positive(chunk_size, "chunk_size", integer=True)
            for _ in self._host_chunks(start, stop, chunk, out):
                pass
            return out
        for a, block in self.iter_frames(start, stop, chunk_size=chunk_size, devices=devices,
                                         mesh=mesh):
            out[a - start: a - start + block.shape[0]] = block
        return out

    def _on_cpu(self) -> bool:
        """Basis and neutral live on the host's CPU device (the dense product then runs in the
        host BLAS straight into the output: no device buffer per chunk, no copy out)."""
        return all(isinstance(x, jax.Array) and x.is_fully_addressable
                   and all(d.platform == "cpu" for d in x.devices())
                   for x in (self.neutral, self.basis, self.coefficients))

    def _host_chunks(self, start: int, stop: int, chunk: int, out: np.ndarray | None = None
                     ) -> Iterator[tuple[int, np.ndarray]]:
        """Frames ``[start, stop)`` on the host, ``chunk`` at a time: ``(first frame, block)``.

        One GEMM of ``[w, 1]`` with the stacked ``[basis; neutral]`` (J + 1, 3V) gives
        ``neutral + w @ basis`` in one pass, written into a new block or, with ``out``
        ((stop - start, V, 3)), into its rows.
        """
        j, v = self.n_basis, self.n_vertices
        dt = np.dtype(self.neutral.dtype)
        stacked = np.empty((j + 1, 3 * v), dt)
        stacked[:j] = np.asarray(self.basis).reshape(j, 3 * v)
        stacked[j] = np.asarray(self.neutral).reshape(-1)
        coeff = np.asarray(self.coefficients)
        for a in range(start, stop, chunk):
            b = min(a + chunk, stop)
            block = (np.empty((b - a, v, 3), dt) if out is None
                     else out[a - start: b - start])
            w = np.empty((b - a, j + 1), dt)
            w[:, :j] = coeff[a:b]
            w[:, j] = 1
            np.matmul(w, stacked, out=block.reshape(b - a, -1))
            if self.offsets is not None:
                block += np.asarray(self.offsets)[a:b]
            yield a, block

    def frame(self, t: int) -> np.ndarray:
        """Dense vertices of one frame, (V, 3)."""
        t = int(t) + (self.n_frames if int(t) < 0 else 0)
        if not 0 <= t < self.n_frames:
            raise ValueError(f"t must be in [0, {self.n_frames}), got {t}")
        return self.frames(t, t + 1)[0]

    @property
    def vertices(self) -> np.ndarray:
        """All dense frames, (T, V, 3). Materialises ``T * V * 3`` floats: prefer
        :meth:`iter_frames` for long takes."""
        return self.frames()

    # -- construction helpers ---------------------------------------------------------------

    @classmethod
    def from_frames(cls, frames, faces, rate, *, valid=None, **kwargs) -> Animation:
        """A dense animation: ``neutral`` is the first valid frame, ``offsets`` the rest."""
        fr = float_array(frames, "frames", (None, None, 3), what="(T, V, 3)")
        if fr.shape[0] == 0 or fr.shape[1] == 0:
            raise ValueError(f"frames must have shape (T, V, 3) with T, V >= 1, got "
                             f"{tuple(fr.shape)}")
        ok = (np.ones(fr.shape[0], bool) if valid is None else np.asarray(valid))
        if ok.shape != (fr.shape[0],) or ok.dtype != bool:
            raise ValueError(f"valid must be a bool array of shape ({fr.shape[0]},), got "
                             f"{ok.dtype} {ok.shape}")
        good = np.flatnonzero(ok)
        neutral = fr[int(good[0]) if good.size else 0]
        neutral = jnp.where(jnp.isfinite(neutral), neutral, 0.0).astype(fr.dtype)
        off = jnp.where(jnp.asarray(ok)[:, None, None], fr - neutral[None], 0.0)
        off = jnp.where(jnp.isfinite(off), off, 0.0).astype(fr.dtype)
        v = fr.shape[1]
        return cls(neutral, faces, jnp.zeros((0, v, 3), fr.dtype),
                   jnp.zeros((fr.shape[0], 0), fr.dtype), rate, valid=jnp.asarray(ok),
                   offsets=off, **kwargs)

    def with_basis(self, neutral, basis, *, faces=None) -> Animation:
        """The same coefficients and diagnostics on another neutral/basis (e.g. the performer's
        cloned basis). Markers are dropped: they live in the source's space."""
        b = float_array(basis, "basis", (self.n_basis, None, 3),
                        what=f"({self.n_basis}, V, 3)")
        return Animation(neutral, self.faces if faces is None else faces, b, self.coefficients,
                         self.rate, basis_names=self.basis_names, valid=self.valid,
                         fitness=self.fitness, status=self.status,
                         head_rotation=self.head_rotation, units=self.units)

    def slice(self, start=None, stop=None) -> Animation:
        """Frames ``[start, stop)`` as a new Animation (the basis is shared)."""
        a, b = self._range(start, stop)
        if a == b:
            raise ValueError(f"slice must hold at least one frame, got [{a}, {b})")
        cut = lambda x: None if x is None else x[a:b]  # noqa: E731
        return Animation(self.neutral, self.faces, self.basis, self.coefficients[a:b], self.rate,
                         basis_names=self.basis_names, valid=self.valid[a:b],
                         markers=cut(self.markers), solved_markers=cut(self.solved_markers),
                         marker_names=self.marker_names if self.markers is not None
                         or self.solved_markers is not None else None,
                         fitness=cut(self.fitness), status=cut(self.status),
                         offsets=cut(self.offsets), head_rotation=cut(self.head_rotation),
                         units=self.units)

    def shapes_only(self) -> Animation:
        """The databank shapes alone: the basis elements whose names do not start with
        ``corrective:`` (a solver's corrective layer, e.g. the hybrid's feature-point
        fields), with their coefficients unchanged: a pure rig animation."""
        keep = [i for i, n in enumerate(self.basis_names) if not n.startswith(CORRECTIVE)]
        if len(keep) == self.n_basis:
            return self
        idx = np.asarray(keep, np.int64)
        return Animation(self.neutral, self.faces, self.basis[idx], self.coefficients[:, idx],
                         self.rate, basis_names=[self.basis_names[i] for i in keep],
                         valid=self.valid, markers=self.markers, marker_names=self.marker_names
                         if self.markers is not None else None, status=self.status,
                         offsets=self.offsets, head_rotation=self.head_rotation,
                         units=self.units)

    def to_arkit(self):
        """The ARKit curves of the shape weights: :func:`facemocap_jax.arkit.to_arkit`
        (``Curves`` of shape (T, 52); the corrective layer is ignored)."""
        from .arkit import to_arkit

        return to_arkit(self)

    @property
    def corrective_names(self) -> tuple[str, ...]:
        """Names of the corrective layer's basis elements (``corrective:...``)."""
        return tuple(n for n in self.basis_names if n.startswith(CORRECTIVE))


def _check_animation(anim, name: str = "anim") -> Animation:
    if not isinstance(anim, Animation):
        raise ValueError(f"{name} must be a facemocap_jax.Animation, got {type(anim).__name__}")
    return anim


class Reconstruction(NamedTuple):
    """Result of :func:`~facemocap_jax.reconstruct`: the animation(s) in linear form plus the
    solve's record.

    Attributes
    ----------
    animation : Animation
        The motion on the databank face: ``neutral``, ``basis`` = the databank shapes' deltas
        (``examples - neutral``) then the solver's corrective layer (``corrective:...``, e.g.
        the hybrid's feature-point fields); ``coefficients`` = the shapes' own
        weights (never scaled), then the corrective coefficients; ``markers`` = the targets and
        ``solved_markers`` = the surface at the feature points (databank space), ``fitness``,
        ``status`` and ``valid`` per frame. ``animation.shapes_only()``: the shapes alone.
    performer : Animation or None
        The same coefficients on the calibration's basis cloned onto the performer.
    fitness : (T,) float
        Feature-point RMS distance of the surface to the targets (databank units).
    valid : (T,) bool
        Frame was normalized (>= 3 rigid markers) and solved (enough face markers).
    targets : (T, M, 3) float
        Feature-point targets in databank space (NaN where a marker is missing).
    scale : float
        The scale ``S`` (databank units per mocap unit).
    rotation : (3, 3) float
        Rotation of the take's stabilized frame onto the databank's frame.
    reference_frame : int
        The calibration take's frame used as the neutral.
    rigid_residual : (T,) float
        RMS of the rigid markers after stabilization (mocap units).
    normalize_status : (T,) int32
        :func:`~facemocap_jax.normalize_markers`' per-frame :class:`Status`.
    timings : dict
        Seconds spent per stage (``targets``: normalization, and with a databank the whole
        calibration; ``solve``).
    implausible_samples : int
        Marker samples treated as missing because they were implausibly far from the take.
    calibration : Calibration or None
        The calibration the take was solved with (made from the take itself when
        :func:`~facemocap_jax.reconstruct` was given a databank): reuse it for the next take.
    warnings : tuple of str
        What looked wrong with the take and was warned about (a marker extent unlike the
        calibration's, a median residual far above the calibration take's); also the
        report's ``warnings``.

    ``frames``, ``performer_frames`` (dense, materialised on access: prefer
    ``animation.iter_frames`` for long takes) and ``weights`` are kept as properties.
    """

    animation: Animation
    performer: Animation | None
    fitness: jax.Array
    valid: jax.Array
    targets: jax.Array
    scale: float
    rotation: jax.Array
    reference_frame: int
    rigid_residual: jax.Array
    normalize_status: jax.Array
    timings: dict
    implausible_samples: int = 0
    calibration: object = None
    warnings: tuple = ()

    @property
    def weights(self) -> jax.Array:
        """(T, J) coefficients of ``animation.basis``: the K shape weights first."""
        return self.animation.coefficients

    @property
    def frames(self) -> np.ndarray:
        """(T, V, 3) dense blended faces in databank space (computed in chunks)."""
        return self.animation.frames()

    @property
    def performer_frames(self) -> np.ndarray | None:
        """(T, V', 3) dense performer faces, or None."""
        return None if self.performer is None else self.performer.frames()

    def report(self) -> dict:
        """Per-take diagnostics as a JSON-ready dict (see :func:`take_report`)."""
        from .report import take_report

        return take_report(self)

"""What a USD file may declare, checked before its stage is composed (:func:`~facemocap_jax.load_usd`).

USD composes a stage from a layer stack and its arcs (sublayers, references, payloads,
inherits, specializes, variants, value clips), and one small file can declare a composition
that costs exponential time and memory (prims that reference prims that reference ... twice
each). Before ``Usd.Stage.Open`` the reader therefore opens every layer with ``Sdf`` alone (a
parse, no composition) and walks their prim specs:

* every asset a layer names (sublayers, references, payloads, value clips) must resolve inside
  the root file's folder (or a folder below it), as a ``.gltf``'s ``.bin`` must lie beside it,
  unless the caller allows it (``allow_external=True``);
* at most :data:`MAX_LAYERS` layers, arcs nested at most :data:`MAX_DEPTH` deep, no cycle;
* the composed prims, counted over the arcs (each reference counts its target's whole
  subtree, every variant counts; an upper bound of what ``Usd`` composes), at most
  :data:`MAX_PRIMS`.

A parse error is reported with the parser's own words: the file, line and column.
"""

from __future__ import annotations

import os
import re
import struct
from pathlib import Path

from ._common import MeshFormatError, _decode

__all__ = ["MAX_LAYERS", "MAX_DEPTH", "MAX_PRIMS"]

#: Layers (files) a stage may be composed of.
MAX_LAYERS = 256
#: Composition arcs and namespace levels nested in one another.
MAX_DEPTH = 200
#: Prims the composed stage may hold (counted over the arcs, before composing).
MAX_PRIMS = 250_000

_TF = re.compile(r"Error in '[^']*' at line \d+ in file \S+ : '(.*?)'\s*(?=Error in '|$)", re.S)
_NOT_UTF8 = "its message quotes bytes that are not UTF-8"
_PXR_NS = re.compile(r"pxrInternal_v\d+_\d+(?:_\d+)?__pxrReserved__::")


def tf_message(err: BaseException) -> str:
    """The messages of a ``Tf.ErrorException`` without the C++ location around them (a parse
    error reads ``'<file>:<line>:<column>: <what>'``)."""
    try:
        text = str(err)
    except UnicodeError:  # Tf quotes the file's bytes, and they are not UTF-8
        return _NOT_UTF8
    found = [m.strip() for m in _TF.findall(text)] or [text.strip()]
    return _PXR_NS.sub("", "; ".join(f for f in found if f))[:1000] or type(err).__name__


def _error(p: Path, msg: str) -> MeshFormatError:
    return MeshFormatError(f"{str(p)!r}: {msg}")


def _inside(real: str, folder: str) -> bool:
    """Whether the real path ``real`` is ``folder`` or lies below it."""
    return real == folder or real.startswith(folder.rstrip(os.sep) + os.sep)


class _Scan:
    def __init__(self, p: Path, allow_external: bool, Sdf):
        self.p, self.allow, self.Sdf = p, allow_external, Sdf
        self.folder = os.path.realpath(p.parent)
        self.layers: dict[str, object] = {}  # real path -> Sdf.Layer (None: no such file)
        self.owner: dict[str, object] = {}  # layer identifier -> the root of its layer stack
        self.memo: dict[tuple[str, str], int] = {}
        self.busy: set[tuple[str, str]] = set()

    # layers -----------------------------------------------------------------------------------

    def where(self, layer, asset: str, what: str) -> str | None:
        """The real path an asset path of ``layer`` names, refused outside the folder (unless
        allowed); None for a URI the caller allowed."""
        if re.match(r"^[A-Za-z][A-Za-z0-9+.-]+:", asset):  # a URI scheme (C:\\ has one letter)
            if not self.allow:
                raise _error(self.p, f"{layer.identifier!r} names {what} {asset!r}, not a file "
                             "in its folder; pass allow_external=True to compose it")
            return None
        real = os.path.realpath(layer.ComputeAbsolutePath(asset))
        if not _inside(real, self.folder) and not self.allow:
            raise _error(self.p, f"{layer.identifier!r} names {what} {asset!r} ({real!r}), "
                         f"outside the file's folder {self.folder!r}; pass allow_external=True "
                         "to compose files from other folders")
        return real

    def open(self, real: str):
        """The layer of the file ``real`` (opened once, reloaded when it was open before: a
        file replaced since), or None when there is no such file (USD skips it, warning)."""
        if real in self.layers:
            return self.layers[real]
        if not os.path.isfile(real):
            self.layers[real] = None
            return None
        if len(self.layers) >= MAX_LAYERS:
            raise _error(self.p, f"the stage is composed of more than {MAX_LAYERS} layers")
        check_crate(Path(real), self.p)
        try:
            layer = self.Sdf.Layer.Find(real)
            if layer is not None:
                layer.Reload(True)
            else:
                layer = self.Sdf.Layer.FindOrOpen(real)
        except Exception as err:  # noqa: BLE001 - Tf errors of a broken file
            why = tf_message(err)
            if why == _NOT_UTF8:  # name the byte, as the text readers do
                _decode(Path(real).read_bytes(), Path(real), MeshFormatError)
            raise _error(self.p, f"not a readable USD file ({why})") from None
        if layer is None:
            raise _error(self.p, f"not a readable USD file ({real!r} does not open as a layer)")
        self.layers[real] = layer
        return layer

    def asset(self, layer, asset: str, what: str):
        real = self.where(layer, asset, what)
        return None if real is None else self.open(real)

    def stack(self, layer, depth: int) -> list:
        """``layer`` and its sublayers, recursively (the layer stack it roots)."""
        out, todo = [], [(layer, depth)]
        while todo:
            lay, d = todo.pop()
            if d > MAX_DEPTH:
                raise _error(self.p, f"sublayers nest more than {MAX_DEPTH} deep")
            if any(lay is o for o in out):
                continue
            out.append(lay)
            self.owner.setdefault(lay.identifier, layer)
            for sub in reversed(list(lay.subLayerPaths)):
                child = self.asset(lay, sub, "the sublayer")
                if child is not None:
                    todo.append((child, d + 1))
        return out

    # prims ------------------------------------------------------------------------------------

    def spec(self, layer, path, depth: int) -> int:
        """Prims composed from the spec at ``path`` of ``layer``: itself, its children and
        variants, and the targets of its arcs (memoized; deep nesting and cycles refused)."""
        spec = layer.GetPrimAtPath(path)
        if spec is None:
            return 0
        key = (layer.identifier, str(path))
        if key in self.memo:
            return self.memo[key]
        self.deep(layer, path, depth)
        if key in self.busy:
            raise _error(self.p, f"{str(path)!r} of {layer.identifier!r} is composed from itself "
                         "(a cycle of composition arcs)")
        self.busy.add(key)
        n = 1 + sum(self.spec(layer, c.path, depth + 1) for c in spec.nameChildren)
        for vset in spec.variantSets:
            for variant in vset.variants.values():
                n += self.spec(layer, variant.primSpec.path, depth + 1)
        for target, at in self.arcs(layer, spec):
            n += self.composed(target, at, depth + 1)
            if n > MAX_PRIMS:
                break
        if spec.HasInfo("clips"):
            self.clips(layer, spec.GetInfo("clips"))
        self.busy.discard(key)
        return self.store(key, n, layer, path)

    def deep(self, layer, path, depth: int) -> None:
        """More than :data:`MAX_DEPTH` nested prims and arcs at ``path`` is an error."""
        if depth > MAX_DEPTH:
            raise _error(self.p, f"prims and composition arcs nest more than {MAX_DEPTH} deep "
                         f"(at {str(path)!r} of {layer.identifier!r})")

    def store(self, key, n: int, layer, path) -> int:
        """``n`` memoized under ``key``; more than :data:`MAX_PRIMS` is an error."""
        self.memo[key] = n
        if n > MAX_PRIMS:
            raise _error(self.p, f"its composition arcs declare more than {MAX_PRIMS} prims (at "
                         f"{str(path)!r} of {layer.identifier!r}: nested references?)")
        return n

    def arcs(self, layer, spec) -> list:
        """(layer stack root, prim path) of each reference, payload, inherit and specialize of
        ``spec`` (internal ones in the layer stack of ``layer``)."""
        home = self.owner.get(layer.identifier, layer)
        out = []
        for kind, items in (("a reference", spec.referenceList), ("a payload", spec.payloadList)):
            for arc in _items(items):
                target = self.asset(layer, arc.assetPath, kind) if arc.assetPath else home
                if target is None:
                    continue
                at = arc.primPath if not arc.primPath.isEmpty else (
                    self.Sdf.Path("/" + target.defaultPrim) if target.defaultPrim else None)
                if at is not None and at.IsPrimPath():
                    out.append((target, at))
        for items in (spec.inheritPathList, spec.specializesList):
            out.extend((home, at) for at in _items(items) if at.IsPrimPath())
        return out

    def composed(self, layer, path, depth: int) -> int:
        """Composed prims under ``path`` in the layer stack ``layer`` roots (an upper bound),
        plus what the arcs of its ancestors bring under it (a reference to ``/B/C`` composes
        ``C`` from under every target of ``/B``'s arcs too)."""
        key = ("*", layer.identifier, str(path))
        if key in self.memo:
            return self.memo[key]
        self.deep(layer, path, depth)
        layers = self.stack(layer, depth)  # walked once, for the path and each ancestor
        n = sum(self.spec(lay, path, depth) for lay in layers)
        anc = path.GetParentPath()
        while anc.IsPrimPath() and n <= MAX_PRIMS:
            rel = path.MakeRelativePath(anc)
            for lay in layers:
                spec = lay.GetPrimAtPath(anc)
                for target, at in (self.arcs(lay, spec) if spec is not None else []):
                    n += self.composed(target, at.AppendPath(rel), depth + 1)
            anc = anc.GetParentPath()
        return self.store(key, n, layer, path)

    def clips(self, layer, clips) -> None:
        """Value clips are opened by USD when their values are read: their files are only
        checked against the folder."""
        for clip in (clips or {}).values():
            if not hasattr(clip, "get"):
                continue
            paths = list(clip.get("assetPaths") or [])
            if clip.get("manifestAssetPath") is not None:
                paths.append(clip["manifestAssetPath"])
            if clip.get("templateAssetPath"):
                paths.append(clip["templateAssetPath"])
            for a in paths:
                a = str(getattr(a, "path", a))
                if a:
                    self.where(layer, a, "a value clip")


_CRATE_MAGIC = b"PXR-USDC"


def check_crate(path: Path, p: Path) -> None:
    """A crate (binary USD) file's bootstrap and table of contents, checked before USD reads it:
    the table lies inside the file and every section starts and ends inside it. USD sizes its
    section table from the count it finds at the table's offset and allocates before it checks
    (30 bytes deleted ahead of the table made it read a count of 35.7 million: 1.1 GB). Other
    files (text USD) pass unchecked."""
    size = path.stat().st_size
    with open(path, "rb") as f:
        head = f.read(24)
        if head[:8] != _CRATE_MAGIC:
            return
        if len(head) < 24:
            raise _error(p, f"{str(path)!r} is a truncated USD crate ({size} bytes)")
        toc = struct.unpack("<q", head[16:24])[0]
        if not 24 <= toc <= size - 8:
            raise _error(p, f"{str(path)!r} is a damaged USD crate: its table of contents at "
                         f"byte {toc} is not inside the file ({size} bytes)")
        f.seek(toc)
        n = struct.unpack("<Q", f.read(8))[0]
        if n > (size - toc - 8) // 32:
            raise _error(p, f"{str(path)!r} is a damaged USD crate: its table of contents "
                         f"declares {n} sections, the {size - toc - 8} bytes after it hold at "
                         f"most {(size - toc - 8) // 32}")
        table = f.read(32 * n)
    for i in range(n):
        name = table[32 * i:32 * i + 16].split(b"\0", 1)[0].decode("latin-1")
        start, length = struct.unpack("<qq", table[32 * i + 16:32 * i + 32])
        if start < 0 or length < 0 or start + length > size:
            raise _error(p, f"{str(path)!r} is a damaged USD crate: section {name!r} "
                         f"(bytes {start} to {start + length}) is not inside the file "
                         f"({size} bytes)")


def _items(list_op) -> list:
    out = []
    for name in ("explicitItems", "addedItems", "prependedItems", "appendedItems",
                 "orderedItems"):
        out.extend(getattr(list_op, name, []) or [])
    return out


def scan_layers(p: Path, allow_external: bool, Sdf):
    """The root layer of ``p`` and the bytes of all the stage's layers, after checking every
    layer of the stage (module notes)."""
    scan = _Scan(p, allow_external, Sdf)
    root = scan.open(os.path.realpath(p))
    if root is None:
        raise _error(p, "not a readable USD file")
    total = 0
    for lay in scan.stack(root, 0):
        for child in lay.rootPrims:
            total += scan.spec(lay, child.path, 1)
            if total > MAX_PRIMS:
                raise _error(p, f"its composition arcs declare more than {MAX_PRIMS} prims")
    return root, sum(os.path.getsize(k) for k, v in scan.layers.items() if v is not None)


def check_used_layers(stage, p: Path, allow_external: bool) -> None:
    """After composing: every layer the stage used lies in the folder (a second line of defence
    behind :func:`scan_layers`, should the resolver find a file the scan did not)."""
    if allow_external:
        return
    folder = os.path.realpath(p.parent)
    for layer in stage.GetUsedLayers():
        real = os.path.realpath(layer.realPath) if layer.realPath else None
        if real and not _inside(real, folder):
            raise _error(p, f"the composed stage uses {real!r}, outside the file's folder "
                         f"{folder!r}; pass allow_external=True to compose files from other "
                         "folders")

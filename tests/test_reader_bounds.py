"""Hostile files for the readers (issue 30): Live Link CSV numbers, timecodes, digits, long and
blank lines, bad UTF-8 in every text reader; the glTF mesh path with the animation path's
checks; USD stages that declare more than they hold, that reach outside their folder, or that do
not parse. Every file is generated here and small; a bomb is asserted refused by its message,
before the allocation."""

from __future__ import annotations

import re

import numpy as np
import pytest
from conftest import assert_close

import facemocap_jax as fm
from facemocap_jax import arkit
from facemocap_jax.io import LiveLinkFormatError

HEADER = "Timecode,BlendShapeCount," + ",".join(arkit.LIVELINK_CSV_COLUMNS) + "\n"


def _row(tc: str, value: str = "0.1000000000", count: str = "61") -> str:
    return f"{tc},{count}," + ",".join([value] + ["0.2000000000"] * 60) + "\n"


def _livelink(tmp_path, *rows: str, name="t.csv"):
    p = tmp_path / name
    p.write_bytes((HEADER + "".join(rows)).encode("utf-8"))
    return p


# ----------------------------------------------------------------------------------------------
# Live Link CSV


def test_livelink_value_beyond_float32_is_refused(tmp_path):
    p = _livelink(tmp_path, _row("00:00:00:00.000"), _row("00:00:00:02.000", "1e300"))
    with pytest.raises(LiveLinkFormatError, match=r"line 3, column 3 \(EyeBlinkLeft\): '1e300' "
                                                  r"is beyond the float32 range"):
        fm.load_livelink(p)
    ok = _livelink(tmp_path, _row("00:00:00:00.000", "3.4e38"), _row("00:00:00:02.000"))
    assert fm.load_livelink(ok).values[0, 0] == np.float32(3.4e38)


def test_livelink_backward_jump_is_not_read_as_midnight(tmp_path):
    # 18:00 -> 01:00 goes back 17 h: not a day wrap (crossing midnight would take 7 h)
    p = _livelink(tmp_path, _row("18:00:00:00.000"), _row("18:00:00:02.000"),
                  _row("01:00:00:00.000"))
    with pytest.raises(LiveLinkFormatError, match=r"line 4: the timecode does not increase.*"
                                                  r"goes back 61200 s.*at most 60 minutes"):
        fm.load_livelink(p)
    # a real wrap, 23:59:59 -> 00:00:00, still reads on
    wrap = _livelink(tmp_path, _row("23:59:59:56.000"), _row("23:59:59:58.000"),
                     _row("00:00:00:00.000"), _row("00:00:00:02.000"))
    c = fm.load_livelink(wrap)
    # differences of seconds near 86,400: float64 keeps ~1e-11 of them
    assert_close(np.diff(fm.io._livelink.timecode_seconds(c.timecodes)), np.full(3, 1 / 30),
                 rtol=1e-9)
    assert c.rate == 30.0
    # and a jump back of a few hours in the day is an error too
    with pytest.raises(ValueError, match="goes back 7200 s"):
        fm.io._livelink.timecode_seconds(["12:00:00:00.000", "10:00:00:00.000"])


@pytest.mark.parametrize("where", ["timecode", "value", "count", "superscript"])
def test_livelink_non_ascii_digits_are_refused(tmp_path, where):
    arabic = str.maketrans("0123456789", "\u0660\u0661\u0662\u0663\u0664\u0665\u0666\u0667"
                                         "\u0668\u0669")
    rows = [_row("00:00:00:00.000"), _row("00:00:00:02.000")]
    if where == "timecode":
        rows[1] = _row("00:00:00:02.000".translate(arabic))
        msg = r"line 3: the timecode .* is not HH:MM:SS:FF"
    elif where == "value":
        rows[1] = _row("00:00:00:02.000", "0.5".translate(arabic))
        msg = r"line 3, column 3 \(EyeBlinkLeft\): .* is not a number \(ASCII digits"
    elif where == "count":
        rows[1] = _row("00:00:00:02.000", count="61".translate(arabic))
        msg = r"line 3 \(data row 2\): BlendShapeCount is .*, expected 61"
    else:  # '²'.isdigit() is True and int('²') a bare ValueError
        rows[1] = _row("00:00:00:02.000", count="\u00b2")
        msg = r"line 3 \(data row 2\): BlendShapeCount is '\u00b2', expected 61"
    with pytest.raises(LiveLinkFormatError, match=msg):
        fm.load_livelink(_livelink(tmp_path, *rows))


def test_livelink_underscored_number_is_refused(tmp_path):
    p = _livelink(tmp_path, _row("00:00:00:00.000"), _row("00:00:00:02.000", "1_0"))
    with pytest.raises(LiveLinkFormatError, match=r"line 3, column 3 .*'1_0' is not a number"):
        fm.load_livelink(p)


def test_livelink_long_line_is_refused_before_it_is_read_whole(tmp_path, monkeypatch):
    import facemocap_jax.io._common as common

    sizes = []
    monkeypatch.setattr(common, "_decode", lambda raw, *a, **k: (sizes.append(len(raw)),
                                                                 raw.decode())[1])
    p = tmp_path / "long.csv"
    p.write_bytes(HEADER.encode() + b"0" * (3 << 20) + b"\n")
    with pytest.raises(LiveLinkFormatError, match=r"'.*long.csv' line 2 \(from byte \d+\) is "
                                                  r"longer than 1048576 bytes"):
        fm.load_livelink(p)
    assert sizes == [len(HEADER)]  # the long line was never decoded (held whole)


def test_livelink_blank_lines_are_skipped_and_counted(tmp_path):
    blank = "\n" * 200_000 + " \r\n" * 1000
    p = _livelink(tmp_path, blank, _row("00:00:00:00.000"), blank, _row("00:00:00:02.000"),
                  blank, _row("00:00:00:04.000", "x"), blank)
    with pytest.raises(LiveLinkFormatError, match=r"line 603004, column 3 .*'x' is not a number"):
        fm.load_livelink(p)
    ok = _livelink(tmp_path, blank, _row("00:00:00:00.000"), blank, _row("00:00:00:02.000"),
                   blank, name="ok.csv")
    c = fm.load_livelink(ok)
    assert c.values.shape == (2, 61) and c.rate == 30.0


def test_text_readers_name_the_file_and_byte_of_bad_utf8(tmp_path):
    good = _row("00:00:00:00.000").encode()
    p = tmp_path / "bad.csv"
    p.write_bytes(HEADER.encode() + good + b"00:00:00:02.000,61,0.\xff" + good[20:])
    at = len(HEADER) + len(good) + 21
    with pytest.raises(LiveLinkFormatError, match=rf"'.*bad.csv' line 3, byte {at}: b'\\xff' "
                                                  r"is not UTF-8"):
        fm.load_livelink(p)
    trc = tmp_path / "bad.trc"
    trc.write_bytes(b"PathFileType\t4\t(X/Y/Z)\tbad.trc\nDataRate\n\xc3(\n")
    with pytest.raises(fm.MarkerFormatError,
                       match=r"'.*bad.trc' byte 40: b'\\xc3' is not UTF-8"):
        fm.load_markers(trc)
    csv_ = tmp_path / "bad_markers.csv"
    csv_.write_bytes(b"time,a_x,a_y,a_z\n0,1,2,3\n0.1,1,2,\xe9\n")
    with pytest.raises(fm.MarkerFormatError, match=r"line 3, byte 33: b'\\xe9' is not UTF-8"):
        fm.load_markers(csv_)
    # a BOM and CRLF are still fine
    ok = tmp_path / "ok.csv"
    ok.write_bytes(b"\xef\xbb\xbftime,a_x,a_y,a_z\r\n0,1,2,3\r\n0.1,1,2,4\r\n")
    assert fm.load_markers(ok).positions.shape == (2, 1, 3)


def test_text_lines_matches_a_plain_split(tmp_path, monkeypatch):
    """The bounded line reader against str.split, at piece sizes that cut lines anywhere."""
    import facemocap_jax.io._common as common

    rng = np.random.default_rng(0)
    pieces = ["", " ", "\n", "\r\n", "ab", "x,y", "\t", "\u00e9"]
    p = tmp_path / "t.txt"
    for chunk in (1, 2, 5):
        monkeypatch.setattr(common, "_CHUNK", chunk)
        for _ in range(60):
            text = ("\ufeff" if rng.random() < 0.3 else "") + "".join(
                pieces[k] for k in rng.integers(0, len(pieces), rng.integers(0, 12)))
            p.write_bytes(text.encode())
            lines = common.TextLines(p, ValueError, max_line=100)
            got = [(lines.line, s.rstrip("\n")) for s in lines]
            want = [(i, s.lstrip(" \t\r\f\v")) for i, s in
                    enumerate(text.lstrip("\ufeff").split("\n"), 1) if s.strip()]
            assert got == want, (text, got)


# ----------------------------------------------------------------------------------------------
# glTF through load_mesh: the checks of load_animation


def _glb(path, doc: dict, blob: bytes):
    import json
    import struct

    blob += b"\0" * ((-len(blob)) % 4)
    doc = {"asset": {"version": "2.0"}, "buffers": [{"byteLength": len(blob)}], **doc}
    js = json.dumps(doc).encode()
    js += b" " * ((-len(js)) % 4)
    total = 12 + 8 + len(js) + 8 + len(blob)
    path.write_bytes(struct.pack("<4sII", b"glTF", 2, total) + struct.pack("<I4s", len(js), b"JSON")
                     + js + struct.pack("<I4s", len(blob), b"BIN\0") + blob)
    return path


_TRI = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]], np.float32)


def _tri_doc(*, count=4, stride=None, view=True, mode=4, node=None, indices=True):
    bv = {"buffer": 0, "byteOffset": 0, "byteLength": 48}
    if stride is not None:
        bv["byteStride"] = stride
    pos = {"componentType": 5126, "count": count, "type": "VEC3"}
    if view:
        pos["bufferView"] = 0
    prim = {"attributes": {"POSITION": 0}, "mode": mode}
    accs = [pos]
    if indices:
        prim["indices"] = 1
        accs.append({"bufferView": 1, "componentType": 5125, "count": 6, "type": "SCALAR"})
    doc = {"meshes": [{"primitives": [prim]}], "accessors": accs,
           "bufferViews": [bv, {"buffer": 0, "byteOffset": 48, "byteLength": 24}],
           "nodes": [node or {"mesh": 0}], "scenes": [{"nodes": [0]}], "scene": 0}
    return doc, _TRI.tobytes() + np.array([0, 1, 2, 1, 3, 2], np.uint32).tobytes()


def test_load_mesh_glb_matches_trimesh_and_places_nodes(tmp_path):
    node = {"mesh": 0, "translation": [1.0, 2.0, 3.0], "rotation": [0, 0, 0.7071068, 0.7071068],
            "scale": [2.0, 2.0, 2.0]}
    p = _glb(tmp_path / "t.glb", *_tri_doc(node=node))
    m = fm.load_mesh(p)
    want = _TRI.astype(np.float64) * 2 @ np.array([[0, 1, 0], [-1, 0, 0], [0, 0, 1]]) + [1, 2, 3]
    np.testing.assert_allclose(np.asarray(m.vertices), want, atol=1e-6)
    np.testing.assert_array_equal(np.asarray(m.faces), [[0, 1, 2], [1, 3, 2]])
    import trimesh

    ref = trimesh.load(str(p), force="mesh", process=False)
    np.testing.assert_allclose(np.asarray(m.vertices), ref.vertices, atol=1e-6)
    # a strip: the spec's winding {i, i + 1 + i % 2, i + 2 - i % 2}, corners as trimesh gives
    doc, blob = _tri_doc(mode=5, indices=False)
    s = fm.load_mesh(_glb(tmp_path / "s.glb", doc, blob))
    np.testing.assert_array_equal(np.asarray(s.faces), [[0, 1, 2], [3, 2, 1]])
    ref = trimesh.load(str(tmp_path / "s.glb"), force="mesh", process=False)
    np.testing.assert_array_equal(np.asarray(s.faces), ref.faces)


def test_load_mesh_refuses_what_load_animation_refuses(tmp_path):
    # an accessor stride shorter than its element (rows overlap)
    p = _glb(tmp_path / "stride.glb", *_tri_doc(count=3, stride=4))
    with pytest.raises(fm.MeshFormatError, match=r"bufferView 0 \(of accessor 0\)\.byteStride "
                                                 r"is 4, expected an integer from 12"):
        fm.load_mesh(p)
    # a count beyond its view: refused before the allocation (3.8 KB took 7.5 GB)
    p = _glb(tmp_path / "count.glb", *_tri_doc(count=2**30))
    with pytest.raises(fm.MeshFormatError, match=r"accessor 0: 1073741824 x VEC3 float32 .* "
                                                 r"its bufferView 0 \(of accessor 0\) has 48"):
        fm.load_mesh(p)
    # an accessor with no buffer view (all zeros, of any count)
    p = _glb(tmp_path / "zeros.glb", *_tri_doc(count=2**30, view=False))
    with pytest.raises(fm.MeshFormatError, match="accessor 0 is sparse or has no bufferView"):
        fm.load_mesh(p)
    # a node tree with a cycle
    doc, blob = _tri_doc()
    doc["nodes"] = [{"mesh": 0, "children": [1]}, {"children": [0]}]
    with pytest.raises(fm.MeshFormatError, match="node 0 is reached twice"):
        fm.load_mesh(_glb(tmp_path / "cycle.glb", doc, blob))



def test_facemocap_info_reads_glb_meshes_through_the_checks(tmp_path, capsys):
    from facemocap_jax.cli import main

    ok = _glb(tmp_path / "ok.glb", *_tri_doc())
    assert main(["info", str(ok)]) == 0
    assert "mesh, 4 vertices, 2 triangles" in capsys.readouterr().out
    bomb = _glb(tmp_path / "count.glb", *_tri_doc(count=2**30))
    assert main(["info", str(bomb)]) == 2
    assert re.search(r"count.glb' is not a glTF mesh this library can read: accessor 0: "
                     r"1073741824 x VEC3", capsys.readouterr().err)


def test_load_mesh_gltf_beside_the_wrong_bin(tmp_path):
    def anim(seed):
        rng = np.random.default_rng(seed)
        m = fm.load_mesh(_glb(tmp_path / "base.glb", *_tri_doc()))
        return fm.Animation(m.vertices, m.faces, rng.normal(size=(2, 4, 3)).astype(np.float32),
                            rng.uniform(size=(3, 2)).astype(np.float32), 30.0)

    fm.save_animation(anim(0), tmp_path / "a.gltf")
    fm.save_animation(anim(1), tmp_path / "b.gltf")
    (tmp_path / "a.bin").write_bytes((tmp_path / "b.bin").read_bytes())  # same size, other data
    with pytest.raises(fm.MeshFormatError, match=r"a.gltf' and '.*a.bin' do not belong together"):
        fm.load_animation(tmp_path / "a.gltf")
    with pytest.raises(fm.MeshFormatError, match=r"a.gltf' and '.*a.bin' do not belong together"):
        fm.load_mesh(tmp_path / "a.gltf")
    (tmp_path / "b.bin").write_bytes((tmp_path / "b.bin").read_bytes()[:-8])  # shorter
    with pytest.raises(fm.MeshFormatError, match=r"the .gltf says its buffer holds \d+ bytes"):
        fm.load_mesh(tmp_path / "b.gltf")


# ----------------------------------------------------------------------------------------------
# USD: bounds before the stage is composed, assets outside the folder, parser messages

_USD_HEAD = '#usda 1.0\n(\n    defaultPrim = "Face"\n{meta})\n'
_USD_MESH = ('def Mesh "Face"\n{{\n    point3f[] points = [(0, 0, 0), (1, 0, 0), (0, 1, 0)]\n'
             '    int[] faceVertexCounts = [3]\n    int[] faceVertexIndices = [0, 1, 2]\n'
             '{extra}}}\n')


def _usda(path, meta="", extra="", body=None):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(_USD_HEAD.format(meta=meta) + (body if body is not None else
                                                   _USD_MESH.format(extra=extra)))
    return path


def _small_anim():
    rng = np.random.default_rng(0)
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]], np.float32)
    return fm.Animation(v, np.array([[0, 1, 2], [1, 3, 2]], np.int32),
                        rng.normal(size=(2, 4, 3)).astype(np.float32),
                        rng.uniform(size=(3, 2)).astype(np.float32), 30.0)


def test_usd_time_range_bomb_is_refused_before_allocating(tmp_path):
    p = _usda(tmp_path / "t.usda", meta="    startTimeCode = 0\n    endTimeCode = 1e12\n",
              extra="    point3f[] points.timeSamples = {0: [(0, 0, 0), (1, 0, 0), (0, 1, 0)]}\n")
    assert p.stat().st_size < 400
    with pytest.raises(fm.MeshFormatError, match=r"its time codes 0 to 1e\+12 \(step 1\) "
                                                 r"declare \d+ frames or more, for 1 time "
                                                 r"samples: more than 10000000"):
        fm.load_usd(p)
    # 200,000 frames held from one sample: within the bytes, but 4 frames a sample at most
    held = _usda(tmp_path / "h.usda", meta="    startTimeCode = 0\n    endTimeCode = 199999\n",
                 extra="    point3f[] points.timeSamples = {0: [(0, 0, 0), (1, 0, 0), (0, 1, 0)]}\n")
    with pytest.raises(fm.MeshFormatError, match=r"declare 200000 frames or more, for 1 time "
                                                 r"samples: .* than 100000 and 4 frames a sample"):
        fm.load_usd(held)
    nan = _usda(tmp_path / "n.usda", meta="    timeCodesPerSecond = 0\n",
                extra="    point3f[] points.timeSamples = {0: [(0, 0, 0), (1, 0, 0), (0, 1, 0)]}\n")
    with pytest.raises(fm.MeshFormatError, match="timeCodesPerSecond 0.0 .* must be finite and"):
        fm.load_usd(nan)


def test_usd_blend_shapes_times_points_is_bounded(tmp_path, monkeypatch):
    import facemocap_jax.io._usd as usd

    v, j = 500, 100
    path = tmp_path / "shapes.usda"
    fm.save_usd(fm.Animation(np.random.default_rng(0).normal(size=(v, 3)).astype(np.float32),
                             np.array([[0, 1, 2]], np.int32),
                             np.zeros((j, v, 3), np.float32), np.zeros((2, j), np.float32),
                             30.0), path)  # sparse shapes: one offset each, a small file
    assert fm.load_usd(path).basis.shape == (j, v, 3)
    monkeypatch.setattr(usd, "_FREE_BYTES", 1 << 20)  # v * j * 24 = 1.2 MB: over it
    monkeypatch.setattr(usd, "_BYTES_RATIO", 16)  # and over 16 x the file's size
    assert v * j * 24 > 16 * path.stat().st_size
    with pytest.raises(fm.MeshFormatError, match=rf"declares {j} blend shapes x {v} points x 3: "
                                                 rf"{j * v * 3} values"):
        fm.load_usd(path)


def test_usd_nested_references_are_refused_before_composing(tmp_path):
    body = "".join(f'def Xform "P{i}"\n{{\n    def Xform "a" (references = </P{i + 1}>)\n    {{\n'
                   f'    }}\n    def Xform "b" (references = </P{i + 1}>)\n    {{\n    }}\n}}\n'
                   for i in range(40))
    p = _usda(tmp_path / "nest.usda", body=body + _USD_MESH.format(extra="").replace(
        '"Face"', '"P40"'))
    assert p.stat().st_size < 6000
    with pytest.raises(fm.MeshFormatError, match=r"composition arcs declare more than 250000 "
                                                 r"prims"):
        fm.load_usd(p)
    # through an ancestor's arc: </Q1/x> composes x from under </P1>, which references twice
    body = "".join(f'def Xform "Q{i}" (references = </P{i}>)\n{{\n}}\ndef Xform "P{i}"\n{{\n'
                   f'    def Xform "x"\n    {{\n'
                   f'        def Xform "a" (references = </Q{i + 1}/x>)\n        {{\n        }}\n'
                   f'        def Xform "b" (references = </Q{i + 1}/x>)\n        {{\n        }}\n'
                   f'    }}\n}}\n' for i in range(30))
    p = _usda(tmp_path / "ancestral.usda", body=body + _USD_MESH.format(extra=""))
    assert p.stat().st_size < 12000
    with pytest.raises(fm.MeshFormatError, match=r"composition arcs declare more than 250000 "
                                                 r"prims"):
        fm.load_usd(p)
    cycle = _usda(tmp_path / "cycle.usda", body='def Xform "A" (references = </B>)\n{\n}\n'
                  'def Xform "B" (references = </A>)\n{\n}\n' + _USD_MESH.format(extra=""))
    with pytest.raises(fm.MeshFormatError, match="is composed from itself"):
        fm.load_usd(cycle)


@pytest.mark.parametrize("arc", ["sublayer", "reference", "payload"])
def test_usd_assets_outside_the_folder_are_refused(tmp_path, arc):
    (tmp_path / "other").mkdir()
    fm.save_usd(_small_anim(), tmp_path / "other" / "face.usda")
    meta = '    subLayers = [@../other/face.usda@]\n' if arc == "sublayer" else ""
    body = {"sublayer": "",
            "reference": 'def "Face" (prepend references = @../other/face.usda@)\n{\n}\n',
            "payload": 'def "Face" (prepend payload = @../other/face.usda@)\n{\n}\n'}[arc]
    p = _usda(tmp_path / "shot" / "root.usda", meta=meta, body=body)
    with pytest.raises(fm.MeshFormatError, match=r"root.usda' names .* '../other/face.usda' "
                                                 r"\(.*\), outside the file's folder"):
        fm.load_usd(p)
    with pytest.raises(fm.MeshFormatError, match="outside the file's folder"):
        fm.load_animation(p)
    anim = fm.load_usd(p, allow_external=True)
    assert_close(np.asarray(anim.neutral), np.asarray(_small_anim().neutral))
    # the same file in a folder below is fine
    (tmp_path / "shot" / "assets").mkdir()
    fm.save_usd(_small_anim(), tmp_path / "shot" / "assets" / "face.usda")
    inside = _usda(tmp_path / "shot" / "ok.usda", meta=meta.replace("../other", "assets"),
                   body=body.replace("../other", "assets"))
    assert fm.load_usd(inside).n_basis == 2


def test_usd_search_path_asset_found_in_the_working_directory_is_refused(tmp_path, monkeypatch):
    (tmp_path / "cwd").mkdir()
    fm.save_usd(_small_anim(), tmp_path / "cwd" / "face.usda")
    p = _usda(tmp_path / "shot" / "root.usda",
              body='def "Face" (prepend references = @face.usda@)\n{\n}\n')
    monkeypatch.chdir(tmp_path / "cwd")  # USD's resolver looks there for a search path
    with pytest.raises(fm.MeshFormatError, match=r"names a reference 'face.usda' \('.*cwd/"
                                                 r"face.usda'\), outside the file's folder"):
        fm.load_usd(p)
    assert fm.load_usd(p, allow_external=True).n_basis == 2
    # behind the scan, the layers the composed stage used are checked too
    import facemocap_jax.io._usd as usd

    scan = usd.scan_layers
    monkeypatch.setattr(usd, "scan_layers", lambda p, allow, Sdf: scan(p, True, Sdf))
    with pytest.raises(fm.MeshFormatError, match=r"the composed stage uses '.*cwd/face.usda', "
                                                 r"outside the file's folder"):
        fm.load_usd(p)


def test_usd_parse_error_gives_the_parsers_message(tmp_path):
    p = tmp_path / "bad.usda"
    p.write_text('#usda 1.0\ndef Mesh "M"\n{\n    point3f[] points = [(0, 0, 0), (1, 0, 0]\n}\n')
    with pytest.raises(fm.MeshFormatError, match=r"not a readable USD file \(.*bad.usda:4:\d+: "
                                                 r"parse error"):
        fm.load_usd(p)
    with pytest.raises(ValueError, match="allow_external must be a bool"):
        fm.load_usd(p, allow_external="yes")


def test_usd_text_that_is_not_utf8_names_the_byte(tmp_path):
    p = tmp_path / "bytes.usda"
    p.write_bytes(b'#usda 1.0\ndef Mesh "M\xff"\n{\n}\n')
    with pytest.raises(fm.MeshFormatError, match=r"bytes.usda' byte 21: b'\\xff' is not UTF-8"):
        fm.load_usd(p)


def test_load_mesh_gltf_buffer_uri_is_percent_decoded(tmp_path):
    import json

    doc, blob = _tri_doc()
    (tmp_path / "my face.bin").write_bytes(blob)
    doc["buffers"] = [{"byteLength": len(blob), "uri": "my%20face.bin"}]
    (tmp_path / "m.gltf").write_text(json.dumps({"asset": {"version": "2.0"}, **doc}))
    assert fm.load_mesh(tmp_path / "m.gltf").n_faces == 2
    doc["buffers"] = [{"byteLength": len(blob), "uri": "..%2Fmy%20face.bin"}]
    (tmp_path / "up.gltf").write_text(json.dumps({"asset": {"version": "2.0"}, **doc}))
    with pytest.raises(fm.MeshFormatError, match=r"its buffer '..%2Fmy%20face.bin' is not a "
                                                 r"file next to it"):
        fm.load_mesh(tmp_path / "up.gltf")

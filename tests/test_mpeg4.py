"""MPEG-4 feature point tables, marker sets and name maps (facemocap_jax.mpeg4).

``derive_ict_tables`` below is the offline derivation of ``ICT_FEATURE_VERTICES`` and
``ICT_HEAD_VERTICES``; run ``python tests/test_mpeg4.py [path/to/ict_facekit_face.npz]`` to print
the dicts. The tests re-run it on the real data and compare with the literals in the library.
"""

from __future__ import annotations

import re
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

import facemocap_jax as fm
from facemocap_jax import mpeg4

FACE_RANGE = (0, 9409)


# ------------------------------------------------------------------------------------------
# the offline derivation of the ICT tables
# ------------------------------------------------------------------------------------------

def derive_ict_tables(npz):
    """Re-derive ICT_FEATURE_VERTICES and ICT_HEAD_VERTICES from ``ict_facekit_face.npz``."""
    z = np.load(npz)
    n = z["neutral"].astype(np.float64)
    lm = z["landmarks68"]
    face = np.arange(*(int(v) for v in z["face_vertex_range"]))

    def P(i):
        return n[lm[i]]

    out = {}
    direct = {"2.1": 8, "4.6": 17, "4.4": 19, "4.2": 21, "4.1": 22, "4.3": 24, "4.5": 26,
              "9.3": 30, "9.2": 31, "9.15": 33, "9.1": 35,
              "3.12": 36, "3.8": 39, "3.11": 42, "3.7": 45,
              "8.4": 48, "8.9": 50, "8.1": 51, "8.10": 52, "8.3": 54, "8.2": 57,
              "2.5": 60, "2.7": 61, "2.2": 62, "2.6": 63, "2.4": 64, "2.8": 65, "2.3": 66,
              "2.9": 67, "2.12": 7, "2.11": 9}
    for k, i in direct.items():
        out[k] = int(lm[i])

    def nearest(p):
        return int(face[np.argmin(np.linalg.norm(n[face] - p[None], axis=1))])

    def half_arc(ids):
        pts = np.stack([P(i) for i in ids])
        seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        s = np.concatenate([[0.0], np.cumsum(seg)])
        t = s[-1] / 2
        j = int(np.searchsorted(s, t)) - 1
        a = (t - s[j]) / seg[j]
        return nearest(pts[j] * (1 - a) + pts[j + 1] * a)

    out["8.5"] = half_arc([54, 53, 52, 51])
    out["8.6"] = half_arc([48, 49, 50, 51])
    out["8.7"] = half_arc([54, 55, 56, 57])
    out["8.8"] = half_arc([48, 59, 58, 57])

    def front(x, y, r=0.35):
        d = np.hypot(n[face, 0] - x, n[face, 1] - y)
        c = face[d < r]
        return int(c[np.argmax(n[c, 2])])

    def jaw_corner(ids):
        pts = np.stack([P(i) for i in ids])
        a, b = pts[0], pts[-1]
        u = (b - a) / np.linalg.norm(b - a)
        d = np.linalg.norm((pts - a) - ((pts - a) @ u)[:, None] * u[None], axis=1)
        return int(lm[ids[int(np.argmax(d))]])

    out["2.14"] = jaw_corner(list(range(0, 9)))
    out["2.13"] = jaw_corner(list(range(16, 7, -1)))
    y21, y82 = P(8)[1], P(57)[1]
    c = face[(np.abs(n[face, 0]) < 0.05) & (n[face, 1] > y21)
             & (n[face, 1] < y21 + 0.6 * (y82 - y21))]
    out["2.10"] = int(c[np.argmax(n[c, 2])])
    for s in (1.0, -1.0):
        eye = P(45) if s > 0 else P(36)
        nose = P(35) if s > 0 else P(31)
        bone = front(eye[0] + s * 1.0, 0.5 * (eye[1] + P(30)[1]))
        mid = front(0.8 * eye[0], nose[1])
        out["5.3" if s > 0 else "5.4"] = bone
        out["5.1" if s > 0 else "5.2"] = mid
    ybrow = 0.5 * (P(19)[1] + P(24)[1])
    yhair = min(ybrow + (ybrow - P(33)[1]), n[face, 1].max() - 0.3)
    out["11.1"] = front(0.0, yhair)
    out["11.3"] = front(0.5 * P(26)[0], yhair - 0.5)
    out["11.2"] = front(0.5 * P(17)[0], yhair - 0.5)

    rig = z["rigid_vertices"]
    R = n[rig]
    mid = rig[np.abs(R[:, 0]) < 0.05]
    head = {"jig_top": int(mid[np.argmax(n[mid, 1] + n[mid, 2])])}
    ybrow_top = P(24)[1]
    for name, s in (("jig_left", 1.0), ("jig_right", -1.0)):
        c = rig[(s * R[:, 0] > 0) & (R[:, 1] > ybrow_top) & (R[:, 1] < ybrow_top + 3.0)]
        head[name] = int(c[np.argmax(s * n[c, 0] + n[c, 2])])
    key = lambda kv: tuple(int(p) for p in kv[0].split("."))  # noqa: E731
    return dict(sorted(out.items(), key=key)), head


# ------------------------------------------------------------------------------------------
# tables
# ------------------------------------------------------------------------------------------

def test_feature_point_names_and_groups():
    for name in mpeg4.FEATURE_POINTS:
        assert re.fullmatch(r"\d+\.\d+", name), name
    assert {2, 3, 4, 5, 8, 9, 11} <= set(mpeg4.GROUPS)
    assert sum(len(v) for v in mpeg4.GROUPS.values()) == len(mpeg4.FEATURE_POINTS)
    for g, names in mpeg4.GROUPS.items():
        for n in names:
            assert mpeg4.group_of(n) == g
    # sizes of the standard's groups
    assert len(mpeg4.GROUPS[2]) == 14 and len(mpeg4.GROUPS[3]) == 14
    assert len(mpeg4.GROUPS[4]) == 6 and len(mpeg4.GROUPS[5]) == 4
    assert len(mpeg4.GROUPS[8]) == 10 and len(mpeg4.GROUPS[9]) == 15
    assert mpeg4.GROUPS[2][-1] == "2.14"  # numeric, not string, order
    assert mpeg4.FEATURE_POINTS["9.3"] == "Nose tip"
    assert "outer" in mpeg4.FEATURE_POINTS["3.7"] and "inner" in mpeg4.FEATURE_POINTS["3.8"]


def _swap_lr(text: str) -> str:
    return re.sub(r"(?i)\b(left|right)\b",
                  lambda m: {"left": "right", "right": "left"}[m.group(1).lower()]
                  if m.group(1).islower() else
                  {"left": "Right", "right": "Left"}[m.group(1).lower()], text)


def test_mirror_pairs_match_descriptions():
    fp = mpeg4.FEATURE_POINTS
    paired = set()
    for a, b in mpeg4.MIRROR_PAIRS:
        paired |= {a, b}
        assert mpeg4.mirror_of(a) == b and mpeg4.mirror_of(b) == a
        if a in fp and re.search(r"(?i)\b(left|right)\b", fp[a]):
            assert _swap_lr(fp[a]) == fp[b], (a, b)
    # every point whose description names a side has a partner; midline points map to themselves
    for n, d in fp.items():
        if re.search(r"(?i)\b(left|right)\b", d):
            assert n in paired, n
        elif n not in paired:
            assert mpeg4.mirror_of(n) == n


def test_default_markers():
    dm = mpeg4.DEFAULT_MARKERS
    assert len(dm) == 32 and len(set(dm)) == 32
    assert set(dm) <= set(mpeg4.FEATURE_POINTS)
    for n in ("3.7", "3.12", "8.3", "8.4", "9.15", "9.3", "2.1"):
        assert n in dm
    excluded = {f"3.{i}" for i in (1, 2, 3, 4, 5, 6, 9, 10, 13, 14)} | {f"2.{i}" for i in
                                                                         range(2, 10)}
    assert not set(dm) & excluded
    for a, b in mpeg4.SCALE_PAIRS:
        assert a in dm and b in dm
    assert mpeg4.NOSE_TIP in dm
    # the default set is mirror-closed
    assert {mpeg4.mirror_of(n) for n in dm} == set(dm)
    assert mpeg4.HEAD_MARKERS == ("jig_top", "jig_left", "jig_right")
    assert mpeg4.SCALE_PAIRS == (("3.7", "3.12"), ("8.3", "8.4"), ("9.15", "9.3"), ("9.3", "2.1"))
    # the horizontal eye span joins the two outer corners
    for n in mpeg4.SCALE_PAIRS[0]:
        assert "outer" in mpeg4.FEATURE_POINTS[n].lower()


@pytest.mark.parametrize("bad", ["1.1", "3.15", "nose", 3.7, None, "jig_top"])
def test_group_of_rejects(bad):
    with pytest.raises(ValueError, match="name"):
        mpeg4.group_of(bad)


def test_mirror_of_rejects():
    with pytest.raises(ValueError, match="name"):
        mpeg4.mirror_of("13.1")
    assert mpeg4.mirror_of("jig_left") == "jig_right"


# ------------------------------------------------------------------------------------------
# ICT tables on the real mesh
# ------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def ict(data_dir):
    return np.load(data_dir / "ict" / "ict_facekit_face.npz")


def test_ict_tables_match_derivation(data_dir):
    feat, head = derive_ict_tables(data_dir / "ict" / "ict_facekit_face.npz")
    assert feat == mpeg4.ICT_FEATURE_VERTICES
    assert head == mpeg4.ICT_HEAD_VERTICES


def test_ict_tables_geometry(ict):
    n = ict["neutral"].astype(np.float64)
    fv = mpeg4.ICT_FEATURE_VERTICES
    assert set(mpeg4.DEFAULT_MARKERS) <= set(fv)
    assert set(fv) <= set(mpeg4.FEATURE_POINTS)
    ids = np.array(list(fv.values()))
    assert len(set(ids.tolist())) == len(ids)
    assert ids.min() >= FACE_RANGE[0] and ids.max() < FACE_RANGE[1]
    # the vertices are used by the face triangles (on the surface, not stray points)
    assert np.isin(ids, ict["face_tris"]).all()
    p = {k: n[v] for k, v in fv.items()}
    for a, b in mpeg4.MIRROR_PAIRS:
        if a in p:
            assert p[a][0] > 0.5 and p[b][0] < -0.5, (a, b)
            mirrored = p[b] * np.array([-1.0, 1.0, 1.0])
            assert np.linalg.norm(p[a] - mirrored) < 0.3, (a, b)
    for n_ in fv:
        if mpeg4.mirror_of(n_) == n_:
            assert abs(p[n_][0]) < 0.05, n_
    y = {k: v[1] for k, v in p.items()}
    assert min(y["4.1"], y["4.3"], y["4.5"]) > max(y["3.7"], y["3.11"])  # brows above eyes
    assert min(y["3.7"], y["3.11"]) > y["9.3"] > y["9.15"] > y["8.1"]      # eyes > nose > mouth
    assert y["8.1"] > y["2.2"] > y["2.3"] > y["8.2"] > y["2.10"] > y["2.1"]  # lips, chin
    assert y["11.1"] > y["4.3"] and y["5.3"] > y["5.1"]
    assert p["9.3"][2] > n[FACE_RANGE[0]:FACE_RANGE[1], 2].max() - 0.05  # nose tip ~frontmost
    # eye corners: outer corners are wider apart than inner ones (the standard's numbering)
    assert p["3.7"][0] - p["3.12"][0] > 2 * (p["3.11"][0] - p["3.8"][0])
    assert abs(np.linalg.norm(p["3.7"] - p["3.12"]) - 8.9) < 0.1  # README: 8.9 cm


def test_ict_head_vertices(ict):
    n = ict["neutral"]
    hv = mpeg4.ICT_HEAD_VERTICES
    assert set(hv) == set(mpeg4.HEAD_MARKERS)
    assert np.isin(list(hv.values()), ict["rigid_vertices"]).all()
    top, left, right = (n[hv[k]] for k in mpeg4.HEAD_MARKERS)
    assert left[0] > 3 and right[0] < -3 and abs(top[0]) < 1e-6
    np.testing.assert_allclose(left * np.array([-1, 1, 1]), right, atol=0.05)
    brow = n[mpeg4.ICT_FEATURE_VERTICES["4.3"]]
    assert top[1] > brow[1] + 5 and left[1] > brow[1]
    # the three points span a well-shaped triangle (a usable rigid frame)
    e1, e2 = left - top, right - top
    area = 0.5 * np.linalg.norm(np.cross(e1, e2))
    assert area > 20.0  # cm^2


# ------------------------------------------------------------------------------------------
# marker_positions
# ------------------------------------------------------------------------------------------

def _table(V):
    return {f"p{i}": i for i in range(0, V, 3)}


@pytest.mark.slow
def test_marker_positions_matches_indexing(dtype):
    rng = np.random.default_rng(0)
    V = 40
    verts = rng.normal(size=(5, V, 3)).astype(dtype)
    table = _table(V)
    names = ["p9", "p0", "p39", "p9"]
    out = mpeg4.marker_positions(verts, names, table)
    assert out.dtype == dtype and out.shape == (5, 4, 3)
    np.testing.assert_array_equal(np.asarray(out), verts[:, [9, 0, 39, 9]])
    one = mpeg4.marker_positions(verts[2], names, table)
    np.testing.assert_array_equal(np.asarray(one), verts[2, [9, 0, 39, 9]])
    # vmap over frames == loop == batched call
    f = lambda v: mpeg4.marker_positions(v, names, table)  # noqa: E731
    vm = jax.vmap(f)(jnp.asarray(verts))
    loop = np.stack([np.asarray(f(v)) for v in verts])
    np.testing.assert_array_equal(np.asarray(vm), loop)
    np.testing.assert_array_equal(np.asarray(jax.jit(f)(verts)), np.asarray(out))


@pytest.mark.slow
@given(st.lists(st.integers(0, 29), min_size=1, max_size=10),
       st.lists(st.integers(1, 3), max_size=2))
def test_marker_positions_property(ids, batch):
    rng = np.random.default_rng(len(ids))
    verts = rng.normal(size=(*batch, 30, 3)).astype(np.float32)
    table = {f"v{i}": i for i in range(30)}
    out = mpeg4.marker_positions(verts, [f"v{i}" for i in ids], table)
    np.testing.assert_array_equal(np.asarray(out), verts[..., ids, :])


def test_marker_positions_default_table(ict):
    out = mpeg4.marker_positions(ict["neutral"], ["9.3", "jig_top"])
    np.testing.assert_array_equal(np.asarray(out), ict["neutral"][[4857, 10558]])


def test_marker_positions_errors():
    v = np.zeros((10, 3), np.float32)
    t = {"a": 1, "b": 12}
    with pytest.raises(ValueError, match="names must be keys"):
        mpeg4.marker_positions(v, ["a", "zz"], t)
    with pytest.raises(ValueError, match=r"vertex ids in \[0, 10\)"):
        mpeg4.marker_positions(v, ["b"], t)
    with pytest.raises(ValueError, match=r"vertices must have shape \(\.\.\., V, 3\)"):
        mpeg4.marker_positions(np.zeros((10, 2)), ["a"], t)
    with pytest.raises(ValueError, match=r"vertices must have shape"):
        mpeg4.marker_positions(np.zeros(3), ["a"], t)
    with pytest.raises(ValueError, match="string"):
        mpeg4.marker_positions(v, "a", t)
    with pytest.raises(ValueError, match="at least one"):
        mpeg4.marker_positions(v, [], t)
    with pytest.raises(ValueError, match="mapping"):
        mpeg4.marker_positions(v, ["a"], [1, 2])


# ------------------------------------------------------------------------------------------
# AnimFace mapping on the data
# ------------------------------------------------------------------------------------------

def _animface(data_dir, take):
    z = np.load(data_dir / "mocap" / f"animface_{take}MoCap.npz")
    return fm.MarkerTake(z["markers"], tuple(str(s) for s in z["marker_names"]),
                         float(z["frame_rate"]))


def _similarity_fit(A, B):
    """Least-squares similarity transform of A onto B (Umeyama); returns the moved A."""
    ma, mb = A.mean(0), B.mean(0)
    A0, B0 = A - ma, B - mb
    U, S, Vt = np.linalg.svd(A0.T @ B0)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    s = (S * np.diag(D)).sum() / (A0 ** 2).sum()
    return s * A0 @ (U @ D @ Vt) + mb


@pytest.mark.slow
@pytest.mark.parametrize("take", ["Cheeks", "Eyebrows", "Jaw"])
def test_animface_mapping_on_data(data_dir, take):
    raw = _animface(data_dir, take)
    assert set(mpeg4.ANIMFACE_TO_MPEG4) <= set(raw.names)
    assert set(mpeg4.ANIMFACE_RIGID) <= set(raw.names) and mpeg4.ANIMFACE_NOSE in raw.names
    assert mpeg4.ANIMFACE_TO_MPEG4[mpeg4.ANIMFACE_NOSE] == mpeg4.NOSE_TIP
    t = mpeg4.animface_to_mpeg4(raw)
    assert set(t.names) == set(mpeg4.ANIMFACE_TO_MPEG4.values())
    assert set(t.names) <= set(mpeg4.DEFAULT_MARKERS)
    ref = np.asarray(t.positions).mean(0)  # the mean pose of the take
    p = dict(zip(t.names, ref))
    mid_x = np.mean([p[n][0] for n in ("9.3", "8.1", "8.2", "2.1")])
    for a, b in mpeg4.MIRROR_PAIRS:
        if a in p:
            assert p[a][0] > mid_x + 0.5 > mid_x - 0.5 > p[b][0], (take, a, b)
    y = {k: v[1] for k, v in p.items()}
    assert min(y[n] for n in ("4.1", "4.2", "4.3", "4.4", "4.5", "4.6")) > \
        max(y[n] for n in ("3.7", "3.8", "3.11", "3.12"))
    assert min(y[n] for n in ("3.7", "3.8", "3.11", "3.12")) > y["9.3"] > y["8.1"] > y["8.2"]
    assert y["8.2"] > y["2.1"] and y["8.3"] > y["2.11"] and y["5.1"] > y["8.3"]
    # against ICT: the mapped markers fit ICT's feature vertices by a similarity transform much
    # better than the left/right-swapped mapping would
    n = np.load(data_dir / "ict" / "ict_facekit_face.npz")["neutral"].astype(np.float64)
    names = list(t.names)
    Q = n[[mpeg4.ICT_FEATURE_VERTICES[k] for k in names]]
    Qs = n[[mpeg4.ICT_FEATURE_VERTICES[mpeg4.mirror_of(k)] for k in names]]
    A = np.stack([p[k] for k in names]).astype(np.float64)
    rms = np.sqrt(((_similarity_fit(A, Q) - Q) ** 2).sum(1).mean())
    rms_swapped = np.sqrt(((_similarity_fit(A, Qs) - Qs) ** 2).sum(1).mean())
    assert rms < 1.6 and rms_swapped > 1.6 * rms, (rms, rms_swapped)


def test_animface_to_mpeg4_keep_and_order():
    names = ("ForeHead_M", "NoseHead", "Chin", "NoseTop", "Mouth_Lend")
    pos = np.arange(2 * 5 * 3, dtype=np.float32).reshape(2, 5, 3)
    t = fm.MarkerTake(pos, names, 60.0)
    out = mpeg4.animface_to_mpeg4(t)
    assert out.names == ("9.3", "2.1", "8.3") and out.rate == 60.0
    np.testing.assert_array_equal(np.asarray(out.positions), pos[:, [1, 2, 4]])
    kept = mpeg4.animface_to_mpeg4(t, keep=("NoseTop",))
    assert kept.names == ("9.3", "2.1", "8.3", "NoseTop")
    np.testing.assert_array_equal(np.asarray(kept.positions), pos[:, [1, 2, 4, 3]])
    np.testing.assert_array_equal(np.asarray(t.positions), pos)  # input unchanged


def test_animface_to_mpeg4_errors():
    t = fm.MarkerTake(np.zeros((1, 2, 3)), ("a", "b"), 60.0)
    with pytest.raises(ValueError, match="no AnimFace marker"):
        mpeg4.animface_to_mpeg4(t)
    with pytest.raises(ValueError, match="MarkerTake"):
        mpeg4.animface_to_mpeg4(np.zeros((1, 2, 3)))
    t2 = fm.MarkerTake(np.zeros((1, 2, 3)), ("NoseHead", "NoseTop"), 60.0)
    with pytest.raises(ValueError, match="keep"):
        mpeg4.animface_to_mpeg4(t2, keep=("ForeHead_L",))
    with pytest.raises(ValueError, match="keep"):
        mpeg4.animface_to_mpeg4(t2, keep=("NoseHead",))
    with pytest.raises(ValueError, match="keep"):
        mpeg4.animface_to_mpeg4(t2, keep="NoseTop")


if __name__ == "__main__":
    path = Path(sys.argv[1]) if len(sys.argv) > 1 else \
        Path(__file__).resolve().parents[2] / "shared" / "data" / "ict" / "ict_facekit_face.npz"
    feat, head = derive_ict_tables(path)
    print("ICT_FEATURE_VERTICES =", feat)
    print("ICT_HEAD_VERTICES =", head)

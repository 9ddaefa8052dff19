"""Marker positions calibrated from motion (refine.py): the gradient through the solve against
finite differences, and misplaced markers moved back toward where they really are."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import facemocap_jax as fm
from facemocap_jax import datasets
from facemocap_jax.refine import _frame, refine_loss


def _setup(bank, rng, n_frames=12):
    """Random points on random triangles with random motion: the objective's arguments."""
    faces = np.asarray(bank.faces)
    neutral = np.asarray(bank.neutral, np.float64)
    deltas = np.asarray(bank.examples, np.float64) - neutral[None]
    m = 9
    ids = faces[rng.choice(len(faces), m, replace=False)]
    corners = neutral[ids]
    e1, e2 = _frame(corners)
    origin = corners.mean(1)
    motion = rng.normal(0, 0.2, (n_frames, m, 3))
    mask = rng.random((n_frames, m)) > 0.15
    args = (origin, e1, e2, corners, deltas[:, ids], np.where(mask[..., None], motion, 0),
            mask, origin + 0.01, 0.05, 0.3)
    return tuple(jnp.asarray(a) if isinstance(a, np.ndarray) else a for a in args), m


@pytest.mark.slow
def test_gradient_through_the_solve_matches_finite_differences(bank, x64):
    rng = np.random.default_rng(0)
    args, m = _setup(bank, rng)
    y = jnp.asarray(rng.normal(0, 0.05, (m, 2)))
    g = np.asarray(jax.grad(refine_loss)(y, *args))
    f = lambda yy: float(refine_loss(jnp.asarray(yy), *args))  # noqa: E731
    eps = 1e-6
    fd = np.zeros((m, 2))
    for i in range(m):
        for j in range(2):
            e = np.zeros((m, 2))
            e[i, j] = eps
            fd[i, j] = (f(np.asarray(y) + e) - f(np.asarray(y) - e)) / (2 * eps)
    assert np.abs(g).max() > 1e-3  # not trivially zero
    np.testing.assert_allclose(g, fd, rtol=1e-5, atol=1e-8)


@pytest.mark.slow
def test_the_solve_is_inside_the_objective(bank, x64):
    # the data term is the ridge solve's residual: at the optimum of w the envelope theorem
    # holds, so the gradient equals the gradient with w held fixed (a check of the implicit
    # derivative's value, not only of its consistency)
    from facemocap_jax.refine import _design, _penalty, _ridge_weights

    rng = np.random.default_rng(1)
    args, m = _setup(bank, rng)
    origin, e1, e2, corners, cd, motion, mask, start, ridge, stiff = args
    y = jnp.asarray(rng.normal(0, 0.05, (m, 2)))
    w = _ridge_weights(_design(y, origin, e1, e2, corners, cd)[0], motion, mask, ridge)

    def fixed_w(yy):
        d, q = _design(yy, origin, e1, e2, corners, cd)
        r = jnp.einsum("mck,tk->tmc", d, w) - motion
        data = jnp.sum(jnp.where(mask[..., None], r, 0.0) ** 2) / jnp.sum(mask).astype(y.dtype)
        # the ridge's scale depends on y too: keep that dependence with w fixed
        pen = jnp.sum(_penalty(d, ridge)[None] * w ** 2) / jnp.sum(mask).astype(y.dtype)
        return data + pen + stiff * jnp.mean(jnp.sum((q - start) ** 2, -1))

    def with_pen(yy):
        d, _ = _design(yy, origin, e1, e2, corners, cd)
        ww = _ridge_weights(d, motion, mask, ridge)
        n = jnp.sum(mask).astype(y.dtype)
        return refine_loss(yy, *args) + jnp.sum(_penalty(d, ridge)[None] * ww ** 2) / n

    np.testing.assert_allclose(np.asarray(jax.grad(with_pen)(y)),
                               np.asarray(jax.grad(fixed_w)(y)), rtol=1e-6, atol=1e-9)


@pytest.fixture(scope="module")
def misplaced(face, bank):
    """A take whose markers sit on the bank's feature vertices, and a map that puts the mouth
    and brow markers 2-4 mm away from them (on the surface)."""
    st = datasets.synthetic_take(n_frames=160, seed=2, face=face, weights="box", noise=0.0)
    names = list(bank.feature_names)
    truth = fm.MarkerMap.from_vertex_ids(names, np.asarray(bank.feature_idx))
    neutral = np.asarray(bank.neutral, np.float64)
    faces = np.asarray(bank.faces)
    rng = np.random.default_rng(5)
    ids, ws = [], []
    for v in np.asarray(bank.feature_idx):
        # a triangle 2-4 mm away, barycentric centre
        c = neutral[faces].mean(1)
        d = np.linalg.norm(c - neutral[v], axis=1)
        cand = np.flatnonzero((d > 0.2) & (d < 0.4))
        f = faces[rng.choice(cand)]
        ids.append(f)
        ws.append(np.full(3, 1 / 3))
    start = fm.MarkerMap(tuple(names), np.asarray(ids, np.int32), np.asarray(ws),
                         np.zeros(len(names)))
    return st, truth, start


@pytest.mark.slow
def test_refine_moves_misplaced_markers_toward_the_truth(bank, misplaced):
    st, truth, start = misplaced
    r = fm.refine_marker_map(st.take, bank, start, reference_frame=st.reference_frame,
                             frames=160, stiffness=0.0, rounds=4)
    neutral = np.asarray(bank.neutral)
    err0 = np.linalg.norm(start.positions(neutral) - truth.positions(neutral), axis=1)
    err1 = np.linalg.norm(r.marker_map.positions(neutral) - truth.positions(neutral), axis=1)
    # only motion tells where a marker is: the markers the bank's examples move by > 3 mm
    fv = np.asarray(bank.feature_idx)
    amp = np.linalg.norm(np.asarray(bank.examples)[:, fv] - neutral[fv], axis=-1).max(0)
    moving = amp > 0.3
    assert moving.sum() >= 15
    assert err0[moving].mean() > 0.25
    assert err1[moving].mean() < 0.5 * err0[moving].mean()
    # a marker no example moves gives no gradient: it stays where it was
    np.testing.assert_allclose(r.moved[amp == 0], 0.0, atol=1e-5)
    assert r.residual[-1] < 0.5 * r.residual[0]
    assert r.marker_map.names == start.names
    np.testing.assert_allclose(r.marker_map.weights.sum(1), 1.0, atol=1e-9)
    # the points stay on the face: barycentric weights of real triangles
    assert (r.marker_map.weights >= 0).all()


@pytest.mark.slow
def test_stiffness_keeps_points_near_the_start(bank, misplaced):
    st, _, start = misplaced
    free = fm.refine_marker_map(st.take, bank, start, reference_frame=st.reference_frame,
                                frames=60, stiffness=0.0, rounds=1)
    stiff = fm.refine_marker_map(st.take, bank, start, reference_frame=st.reference_frame,
                                 frames=60, stiffness=100.0, rounds=1)
    assert stiff.moved.mean() < 0.2 * free.moved.mean()


def test_bad_input(bank, misplaced):
    st, _, start = misplaced
    with pytest.raises(ValueError, match="frames"):
        fm.refine_marker_map(st.take, bank, start, frames=0)
    with pytest.raises(ValueError, match="stiffness"):
        fm.refine_marker_map(st.take, bank, start, stiffness=-1.0)
    with pytest.raises(ValueError, match="marker_map"):
        fm.refine_marker_map(st.take, bank, None)
    with pytest.raises(ValueError, match="rigid"):
        fm.refine_marker_map(st.take, bank, start, rigid=["nope", "nada", "nix"])


@pytest.mark.slow
def test_calibrate_refine_markers_solves_other_takes_better(face, bank, misplaced):
    st, _, start = misplaced
    kw = dict(marker_map=start, solver=fm.LSQ(constraint="box"),
              reference_frame=st.reference_frame)
    plain = fm.calibrate(st.take, bank, **kw)
    refined = fm.calibrate(st.take, bank, refine="markers", **kw)
    assert refined.features.names == plain.features.names
    assert not np.allclose(np.asarray(refined.features.neutral),
                           np.asarray(plain.features.neutral))
    # another take of the same face: the refined calibration's solve fits it better
    other = datasets.synthetic_take(n_frames=60, seed=9, face=face, weights="box", noise=0.0)
    e = [float(np.nanmean(np.asarray(fm.reconstruct(other.take, c).fitness)))
         for c in (plain, refined)]
    assert e[1] < 0.7 * e[0]
    # the default hybrid keeps the refinement's ridge (not one cross-validated on the take the
    # points were fitted to); a ridge the user gives is kept
    h = fm.calibrate(st.take, bank, marker_map=start, reference_frame=st.reference_frame,
                     refine="markers")
    assert isinstance(h.solver, fm.Hybrid) and h.state.ridge == fm.calibration.REFINE_RIDGE
    assert fm.calibrate(st.take, bank, marker_map=start, reference_frame=st.reference_frame,
                        refine="markers", solver=fm.Hybrid(ridge=0.2)).state.ridge == 0.2
    with pytest.raises(ValueError, match="refine"):
        fm.calibrate(st.take, bank, refine="everything", **kw)


@pytest.mark.slow
def test_cli_calibrate_refine_markers_is_the_api(face, bank, misplaced, tmp_path, capsys):
    from facemocap_jax.cli import main

    st, _, _ = misplaced
    c3d = tmp_path / "rom.c3d"
    fm.save_c3d(st.take, c3d)
    cal = tmp_path / "cal.npz"
    assert main(["calibrate", str(c3d), "--solver", "lsq", "--constraint", "box",
                 "--reference", str(st.reference_frame), "--refine", "markers",
                 "-o", str(cal)]) == 0
    assert f"wrote {cal}" in capsys.readouterr().out
    api = fm.calibrate(fm.load_c3d(c3d), bank, solver=fm.LSQ(constraint="box"),
                       reference_frame=st.reference_frame, refine="markers")
    got = fm.load_calibration(cal)
    np.testing.assert_allclose(np.asarray(got.features.neutral),
                               np.asarray(api.features.neutral), atol=1e-6)

"""Many takes on Dask: fm.reconstruct_many and facemocap reconstruct --scheduler.

A LocalCluster of 2 worker processes (one thread each) on this machine; 3 takes, one corrupt:
two outputs equal to the serial fm.reconstruct ones, one clear error record, nothing stopped.
"""

from __future__ import annotations

import numpy as np
import pytest

import facemocap_jax as fm
from facemocap_jax import datasets
from facemocap_jax.cli import main

pytest.importorskip("distributed")

OPTIONS = {"solver": fm.LSQ(), "reference_frame": 0}


@pytest.fixture(scope="module")
def bank():
    return fm.databank_from_synthetic(datasets.synthetic_face(),
                                      feature_names=fm.mpeg4.DEFAULT_MARKERS)


@pytest.fixture(scope="module")
def takes(tmp_path_factory):
    d = tmp_path_factory.mktemp("takes")
    paths = []
    for seed in (1, 2):
        st = datasets.synthetic_take(n_frames=48, seed=seed, weights="convex", noise=0.01)
        p = d / f"take{seed}.c3d"
        fm.save_c3d(st.take, p)
        paths.append(p)
    bad = d / "corrupt.c3d"
    bad.write_bytes(b"\x02P" + bytes(range(256)) * 4)
    return [paths[0], bad, paths[1]]


@pytest.fixture(scope="module")
def cluster():
    from distributed import LocalCluster

    with LocalCluster(processes=True, n_workers=2, threads_per_worker=1,
                      dashboard_address=None) as c:
        yield c


@pytest.mark.slow
def test_reconstruct_many_matches_serial_and_reports_the_bad_take(cluster, takes, bank,
                                                                  tmp_path):
    from distributed import Client

    with Client(cluster) as client:
        recs = fm.reconstruct_many(takes, bank, out=tmp_path, fmt="npz", client=client,
                                   progress=False, **OPTIONS)
    assert [r["path"] for r in recs] == [str(p) for p in takes]
    assert [r["status"] for r in recs] == ["ok", "failed", "ok"]
    bad = recs[1]
    assert "corrupt.c3d" in bad["error"] or "C3D" in bad["error"], bad["error"]
    assert bad["output"] is None and not (tmp_path / "corrupt.npz").exists()
    for path, rec in zip(takes[::2], recs[::2]):
        assert rec["error"] is None and rec["frames"] == 48 and rec["valid"] == 1.0
        assert rec["output"] == str((tmp_path / f"{path.stem}.npz").resolve())
        got = fm.load_animation(rec["output"])
        serial = fm.reconstruct(fm.load_markers(path), bank, **OPTIONS)
        np.testing.assert_allclose(np.asarray(got.coefficients),
                                   np.asarray(serial.animation.coefficients), atol=1e-5)
        np.testing.assert_array_equal(np.asarray(got.valid), np.asarray(serial.valid))
        assert rec["residual_mm"] == pytest.approx(serial.report()["residual_mm"]["rms"],
                                                   rel=1e-4)


@pytest.mark.slow
def test_cli_scheduler_address_and_no_output(cluster, takes, bank, tmp_path, capsys):
    rc = main(["reconstruct", *map(str, takes), "--databank", "synthetic", "-o", str(tmp_path),
               "--format", "glb", "--solver", "lsq", "--reference", "0",
               "--scheduler", cluster.scheduler_address])
    cap = capsys.readouterr()
    assert rc == 1
    assert "2 of 3 takes reconstructed" in cap.out and "FAILED" in cap.out
    assert "corrupt.c3d: error:" in cap.err
    # a line as each take finishes (and when it starts, from the worker's event)
    for name in ("take1.c3d", "take2.c3d"):
        assert any(line.startswith(f"facemocap reconstruct: finished {name} (") and
                   ": ok, 48 frames in " in line for line in cap.err.splitlines()), cap.err
    assert "finished corrupt.c3d (" in cap.err and "FAILED" in cap.err
    assert "facemocap reconstruct: started " in cap.err
    assert sorted(p.name for p in tmp_path.glob("*.glb")) == ["take1.glb", "take2.glb"]
    # out=None: the animations come back in the records (the workers' kernels are warm)
    recs = fm.reconstruct_many(takes[::2], bank, client=cluster.scheduler_address,
                               progress=False, **OPTIONS)
    assert all(r["status"] == "ok" and r["output"] is None for r in recs)
    serial = fm.reconstruct(fm.load_markers(takes[0]), bank, **OPTIONS)
    np.testing.assert_allclose(np.asarray(recs[0]["animation"].coefficients),
                               np.asarray(serial.animation.coefficients), atol=1e-5)


def test_reconstruct_many_with_a_calibration_matches_serial(cluster, takes, bank):
    """One calibration for every take: the same numbers as fm.reconstruct(take, calibration)."""
    cal = fm.calibrate(fm.load_markers(takes[0]), bank, solver=fm.LSQ(), reference_frame=0)
    recs = fm.reconstruct_many(takes[::2], cal, client=cluster.scheduler_address,
                               progress=False)
    assert [r["status"] for r in recs] == ["ok", "ok"]
    for path, r in zip(takes[::2], recs):
        serial = fm.reconstruct(fm.load_markers(path), cal)
        np.testing.assert_allclose(np.asarray(r["animation"].coefficients),
                                   np.asarray(serial.animation.coefficients), atol=1e-5)
        np.testing.assert_array_equal(np.asarray(r["animation"].valid), np.asarray(serial.valid))


def test_reconstruct_many_checks_arguments_first(takes, bank, tmp_path):
    with pytest.raises(ValueError, match="paths must be a sequence"):
        fm.reconstruct_many(str(takes[0]), bank, **OPTIONS)
    with pytest.raises(ValueError, match="source must be a facemocap_jax.Calibration or Databank"):
        fm.reconstruct_many(takes, "bank", **OPTIONS)
    with pytest.raises(ValueError, match="reconstruct_options"):
        fm.reconstruct_many(takes, bank, solver=fm.LSQ(), soler="ga")
    with pytest.raises(ValueError, match="GA needs a PRNG key"):  # before any worker starts
        fm.reconstruct_many(takes, bank, solver=fm.GA(), reference_frame=0)
    with pytest.raises(ValueError, match=r"solver='lsq' is now fm\.LSQ"):
        fm.reconstruct_many(takes, bank, solver="lsq", reference_frame=0)
    cal = fm.calibrate(fm.load_markers(takes[0]), bank, solver=fm.LSQ(), reference_frame=0)
    with pytest.raises(ValueError, match="fixed by the calibration"):
        fm.reconstruct_many(takes, cal, reference_frame=0)
    with pytest.raises(ValueError, match="fmt"):
        fm.reconstruct_many(takes, bank, fmt="obj", **OPTIONS)
    with pytest.raises(ValueError, match="log must be a callable"):
        fm.reconstruct_many(takes, bank, log="stderr", **OPTIONS)
    # output files are checked before any worker starts: suffix, folder
    with pytest.raises(ValueError, match="out files must end in one of"):
        fm.reconstruct_many(takes[:1], bank, out=tmp_path / "out.xyz", **OPTIONS)
    with pytest.raises(ValueError, match="does not exist"):
        fm.reconstruct_many(takes[:1], bank, out=tmp_path / "missing" / "o.glb", **OPTIONS)
    with pytest.raises(ValueError, match="out files must end in one of"):
        fm.reconstruct_many(takes, bank, out=[tmp_path / f"{i}.obj" for i in range(3)],
                            **OPTIONS)
    assert list(tmp_path.iterdir()) == []
    same = [takes[0], takes[0]]
    with pytest.raises(ValueError, match="share the file names"):
        fm.reconstruct_many(same, bank, out=tmp_path, **OPTIONS)


@pytest.mark.slow
@pytest.mark.real_data
def test_reconstruct_many_writes_live_link_csv(cluster, data_dir, tmp_path, capsys):
    """fmt="livelink" (and the CLI's --format livelink --scheduler): the workers write the
    Live Link Face CSV of each take, equal to the serial one."""
    take = fm.datasets.load_animface(data_dir, take="Jaw").frames(0, 150)
    c3d = tmp_path / "jaw.c3d"
    fm.save_c3d(take, c3d)
    ict = fm.databank_from_ict(data_dir / "ict" / "ict_facekit_face.npz", bank="shapes53")
    opts = dict(solver=fm.LSQ(constraint="box"), marker_map=fm.animface_ict_map(),
                rigid=fm.mpeg4.ANIMFACE_RIGID, scale_pairs=fm.ANIMFACE_SCALE_PAIRS)
    out = tmp_path / "out"
    recs = fm.reconstruct_many([c3d], ict, out=out, fmt="livelink",
                               client=cluster.scheduler_address, progress=False, **opts)
    assert recs[0]["status"] == "ok" and recs[0]["output"] == str((out / "jaw.csv").resolve())
    got = fm.load_livelink(out / "jaw.csv")
    serial = tmp_path / "serial.csv"
    fm.save_animation(fm.reconstruct(fm.load_c3d(c3d), ict, **opts).animation, serial,
                      format="livelink")
    want = fm.load_livelink(serial)
    assert got.names == want.names == fm.arkit.LIVELINK_CSV_COLUMNS
    np.testing.assert_allclose(got.values, want.values, atol=1e-5)
    assert np.abs(got.values[:, got.names.index("JawOpen")]).max() > 0.1
    # the command line: --format livelink with --scheduler
    cli_out = tmp_path / "cli"
    rc = main(["reconstruct", str(c3d), f"ict:{data_dir / 'ict' / 'ict_facekit_face.npz'}",
               "--marker-map", "animface", "--solver", "lsq", "--constraint", "box",
               "-o", str(cli_out), "--format", "livelink",
               "--scheduler", cluster.scheduler_address])
    assert rc == 0, capsys.readouterr().err
    np.testing.assert_allclose(fm.load_livelink(cli_out / "jaw.csv").values, want.values,
                               atol=1e-5)

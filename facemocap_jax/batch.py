"""Many takes on a Dask cluster: one task per take, the databank sent once to every worker.

A studio's library of takes outgrows one process and one machine; frames are independent given
the databank, and so are takes. :func:`reconstruct_many` runs :func:`~facemocap_jax.reconstruct`
once per take on a ``dask.distributed`` cluster:

- the databank is scattered to every worker once (``broadcast=True``), not sent with each task;
- each worker is one process with one thread, so the takes it runs one after the other reuse
  the kernels it compiled (a take of a new length compiles the solver for that length, unless
  the solver works in fixed frame chunks);
- each task reads its take, reconstructs it and writes its output itself (atomic writes, see
  :func:`~facemocap_jax.save_animation`), so only a small record travels back;
- a take that fails (unreadable file, too few markers...) becomes an error record and the other
  takes go on; lost workers are retried by Dask (``distributed.scheduler.allowed-failures``).

Without a client a ``LocalCluster`` of worker processes on this machine is started and closed
afterwards. Needs the optional dependency: ``pip install "facemocap_jax[cluster]"``.
"""

from __future__ import annotations

import inspect
import os
import socket
import time
import uuid
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ._validate import check_option
from .calibration import Calibration
from .io import animation_formats
from .mpeg4 import HEAD_MARKERS, rename_take
from .types import Databank

__all__ = ["reconstruct_many"]



def _output_paths(paths: list[str], out, fmt: str) -> list[Path | None]:
    """One absolute output path per take (None: keep the animation in the record)."""
    if out is None:
        return [None] * len(paths)
    if isinstance(out, (str, os.PathLike)):
        o = Path(out)
        if len(paths) == 1 and o.suffix and not o.is_dir():
            return [_check_file_out(o)]
        if o.exists() and not o.is_dir():
            raise ValueError(f"out must be a folder for {len(paths)} takes, got the file "
                             f"{str(out)!r}")
        stems = [Path(p).stem for p in paths]
        dup = sorted({s for s in stems if stems.count(s) > 1})
        if dup:
            raise ValueError(f"takes share the file names {dup}; give them different names or "
                             "pass one output path per take")
        o.mkdir(parents=True, exist_ok=True)
        ext = "csv" if fmt == "livelink" else fmt
        return [(o / f"{s}.{ext}").resolve() for s in stems]
    if isinstance(out, Sequence) and not isinstance(out, (bytes, bytearray)):
        outs = list(out)
        if len(outs) != len(paths) or not all(isinstance(x, (str, os.PathLike)) for x in outs):
            raise ValueError(f"out must be a folder, or one output path per take ({len(paths)}),"
                             f" got {len(outs)} entries")
        return [_check_file_out(Path(x)) for x in outs]
    raise ValueError(f"out must be None, a folder or a sequence of paths, got "
                     f"{type(out).__name__}")


def _check_file_out(p: Path) -> Path:
    """An output file, checked before any worker starts: a writer's suffix, an existing
    folder. Returns the absolute path."""
    suffixes = [x for x in animation_formats("write") if x.startswith(".")]
    if p.is_dir():
        raise ValueError(f"out names the folder {str(p)!r}; give file names or one folder")
    if p.suffix.lower() not in suffixes:
        raise ValueError(f"out files must end in one of {', '.join(suffixes)}, got {str(p)!r}")
    if not p.resolve().parent.is_dir():
        raise ValueError(f"the folder of {str(p)!r} does not exist: {str(p.parent)!r}")
    return p.resolve()


def _record(path, **kw) -> dict:
    rec = {"path": str(path), "status": "ok", "frames": 0, "valid": None, "residual_mm": None,
           "seconds": 0.0, "output": None, "error": None, "worker": None}
    rec.update(kw)
    return rec


def _reconstruct_take(path: str, source, output: Path | None, rename: str,
                      report: bool, options: dict, topic: str | None = None,
                      writer: str | None = None) -> dict:
    """One task, on a worker: read, reconstruct, write; never raises for a bad take. With a
    ``topic``, a start event is sent to the client (``Client.subscribe_topic``)."""
    from .io import load_markers, save_animation
    from .pipeline import reconstruct
    from .report import save_report

    t0 = time.perf_counter()
    worker = f"{socket.gethostname()}:{os.getpid()}"
    if topic is not None:
        try:
            from distributed import get_worker

            get_worker().log_event(topic, {"path": str(path), "worker": worker})
        except Exception:  # not on a worker (or an old scheduler): no start line
            pass
    try:
        take = load_markers(path)
        if isinstance(source, Calibration):
            rigid, nose = source.alignment.rigid, source.alignment.nose
        else:
            rigid, nose = options.get("rigid") or HEAD_MARKERS, options.get("nose")
        take = rename_take(take, rename, rigid=rigid, nose=nose)
        rec = reconstruct(take, source, **options)
        anim = rec.performer if rec.performer is not None else rec.animation
        rep = rec.report()
        extra = {}
        if output is None:
            extra["animation"] = anim
        else:
            save_animation(anim, output, format=writer)
            if report:
                save_report(rep, output.with_name(output.stem + "_report.json"))
        return _record(path, frames=take.n_frames, valid=float(np.asarray(rec.valid).mean()),
                       residual_mm=rep["residual_mm"]["rms"],
                       seconds=time.perf_counter() - t0,
                       output=None if output is None else str(output), worker=worker, **extra)
    except Exception as err:  # one bad take is a record, not the end of the batch
        return _record(path, status="failed", error=f"{type(err).__name__}: {err}",
                       seconds=time.perf_counter() - t0, worker=worker)


def _check_options(options: dict) -> None:
    from .pipeline import reconstruct

    allowed = [n for n, p in inspect.signature(reconstruct).parameters.items()
               if p.kind is inspect.Parameter.KEYWORD_ONLY]
    bad = sorted(set(options) - set(allowed))
    if bad:
        raise ValueError(f"reconstruct_options must be keyword options of fm.reconstruct "
                         f"({', '.join(allowed)}), got {bad}")
    if "solver" in options:  # an unusable solver fails here, not on every worker
        from .solvers import check_solver

        check_solver(options["solver"]).check()


def reconstruct_many(paths, source: Databank | Calibration, *, out=None, fmt: str = "glb", client=None,
                     n_workers: int | None = None, rename: str = "none", report: bool = False,
                     progress: bool = True, log=None, **reconstruct_options) -> list[dict]:
    """Reconstruct many takes on a Dask cluster, one task per take.

    Parameters
    ----------
    paths : sequence of str or os.PathLike
        Take files (``.c3d``, ``.trc``, ``.csv``, AnimFace ``.npz``). On a cluster of several
        machines they (and ``out``) must be on a file system every worker sees.
    source : Calibration or Databank
        A performer's :class:`~facemocap_jax.Calibration` (every take solved with it, the same
        compiled programs on every worker), or a databank (each take calibrates itself, as in
        :func:`~facemocap_jax.reconstruct`). Scattered once to every worker
        (``client.scatter(..., broadcast=True)``).
    out : str, os.PathLike, sequence of paths or None
        A folder (created; ``<take stem>.<fmt>`` in it), a file for a single take, or one
        output path per take. ``None``: nothing is written and each record holds the result's
        ``animation`` (sent back to this process).
    fmt : str
        Output format: a suffix of the writer registry (``fm.io.animation_formats("write")``:
        glb, gltf, npz, csv, c3d, usdc, ...) for the files of a folder ``out``, or
        ``"livelink"``: Live Link Face CSVs of the ARKit curves (``<take stem>.csv``, also for
        file paths in ``out``; the bank's shapes must map onto ARKit).
    client : dask.distributed.Client, str or None
        The cluster to use: a client, or a scheduler address (``"tcp://host:8786"``) to connect
        to (closed afterwards). ``None``: a ``LocalCluster`` of ``n_workers`` worker processes
        (one thread each) on this machine, closed afterwards.
    n_workers : int, optional
        Worker processes of the local cluster (default ``min(len(paths), os.cpu_count())``).
    rename : {"none", "animface"}
        Map AnimFace marker names to MPEG-4 before reconstructing.
    report : bool
        Also write each take's report (:func:`~facemocap_jax.take_report`) as
        ``<output stem>_report.json`` next to its output.
    progress : bool
        Show a tqdm progress bar (stderr) while the takes complete.
    log : callable, optional
        Called with one line of text when a take starts on a worker (``"started TAKE on
        host:pid"``) and when it finishes (``"finished TAKE (i/n): ok, F frames in S s on
        host:pid"`` or ``"... FAILED: error"``); a long take is then visible before the bar
        moves. The CLI prints these to stderr.
    **reconstruct_options
        Passed to :func:`~facemocap_jax.reconstruct` for every take (with a databank:
        ``solver``, ``rigid``, ``marker_map``, ``performer_neutral``...; with a calibration only
        ``devices``), with reconstruct's own defaults.

    Returns
    -------
    records : list of dict, one per take in the order of ``paths``
        ``path``, ``status`` (``"ok"`` or ``"failed"``), ``frames``, ``valid`` (fraction of
        solved frames), ``residual_mm`` (RMS marker residual of the report), ``seconds`` (on
        the worker), ``output`` (the file written), ``error`` (the message of a failed take),
        ``worker`` (``host:pid``), and ``animation`` when ``out`` is None.

    Notes
    -----
    Workers keep their own JAX configuration: float64 (``jax_enable_x64``) must be turned on in
    the workers too (e.g. ``JAX_ENABLE_X64=1`` in their environment) to solve in float64.
    The local cluster starts its workers with ``spawn``: a script that calls this without a
    client must do so under ``if __name__ == "__main__":``. The first take on each worker pays
    that worker's compilation; later takes of the same length reuse it.
    """
    if isinstance(paths, (str, os.PathLike)) or not isinstance(paths, Sequence):
        raise ValueError(f"paths must be a sequence of take paths, got {type(paths).__name__}")
    paths = [p for p in paths]
    if not paths:
        raise ValueError("paths must hold at least one take, got an empty sequence")
    bad = [p for p in paths if not isinstance(p, (str, os.PathLike))]
    if bad:
        raise ValueError(f"paths must be str or os.PathLike, got {bad[:3]}")
    if not isinstance(source, (Databank, Calibration)):
        raise ValueError(f"source must be a facemocap_jax.Calibration or Databank, got "
                         f"{type(source).__name__}")
    if isinstance(source, Calibration):
        fixed = sorted(set(reconstruct_options) - {"devices"})
        if fixed:
            raise ValueError(f"{', '.join(fixed)}: fixed by the calibration (pass them to "
                             "fm.calibrate)")
    check_option(fmt, "fmt", [f for f in animation_formats("write", dot=False) if f != "<folder>"]
                 + ["livelink"])
    check_option(rename, "rename", ("none", "animface"))
    if n_workers is not None and (isinstance(n_workers, bool) or not isinstance(n_workers, int)
                                  or n_workers < 1):
        raise ValueError(f"n_workers must be a positive int or None, got {n_workers!r}")
    if log is not None and not callable(log):
        raise ValueError(f"log must be a callable or None, got {type(log).__name__}")
    _check_options(reconstruct_options)
    outputs = _output_paths([str(p) for p in paths], out, fmt)
    takes = [str(Path(p).resolve()) for p in paths]
    try:
        from distributed import Client, LocalCluster, as_completed
    except ImportError:
        raise ImportError('reconstruct_many needs dask.distributed: pip install '
                          '"facemocap_jax[cluster]"') from None
    from tqdm.auto import tqdm

    owned = []
    try:
        if client is None:
            cluster = LocalCluster(n_workers=n_workers or min(len(paths), os.cpu_count() or 1),
                                   threads_per_worker=1, processes=True,
                                   dashboard_address=None)
            owned.append(cluster)
            client = Client(cluster)
            owned.append(client)
        elif isinstance(client, str):
            client = Client(client)
            owned.append(client)
        bank = client.scatter(source, broadcast=True)
        tag = uuid.uuid4().hex[:8]
        topic = None
        if log is not None:
            topic = f"facemocap-take-start-{tag}"
            try:
                client.subscribe_topic(topic, lambda event: log(
                    f"started {Path(event[1]['path']).name} on {event[1]['worker']}"))
                owned.append(_Unsubscribe(client, topic))
            except Exception:  # no topics on this client: finish lines only
                topic = None
        writer = "livelink" if fmt == "livelink" else None
        futures = [client.submit(_reconstruct_take, t, bank, o, rename, report,
                                 reconstruct_options, topic, writer,
                                 key=f"facemocap-take-{tag}-{i}", pure=False)
                   for i, (t, o) in enumerate(zip(takes, outputs))]
        where = {f.key: i for i, f in enumerate(futures)}
        records: list[dict | None] = [None] * len(paths)
        bar = tqdm(total=len(paths), desc="takes", unit="take", disable=not progress)
        for done, fut in enumerate(as_completed(futures), 1):
            i = where[fut.key]
            try:
                records[i] = fut.result()
            except Exception as err:  # the task itself never raises: a lost worker did
                records[i] = _record(paths[i], status="failed",
                                     error=f"{type(err).__name__}: {err}")
            records[i]["path"] = str(paths[i])
            if log is not None:
                log(_finish_line(records[i], done, len(paths)))
            bar.update(1)
        bar.close()
    finally:
        for obj in reversed(owned):
            obj.close()
    return records


class _Unsubscribe:
    """Closing it ends the client's subscription to a topic (in :func:`reconstruct_many`'s
    ``owned`` list, closed before the client)."""

    def __init__(self, client, topic):
        self.client, self.topic = client, topic

    def close(self):
        try:
            self.client.unsubscribe_topic(self.topic)
        except Exception:
            pass


def _finish_line(r: dict, done: int, n: int) -> str:
    """The ``log`` line of a finished take."""
    name = Path(r["path"]).name
    where = f" on {r['worker']}" if r.get("worker") else ""
    if r["status"] == "ok":
        return (f"finished {name} ({done}/{n}): ok, {r['frames']} frames in "
                f"{r['seconds']:.1f} s{where}")
    return f"finished {name} ({done}/{n}): FAILED{where}: {r['error']}"


def _summary_table(records) -> str:
    """The CLI's summary table of :func:`reconstruct_many` records."""
    lines = [f"{'take':<32}{'status':>8}{'frames':>8}{'valid':>8}{'resid mm':>10}{'s':>7}"
             f"  output"]
    for r in records:
        res = "-" if r["residual_mm"] is None else f"{r['residual_mm']:.3g}"
        status = "ok" if r["status"] == "ok" else "FAILED"
        lines.append(f"{Path(r['path']).name[:31]:<32}{status:>8}{r['frames']:>8}"
                     f"{r['valid'] or 0.0:>8.1%}{res:>10}{r['seconds']:>7.1f}"
                     f"  {r['output'] or ''}")
    ok = sum(r["status"] == "ok" for r in records)
    lines.append(f"{ok} of {len(records)} takes reconstructed")
    return "\n".join(lines)

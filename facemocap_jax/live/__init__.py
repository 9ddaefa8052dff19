"""Live solving: calibrate once, solve each frame as it arrives, stream the result.

* :class:`LiveSolver` (``solver.py``): one frame at a time with a calibration, the offline
  math (``_frame.py``);
* sources (``sources.py``: ``replay:PATH``, ``osc://HOST:PORT``) and sinks (``sinks.py``:
  ``livelink://HOST:PORT``, ``osc://HOST:PORT``, the live viewer), one file per protocol,
  opened by URL (``registry.py``);
* :func:`run` (``session.py``): source -> solver -> sinks with counters, what ``facemocap
  live`` runs.

See docs/live.md.
"""

from .filter import OneEuro as OneEuro
from .solver import LiveBatch as LiveBatch
from .solver import LiveFrame as LiveFrame
from .solver import LiveSolver as LiveSolver

__all__ = ["LiveSolver", "LiveFrame", "LiveBatch", "OneEuro"]

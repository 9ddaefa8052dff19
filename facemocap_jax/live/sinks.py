"""Where solved frames go: one small interface, one file per protocol.

A sink is opened on a URL for a :class:`~facemocap_jax.live.LiveSolver` and receives every
solved :class:`~facemocap_jax.live.LiveFrame` (:meth:`Sink.send`). ``livelink://HOST:PORT``
(Unreal's Live Link Face UDP packets, ``livelink.py``), ``osc://HOST:PORT`` (``osc.py``), and
the live viewer (``_view.py``, ``--view``).
"""

from __future__ import annotations

__all__ = ["Sink"]


class Sink:
    """A consumer of solved frames (base class): ``from_url``, ``send``, ``close``."""

    #: What the ``listening`` line says.
    address: str = ""

    @classmethod
    def from_url(cls, url: str, solver) -> Sink:
        """Open the sink named by ``url`` for the frames of ``solver``."""
        raise NotImplementedError

    def send(self, frame) -> None:
        """Send one :class:`~facemocap_jax.live.LiveFrame` (never raises on network errors)."""
        raise NotImplementedError

    def close(self) -> None:
        """Release the socket / server."""

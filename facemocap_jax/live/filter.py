"""The One Euro filter (Casiez, Roussel and Vogel, CHI 2012) over a vector of channels.

Per channel, a first-order low-pass filter whose cutoff rises with the (low-passed) speed:
jitter is removed while the signal is slow, lag is small while it is fast::

    alpha(fc) = 1 / (1 + tau / te),  tau = 1 / (2 pi fc),  te = the sample interval
    dx  = (x - x_hat_prev) / te          (0 on the first sample)
    edx = alpha(d_cutoff) dx + (1 - alpha(d_cutoff)) edx_prev   (dx on the first sample)
    fc  = min_cutoff + beta |edx|
    x_hat = alpha(fc) x + (1 - alpha(fc)) x_hat_prev              (x on the first sample)

This is the authors' reference implementation (the ``OneEuroFilter`` package on PyPI, checked
against it in tests/test_live.py), vectorized with numpy over the channels; the sample interval
comes from the frame numbers (``frame / rate``).
"""

from __future__ import annotations

import math

import numpy as np

from .._validate import check_positive

__all__ = ["OneEuro"]


class OneEuro:
    """A One Euro filter over a vector of channels (stateful; one per stream).

    Parameters
    ----------
    rate : float
        Frames per second (the sample interval is ``(frame - last_frame) / rate``).
    min_cutoff : float > 0
        Cutoff (Hz) at rest: lower removes more jitter.
    beta : float >= 0
        Speed coefficient: higher follows fast motion with less lag.
    d_cutoff : float > 0
        Cutoff (Hz) of the speed estimate.
    """

    def __init__(self, rate: float, *, min_cutoff: float = 1.0, beta: float = 0.0,
                 d_cutoff: float = 1.0):
        self.rate = float(check_positive(rate, "rate"))
        self.min_cutoff = float(check_positive(min_cutoff, "min_cutoff"))
        self.beta = float(check_positive(beta, "beta", allow_zero=True))
        self.d_cutoff = float(check_positive(d_cutoff, "d_cutoff"))
        self.reset()

    def reset(self) -> None:
        """Forget the past (the next sample passes through unchanged)."""
        self._x = None
        self._dx = None
        self._frame = None

    @staticmethod
    def _alpha(cutoff, te):
        tau = 1.0 / (2 * math.pi * cutoff)
        return 1.0 / (1.0 + tau / te)

    def __call__(self, x, frame: int) -> np.ndarray:
        """Filter one sample.

        Parameters
        ----------
        x : (N,) float
            The channels at this frame.
        frame : int
            Its frame number (increasing).

        Returns
        -------
        (N,) float64
            The filtered channels.
        """
        x = np.asarray(x, np.float64)
        if self._x is None or self._x.shape != x.shape:
            self._x, self._dx, self._frame = x.copy(), np.zeros_like(x), int(frame)
            return x.copy()
        te = max(int(frame) - self._frame, 1) / self.rate
        self._frame = int(frame)
        dx = (x - self._x) / te
        ad = self._alpha(self.d_cutoff, te)
        self._dx = ad * dx + (1 - ad) * self._dx
        a = self._alpha(self.min_cutoff + self.beta * np.abs(self._dx), te)
        self._x = a * x + (1 - a) * self._x
        return self._x.copy()

"""JAX's compile log as a test helper: what XLA compiles inside a block."""

from __future__ import annotations

import logging
from contextlib import contextmanager

import jax

__all__ = ["compile_log", "compiled"]


@contextmanager
def compile_log():
    """Collect the messages of the functions XLA compiles inside the block (JAX's compile log)."""
    names: list[str] = []

    class _H(logging.Handler):
        def emit(self, record):
            msg = record.getMessage()
            if "Finished XLA compilation of" in msg or "Compiling " in msg:
                names.append(msg)

    h = _H(level=logging.DEBUG)
    loggers = [logging.getLogger("jax._src.dispatch"),
               logging.getLogger("jax._src.interpreters.pxla")]
    old = [lg.level for lg in loggers]
    for lg in loggers:
        lg.addHandler(h)
        lg.setLevel(logging.DEBUG)
    with jax.log_compiles(True):
        try:
            yield names
        finally:
            for lg, lv in zip(loggers, old):
                lg.removeHandler(h)
                lg.setLevel(lv)


def compiled(log: list[str]) -> list[str]:
    """The compilations of a :func:`compile_log` (one message each)."""
    return [m for m in log if "Finished XLA compilation of" in m]

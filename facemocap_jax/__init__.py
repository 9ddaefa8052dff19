"""facemocap_jax: dense facial animation from sparse motion-capture markers by surface blending.

Zhu & Lee, "Facial animation with motion capture based on surface blending", in JAX.
Public names are re-exported here, one stage per module::

    import facemocap_jax as fm
"""

from . import datasets as datasets
from . import mpeg4 as mpeg4
from .types import MarkerTake as MarkerTake
from .types import Mesh as Mesh

__version__ = "0.1.0"

__all__ = ["Mesh", "MarkerTake", "datasets", "mpeg4"]

# Each stage module defines its own __all__; its public names are re-exported here.
import importlib as _importlib

for _name in ("io", "markers", "rbf", "subdivision", "projection", "parameterize", "blending",
              "retarget", "pipeline"):
    try:
        _mod = _importlib.import_module(f".{_name}", __name__)
    except ModuleNotFoundError as _err:  # stage not written yet
        if _err.name != f"{__name__}.{_name}":
            raise
        continue
    for _pub in getattr(_mod, "__all__", ()):
        globals()[_pub] = getattr(_mod, _pub)
        __all__.append(_pub)
del _importlib, _name

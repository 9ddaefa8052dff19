"""An embedded synthetic face and take, and loaders for the public test data (by path).

Two kinds of data:

* **Procedural** (nothing read from disk, so ``facemocap demo`` runs on a fresh machine):
  :func:`synthetic_face` builds a small head/face mesh with MPEG-4 feature vertices, head-jig
  vertices and a few expression shapes; :func:`synthetic_take` animates it with known weights and
  known rigid head motion and samples the markers.
* **Real public data**, read from a folder laid out as ``../shared/data`` (see its READMEs):
  :func:`load_ict`, :func:`load_animface`, :func:`load_facecap`, :func:`load_lee_perry_smith`.
  The library ships none of it; every loader takes a path (to the file or to the data folder) and
  :func:`data_dir` finds the folder.

Units are centimetres throughout (the Lee Perry-Smith scan excepted: arbitrary units as stored).
Axes: +y up, +z out of the face, +x the subject's left.
"""

from ._public import ANIMFACE_TAKES as ANIMFACE_TAKES
from ._public import FaceCap as FaceCap
from ._public import ICTModel as ICTModel
from ._public import data_dir as data_dir
from ._public import facecap_to_ict_weights as facecap_to_ict_weights
from ._public import ict_identity as ict_identity
from ._public import load_animface as load_animface
from ._public import load_facecap as load_facecap
from ._public import load_ict as load_ict
from ._public import load_lee_perry_smith as load_lee_perry_smith
from ._synthetic import SYNTHETIC_EXPRESSIONS as SYNTHETIC_EXPRESSIONS
from ._synthetic import SyntheticFace as SyntheticFace
from ._synthetic import SyntheticTake as SyntheticTake
from ._synthetic import synthetic_face as synthetic_face
from ._synthetic import synthetic_take as synthetic_take

__all__ = [
    "data_dir", "ICTModel", "load_ict", "ict_identity", "load_animface", "ANIMFACE_TAKES",
    "FaceCap", "load_facecap", "facecap_to_ict_weights", "load_lee_perry_smith",
    "SyntheticFace", "synthetic_face", "SyntheticTake", "synthetic_take",
    "SYNTHETIC_EXPRESSIONS",
]

"""Head-motion removal on the real AnimFace takes: rigid-marker residuals after normalization.

AnimFace marker takes by Miguel Ramos Carretero (github.com/bigoMay/AnimFace), CC BY-SA 4.0,
converted; read from $FACEMOCAP_DATA (default ../shared/data). There is no head jig: the most
rigid markers (ForeHead_L, ForeHead_R, NoseTop) stand in for it and NoseHead is the nose tip.
"""

from __future__ import annotations

import numpy as np
from _harness import data_dir

import facemocap_jax as fm
from facemocap_jax import datasets, mpeg4


def main():
    data = data_dir()
    if data is None:
        raise SystemExit("the data folder is missing: set FACEMOCAP_DATA")
    print(f"{'take':<10}{'frames':>7}{'ref':>5}  {'rule':<6}{'RMS mm':>8}{'mean mm':>9}"
          f"{'p95 mm':>8}{'max mm':>8}")
    for name in datasets.ANIMFACE_TAKES:
        take = datasets.load_animface(data, take=name)
        for ref in (0, fm.select_reference_frame(take, rigid=mpeg4.ANIMFACE_RIGID)):
            for rule in ("rigid", "nose"):
                out = fm.normalize_markers(take, rigid=mpeg4.ANIMFACE_RIGID,
                                           nose=mpeg4.ANIMFACE_NOSE, reference_frame=ref,
                                           translation=rule)
                r = 10.0 * np.asarray(out.residual, np.float64)[np.asarray(out.valid)]
                print(f"{name:<10}{take.n_frames:>7}{ref:>5}  {rule:<6}{np.sqrt(np.mean(r**2)):>8.2f}"
                      f"{r.mean():>9.2f}{np.percentile(r, 95):>8.2f}{r.max():>8.2f}")


if __name__ == "__main__":
    main()

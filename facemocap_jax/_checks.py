"""Re-exports of :mod:`._validate` and :mod:`._memory` (the old home of both)."""

# transitional: removed once pipeline/solve/evaluate/batch/cli/report import the split modules

from __future__ import annotations

from ._memory import HOST_BLOCK as HOST_BLOCK
from ._memory import TRIM_FRAMES as TRIM_FRAMES
from ._memory import device_array as device_array
from ._memory import finite_points as finite_points
from ._memory import host_blocks as host_blocks
from ._memory import point_distances as point_distances
from ._memory import release_memory as release_memory
from ._validate import _shape_str as _shape_str
from ._validate import check_option as check_option
from ._validate import check_positive as check_positive
from ._validate import check_shape as check_shape
from ._validate import check_surface as check_surface
from ._validate import default_float as default_float
from ._validate import float_array as float_array
from ._validate import index_array as index_array
from ._validate import is_concrete as is_concrete

__all__: list[str] = []

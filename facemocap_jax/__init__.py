"""facemocap_jax: dense facial animation from sparse motion-capture markers by surface blending.

Zhu & Lee, "Facial animation with motion capture based on surface blending", in JAX. One module
per pipeline stage; their public names are re-exported here::

    import facemocap_jax as fm
    cal = fm.calibrate(fm.load_c3d("rom.c3d"), bank, rigid=[...])   # once per performer
    rec = fm.reconstruct(fm.load_c3d("take.c3d"), cal)
"""

from . import arkit as arkit
from . import datasets as datasets
from . import mpeg4 as mpeg4

# the persistent compilation cache (docs/scaling.md), turned on at the end of the imports
from ._cache import cache_dir as cache_dir
from ._cache import enable_cache as _enable_cache
from ._calfile import CalibrationFormatError as CalibrationFormatError

# arkit (ARKit curves, Live Link Face)
from .arkit import ArkitMap as ArkitMap
from .arkit import Curves as Curves
from .arkit import arkit_map as arkit_map
from .arkit import to_arkit as to_arkit

# batch (many takes on Dask)
from .batch import reconstruct_many as reconstruct_many

# blending
from .blending import GAResult as GAResult
from .blending import LSQResult as LSQResult
from .blending import blend as blend
from .blending import blend_features as blend_features
from .blending import blend_fitness as blend_fitness
from .blending import ga_blend as ga_blend
from .blending import lsq_blend as lsq_blend

# calibration
from .calibration import Calibration as Calibration
from .calibration import calibrate as calibrate
from .calibration import load_calibration as load_calibration
from .calibration import save_calibration as save_calibration

# corrective
from .corrective import Corrective as Corrective
from .corrective import learn_corrective as learn_corrective
from .databank import PAPER25_RECIPES as PAPER25_RECIPES
from .databank import databank_from_ict as databank_from_ict
from .databank import databank_from_meshes as databank_from_meshes
from .databank import databank_from_synthetic as databank_from_synthetic

# drive (ARKit curves -> animation)
from .drive import animation_from_curves as animation_from_curves

# evaluate
from .evaluate import DEFAULT_METHODS as DEFAULT_METHODS
from .evaluate import METHODS as METHODS
from .evaluate import Evaluation as Evaluation
from .evaluate import evaluate as evaluate

# features
from .features import ANIMFACE_ICT_ANCHORS as ANIMFACE_ICT_ANCHORS
from .features import ANIMFACE_ICT_MAP as ANIMFACE_ICT_MAP
from .features import ANIMFACE_SCALE_PAIRS as ANIMFACE_SCALE_PAIRS
from .features import FeaturePoints as FeaturePoints
from .features import MarkerMap as MarkerMap
from .features import animface_ict_map as animface_ict_map
from .features import eyelid_vertices as eyelid_vertices
from .features import feature_points as feature_points
from .features import marker_map as marker_map
from .io import C3DFormatError as C3DFormatError
from .io import MarkerFormatError as MarkerFormatError

# io
from .io import MeshFormatError as MeshFormatError
from .io import load_animation as load_animation
from .io import load_c3d as load_c3d
from .io import load_livelink as load_livelink
from .io import load_marker_csv as load_marker_csv
from .io import load_markers as load_markers
from .io import load_mesh as load_mesh
from .io import load_trc as load_trc
from .io import load_usd as load_usd
from .io import save_animation as save_animation
from .io import save_c3d as save_c3d
from .io import save_livelink as save_livelink
from .io import save_marker_csv as save_marker_csv
from .io import save_markers as save_markers
from .io import save_mesh as save_mesh
from .io import save_obj_sequence as save_obj_sequence
from .io import save_trc as save_trc
from .io import save_usd as save_usd

# live (calibrate once, solve each frame as it arrives)
from .live import LiveBatch as LiveBatch
from .live import LiveFrame as LiveFrame
from .live import LiveSolver as LiveSolver
from .live import OneEuro as OneEuro

# markers
from .markers import NormalizedTake as NormalizedTake
from .markers import RigidFit as RigidFit
from .markers import fit_rigid as fit_rigid
from .markers import normalize_markers as normalize_markers
from .markers import scale_factor as scale_factor

# neutral
from .neutral import select_neutral_frame as select_neutral_frame
from .neutral import select_reference_frame as select_reference_frame

# parameterize
from .parameterize import ParameterizeResult as ParameterizeResult
from .parameterize import decimate_face as decimate_face
from .parameterize import parameterize as parameterize
from .parameterize import snap_landmarks as snap_landmarks

# pipeline
from .pipeline import reconstruct as reconstruct
from .pipeline import solve_targets as solve_targets

# plausibility (a take read in the wrong unit)
from .plausibility import TakeUnitsError as TakeUnitsError
from .plausibility import marker_extent as marker_extent

# projection
from .projection import CylIndex as CylIndex
from .projection import ProjectionInfo as ProjectionInfo
from .projection import cylindrical_index as cylindrical_index
from .projection import project_cylindrical as project_cylindrical
from .projection import project_cylindrical_info as project_cylindrical_info
from .projection import snap_to_surface as snap_to_surface
from .rbf import RBF_KERNELS as RBF_KERNELS

# rbf
from .rbf import RBFWarp as RBFWarp
from .rbf import rbf_apply as rbf_apply
from .rbf import rbf_deform as rbf_deform
from .rbf import rbf_fit as rbf_fit

# refine
from .refine import RefinedMap as RefinedMap
from .refine import refine_marker_map as refine_marker_map

# report
from .report import save_report as save_report
from .report import save_report_png as save_report_png
from .report import take_report as take_report

# retarget
from .retarget import CloneMap as CloneMap
from .retarget import CloneResult as CloneResult
from .retarget import Correspondence as Correspondence
from .retarget import apply_clone as apply_clone
from .retarget import build_correspondence as build_correspondence
from .retarget import clone_map as clone_map
from .retarget import clone_motion as clone_motion
from .retarget import fit_neutral_from_markers as fit_neutral_from_markers
from .retarget import local_frames as local_frames

# solvers
from .solvers import GA as GA
from .solvers import LSQ as LSQ
from .solvers import RIDGE_GRID as RIDGE_GRID
from .solvers import SOLVERS as SOLVERS
from .solvers import SYMMETRY_GRID as SYMMETRY_GRID
from .solvers import Hybrid as Hybrid
from .solvers import HybridState as HybridState
from .solvers import MarkerFit as MarkerFit
from .solvers import Solution as Solution
from .solvers import Solver as Solver
from .solvers import fit_markers as fit_markers

# subdivision
from .subdivision import LoopOperator as LoopOperator
from .subdivision import apply_loop_operator as apply_loop_operator
from .subdivision import loop_reference_permutation as loop_reference_permutation
from .subdivision import loop_subdivide as loop_subdivide
from .subdivision import loop_subdivision_operator as loop_subdivision_operator

# subjects (Vicon Subject:Marker labels)
from .subjects import resolve_subject as resolve_subject
from .subjects import strip_subject as strip_subject
from .subjects import take_subjects as take_subjects

# targets
from .targets import Alignment as Alignment
from .targets import Targets as Targets
from .targets import align_take as align_take
from .targets import align_to_databank as align_to_databank
from .targets import take_targets as take_targets
from .types import CORRECTIVE as CORRECTIVE
from .types import Animation as Animation
from .types import Databank as Databank
from .types import MarkerTake as MarkerTake
from .types import Mesh as Mesh
from .types import Reconstruction as Reconstruction
from .types import Status as Status

# viewer
from .viewer import save_viewer as save_viewer
from .viewer import show as show
from .viewer import viewer_html as viewer_html

_enable_cache()  # once, at import: nothing above compiles

__version__ = "0.2.0"

__all__ = [
    "Mesh", "MarkerTake", "Databank", "datasets", "mpeg4", "MeshFormatError", "MarkerFormatError",
    "C3DFormatError", "Animation", "load_mesh", "save_mesh", "save_animation", "load_animation",
    "save_obj_sequence", "load_c3d", "save_c3d", "load_trc", "save_trc", "load_marker_csv",
    "save_marker_csv", "load_markers", "save_markers", "save_usd", "load_usd",
    "NormalizedTake", "RigidFit",
    "normalize_markers", "select_reference_frame", "select_neutral_frame", "fit_rigid", "scale_factor", "RBFWarp",
    "rbf_fit", "rbf_apply", "rbf_deform", "RBF_KERNELS", "LoopOperator",
    "loop_subdivision_operator", "loop_subdivide", "apply_loop_operator",
    "loop_reference_permutation", "CylIndex", "ProjectionInfo", "cylindrical_index",
    "project_cylindrical", "project_cylindrical_info", "snap_to_surface", "ParameterizeResult",
    "decimate_face", "parameterize", "snap_landmarks", "GAResult", "LSQResult", "blend",
    "blend_features", "ga_blend", "lsq_blend", "blend_fitness", "databank_from_meshes",
    "databank_from_ict", "databank_from_synthetic", "PAPER25_RECIPES", "CloneMap", "CloneResult",
    "Correspondence", "build_correspondence", "clone_map", "apply_clone", "clone_motion",
    "fit_neutral_from_markers", "local_frames", "Reconstruction", "reconstruct",
    "align_to_databank", "take_report", "save_report", "save_report_png", "save_viewer", "show",
    "viewer_html", "reconstruct_many", "Status",
    "MarkerMap", "marker_map", "eyelid_vertices", "feature_points", "FeaturePoints",
    "ANIMFACE_ICT_ANCHORS", "ANIMFACE_ICT_MAP", "ANIMFACE_SCALE_PAIRS", "animface_ict_map",
    "MarkerFit", "fit_markers", "SOLVERS", "RIDGE_GRID", "SYMMETRY_GRID", "Solver", "Solution",
    "Hybrid", "HybridState", "LSQ", "GA", "Calibration", "calibrate", "save_calibration",
    "load_calibration", "Alignment", "Targets", "CORRECTIVE", "solve_targets", "align_take",
    "take_targets", "strip_subject", "resolve_subject", "take_subjects", "TakeUnitsError",
    "marker_extent", "CalibrationFormatError",
    "Evaluation", "evaluate", "METHODS", "DEFAULT_METHODS",
    "RefinedMap", "refine_marker_map", "Corrective", "learn_corrective",
    "arkit", "Curves", "ArkitMap", "arkit_map", "to_arkit", "load_livelink", "save_livelink",
    "animation_from_curves",
    "live", "LiveSolver", "LiveFrame", "LiveBatch", "OneEuro",
    "cache_dir",
]

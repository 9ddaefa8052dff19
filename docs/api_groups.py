"""The API reference's grouping: every name of ``facemocap_jax.__all__``, once, in one table.

``docs/conf.py`` writes one page per group from :data:`GROUPS` (``docs/api/<slug>.rst``) and
``tests/test_docs.py`` compares the built pages with ``__all__``. A public name missing here, or
a name here that is not public, fails the build (:func:`check`): add a new name to its group's
section below. A group with no names gets no page.
"""

from __future__ import annotations

# (slug, title, intro, sections); a section is (heading or "", names). Order is page order.
GROUPS: list[tuple[str, str, str, list[tuple[str, tuple[str, ...]]]]] = [
    ("types", "Types",
     "The data types every stage passes around: pytrees with array leaves (equinox modules).",
     [("", ("Mesh", "MarkerTake", "Databank", "Animation", "Reconstruction", "Status",
            "CORRECTIVE"))]),
    ("io", "Input and output",
     "Marker takes (C3D, TRC, CSV) and meshes (OBJ, PLY, GLB, STL, OFF). Guide: :doc:`../io`.",
     [("Marker takes", ("load_markers", "save_markers", "load_c3d", "save_c3d", "load_trc",
                        "save_trc", "load_marker_csv", "save_marker_csv")),
      ("Meshes", ("load_mesh", "save_mesh")),
      ("Errors", ("MeshFormatError", "MarkerFormatError", "C3DFormatError"))]),
    ("data", "Data sets",
     "The embedded synthetic face and take, and loaders for the public data by path.",
     [("", ("datasets",))]),
    ("parameterization", "Consistent parameterization",
     "Paper section 2: one mesh topology for every databank face. Guide: "
     ":doc:`../parameterization`.",
     [("RBF warp (rbf)", ("RBFWarp", "rbf_fit", "rbf_apply", "rbf_deform", "RBF_KERNELS")),
      ("Loop subdivision (subdivision)", ("LoopOperator", "loop_subdivision_operator",
                                          "loop_subdivide", "apply_loop_operator",
                                          "loop_reference_permutation")),
      ("Cylindrical projection (projection)", ("CylIndex", "ProjectionInfo", "cylindrical_index",
                                               "project_cylindrical",
                                               "project_cylindrical_info", "snap_to_surface")),
      ("The whole step (parameterize)", ("ParameterizeResult", "parameterize", "decimate_face",
                                         "snap_landmarks")),
      ("Databanks (databank)", ("databank_from_meshes", "databank_from_ict",
                                "databank_from_synthetic", "PAPER25_RECIPES"))]),
    ("normalization", "Marker normalization",
     "Paper sections 3 and 4.1: the head's rigid motion out, the scale in, the targets for the "
     "solvers. Guide: :doc:`../normalization`.",
     [("Markers (markers)", ("normalize_markers", "NormalizedTake", "fit_rigid", "RigidFit",
                             "scale_factor")),
      ("The reference frame (neutral)", ("select_reference_frame", "select_neutral_frame")),
      ("Targets (targets)", ("align_take", "align_to_databank", "take_targets", "Alignment",
                             "Targets")),
      ("Vicon subject prefixes (subjects)", ("strip_subject", "resolve_subject",
                                             "take_subjects")),
      ("A take in the wrong unit (plausibility)", ("marker_extent", "TakeUnitsError")),
      ("Feature points (features)", ("marker_map", "MarkerMap", "feature_points",
                                     "FeaturePoints", "eyelid_vertices", "animface_ict_map",
                                     "ANIMFACE_ICT_ANCHORS", "ANIMFACE_ICT_MAP",
                                     "ANIMFACE_SCALE_PAIRS", "refine_marker_map",
                                     "RefinedMap")),
      ("MPEG-4 feature points (mpeg4)", ("mpeg4",))]),
    ("blending", "Blending and solvers",
     "Paper section 4.2: per frame, the blend of databank examples whose feature points match "
     "the markers; the solvers as objects. Guides: :doc:`../blending`, :doc:`../calibration`, "
     ":doc:`../extending`.",
     [("Solvers (solvers)", ("Hybrid", "HybridState", "LSQ", "GA", "Solver", "Solution",
                             "MarkerFit", "fit_markers", "SOLVERS", "RIDGE_GRID",
                             "SYMMETRY_GRID")),
      ("Blending (blending)", ("blend", "ga_blend", "lsq_blend", "blend_features",
                               "blend_fitness", "GAResult", "LSQResult"))]),
    ("retargeting", "Retargeting",
     "Paper section 5: expression cloning onto the performer's face. Guide: "
     ":doc:`../retargeting`.",
     [("", ("clone_motion", "clone_map", "apply_clone", "CloneMap", "CloneResult",
            "build_correspondence", "Correspondence", "fit_neutral_from_markers",
            "local_frames"))]),
    ("pipeline", "Pipeline and calibration",
     "Calibrate once per performer, reconstruct every take. Guide: :doc:`../calibration`.",
     [("Calibration (calibration)", ("calibrate", "Calibration", "save_calibration",
                                     "load_calibration", "CalibrationFormatError")),
      ("Per-performer corrective (corrective)", ("learn_corrective", "Corrective")),
      ("Reconstruction (pipeline)", ("reconstruct", "solve_targets")),
      ("Many takes (batch)", ("reconstruct_many",)),
      ("Compilation cache", ("cache_dir",))]),
    ("evaluation", "Evaluation and reports",
     "Leave-markers-out evaluation on real takes and the per-take report. Guides: "
     ":doc:`../evaluation`, :doc:`../animation`.",
     [("Evaluation (evaluate)", ("evaluate", "Evaluation", "METHODS", "DEFAULT_METHODS")),
      ("Reports (report)", ("take_report", "save_report", "save_report_png"))]),
    ("export", "Export",
     "Animations to glTF/GLB (Blender, three.js), USD (UsdSkel blend shapes), Live Link Face "
     "CSV (Unreal), npz, csv, c3d, OBJ sequences and the other registered formats; ARKit "
     "curves. Guides: :doc:`../animation`, :doc:`../usd`, :doc:`../arkit`.",
     [("Animations (io)", ("save_animation", "load_animation", "save_obj_sequence",
                           "save_usd", "load_usd")),
      ("ARKit curves (arkit)", ("to_arkit", "Curves", "arkit_map", "ArkitMap",
                                "animation_from_curves", "arkit")),
      ("Live Link Face CSV", ("save_livelink", "load_livelink"))]),
    ("viewer", "Viewer",
     "A take in the browser or a notebook: one self-contained page. Guide: :doc:`../viewer`.",
     [("", ("viewer_html", "save_viewer", "show"))]),
    ("live", "Live",
     "Calibrate once, then solve each marker frame as it arrives (sources, filters, sinks). "
     "Guide: :doc:`../live`.",
     [("", ("LiveSolver", "LiveFrame", "LiveBatch", "OneEuro", "live"))]),
]


def grouped_names() -> list[str]:
    """Every name in the table, in page order."""
    return [n for _, _, _, sections in GROUPS for _, names in sections for n in names]


def check(public) -> None:
    """Raise ``ValueError`` when the table and ``public`` (``__all__``) differ, naming the names."""
    names = grouped_names()
    dup = sorted({n for n in names if names.count(n) > 1})
    missing = sorted(set(public) - set(names))
    extra = sorted(set(names) - set(public))
    problems = []
    if missing:
        problems.append(f"public names with no API group (add them to docs/api_groups.py): "
                        f"{missing}")
    if extra:
        problems.append(f"names in docs/api_groups.py that are not in facemocap_jax.__all__: "
                        f"{extra}")
    if dup:
        problems.append(f"names in more than one API group: {dup}")
    if problems:
        raise ValueError("; ".join(problems))

"""The lines package keeps the public surface of the former lines.py, with the British line names."""

from warpmuscle import lines as L

#: every public name of warpmuscle/lines.py at 2070624 (before the split into a package)
FORMER_PUBLIC = ["SIGN_CONVENTION", "LINE_TYPES", "DEFAULT_THRESHOLDS_DEG", "MOMENT_ARM_METHODS", "Kinematics",
                 "MuscleFrames", "ActionLine", "AdaptiveSettings", "AdaptiveResult", "LineAnalysis",
                 "polyline_lengths", "bernstein_matrix", "bezier_segments", "fit_bezier_controls", "arc_fractions",
                 "via_point_angles", "apply_adaptive_rules", "adaptive_lines", "compute_action_lines",
                 "moment_arm_fd", "smooth_poly", "moment_arm_fixed_topology", "moment_arm_virtual_work",
                 "compute_moment_arms", "line_metrics", "metrics_table", "analyse_muscle"]


def test_every_former_public_name_is_still_exported():
    """``from warpmuscle import lines as L`` gives every name the single module gave, each listed in __all__."""
    missing = [n for n in FORMER_PUBLIC if n not in L.__all__ or not hasattr(L, n)]
    assert not missing
    assert all(hasattr(L, n) for n in L.__all__)


def test_line_names_are_british_and_grouped():
    """The line names use -re spellings; the groups are subsets of LINE_TYPES; adaptive names are formatted."""
    assert L.LINE_TYPES == ("straight", "via_points", "quadratic", "cubic", "fibres", "contour_centre",
                            "fibre_centroid", "template_centre")
    assert set(L.COMMON_LINES) | set(L.DEFORMABLE_LINES) | {"fibres"} == set(L.LINE_TYPES)
    assert not any("center" in n or "fiber" in n for n in L.LINE_TYPES)
    assert [L.adaptive_line_name(t) for t in (3, 3.0, 2.5)] == ["adaptive_3deg", "adaptive_3deg", "adaptive_2.5deg"]

"""Names and conventions shared by the action-line modules."""

from __future__ import annotations

__all__ = ["SIGN_CONVENTION", "LINE_TYPES", "COMMON_LINES", "DEFORMABLE_LINES", "DEFAULT_THRESHOLDS_DEG",
           "MOMENT_ARM_METHODS", "REFERENCE", "REFERENCE_DESCRIPTION", "GOAL_THRESHOLD_DEG", "adaptive_line_name",
           "adaptive_threshold"]

SIGN_CONVENTION = ("moment arm r = -dL/dq [m] (OpenSim); positive when shortening the line "
                   "increases q. The thesis reported +dl/dtheta in cm, i.e. -100 * r.")

#: the fixed line names, in table order (the adaptive lines follow as ``adaptive_<T>deg``)
LINE_TYPES = ("straight", "via_points", "quadratic", "cubic", "fibres", "contour_centre",
              "fibre_centroid", "template_centre")

#: the common lines: a fixed path through bone-fixed points (the adaptive line's competitors)
COMMON_LINES = ("straight", "via_points", "quadratic", "cubic")

#: lines recomputed from the deformed muscle every frame
DEFORMABLE_LINES = ("contour_centre", "fibre_centroid", "template_centre")

DEFAULT_THRESHOLDS_DEG = (1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 15, 20)

#: moment-arm methods of the lines in the tables: finite differences along the sweep (raw), the same
#: smoothed by a degree-4 polynomial (thesis "Poly"), fixed topology (points frozen in their bones, bones
#: moved by +-h). The virtual-work formula is the same computation as fixed topology and serves as its
#: test (:func:`~.moment_arms.moment_arm_virtual_work`), not as a method of its own.
MOMENT_ARM_METHODS = ("fd", "fd_poly", "fixed_topology")

#: the ground truth every line and method is scored against: the fibres' tendon-excursion moment arm,
#: each fibre's FD moment arm smoothed by the degree-4 polynomial, mean over fibres
REFERENCE = ("fibres", "fd_poly")
#: what :data:`REFERENCE` is, in words (reports and file attributes)
REFERENCE_DESCRIPTION = ("the fibres' tendon-excursion moment arm: each simulated fibre's length differentiated "
                         "along the sweep (finite differences), smoothed by the degree-4 polynomial, mean over the fibres")
#: the one adaptive threshold reported for every muscle (docs/action_lines.md: 1 deg meets the goal on
#: the most pairs of the three scenes, 26 of 32 against 24 at 2 deg, with the lower error)
GOAL_THRESHOLD_DEG = 1.0

_EPS = 1e-15


def adaptive_line_name(threshold_deg, thesis: bool = False) -> str:
    """The adaptive line's name at a threshold [deg]: ``adaptive_3deg``, ``adaptive_2.5deg`` (the improved
    line), ``adaptive_thesis_3deg`` (the thesis's rules, ``thesis=True``)."""
    T = float(threshold_deg)
    t = f"{int(T)}" if T == int(T) else f"{T:g}"
    return f"adaptive_{'thesis_' if thesis else ''}{t}deg"


def adaptive_threshold(name: str):
    """(threshold [deg], thesis?) of an adaptive line's name, or None for any other line."""
    if not (name.startswith("adaptive_") and name.endswith("deg")):
        return None
    body = name[len("adaptive_"):-len("deg")]
    thesis = body.startswith("thesis_")
    try:
        return float(body[len("thesis_"):] if thesis else body), thesis
    except ValueError:
        return None

"""Names and conventions shared by the action-line modules."""

from __future__ import annotations

__all__ = ["SIGN_CONVENTION", "LINE_TYPES", "COMMON_LINES", "DEFORMABLE_LINES", "DEFAULT_THRESHOLDS_DEG",
           "MOMENT_ARM_METHODS", "adaptive_line_name"]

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

#: moment-arm methods in the tables: FD raw, FD smoothed (thesis "Poly"), fixed topology, virtual work
MOMENT_ARM_METHODS = ("fd", "fd_poly", "fixed_topology", "virtual_work")

_EPS = 1e-15


def adaptive_line_name(threshold_deg) -> str:
    """The adaptive line's name at a threshold [deg]: ``adaptive_3deg``, ``adaptive_2.5deg``."""
    T = float(threshold_deg)
    return f"adaptive_{int(T)}deg" if T == int(T) else f"adaptive_{T:g}deg"

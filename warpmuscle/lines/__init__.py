"""Action lines of a muscle over a joint sweep, their lengths, moment arms and metrics.

Thesis Sections 4 (action lines), 5 (moment arms) and 6.2 (comparison), in numpy.

Inputs are two dataclasses: :class:`Kinematics` (the swept joint's angles and every bone's world
pose as a function of the angle) and :class:`MuscleFrames` (attachment centroids, fibre nodes,
contours and the template centre at every frame, plus the same at the rest pose).
:func:`compute_action_lines` builds every line type for every frame, :func:`compute_moment_arms`
differentiates them with three methods, :func:`metrics_table` compares each line with the fibres.
:func:`analyse_muscle` does all three.

Modules: :mod:`.inputs` (the two input types), :mod:`.constants` (line names, methods, the sign
convention), :mod:`.geometry` (polylines), :mod:`.bezier` (curves), :mod:`.curves` (``ActionLine``
and the non-adaptive lines), :mod:`.adaptive` (the adaptive line's rules), :mod:`.moment_arms`,
:mod:`.metrics`, :mod:`.analysis` (every line of a muscle, the entry point). Every public name is
re-exported here: ``from warpmuscle import lines as L; L.analyse_muscle(...)``.

Line types (``LINE_TYPES``; ``COMMON_LINES`` and ``DEFORMABLE_LINES`` name two groups of them)
-----------------------------------------------------------------------------------------------
``straight``
    Origin centroid to insertion centroid.
``via_points``
    Origin centroid -> via points fixed in bone frames -> insertion centroid. The scene's via
    points when it gives them (``MuscleFrames.via_points``); otherwise two points on the rest
    fibre-centroid path at 1/3 and 2/3 of its arc length, each fixed in the bone whose surface is
    nearest at rest (with ``MuscleFrames.bones``; without them the 1/3 point in the origin bone and
    the 2/3 point in the insertion bone).
``quadratic``, ``cubic``
    Bezier curves (thesis eq. 12-13) from the origin to the insertion centroid with one / two
    bone-fixed control points. The control points are chosen once, at rest, as the least-squares
    fit of the curve to the rest fibre-centroid path (ends clamped to the rest centroids; parameters
    start at normalised chord length and are corrected by orthogonal projection onto the curve
    until they stop moving, so the fit minimises the point-to-curve distances). Each control point
    is then fixed in the bone whose surface is nearest at rest (with ``MuscleFrames.bones``;
    without them: the origin bone if the arc-length fraction of its closest point on the rest path
    is <= 0.5, else the insertion bone). A curve is
    evaluated as a polyline of ``n`` uniform-in-``u`` segments, ``n`` doubled until the Richardson
    estimate of the length error is under a tenth of ``bezier_tol`` (1e-6 m) on every frame
    (:func:`bezier_segments`).
``fibres``
    One polyline per fibre through its own nodes (slice 0 ... slice S-1): the ground truth,
    lengths (F, n_fibres).
``contour_centre``, ``fibre_centroid``, ``template_centre``
    Polylines through the mean of each slice's contour points, the mean of each slice's fibre
    nodes, or the given template centre, recomputed from the deformed data every frame. All lines
    share the same ends: the first and last slice points (the outlines of the attachment areas)
    are replaced by the origin and insertion centroids, so these lines run
    ``origin centroid -> slices 1..S-2 -> insertion centroid``.
``adaptive_<T>deg``
    The improved adaptive line for each threshold ``T`` (:mod:`.improved`, needs
    ``MuscleFrames.bones``): the thesis's angle rules with every via point on its nearest bone,
    symmetric rules, rules from the rest pose, via points re-projected onto the fibre-centroid line,
    and finite differences of its topology-continuous length.
``adaptive_thesis_<T>deg``
    The thesis's adaptive line (thesis 4.3, 6.1.2; :func:`adaptive_lines_thesis` and
    :func:`apply_adaptive_rules`), kept exactly. Choices made where the thesis is silent: the via
    points start as the interior fibre-centroid points of frame 0, the first half by arc length
    fixed in the origin bone and the second half in the insertion bone; the rules run from frame 1
    on; within a frame one rule is applied at a time (merges before splits, the first via point
    from the origin first) until none applies; a merged via point goes in the bone of the
    origin-side one of the pair; a lone via point is never merged; split children keep the removed
    point's bone; new points take their angle at creation as starting angle; ``max_via_points`` and
    ``max_ops_per_frame`` cap a run, which is then flagged and its topology frozen. The thesis'
    midpoint merge does not invert a split exactly (it lands at ``(A + 2p + B) / 4``);
    ``AdaptiveSettings.merge_restores_split`` makes the merge of a split's two children restore
    the split via point exactly. On long muscles these bone choices fail (docs/action_lines.md).

Moment arms
-----------
Every method returns metres with OpenSim's sign, ``r = -dL/dq`` (``SIGN_CONVENTION``). The thesis
(eq. 14) reported ``+dl/dtheta`` in cm: multiply by -100 to compare with its figures.

- :func:`moment_arm_fd`: the thesis method, finite differences of the length along the sweep,
  and :func:`smooth_poly` for its 4th-degree "Poly" curves (``fd``, ``fd_poly``).
- :func:`moment_arm_fixed_topology`: at each frame the frame's points are held fixed in their bone
  frames and the bones are moved by +-h through ``Kinematics.poses``; central difference.
- :func:`moment_arm_virtual_work`: the analytic virtual-work moment arm of the same frozen point set
  (the derivative of the frozen length): the same computation as fixed topology, kept as its test
  and not listed in ``MOMENT_ARM_METHODS``.

Every line and method is scored against one reference (``REFERENCE``): the fibres' tendon-excursion
moment arm (each fibre's ``fd_poly``, mean over fibres); :func:`metrics_table`.

Bone attachment of deformable points (fixed-topology method): at each frame every point of
``fibres``, ``contour_centre``, ``fibre_centroid`` and ``template_centre`` is fixed in the bone whose
surface is nearest at that frame (with ``MuscleFrames.bones``; else the origin bone if its arc-length
fraction along its own polyline is <= 0.5, else the insertion bone); the end points are always on the
origin and insertion bones.
"""

from __future__ import annotations

from .adaptive import AdaptiveResult, AdaptiveSettings, adaptive_lines_thesis, apply_adaptive_rules, via_point_angles
from .analysis import LineAnalysis, analyse_muscle, compute_action_lines
from .bezier import bernstein_matrix, bezier_path_residuals, bezier_segments, fit_bezier_controls
from .bones import BoneSurfaces
from .constants import (COMMON_LINES, DEFAULT_THRESHOLDS_DEG, DEFORMABLE_LINES, LINE_TYPES, MOMENT_ARM_METHODS,
                        REFERENCE, REFERENCE_DESCRIPTION, GOAL_THRESHOLD_DEG, SIGN_CONVENTION, adaptive_line_name, adaptive_threshold)
from .curves import ActionLine, nearest_bodies
from .improved import adaptive_lines, apply_improved_rules
from .geometry import arc_fractions, polyline_lengths
from .inputs import Kinematics, MuscleFrames
from .metrics import line_metrics, metrics_table, reference_moment_arms
from .tables import best_line_grid, best_line_table, format_markdown, goal_count, goal_table
from .moment_arms import (compute_moment_arms, moment_arm_fd, moment_arm_fixed_topology, moment_arm_virtual_work,
                          smooth_poly, frame_leverage)

__all__ = [
    "best_line_table",
    "best_line_grid",
    "goal_table",
    "goal_count",
    "format_markdown",
    "REFERENCE",
    "REFERENCE_DESCRIPTION",
    "GOAL_THRESHOLD_DEG",
    "BoneSurfaces",
    "nearest_bodies",
    "adaptive_threshold",
    "adaptive_lines_thesis",
    "apply_improved_rules",
    "reference_moment_arms",
    "COMMON_LINES",
    "DEFORMABLE_LINES",
    "adaptive_line_name",
    "SIGN_CONVENTION",
    "LINE_TYPES",
    "DEFAULT_THRESHOLDS_DEG",
    "MOMENT_ARM_METHODS",
    "Kinematics",
    "MuscleFrames",
    "ActionLine",
    "AdaptiveSettings",
    "AdaptiveResult",
    "LineAnalysis",
    "polyline_lengths",
    "bernstein_matrix",
    "bezier_segments",
    "bezier_path_residuals",
    "fit_bezier_controls",
    "arc_fractions",
    "via_point_angles",
    "apply_adaptive_rules",
    "adaptive_lines",
    "compute_action_lines",
    "moment_arm_fd",
    "smooth_poly",
    "frame_leverage",
    "moment_arm_fixed_topology",
    "moment_arm_virtual_work",
    "compute_moment_arms",
    "line_metrics",
    "metrics_table",
    "analyse_muscle",
]

"""Every line of a muscle, their moment arms and metrics: the one entry point the study calls."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from ..errors import ParameterError, suggest
from .adaptive import AdaptiveResult, AdaptiveSettings, adaptive_lines
from .constants import DEFAULT_THRESHOLDS_DEG, LINE_TYPES, MOMENT_ARM_METHODS
from .curves import ActionLine, _arc_bodies, _bezier_line, _single, _slice_line, _via_line
from .inputs import Kinematics, MuscleFrames
from .metrics import metrics_table
from .moment_arms import compute_moment_arms

__all__ = ["compute_action_lines", "LineAnalysis", "analyse_muscle"]


def compute_action_lines(kin: Kinematics, muscle: MuscleFrames, *, thresholds_deg=DEFAULT_THRESHOLDS_DEG,
                         adaptive: AdaptiveSettings | None = None, bezier_tol: float = 1e-6,
                         lines: Sequence[str] | None = None):
    """Every action line of a muscle at every frame of a sweep.

    Parameters
    ----------
    kin : Kinematics
    muscle : MuscleFrames
    thresholds_deg : sequence of float
        Adaptive thresholds [deg] (ignored when ``adaptive`` is given).
    adaptive : AdaptiveSettings, optional
        Full adaptive settings.
    bezier_tol : float
        Length tolerance of the Bezier polylines [m].
    lines : sequence of str, optional
        Subset of ``LINE_TYPES`` plus ``"adaptive"`` (default: all available).

    Returns
    -------
    lines : dict
        ``{name: ActionLine}`` in the order of ``LINE_TYPES``, then ``adaptive_<T>deg``.
    adaptive : AdaptiveResult or None
    """
    if kin.frames != muscle.frames:
        raise ParameterError(f"muscle '{muscle.name}' has {muscle.frames} frames, kinematics {kin.frames}")
    want = set(LINE_TYPES + ("adaptive",)) if lines is None else set(lines)
    unknown = want - set(LINE_TYPES + ("adaptive",))
    if unknown:
        u = sorted(unknown)[0]
        raise ParameterError(f"unknown line type '{u}'{suggest(u, LINE_TYPES + ('adaptive',))}")
    names = [muscle.origin_body, muscle.insertion_body]
    if muscle.origin_body == muscle.insertion_body:
        raise ParameterError(f"muscle '{muscle.name}': origin and insertion are on the same body")
    out = {}
    O, I = muscle.origin_centroid, muscle.insertion_centroid
    if "straight" in want:
        out["straight"] = _single(np.stack([O, I], axis=1), [0, 1], "straight", names)
    if "via_points" in want:
        out["via_points"] = _via_line(kin, muscle, names)
    if "quadratic" in want:
        out["quadratic"] = _bezier_line(kin, muscle, 2, names, bezier_tol)
    if "cubic" in want:
        out["cubic"] = _bezier_line(kin, muscle, 3, names, bezier_tol)
    if "fibres" in want:
        car = np.swapaxes(muscle.fibre_nodes, 1, 2)  # (F, n_fibres, S, 3)
        out["fibres"] = ActionLine("fibres", car.copy(), _arc_bodies(car), list(names), info={"deformable": True})
    if "contour_centre" in want and muscle.contour_points is not None:
        cc = np.stack([c.mean(axis=1) for c in muscle.contour_points], axis=1)  # (F, S, 3)
        out["contour_centre"] = _slice_line(cc, muscle, "contour_centre", names)
    if "fibre_centroid" in want:
        out["fibre_centroid"] = _slice_line(muscle.fibre_nodes.mean(axis=2), muscle, "fibre_centroid", names)
    if "template_centre" in want and muscle.template_centre is not None:
        out["template_centre"] = _slice_line(muscle.template_centre, muscle, "template_centre", names)
    res = None
    if "adaptive" in want:
        settings = adaptive if adaptive is not None else AdaptiveSettings(thresholds_deg=tuple(thresholds_deg))
        res = adaptive_lines(kin, muscle, settings)
        out.update(res.lines)
    return out, res


@dataclass
class LineAnalysis:
    """Action lines, moment arms and metrics of one muscle over one sweep.

    Attributes
    ----------
    muscle, joint : str
    angles : (F,) float
        [rad]
    lines : dict
        ``{name: ActionLine}``.
    moment_arms : dict
        ``{name: {method: (F, B)}}`` [m], OpenSim sign (``SIGN_CONVENTION``).
    adaptive : AdaptiveResult or None
    """

    muscle: str
    joint: str
    angles: np.ndarray
    lines: dict
    moment_arms: dict
    adaptive: AdaptiveResult | None = None

    def table(self) -> list:
        """:func:`metrics_table` of this analysis."""
        return metrics_table(self.moment_arms, muscle=self.muscle, joint=self.joint,
                             info={k: v.info for k, v in self.lines.items()})


def analyse_muscle(kin: Kinematics, muscle: MuscleFrames, *, thresholds_deg=DEFAULT_THRESHOLDS_DEG,
                   adaptive: AdaptiveSettings | None = None, h: float = 1e-4, degree: int = 4,
                   bezier_tol: float = 1e-6, lines: Sequence[str] | None = None,
                   methods: Sequence[str] = MOMENT_ARM_METHODS) -> LineAnalysis:
    """Lines (:func:`compute_action_lines`), moment arms (:func:`compute_moment_arms`) and metrics.

    Returns
    -------
    LineAnalysis
        Call ``.table()`` for the metrics rows.
    """
    ls, res = compute_action_lines(kin, muscle, thresholds_deg=thresholds_deg, adaptive=adaptive,
                                   bezier_tol=bezier_tol, lines=lines)
    ma = compute_moment_arms(ls, kin, h=h, degree=degree, methods=methods)
    return LineAnalysis(muscle.name, kin.joint, kin.angles.copy(), ls, ma, res)

"""Best-line and goal tables (warpmuscle.lines.tables) on hand-made metrics rows."""

import numpy as np

from warpmuscle import lines as L


def row(m, j, line, rms, method="fd_poly"):
    return {"muscle": m, "joint": j, "line": line, "method": method, "rms_cm": rms}


ROWS = [row("a", "hip", "straight", 0.5), row("a", "hip", "cubic", 0.3), row("a", "hip", "adaptive_2deg", 0.2),
        row("a", "hip", "adaptive_thesis_2deg", 9.0), row("a", "hip", "adaptive_2deg", 0.01, method="fd"),
        row("a", "knee", "straight", 0.4), row("a", "knee", "adaptive_2deg", 0.6),
        row("b", "hip", "via_points", 0.1), row("b", "hip", "adaptive_2deg", 0.1), row("b", "hip", "adaptive_3deg", 0.05),
        row("b", "hip", "fibre_centroid", np.nan)]


def test_goal_table_compares_with_the_best_common_line_of_the_same_method():
    """Per pair: gap = adaptive - best common line (fd_poly rows only); a tie meets the goal."""
    g = {(r["muscle"], r["joint"]): r for r in L.goal_table(ROWS, 2)}
    assert g[("a", "hip")]["best_common"] == "cubic" and g[("a", "hip")]["meets"]
    np.testing.assert_allclose(g[("a", "hip")]["gap_cm"], -0.1)
    assert g[("a", "hip")]["thesis_rms_cm"] == 9.0
    assert not g[("a", "knee")]["meets"] and g[("b", "hip")]["meets"]
    assert L.goal_count(ROWS) == {2.0: (2, 3), 3.0: (1, 1)}


def test_best_line_per_muscle_and_joint():
    """The lowest RMS wins, NaN rows are skipped, candidates can be restricted; the grid is muscles x joints."""
    best = {(r["muscle"], r["joint"]): r for r in L.best_line_table(ROWS)}
    assert best[("a", "hip")]["line"] == "adaptive_2deg" and best[("a", "hip")]["runner_up"] == "cubic"
    assert best[("b", "hip")]["line"] == "adaptive_3deg"
    muscles, joints, cells = L.best_line_grid(ROWS, lines=L.COMMON_LINES)
    assert muscles == ["a", "b"] and joints == ["hip", "knee"]
    assert cells[("a", "hip")] == ("cubic", 0.3) and ("b", "knee") not in cells
    md = L.format_markdown(L.goal_table(ROWS, 2))
    assert md.splitlines()[0].startswith("| muscle | joint |") and "yes" in md

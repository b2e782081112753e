"""The layout of every HDF5 file kind, as data.

The writers (:mod:`.run`, :mod:`.grid`, :mod:`.preprocess`, :mod:`.partial`) take each dataset's
unit and dimension labels from these tables (:func:`put`), the readers check the format marker
against :data:`FORMATS`, and ``tests/test_h5_schema.py`` checks that ``docs/hdf5.md`` holds exactly
the tables :func:`markdown` renders, so the document cannot drift from the files.

Paths are patterns: ``<muscle>``, ``<sweep>``, ``<line>``, ``<id>`` and ``<k>``
stand for names.
"""

from __future__ import annotations

from dataclasses import dataclass

from .. import lines as L

__all__ = ["Dataset", "Attrs", "SCHEMA", "FORMATS", "METHOD_DATASETS", "COMMON_ROOT_ATTRS", "entry", "put",
           "markdown", "line_names"]

#: the dataset of each moment-arm method (``lines.MOMENT_ARM_METHODS``)
METHOD_DATASETS = {"fd": "moment_arm", "fd_poly": "moment_arm_smoothed", "fixed_topology": "moment_arm_fixed_topology"}

#: the ``format`` root attribute of each file kind
FORMATS = {"preprocess": "warpmuscle-preprocess", "run": "warpmuscle-run", "grid": "warpmuscle-sweep",
           "partial": "warpmuscle-partial"}

COMMON_ROOT_ATTRS = ("format", "format_version", "package_versions", "git_revision", "created_utc", "command_line",
                     "device")


@dataclass(frozen=True)
class Dataset:
    path: str
    dims: tuple
    unit: str
    meaning: str

    @property
    def name(self) -> str:
        return self.path.rsplit("/", 1)[-1]


@dataclass(frozen=True)
class Attrs:
    path: str  #: "" for the root
    names: tuple
    meaning: str


def line_names() -> str:
    """The action lines a run file holds (from :data:`warpmuscle.lines.LINE_TYPES`)."""
    return ", ".join([t for t in L.LINE_TYPES if t != "fibres"] + ["adaptive_<T>deg", "adaptive_thesis_<T>deg"])


_MJ = "muscles/<muscle>/<sweep>"
_METHOD_MEANING = {
    "moment_arm": "thesis method: finite differences of the length along the sweep (raw)",
    "moment_arm_smoothed": "thesis \"Poly\": the raw moment arm fitted by a 4th-degree polynomial",
    "moment_arm_fixed_topology": "dl/dq with the frame's points held fixed in their bones, bones moved by +-h",
}


def _run_entries():
    out = [
        Attrs("", ("scene", "scene_text", "config", "sign_convention", "moment_arm_methods", "timings", "diverged",
                   "run_key"),
              "scene name; the scene TOML as read; JSON of StudyConfig; OpenSim's r = -dL/dq [m] (the thesis "
              "reported +dl/dtheta in cm, -100 r); JSON: what each moment-arm dataset means; JSON: seconds per "
              "stage; JSON: worlds that diverged, with reason and step; hash of scene, parameters and code version "
              "(a rerun into the same file must match it or pass --fresh)"),
        Dataset(f"{_MJ}/angle", ("frame",), "rad", "the swept joint's angles (`<sweep>`: the sweep's name, "
                                                   "e.g. `hip_flexion`)"),
        Attrs(_MJ, ("joint",), "the joint the sweep turns"),
        Dataset(f"{_MJ}/lines/<line>/length", ("frame",), "m", f"line length; `<line>` in {line_names()}"),
    ]
    for ds, meaning in _METHOD_MEANING.items():
        out.append(Dataset(f"{_MJ}/lines/<line>/{ds}", ("frame",), "m", meaning))
    out += [
        Dataset(f"{_MJ}/lines/<line>/via_point_count", ("frame",), "1", "via points of an adaptive line"),
        Attrs(f"{_MJ}/lines/<line>", ("blown_up",), "adaptive lines: 1 if the via points ran away"),
        Dataset(f"{_MJ}/fibres/length", ("frame", "fibre"), "m", "the ground truth: one polyline per fibre"),
    ]
    for ds, meaning in _METHOD_MEANING.items():
        out.append(Dataset(f"{_MJ}/fibres/{ds}", ("frame", "fibre"), "m", f"each fibre's moment arm ({ds})"))
    out += [
        Dataset(f"{_MJ}/simulation/steps", ("frame",), "1", "substeps this muscle stepped in the frame (until it settled, or the budget); more than `max_substeps` (3000) means the frame went on at dt/2, more than `max_substeps + refine_substeps` (11000) at dt/4 (`sweep.refine_substeps`, `sweep.refine_levels`, docs/simulator.md)"),
        Dataset(f"{_MJ}/simulation/settled", ("frame",), "1", "1 if it settled under the fibre-length and speed "
                                                               "tolerances within the step budget (refinement included)"),
        Dataset(f"{_MJ}/simulation/volume", ("frame",), "m^3", "enclosed volume of the muscle surface"),
        Dataset(f"{_MJ}/simulation/residual", ("frame",), "m/s", "fibre length change rate over the frame's last "
                                                                "settling window, root mean square over the fibres "
                                                                "(sweep.settle_fibres 'rms') or the largest ('max') "
                                                                "(when the simulator gives it)"),
        Dataset(f"{_MJ}/simulation/residual_surface", ("frame",), "m/s", "largest surface vertex speed over that "
                                                                        "window (when given)"),
        Dataset(f"{_MJ}/simulation/peak_speed", ("frame",), "m/s", "fastest particle at the frame's end (when given)"),
        Dataset(f"{_MJ}/simulation/clearance_surface", ("frame",), "m", "deepest signed distance of a surface vertex "
                                                                       "into a bone, negative inside (a vertex fixed or anchored to a "
                                                                       "bone is not measured against that bone; when given)"),
        Dataset(f"{_MJ}/simulation/clearance_fibres", ("frame",), "m", "the same for the fibre nodes (when given)"),
        Dataset(f"{_MJ}/geometry/fibre_nodes", ("frame", "slice", "fibre", "xyz"), "m",
                "`run --store-geometry`: every fibre node at every frame (float32, gzip)"),
        Dataset(f"{_MJ}/geometry/surface_vertices", ("frame", "vertex", "xyz"), "m",
                "the muscle surface at every frame (float32, gzip)"),
        Dataset(f"{_MJ}/geometry/surface_faces", ("face", "corner"), "index", "its triangles"),
        Dataset(f"{_MJ}/geometry/bones/<body>/vertices", ("vertex", "xyz"), "m",
                "a bone the muscle is attached to or may touch, in its body frame, decimated for display to at "
                "most 4000 faces (float32)"),
        Dataset(f"{_MJ}/geometry/bones/<body>/faces", ("face", "corner"), "index", "its triangles"),
        Dataset(f"{_MJ}/geometry/bones/<body>/rotation", ("frame", "row", "col"), "1",
                "the bone's pose at every frame: x_world = rotation @ x_body + translation"),
        Dataset(f"{_MJ}/geometry/bones/<body>/translation", ("frame", "xyz"), "m", "(see rotation)"),
        Attrs(f"{_MJ}/simulation", ("rest_volume_m3", "status", "contact_bones", "stats"),
              "rest volume; JSON: ok / NaN or inf / runaway velocity, step; JSON: the bones the muscle may touch; "
              "JSON: particles, springs, batch, `dt_s` (its step), `inertia_scaled`, `inertia_largest`, "
              "`inertia_added` (mass scaling: particles given more inertia, the largest inertia / mass, the inertia "
              "added / the muscle's mass)"),
        Attrs(f"{_MJ}/simulation", ("model", "model_probe"),
              "the fibre model that made these frames (`path`, `kinematic`, `surface` or `full`, docs/ladder.md); "
              "JSON: with `sim.model = auto`, the tolerance [cm], probe angles [deg] and each rung's probe error "
              "[cm] against `full` (`{}` otherwise)"),
        Dataset("metrics", ("row",), "cm; fraction (in_range)",
                "compound: muscle, sweep, joint (the swept joint), line, method, rms_cm, std_cm, in_range, max_jump_cm, "
                "max_jump_beyond_fibres_cm (the jump beyond the fibres' own raw change), rms_sum_cm, "
                "n_frames, max_via_points (-1 if none), blown_up (-1 if none); attribute `reference` says what "
                "they are measured against"),
    ]
    return tuple(out)


def _grid_entries():
    return (
        Attrs("", ("first_created_utc", "spec", "spec_source", "base", "grid", "options", "code_version"),
              "when the file was first made; the sweep file's text and path; JSON of the base parameters, the grid "
              "and the options; warpmuscle version + digest of its Python sources and the computing libraries' versions (code_version)"),
        Dataset("cells", ("cell",), "s (wall_time_s); cm (summary_rms_cm)",
                "compound: index, id, status (ok / diverged / failed / pending), wall_time_s, summary_rms_cm, "
                "batch_size, in_spec, params (JSON), error, computed_utc; one row per cell"),
        Attrs("cell/<id>", ("cell_id", "index", "params", "varied", "identity", "scene_name", "scene_overrides",
                            "config", "status", "error", "traceback", "wall_time_s", "batch_wall_time_s",
                            "summary_rms_cm", "summary_line", "summary_method", "muscle_frames", "code_version",
                            "computed_utc", "run_id", "compute_pid", "compute_host", "attempts", "batch",
                            "batch_size"),
              "the cell's parameters and outcome (see docs/sweeps.md); also every root attribute of a run file"),
        Dataset("cell/<id>/...", ("as in a run file",), "as in a run file",
                "a completed cell holds the groups and datasets of a run file (`muscles/...`, `metrics`)"),
    )


_NET = (
    ("nodes", ("node", "xyz"), "m", "node `k * n_fibres + f` is fibre f on slice k"),
    ("springs", ("spring", "end"), "index", "node pairs"),
    ("spring_rest", ("spring",), "m", "rest lengths"),
    ("spring_stiffness", ("spring",), "1", "thesis stiffness coefficients"),
    ("spring_kind", ("spring",), "1", "0 fibre, 1 in-slice"),
    ("mesh_springs", ("mesh_spring", "node_vertex"), "index", "(node, mesh vertex) pairs"),
    ("mesh_spring_rest", ("mesh_spring",), "m", "rest lengths of the node-to-mesh springs"),
    ("mesh_spring_stiffness", ("mesh_spring",), "1", "their stiffness coefficients"),
    ("node_depth", ("fibre",), "1", "depth layer, 0 = outermost"),
)
_CONTOURS = (
    ("slice_values", ("slice",), "1", "sample value of each slice"),
    ("slice_normals", ("slice", "xyz"), "1", "unit normal of each contour's plane, pointing origin -> insertion"),
    ("slice_subdivided", ("slice",), "1", "points added to reach 4"),
    ("contour_offsets", ("slice_plus_one",), "index", "slice k is rows `offsets[k]:offsets[k+1]` of the contour "
                                                      "arrays"),
    ("contour_vertex_ids", ("contour_point", "term"), "index", "point = sum of weight x vertex"),
    ("contour_vertex_weights", ("contour_point", "term"), "1", "the weights (re-evaluable on a deformed mesh)"),
    ("contour_points", ("contour_point", "xyz"), "m", "rest positions"),
    ("contour_template_points", ("contour_point", "uv"), "1", "matched partner on the template slice (eq. 5)"),
    ("contour_corners", ("slice", "corner"), "index", "contour point matched to each template corner"),
    ("centre_weights", ("contour_point",), "1", "mean value coordinates of the template centre"),
)
_FIBRES = (
    ("template_positions", ("slice", "fibre", "uv"), "1", "fibre points in the template slice"),
    ("fibre_nodes", ("slice", "fibre", "xyz"), "m", "morphed fibre points"),
    ("outside", ("slice", "fibre"), "1", "point landed outside its contour"),
)


def _preprocess_entries():
    out = [
        Attrs("", ("cache_format", "key", "muscle", "params", "timings"),
              "`preprocess-1`; SHA-256 of cleaned mesh, attachment ids, parameters and format; the muscle's name; "
              "JSON of PreprocessParams; JSON: seconds per stage"),
        Dataset("mesh/vertices", ("vertex", "xyz"), "m", "cleaned muscle surface"),
        Dataset("mesh/faces", ("face", "corner"), "index", "triangles"),
        Attrs("mesh", ("intake_report", "digest"), "JSON: merged vertices, dropped faces and components, boundary "
                                                   "and non-manifold edges, genus; SHA-256 of the mesh"),
        Dataset("attachments/origin", ("vertex",), "index", "origin area"),
        Dataset("attachments/insertion", ("vertex",), "index", "insertion area"),
        Dataset("field/values", ("vertex",), "1", "harmonic field, `k_min` on the origin, `k_max` on the insertion"),
        Dataset("field/interior_extrema", ("vertex",), "index", "free vertices that are strict local extrema "
                                                                "(empty when all is well)"),
        Attrs("field", ("k_min", "k_max", "weights", "clamped_angles"), "the field's boundary values and weights"),
    ]
    out += [Dataset(f"contours/{n}", d, u, m) for n, d, u, m in _CONTOURS]
    out.append(Attrs("contours", ("loop_perimeters",), "JSON, m, every loop of every level set"))
    out += [Dataset(f"fibres/{n}", d, u, m) for n, d, u, m in _FIBRES]
    out += [Dataset(f"network/{n}", d, u, m) for n, d, u, m in _NET]
    out.append(Attrs("network", ("c_d", "c_s"), "damping coefficients"))
    return tuple(out)


def _partial_entries():
    return (
        Attrs("", ("key", "sweep", "timings", "world_count"),
              "SHA-256 of the run's identity and code version (a rerun uses the file only when it matches); the "
              "sweep's name; JSON: seconds; how many worlds (muscle x variant) follow"),
        Dataset("worlds/<k>/<field>", ("as the field",), "as the field",
                "one array field of `warpmuscle.simulate.SweepFrames` (units in its docstring); list fields are "
                "groups of arrays `<field>/<n>`, the other fields JSON in attribute `json_fields`"),
    )


SCHEMA = {"preprocess": _preprocess_entries(), "run": _run_entries(), "grid": _grid_entries(),
          "partial": _partial_entries()}

_INDEX = {kind: {e.path: e for e in entries if isinstance(e, Dataset)} for kind, entries in SCHEMA.items()}


def entry(kind: str, path: str) -> Dataset:
    """The schema's dataset entry at pattern ``path`` of file ``kind``."""
    return _INDEX[kind][path]


def put(group, kind: str, path: str, data, **attrs):
    """Write ``data`` as the dataset ``path`` (a schema pattern) of ``kind`` into ``group`` (the group
    the pattern's last component belongs to), with the schema's unit and dimension labels."""
    from .common import write_array

    e = entry(kind, path)
    return write_array(group, e.name, data, e.unit, list(e.dims), **attrs)


def markdown(kind: str) -> str:
    """The table of file ``kind`` as Markdown (what docs/hdf5.md holds)."""
    rows = ["| path | shape | unit | meaning |", "|---|---|---|---|"]
    for e in SCHEMA[kind]:
        if isinstance(e, Dataset):
            shape = "(" + ", ".join(e.dims) + ("," if len(e.dims) == 1 else "") + ")"
            rows.append(f"| `{e.path}` | {shape} | {e.unit} | {e.meaning} |")
        else:
            where = f"`{e.path}` attrs" if e.path else "root attrs"
            rows.append(f"| {where} | | | {', '.join(f'`{n}`' for n in e.names)}: {e.meaning} |")
    return "\n".join(rows)


def update_doc(text: str) -> str:
    """``text`` (docs/hdf5.md) with each kind's table replaced by :func:`markdown`: the table that
    follows the section heading naming the kind's format marker. ``python -m warpmuscle.h5.schema
    docs/hdf5.md`` rewrites the file."""
    lines = text.splitlines()
    out, k = [], 0
    current = None
    while k < len(lines):
        line = lines[k]
        if line.startswith("## "):
            current = next((kind for kind, fmt in FORMATS.items() if f"format = {fmt}" in line), None)
        if line.startswith("|") and current is not None:
            while k < len(lines) and lines[k].startswith("|"):
                k += 1
            out += markdown(current).splitlines()
            current = None
            continue
        out.append(line)
        k += 1
    return "\n".join(out) + "\n"


if __name__ == "__main__":  # pragma: no cover
    import sys

    for doc in sys.argv[1:]:
        with open(doc) as fh:
            new = update_doc(fh.read())
        with open(doc, "w") as fh:
            fh.write(new)

"""Host-side preprocessing (numpy/scipy): mesh intake, attachment areas, harmonic field, contours,
template matching, mean-value morphing and the fibres' mass-spring network (thesis Section 3)."""

from .attachments import attachment_areas, parse_selection, select_vertices
from .cache import load as load_preprocessed
from .cache import save as save_preprocessed
from .contours import Slice, extract_contours, level_set_loops, slice_values
from .field import HarmonicField, cotangent_weights, harmonic_field
from .matching import Matching, arc_parameters, match_contour
from .mesh import IntakeReport, Mesh, clean_mesh, edge_topology, load_mesh
from .morph import mean_value_coordinates, morph_points, points_in_polygon
from .network import Network, build_network
from .pipeline import MuscleFibres, PreprocessParams, preprocess, preprocess_ids, slices_through
from .templates import FibreTemplate, fanned_template, make_template, parallel_template

__all__ = [
    "IntakeReport", "Mesh", "clean_mesh", "edge_topology", "load_mesh",
    "attachment_areas", "parse_selection", "select_vertices",
    "HarmonicField", "cotangent_weights", "harmonic_field",
    "Slice", "extract_contours", "level_set_loops", "slice_values",
    "Matching", "arc_parameters", "match_contour",
    "mean_value_coordinates", "morph_points", "points_in_polygon",
    "FibreTemplate", "fanned_template", "make_template", "parallel_template",
    "Network", "build_network",
    "MuscleFibres", "PreprocessParams", "preprocess", "preprocess_ids", "slices_through",
    "load_preprocessed", "save_preprocessed",
]

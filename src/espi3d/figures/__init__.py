"""Figures of a displacement measurement (the paper's Fig. 6-9, strain and quality), with matplotlib.

Every figure is a plain function of arrays that returns a :class:`matplotlib.figure.Figure`
(drawn without pyplot, so nothing global is kept); those with one panel also take ``ax``.
Magnitudes use viridis, signed components a diverging map centred on 0, units are on every
axis and colour bar, fonts are sized for journal column width. :func:`save_figure` writes PNG
at 300 dpi and SVG or PDF on request.
"""

from ._common import COLUMN_IN, PAGE_IN, DisplayMesh, decimate, save_figure, shell_axis
from .curves import mean_curves, region_curves
from .fields import COMPONENTS, component_values, displacement_maps, field_on_image, field_on_model
from .model import coverage_model, coverage_percentages, distance_to_truth, shape_error, shape_view, vertices_on_phase
from .quality import camera_quality, consistency_summary, vertex_quality
from .strain import principal_glyphs, strain_maps

__all__ = [
    "COLUMN_IN", "PAGE_IN", "DisplayMesh", "decimate", "save_figure", "shell_axis",
    "mean_curves", "region_curves", "COMPONENTS", "component_values", "displacement_maps",
    "field_on_image", "field_on_model", "coverage_model", "coverage_percentages", "distance_to_truth",
    "shape_error", "shape_view", "vertices_on_phase", "camera_quality", "consistency_summary",
    "vertex_quality", "principal_glyphs", "strain_maps",
]

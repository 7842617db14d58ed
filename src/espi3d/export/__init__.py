"""Exports of the results: ParaView (XDMF), MATLAB (.mat), CSV tables, FE meshes (Abaqus, Gmsh) and PLY.

:func:`run_export` writes them into ``results/exports/`` (docs/exports.md); the format modules
(:mod:`.paraview`, :mod:`.tables`, :mod:`.mesh`) each take an :class:`espi3d.results.Results`.
"""

from .stage import FORMATS, ExportConfig, main_lines, parse_states, read_manifest, run_export

__all__ = ["ExportConfig", "run_export", "FORMATS", "parse_states", "read_manifest", "main_lines"]

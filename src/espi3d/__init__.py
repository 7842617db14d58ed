"""espi3d: full-field 3D displacement of inflated shells by multi-camera ESPI and multi-view 3D shape.

The package follows the paper's pipeline (Bianco et al.): phase (Eq. 1), shape (Eq. 4),
matching (Eq. 3, 5) and displacement (Eq. 2), then strain, exports and the report. Positions are
in millimetres in the world frame (WCS), displacements in nanometres, phases in radians.

The public API: :func:`run` (the whole chain, as ``espi3d run``), :func:`simulate` (the virtual
rig, as ``espi3d simulate``) and :func:`load_results` (the results of a run, lazily).
"""

__version__ = "0.1.0"

__all__ = ["__version__", "load_results", "run", "simulate", "RunConfig", "RigConfig"]


def __getattr__(name):
    # The public API at the top, imported on first use so that ``import espi3d`` stays light.
    if name == "load_results":
        from .results import load_results

        return load_results
    if name in ("run", "RunConfig"):
        from . import pipeline

        return getattr(pipeline, name)
    if name in ("simulate", "RigConfig"):
        from . import rig

        return getattr(rig, name)
    raise AttributeError(f"module 'espi3d' has no attribute {name!r}")

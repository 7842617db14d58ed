"""espi3d: full-field 3D displacement of inflated shells by multi-camera ESPI and multi-view 3D shape.

The package follows the paper's pipeline (Bianco et al.): phase (Eq. 1), shape (Eq. 4),
matching (Eq. 3, 5) and displacement (Eq. 2). Positions are in millimetres in the world
frame (WCS), displacements in nanometres, phases in radians.
"""

__version__ = "0.1.0"

"""Shape stage: multi-view 3D reconstruction, ground control points, dense cloud and mesh.

Section 2.1 (second half) and 3.1 of the paper, with pycolmap (COLMAP) for structure from
motion and OpenCV/SciPy for a CPU dense stage. Entry point: :func:`run_shape`.
"""

from .stage import ShapeConfig, run_shape

__all__ = ["ShapeConfig", "run_shape"]

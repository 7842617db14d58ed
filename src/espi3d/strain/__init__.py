"""Surface strain of the reconstructed shell (``espi3d strain``): per triangle and over a gauge.

>>> from espi3d.strain import build_gauge_operator, gauge_strain   # doctest: +SKIP
>>> op = build_gauge_operator(points_mm, normals, gauge_mm=0.5)     # doctest: +SKIP
>>> s = gauge_strain(op, u_nm, sigma_nm)                             # doctest: +SKIP

The pure kinematics and the gauge fit are in :mod:`espi3d.strain.core`; the stage that reads
``results/displacement.h5`` and writes ``results/strain.h5`` is :func:`run_strain`.
"""

from .core import (
    GaugeOperator,
    build_gauge_operator,
    gauge_gradient,
    gauge_strain,
    principal_2x2,
    remove_rigid_body,
    select_gauge,
    strain_from_gradient,
    tangent_basis,
    triangle_deformation,
)
from .stage import StrainConfig, run_strain

__all__ = [
    "GaugeOperator", "build_gauge_operator", "gauge_gradient", "gauge_strain", "principal_2x2",
    "remove_rigid_body", "select_gauge", "strain_from_gradient", "tangent_basis", "triangle_deformation",
    "StrainConfig", "run_strain",
]

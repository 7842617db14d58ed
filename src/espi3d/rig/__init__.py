"""The virtual ESPI-3D rig: simulated inflation tests with ground truth (``espi3d simulate``).

>>> from espi3d.rig import simulate, RigConfig            # doctest: +SKIP
>>> simulate("sim", RigConfig.preset("sclera", small=True))  # doctest: +SKIP

``true_displacement(rig, points_mm, state)`` evaluates the true displacement (nm) at any
surface points, where ``rig`` is the experiment folder, ``truth/rig.json`` (path or parsed) or
the :class:`RigConfig`; ``true_phase(rig, camera, state)`` gives the (H, W) truth phase change of
a camera's pixels (what Eq. (1) minus state 0 should give; NaN off the specimen);
``true_strain(rig, points_mm, state)`` the true surface strain of the field (Green-Lagrange).

The rig family (:data:`RIGS`, ``espi3d simulate --rig NAME``): named sets of RigConfig changes
(3-6 cameras, camera angle, wavelength, principal-point offsets, beam tilt, marker design and
layout, a tilted stump with steep flanks, a rim seen at grazing angles), built by
``rig_preset(name, small=True)``; ``true_regions(rig, points_mm)`` masks the rim and stump
regions where their accuracy is scored separately.
"""

from .config import RIGS, SPECIMENS, RigConfig, beam_direction, rig_preset
from .espi import true_phase
from .loading import schedule, true_displacement
from .regions import true_regions
from .strain_truth import true_strain
from .writer import simulate

__all__ = ["RigConfig", "SPECIMENS", "RIGS", "rig_preset", "beam_direction", "simulate", "true_displacement",
           "true_phase", "schedule", "true_strain", "true_regions"]
